//! Prophesee EVT 3.0: 16-bit little-endian words, type in bits 15..12, decoded as a state
//! machine (the row, the vector base and the time are states that later words use).
//!
//! | type | name | payload |
//! |---|---|---|
//! | 0x0 | EVT_ADDR_Y | y in 10..0 (bit 11: system type) |
//! | 0x1 | EVT_ADDR_Y of exposure-measurement events (ATIS) | ignored |
//! | 0x2 | EVT_ADDR_X | x in 10..0, polarity in 11: one event |
//! | 0x3 | VECT_BASE_X | x in 10..0, polarity in 11 |
//! | 0x4 | VECT_12 | 12-bit mask from the base; base += 12 |
//! | 0x5 | VECT_8 | 8-bit mask from the base; base += 8 |
//! | 0x6 | EVT_TIME_LOW | time bits 11..0 |
//! | 0x7 | CONTINUED_4 | payload of the preceding OTHERS |
//! | 0x8 | EVT_TIME_HIGH | time bits 23..12; wraps every 16.777 s |
//! | 0xA | EXT_TRIGGER | trigger edge |
//! | 0xE | OTHERS | rate-control counters and such |
//! | 0xF | CONTINUED_12 | payload of the preceding OTHERS |

use super::{Ctx, Event, Geometry, Problem, TraceError};

/// A drop of the time-high counter by at least this much is a wrap, not time going back
/// (openeb's rule: half the 12-bit range).
const WRAP_THRESHOLD: u16 = 1 << 11;

/// EVT 3.0 decoder state.
pub(crate) struct Evt3Decoder {
    width: u32,
    height: u16,
    time_base_us: u64,
    started: bool,
    y: u16,
    /// The row is a change-detection row inside the sensor.
    y_ok: bool,
    have_y: bool,
    is_cd: bool,
    base_x: u32,
    base_p: u8,
    time_high: u16,
    loops: u64,
    t: u64,
}

impl Evt3Decoder {
    pub fn new(g: Geometry, time_base_us: u64) -> Self {
        Evt3Decoder {
            width: g.width as u32,
            height: g.height,
            time_base_us,
            started: false,
            y: 0,
            y_ok: false,
            have_y: false,
            is_cd: true,
            base_x: 0,
            base_p: 0,
            time_high: 0,
            loops: 0,
            t: 0,
        }
    }

    fn time_of(&self, high: u16, low: u16) -> u64 {
        self.time_base_us + (self.loops << 24) + ((high as u64) << 12) + low as u64
    }

    #[cold]
    fn bad_event(&self, ctx: &mut Ctx, off: u64, x: u32, what: &str) -> Result<(), TraceError> {
        if !self.have_y {
            return ctx.problem(Problem::CorruptWord, off, || {
                format!("{what} before any EVT_ADDR_Y")
            });
        }
        let (w, h, y) = (self.width, self.height, self.y);
        ctx.problem(Problem::OutOfRange, off, || {
            format!("{what} at x={x} y={y} outside the {w}x{h} sensor")
        })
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
        let n = data.len() & !1;
        out.reserve(n / 2);
        let mut i = 0;
        while i < n {
            let w = u16::from_le_bytes([data[i], data[i + 1]]);
            let off = offset + i as u64;
            i += 2;
            let kind = w >> 12;
            if !self.started {
                if kind == 0x8 {
                    self.started = true;
                    self.time_high = w & 0xfff;
                    self.t = self.time_of(self.time_high, 0);
                } else {
                    ctx.problem(Problem::GarbageAfterHeader, off, || {
                        format!("EVT 3.0 data must start with EVT_TIME_HIGH, found word {w:#06x}")
                    })?;
                }
                continue;
            }
            match kind {
                0x2 => {
                    let x = (w & 0x7ff) as u32;
                    if x < self.width && self.y_ok {
                        out.push(Event {
                            t_us: self.t,
                            x: x as u16,
                            y: self.y,
                            p: ((w >> 11) & 1) as u8,
                        });
                    } else if self.is_cd {
                        self.bad_event(ctx, off, x, "EVT_ADDR_X")?;
                    } else {
                        ctx.stats.other += 1;
                    }
                }
                0x6 => {
                    let t = self.time_of(self.time_high, w & 0xfff);
                    if t >= self.t {
                        self.t = t;
                    } else {
                        let prev = self.t;
                        ctx.problem(Problem::TimeBackwards, off, || {
                            format!("EVT_TIME_LOW goes back from {prev} us to {t} us")
                        })?;
                    }
                }
                0x0 => {
                    self.y = w & 0x7ff;
                    self.have_y = true;
                    self.is_cd = true;
                    self.y_ok = self.y < self.height;
                }
                0x3 => {
                    self.base_x = (w & 0x7ff) as u32;
                    self.base_p = ((w >> 11) & 1) as u8;
                }
                0x4 | 0x5 => {
                    let (mut m, step) = if kind == 0x4 {
                        (w & 0xfff, 12)
                    } else {
                        (w & 0xff, 8)
                    };
                    if self.is_cd {
                        let base = self.base_x;
                        if base + step <= self.width && self.y_ok {
                            while m != 0 {
                                let b = m.trailing_zeros();
                                m &= m - 1;
                                out.push(Event {
                                    t_us: self.t,
                                    x: (base + b) as u16,
                                    y: self.y,
                                    p: self.base_p,
                                });
                            }
                        } else {
                            while m != 0 {
                                let b = m.trailing_zeros();
                                m &= m - 1;
                                let x = base + b;
                                if x < self.width && self.y_ok {
                                    out.push(Event {
                                        t_us: self.t,
                                        x: x as u16,
                                        y: self.y,
                                        p: self.base_p,
                                    });
                                } else {
                                    self.bad_event(ctx, off, x, "VECT")?;
                                }
                            }
                        }
                    } else {
                        ctx.stats.other += 1;
                    }
                    self.base_x += step;
                }
                0x8 => {
                    let h = w & 0xfff;
                    if h >= self.time_high {
                        if h != self.time_high {
                            self.time_high = h;
                            self.t = self.time_of(h, 0);
                        }
                    } else if self.time_high - h >= WRAP_THRESHOLD {
                        self.loops += 1;
                        self.time_high = h;
                        self.t = self.time_of(h, 0);
                    } else {
                        let (prev, now) = (self.time_high, h);
                        ctx.problem(Problem::TimeBackwards, off, || {
                            format!("EVT_TIME_HIGH goes back from {prev:#05x} to {now:#05x}")
                        })?;
                    }
                }
                0x1 => {
                    self.is_cd = false;
                    self.y_ok = false;
                    ctx.stats.other += 1;
                }
                0x7 | 0xA | 0xE | 0xF => ctx.stats.other += 1,
                _ => {
                    ctx.problem(Problem::CorruptWord, off, || {
                        format!("word {w:#06x} has undefined EVT 3.0 type {kind:#x}")
                    })?;
                }
            }
        }
        if eof && data.len() > n {
            ctx.problem(Problem::Truncated, offset + n as u64, || {
                "file ends inside a 16-bit EVT 3.0 word".to_string()
            })?;
            return Ok(data.len());
        }
        Ok(n)
    }
}
