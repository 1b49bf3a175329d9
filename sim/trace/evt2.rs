//! Prophesee EVT 2.0: 32-bit little-endian words, type in bits 31..28.
//!
//! | type | name | payload |
//! |---|---|---|
//! | 0x0 / 0x1 | CD_OFF / CD_ON | time low in 27..22, x in 21..11, y in 10..0 |
//! | 0x8 | EVT_TIME_HIGH | time bits 33..6 in 27..0 |
//! | 0xA | EXT_TRIGGER | trigger edge |
//! | 0xE / 0xF | OTHERS / CONTINUED | vendor data |

use super::{Ctx, Event, Geometry, Problem, TraceError};

/// Time-high drops by at least half its range are wraps (every 2^34 us, about 4.8 h).
pub(crate) const WRAP_THRESHOLD_28: u32 = 1 << 27;

/// EVT 2.0 decoder state.
pub(crate) struct Evt2Decoder {
    width: u32,
    height: u32,
    started: bool,
    time_high: u32,
    loops: u64,
    /// Time of the last event, for the monotonicity check.
    last_t: u64,
}

impl Evt2Decoder {
    pub fn new(g: Geometry) -> Self {
        Evt2Decoder {
            width: g.width as u32,
            height: g.height as u32,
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
        let n = data.len() & !3;
        out.reserve(n / 4);
        let mut base = self.base();
        for (k, c) in data[..n].chunks_exact(4).enumerate() {
            let w = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            let kind = w >> 28;
            if !self.started {
                if kind == 0x8 {
                    self.started = true;
                    self.time_high = w & 0x0fff_ffff;
                    base = self.base();
                    self.last_t = base;
                } else {
                    let off = offset + 4 * k as u64;
                    ctx.problem(Problem::GarbageAfterHeader, off, || {
                        format!("EVT 2.0 data must start with EVT_TIME_HIGH, found word {w:#010x}")
                    })?;
                }
                continue;
            }
            match kind {
                0x0 | 0x1 => {
                    let t = base + ((w >> 22) & 63) as u64;
                    let x = (w >> 11) & 0x7ff;
                    let y = w & 0x7ff;
                    if x < self.width && y < self.height && t >= self.last_t {
                        self.last_t = t;
                        out.push(Event {
                            t_us: t,
                            x: x as u16,
                            y: y as u16,
                            p: kind as u8,
                        });
                    } else {
                        let off = offset + 4 * k as u64;
                        let (wd, ht, last) = (self.width, self.height, self.last_t);
                        if t < last {
                            ctx.problem(Problem::TimeBackwards, off, || {
                                format!("CD event at {t} us after one at {last} us")
                            })?;
                        } else {
                            ctx.problem(Problem::OutOfRange, off, || {
                                format!("CD event at x={x} y={y} outside the {wd}x{ht} sensor")
                            })?;
                        }
                    }
                }
                0x8 => {
                    let h = w & 0x0fff_ffff;
                    if h >= self.time_high {
                        self.time_high = h;
                    } else if self.time_high - h >= WRAP_THRESHOLD_28 {
                        self.loops += 1;
                        self.time_high = h;
                    } else {
                        let off = offset + 4 * k as u64;
                        let prev = self.time_high;
                        ctx.problem(Problem::TimeBackwards, off, || {
                            format!("EVT_TIME_HIGH goes back from {prev:#x} to {h:#x}")
                        })?;
                    }
                    base = self.base();
                }
                0xA | 0xE | 0xF => ctx.stats.other += 1,
                _ => {
                    let off = offset + 4 * k as u64;
                    ctx.problem(Problem::CorruptWord, off, || {
                        format!("word {w:#010x} has undefined EVT 2.0 type {kind:#x}")
                    })?;
                }
            }
        }
        if eof && data.len() > n {
            ctx.problem(Problem::Truncated, offset + n as u64, || {
                "file ends inside a 32-bit EVT 2.0 word".to_string()
            })?;
            return Ok(data.len());
        }
        Ok(n)
    }
}
