//! CSV events: an optional `t_us,x,y,p` header line, `#` comment lines, then one
//! `t_us,x,y,p` event a line (p is 0 or 1), in non-decreasing time.

use super::{Ctx, Event, Geometry, Problem, TraceError};

/// The header line our writer emits and the reader accepts.
pub const HEADER: &str = "t_us,x,y,p";

/// CSV decoder state.
pub(crate) struct CsvDecoder {
    width: u32,
    height: u32,
    lines: u64,
    /// Lines that carried events or the header: a bad first data line is "garbage after
    /// the header" rather than one corrupt line among good ones.
    seen_data: bool,
    last_t: u64,
}

fn num(s: &[u8]) -> Option<u64> {
    let s = s.trim_ascii();
    if s.is_empty() || s.len() > 19 {
        return None;
    }
    let mut v = 0u64;
    for &b in s {
        if !b.is_ascii_digit() {
            return None;
        }
        v = v * 10 + (b - b'0') as u64;
    }
    Some(v)
}

impl CsvDecoder {
    pub fn new(g: Geometry) -> Self {
        CsvDecoder {
            width: g.width as u32,
            height: g.height as u32,
            lines: 0,
            seen_data: false,
            last_t: 0,
        }
    }

    fn line(
        &mut self,
        line: &[u8],
        off: u64,
        ctx: &mut Ctx,
        out: &mut Vec<Event>,
    ) -> Result<(), TraceError> {
        self.lines += 1;
        let line = line.strip_suffix(b"\r").unwrap_or(line);
        if line.trim_ascii().is_empty() || line.first() == Some(&b'#') {
            return Ok(());
        }
        if self.lines == 1 && line.trim_ascii() == HEADER.as_bytes() {
            return Ok(());
        }
        let mut f = line.split(|&b| b == b',');
        let (t, x, y, p) = (f.next(), f.next(), f.next(), f.next());
        let parsed = match (
            t.and_then(num),
            x.and_then(num),
            y.and_then(num),
            p.and_then(num),
        ) {
            (Some(t), Some(x), Some(y), Some(p)) if f.next().is_none() && p <= 1 => {
                Some((t, x, y, p))
            }
            _ => None,
        };
        let Some((t, x, y, p)) = parsed else {
            let kind = if self.seen_data {
                Problem::CorruptWord
            } else {
                Problem::GarbageAfterHeader
            };
            let n = self.lines;
            let text = String::from_utf8_lossy(&line[..line.len().min(60)]).into_owned();
            return ctx.problem(kind, off, || {
                format!("line {n} is not `t_us,x,y,p` with p 0 or 1: {text:?}")
            });
        };
        self.seen_data = true;
        if x >= self.width as u64 || y >= self.height as u64 {
            let (w, h) = (self.width, self.height);
            return ctx.problem(Problem::OutOfRange, off, || {
                format!("event at x={x} y={y} outside the {w}x{h} sensor")
            });
        }
        if t < self.last_t {
            let last = self.last_t;
            return ctx.problem(Problem::TimeBackwards, off, || {
                format!("event at {t} us after one at {last} us")
            });
        }
        self.last_t = t;
        out.push(Event {
            t_us: t,
            x: x as u16,
            y: y as u16,
            p: p as u8,
        });
        Ok(())
    }

    /// Decodes whole lines of `data` (file offset `offset`), returns the bytes consumed.
    pub fn decode(
        &mut self,
        data: &[u8],
        offset: u64,
        eof: bool,
        ctx: &mut Ctx,
        out: &mut Vec<Event>,
    ) -> Result<usize, TraceError> {
        let mut pos = 0;
        while let Some(nl) = data[pos..].iter().position(|&b| b == b'\n') {
            self.line(&data[pos..pos + nl], offset + pos as u64, ctx, out)?;
            pos += nl + 1;
        }
        if pos == 0 && !eof && !data.is_empty() {
            // A whole buffer without a newline: no CSV event line is that long.
            ctx.problem(Problem::CorruptWord, offset, || {
                "line longer than 256 KiB".to_string()
            })?;
            return Ok(data.len());
        }
        if eof && pos < data.len() {
            let rest = &data[pos..];
            let fields = rest.split(|&b| b == b',').count();
            if fields == 4 && rest.split(|&b| b == b',').all(|f| num(f).is_some()) {
                self.line(rest, offset + pos as u64, ctx, out)?;
            } else {
                ctx.problem(Problem::Truncated, offset + pos as u64, || {
                    "file ends inside a line".to_string()
                })?;
            }
            return Ok(data.len());
        }
        Ok(pos)
    }
}
