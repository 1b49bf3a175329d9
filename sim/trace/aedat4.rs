//! iniVation AEDAT 4.0: `#!AER-DAT4.0\r\n`, a 32-bit header length, an `IOHeader`
//! flatbuffer (compression, data-table position, an XML description of the streams), then
//! packets of a 32-bit stream id, a 32-bit byte length and a (maybe LZ4-framed)
//! size-prefixed flatbuffer. Polarity packets (`EVTS`) hold a vector of 16-byte structs
//! `{t: i64, x: i16, y: i16, on: bool}`; frames, IMU and trigger packets are skipped and
//! counted in [`super::Stats::other`].
//!
//! The flatbuffers are read by a small hand-parse with a bounds check at every step: only
//! two tables of one or three fields are needed, not worth a generated schema.

use std::io::Read;

use super::{Ctx, Event, Geometry, Input, Problem, TraceError};

/// Longest IOHeader accepted.
const MAX_HEADER: u32 = 1 << 20;
/// Longest packet accepted, compressed or not.
const MAX_PACKET: u32 = 64 << 20;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Compression {
    None,
    Lz4,
}

#[derive(Debug, Clone)]
struct Stream {
    id: i32,
    kind: String,
}

/// AEDAT 4.0 decoder state.
pub(crate) struct Aedat4Decoder {
    compression: Compression,
    /// File offset where packets stop (the data table), if the header gives one.
    data_end: Option<u64>,
    streams: Vec<Stream>,
    width: u32,
    height: u32,
    packets: u64,
    last_t: u64,
    raw: Vec<u8>,
    plain: Vec<u8>,
}

fn rd<const N: usize>(b: &[u8], p: usize) -> Option<[u8; N]> {
    b.get(p..p.checked_add(N)?)?.try_into().ok()
}
fn u16_at(b: &[u8], p: usize) -> Option<u16> {
    rd::<2>(b, p).map(u16::from_le_bytes)
}
fn u32_at(b: &[u8], p: usize) -> Option<u32> {
    rd::<4>(b, p).map(u32::from_le_bytes)
}
fn i32_at(b: &[u8], p: usize) -> Option<i32> {
    rd::<4>(b, p).map(i32::from_le_bytes)
}
fn i64_at(b: &[u8], p: usize) -> Option<i64> {
    rd::<8>(b, p).map(i64::from_le_bytes)
}
/// Follows a flatbuffers `uoffset` stored at `p`.
fn deref(b: &[u8], p: usize) -> Option<usize> {
    let t = p.checked_add(u32_at(b, p)? as usize)?;
    (t < b.len()).then_some(t)
}
/// Absolute position of field `i` of the table at `table`, None when absent.
fn field(b: &[u8], table: usize, i: usize) -> Option<usize> {
    let soff = i32_at(b, table)? as i64;
    let vt = usize::try_from(table as i64 - soff).ok()?;
    let vt_len = u16_at(b, vt)? as usize;
    let slot = 4 + 2 * i;
    if slot + 2 > vt_len {
        return None;
    }
    let fo = u16_at(b, vt + slot)? as usize;
    (fo != 0).then_some(table + fo)
}
fn string(b: &[u8], p: usize) -> Option<&[u8]> {
    let s = deref(b, p)?;
    let n = u32_at(b, s)? as usize;
    b.get(s + 4..(s + 4).checked_add(n)?)
}

/// The value of `<attr key="KEY" ...>VALUE</attr>` in `xml`.
fn attr<'a>(xml: &'a str, key: &str) -> Option<&'a str> {
    let pat = format!("key=\"{key}\"");
    let at = xml.find(&pat)?;
    let rest = &xml[at..];
    let v0 = rest.find('>')? + 1;
    let v1 = rest[v0..].find('<')?;
    Some(rest[v0..v0 + v1].trim())
}

/// Streams declared in the `outInfo` node: `(id, type identifier, sizeX, sizeY)`.
fn parse_streams(xml: &str) -> Vec<(i32, String, Option<u32>, Option<u32>)> {
    let mut starts = Vec::new();
    let mut from = 0;
    while let Some(i) = xml[from..].find("<node name=\"") {
        let at = from + i;
        let name_end = xml[at + 12..].find('"').map(|e| at + 12 + e);
        if let Some(e) = name_end {
            let name = &xml[at + 12..e];
            let tag_end = xml[e..].find('>').map(|t| e + t).unwrap_or(e);
            let tag = &xml[at..tag_end];
            if let Ok(id) = name.parse::<i32>() {
                if tag.contains("outInfo/") && !tag.contains("/info/") {
                    starts.push((at, id));
                }
            }
        }
        from = at + 12;
    }
    let mut out = Vec::new();
    for (k, &(at, id)) in starts.iter().enumerate() {
        let end = starts.get(k + 1).map(|s| s.0).unwrap_or(xml.len());
        let body = &xml[at..end];
        let kind = attr(body, "typeIdentifier").unwrap_or("").to_string();
        let sx = attr(body, "sizeX").and_then(|v| v.parse().ok());
        let sy = attr(body, "sizeY").and_then(|v| v.parse().ok());
        out.push((id, kind, sx, sy));
    }
    out
}

