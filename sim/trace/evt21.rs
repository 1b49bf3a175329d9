//! Prophesee EVT 2.1: 64-bit little-endian words, type in bits 63..60.
//!
//! | type | name | payload |
//! |---|---|---|
//! | 0x0 / 0x1 | EVT_NEG / EVT_POS | time low in 59..54, x base in 53..43, y in 42..32, 32-bit mask of x base + i |
//! | 0x8 | EVT_TIME_HIGH | time bits 33..6 in 59..32 |
//! | 0xA | EXT_TRIGGER | trigger edge |
//! | 0xE / 0xF | OTHERS / CONTINUED | vendor data |
//!
//! The "legacy" variant (`% format EVT21;endianness=legacy`) swaps the two 32-bit halves.

use super::evt2::WRAP_THRESHOLD_28;
use super::{Ctx, Event, Geometry, Problem, TraceError};

/// EVT 2.1 decoder state.
pub(crate) struct Evt21Decoder {
    width: u32,
    height: u32,
    legacy: bool,
    started: bool,
    time_high: u32,
    loops: u64,
    last_t: u64,
}

impl Evt21Decoder {
    pub fn new(g: Geometry, legacy: bool) -> Self {
        Evt21Decoder {
            width: g.width as u32,
            height: g.height as u32,
            legacy,
            started: false,
            time_high: 0,
            loops: 0,
            last_t: 0,
        }
    }

    fn base(&self) -> u64 {
        (self.loops << 34) + ((self.time_high as u64) << 6)
    }

    /// Decodes whole words of `data` (file offset `offset`), returns the bytes consumed.
    pub fn decode(
        &mut self,
        data: &[u8],
        offset: u64,
        eof: bool,
        ctx: &mut Ctx,
        out: &mut Vec<Event>,
    ) -> Result<usize, TraceError> {
        let n = data.len() & !7;
        let mut base = self.base();
        for (k, c) in data[..n].chunks_exact(8).enumerate() {
            let mut w = u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]);
            if self.legacy {
                w = w.rotate_left(32);
            }
            let kind = (w >> 60) as u32;
            let off = || offset + 8 * k as u64;
            if !self.started {
                if kind == 0x8 {
                    self.started = true;
                    self.time_high = ((w >> 32) & 0x0fff_ffff) as u32;
                    base = self.base();
                    self.last_t = base;
                } else {
                    ctx.problem(Problem::GarbageAfterHeader, off(), || {
                        format!("EVT 2.1 data must start with EVT_TIME_HIGH, found word {w:#018x}")
                    })?;
                }
                continue;
            }
            match kind {
                0x0 | 0x1 => {
                    let t = base + ((w >> 54) & 63);
                    let x0 = ((w >> 43) & 0x7ff) as u32;
                    let y = ((w >> 32) & 0x7ff) as u32;
                    let mut m = w as u32;
                    if t < self.last_t {
                        let last = self.last_t;
                        ctx.problem(Problem::TimeBackwards, off(), || {
                            format!("CD vector at {t} us after one at {last} us")
                        })?;
                        continue;
                    }
                    self.last_t = t;
                    if y >= self.height || (m != 0 && x0 + 31 - m.leading_zeros() >= self.width) {
                        let (wd, ht) = (self.width, self.height);
                        ctx.problem(Problem::OutOfRange, off(), || {
                            format!("CD vector at x={x0}.. y={y} outside the {wd}x{ht} sensor")
                        })?;
                        if y >= self.height {
                            continue;
                        }
                        // Lenient: keep the bits that are inside.
                        let inside = self.width.saturating_sub(x0).min(32);
                        m &= if inside >= 32 {
                            u32::MAX
                        } else {
                            (1u32 << inside) - 1
                        };
                    }
                    while m != 0 {
                        let b = m.trailing_zeros();
                        m &= m - 1;
                        out.push(Event {
                            t_us: t,
                            x: (x0 + b) as u16,
                            y: y as u16,
                            p: kind as u8,
                        });
                    }
                }
                0x8 => {
                    let h = ((w >> 32) & 0x0fff_ffff) as u32;
                    if h >= self.time_high {
                        self.time_high = h;
                    } else if self.time_high - h >= WRAP_THRESHOLD_28 {
                        self.loops += 1;
                        self.time_high = h;
                    } else {
                        let prev = self.time_high;
                        ctx.problem(Problem::TimeBackwards, off(), || {
                            format!("EVT_TIME_HIGH goes back from {prev:#x} to {h:#x}")
                        })?;
                    }
                    base = self.base();
                }
                0xA | 0xE | 0xF => ctx.stats.other += 1,
                _ => {
                    ctx.problem(Problem::CorruptWord, off(), || {
                        format!("word {w:#018x} has undefined EVT 2.1 type {kind:#x}")
                    })?;
                }
            }
        }
        if eof && data.len() > n {
            ctx.problem(Problem::Truncated, offset + n as u64, || {
                "file ends inside a 64-bit EVT 2.1 word".to_string()
            })?;
            return Ok(data.len());
        }
        Ok(n)
    }
}
