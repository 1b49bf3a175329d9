//! Prophesee legacy `.dat`: a `%` text header, then one byte of event type and one of event
//! size (8), then 8-byte little-endian records: a 32-bit timestamp (us) and a 32-bit word
//! with x in bits 13..0, y in 27..14 and polarity in 31..28.

use super::{Ctx, Event, Geometry, Problem, TraceError};

/// Legacy `.dat` decoder state.
pub(crate) struct DatDecoder {
    width: u32,
    height: u32,
    started: bool,
    loops: u64,
    last_ts: u32,
    last_t: u64,
}

impl DatDecoder {
    pub fn new(g: Geometry) -> Self {
        DatDecoder {
            width: g.width as u32,
            height: g.height as u32,
            started: false,
            loops: 0,
            last_ts: 0,
            last_t: 0,
        }
    }

    /// Decodes whole records of `data` (file offset `offset`), returns the bytes consumed.
    pub fn decode(
        &mut self,
        data: &[u8],
        offset: u64,
        eof: bool,
        ctx: &mut Ctx,
        out: &mut Vec<Event>,
    ) -> Result<usize, TraceError> {
        let mut start = 0;
        if !self.started {
            if data.len() < 2 {
                ctx.problem(Problem::Truncated, offset, || {
                    "file ends before the event type and size bytes".to_string()
                })?;
                return Ok(data.len());
            }
            let (ty, size) = (data[0], data[1]);
            if size != 8 || !(ty == 0x00 || ty == 0x0c) {
                ctx.problem(Problem::GarbageAfterHeader, offset, || {
                    format!("expected event type 0x0c and size 8 after the header, found {ty:#04x} and {size}")
                })?;
            }
            self.started = true;
            start = 2;
        }
        let body = &data[start..];
        let n = body.len() & !7;
        out.reserve(n / 8);
        for (k, c) in body[..n].chunks_exact(8).enumerate() {
            let ts = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            let w = u32::from_le_bytes([c[4], c[5], c[6], c[7]]);
            let x = w & 0x3fff;
            let y = (w >> 14) & 0x3fff;
            let p = w >> 28;
            // 32-bit microseconds wrap every 71.6 minutes.
            let mut loops = self.loops;
            if ts < self.last_ts && self.last_ts - ts >= 1 << 31 {
                loops += 1;
            }
            let t = (loops << 32) + ts as u64;
            if x < self.width && y < self.height && p <= 1 && t >= self.last_t {
                self.loops = loops;
                self.last_ts = ts;
                self.last_t = t;
                out.push(Event {
                    t_us: t,
                    x: x as u16,
                    y: y as u16,
                    p: p as u8,
                });
                continue;
            }
            let off = offset + (start + 8 * k) as u64;
            let (wd, ht, last) = (self.width, self.height, self.last_t);
            if p > 1 {
                ctx.problem(Problem::CorruptWord, off, || {
                    format!("record with polarity field {p}")
                })?;
            } else if t < last {
                ctx.problem(Problem::TimeBackwards, off, || {
                    format!("record at {t} us after one at {last} us")
                })?;
            } else {
                ctx.problem(Problem::OutOfRange, off, || {
                    format!("record at x={x} y={y} outside the {wd}x{ht} sensor")
                })?;
            }
        }
        if eof && body.len() > n {
            ctx.problem(Problem::Truncated, offset + (start + n) as u64, || {
                "file ends inside an 8-byte record".to_string()
            })?;
            return Ok(data.len());
        }
        Ok(start + n)
    }
}