impl Aedat4Decoder {
    /// Reads the IOHeader (the magic is already consumed).
    pub fn new(
        input: &mut Input,
        ctx: &mut Ctx,
        geometry: Option<Geometry>,
    ) -> Result<(Aedat4Decoder, Geometry), TraceError> {
        let at = input.offset;
        if !input.want(4).map_err(|e| ctx.io(at, e))? {
            return Err(ctx.header(at, "file ends before the AEDAT 4.0 header length"));
        }
        let len = u32::from_le_bytes(input.data()[..4].try_into().expect("4 bytes"));
        input.consume(4);
        if len > MAX_HEADER {
            return Err(ctx.header(at, format!("IOHeader length {len} is over 1 MiB")));
        }
        let mut hdr = Vec::new();
        if !input
            .read_into(len as u64, &mut hdr)
            .map_err(|e| ctx.io(input.offset, e))?
        {
            return Err(ctx.header(at + 4, "file ends inside the IOHeader"));
        }
        let bad = |what: &str| ctx.header(at + 4, format!("malformed IOHeader: {what}"));
        let root = deref(&hdr, 0).ok_or_else(|| bad("root offset"))?;
        let compression = match field(&hdr, root, 0) {
            None => 0,
            Some(p) => i32_at(&hdr, p).ok_or_else(|| bad("compression"))?,
        };
        let compression = match compression {
            0 => Compression::None,
            1 | 2 => Compression::Lz4,
            3 | 4 => {
                return Err(ctx.header(
                    at + 4,
                    "zstd-compressed AEDAT 4.0 is not supported (re-record with LZ4 or none)",
                ))
            }
            c => return Err(bad(&format!("unknown compression {c}"))),
        };
        let data_end = match field(&hdr, root, 1) {
            None => None,
            Some(p) => {
                let v = i64_at(&hdr, p).ok_or_else(|| bad("dataTablePosition"))?;
                u64::try_from(v).ok().filter(|&v| v > 0)
            }
        };
        let xml = match field(&hdr, root, 2) {
            None => return Err(bad("no infoNode")),
            Some(p) => string(&hdr, p).ok_or_else(|| bad("infoNode string"))?,
        };
        let xml = String::from_utf8_lossy(xml);
        let declared = parse_streams(&xml);
        let evts = declared.iter().find(|s| s.1 == "EVTS");
        let g =
            match (geometry, evts) {
                (Some(g), _) => g,
                (None, Some((_, _, Some(w), Some(h))))
                    if (1..=65535).contains(w) && (1..=65535).contains(h) =>
                {
                    Geometry {
                        width: *w as u16,
                        height: *h as u16,
                    }
                }
                _ => return Err(ctx.header(
                    at + 4,
                    "no polarity stream with sizeX/sizeY in the AEDAT 4.0 header: give --geometry",
                )),
            };
        // A data-table position inside the header cannot be right: ignore it rather than
        // silently read nothing.
        let data_end = data_end.filter(|&e| e > input.offset);
        let streams = declared
            .into_iter()
            .map(|(id, kind, _, _)| Stream { id, kind })
            .collect();
        Ok((
            Aedat4Decoder {
                compression,
                data_end,
                streams,
                width: g.width as u32,
                height: g.height as u32,
                packets: 0,
                last_t: 0,
                raw: Vec::new(),
                plain: Vec::new(),
            },
            g,
        ))
    }

    /// Reads one packet; returns false at the end of the packets.
    pub fn next_packet(
        &mut self,
        input: &mut Input,
        ctx: &mut Ctx,
        out: &mut Vec<Event>,
    ) -> Result<bool, TraceError> {
        let at = input.offset;
        if self.data_end.is_some_and(|e| at >= e) {
            return Ok(false);
        }
        if !input.want(8).map_err(|e| ctx.io(at, e))? {
            if !input.data().is_empty() {
                let n = input.data().len();
                ctx.problem(Problem::Truncated, at, || {
                    "file ends inside a packet header".to_string()
                })?;
                input.consume(n);
            }
            return Ok(false);
        }
        let d = input.data();
        let id = i32::from_le_bytes(d[..4].try_into().expect("4 bytes"));
        let size = u32::from_le_bytes(d[4..8].try_into().expect("4 bytes"));
        let first = self.packets == 0;
        self.packets += 1;
        let stream = self.streams.iter().find(|s| s.id == id).cloned();
        if stream.is_none() || size > MAX_PACKET {
            let problem = if first {
                Problem::GarbageAfterHeader
            } else {
                Problem::CorruptWord
            };
            ctx.problem(problem, at, || {
                format!(
                    "packet header with stream id {id} and size {size} matches no declared stream"
                )
            })?;
            // Lenient: nothing tells where the next packet starts; stop here.
            let n = input.data().len();
            input.consume(n);
            return Ok(false);
        }
        input.consume(8);
        self.raw.clear();
        if !input
            .read_into(size as u64, &mut self.raw)
            .map_err(|e| ctx.io(input.offset, e))?
        {
            ctx.problem(Problem::Truncated, at, || {
                format!("file ends inside a packet of {size} bytes")
            })?;
            return Ok(false);
        }
        let stream = stream.expect("checked above");
        if stream.kind != "EVTS" {
            ctx.stats.other += 1;
            return Ok(true);
        }
        let raw = std::mem::take(&mut self.raw);
        let plain = std::mem::take(&mut self.plain);
        let r = self.decode_packet(&raw, plain, at, ctx, out);
        self.raw = raw;
        r
    }

    fn decode_packet(
        &mut self,
        raw: &[u8],
        mut plain: Vec<u8>,
        at: u64,
        ctx: &mut Ctx,
        out: &mut Vec<Event>,
    ) -> Result<bool, TraceError> {
        let buf: &[u8] = match self.compression {
            Compression::None => raw,
            Compression::Lz4 => {
                plain.clear();
                let dec = lz4_flex::frame::FrameDecoder::new(raw);
                if let Err(e) = dec.take(MAX_PACKET as u64).read_to_end(&mut plain) {
                    self.plain = plain;
                    ctx.problem(Problem::CorruptWord, at, || {
                        format!("LZ4 frame does not decompress: {e}")
                    })?;
                    return Ok(true);
                }
                &plain
            }
        };
        let r = self.events(buf, at, ctx, out);
        self.plain = plain;
        r?;
        Ok(true)
    }

    fn events(
        &mut self,
        b: &[u8],
        at: u64,
        ctx: &mut Ctx,
        out: &mut Vec<Event>,
    ) -> Result<(), TraceError> {
        // Size-prefixed flatbuffer: skip the 4-byte prefix.
        let vec = (|| {
            let b = b.get(4..)?;
            let root = deref(b, 0)?;
            let v = deref(b, field(b, root, 0)?)?;
            let n = u32_at(b, v)? as usize;
            let elems = b.get(v + 4..(v + 4).checked_add(n.checked_mul(16)?)?)?;
            Some(elems)
        })();
        let Some(elems) = vec else {
            return ctx.problem(Problem::CorruptWord, at, || {
                "polarity packet is not a well-formed EventPacket flatbuffer".to_string()
            });
        };
        out.reserve(elems.len() / 16);
        for e in elems.chunks_exact(16) {
            let t = i64::from_le_bytes(e[..8].try_into().expect("8 bytes"));
            let x = i16::from_le_bytes([e[8], e[9]]);
            let y = i16::from_le_bytes([e[10], e[11]]);
            let on = e[12];
            if t < 0 || on > 1 {
                ctx.problem(Problem::CorruptWord, at, || {
                    format!("event with t={t} on={on} in the packet")
                })?;
                continue;
            }
            let t = t as u64;
            if x < 0 || y < 0 || x as u32 >= self.width || y as u32 >= self.height {
                let (w, h) = (self.width, self.height);
                ctx.problem(Problem::OutOfRange, at, || {
                    format!("event at x={x} y={y} outside the {w}x{h} sensor, in the packet")
                })?;
                continue;
            }
            if t < self.last_t {
                let last = self.last_t;
                ctx.problem(Problem::TimeBackwards, at, || {
                    format!("event at {t} us after one at {last} us, in the packet")
                })?;
                continue;
            }
            self.last_t = t;
            out.push(Event {
                t_us: t,
                x: x as u16,
                y: y as u16,
                p: on,
            });
        }
        Ok(())
    }
}
