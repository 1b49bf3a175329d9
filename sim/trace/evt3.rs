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
        // Saturating: the base comes from the header, which nobody vouches for.
        self.time_base_us
            .saturating_add(self.loops << 24)
            .saturating_add(((high as u64) << 12) + low as u64)
    }

    #[cold]
    #[allow(clippy::too_many_arguments)]
    fn bad_event(
        &self,
        ctx: &mut Ctx,
        off: u64,
        x: u32,
        y: u16,
        have_y: bool,
        what: &str,
    ) -> Result<(), TraceError> {
        if !have_y {
            return ctx.problem(Problem::CorruptWord, off, || {
                format!("{what} before any EVT_ADDR_Y")
            });
        }
        let (w, h) = (self.width, self.height);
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
        let words = &data[..n];
        let mut i = 0usize;
        // Until the first EVT_TIME_HIGH nothing has a time: that prefix is garbage.
        while !self.started && i < n {
            let w = u16::from_le_bytes([words[i], words[i + 1]]);
            if w >> 12 == 0x8 {
                self.started = true;
                self.time_high = w & 0xfff;
                self.t = self.time_of(self.time_high, 0);
            } else {
                ctx.problem(Problem::GarbageAfterHeader, offset + i as u64, || {
                    format!("EVT 3.0 data must start with EVT_TIME_HIGH, found word {w:#06x}")
                })?;
            }
            i += 2;
        }
        out.reserve((n - i) / 2);
        // The state lives in locals for the loop so that it stays in registers.
        let width = self.width;
        let height = self.height;
        let mut t = self.t;
        let mut high_base = self.time_of(self.time_high, 0);
        let mut y = self.y;
        let mut y_ok = self.y_ok;
        let mut is_cd = self.is_cd;
        let mut have_y = self.have_y;
        let mut base_x = self.base_x;
        let mut base_p = self.base_p;
        let mut other = 0u64;
        let mut err: Option<TraceError> = None;
        macro_rules! check {
            ($e:expr) => {
                if let Err(e) = $e {
                    err = Some(e);
                    break;
                }
            };
        }
        for (k, c) in words[i..].chunks_exact(2).enumerate() {
            let w = u16::from_le_bytes([c[0], c[1]]);
            let kind = w >> 12;
            let off = || offset + (i + 2 * k) as u64;
            match kind {
                0x2 => {
                    let x = (w & 0x7ff) as u32;
                    if x < width && y_ok {
                        out.push(Event {
                            t_us: t,
                            x: x as u16,
                            y,
                            p: ((w >> 11) & 1) as u8,
                        });
                    } else if is_cd {
                        check!(self.bad_event(ctx, off(), x, y, have_y, "EVT_ADDR_X"));
                    } else {
                        other += 1;
                    }
                }
                0x6 => {
                    let nt = high_base + (w & 0xfff) as u64;
                    if nt >= t {
                        t = nt;
                    } else {
                        let prev = t;
                        check!(ctx.problem(Problem::TimeBackwards, off(), || {
                            format!("EVT_TIME_LOW goes back from {prev} us to {nt} us")
                        }));
                    }
                }
                0x0 => {
                    y = w & 0x7ff;
                    have_y = true;
                    is_cd = true;
                    y_ok = y < height;
                }
                0x3 => {
                    base_x = (w & 0x7ff) as u32;
                    base_p = ((w >> 11) & 1) as u8;
                }
                0x4 | 0x5 => {
                    let (mut m, step) = if kind == 0x4 {
                        (w & 0xfff, 12)
                    } else {
                        (w & 0xff, 8)
                    };
                    if !is_cd {
                        other += 1;
                    } else if base_x.saturating_add(step) <= width && y_ok {
                        while m != 0 {
                            let b = m.trailing_zeros();
                            m &= m - 1;
                            out.push(Event {
                                t_us: t,
                                x: (base_x + b) as u16,
                                y,
                                p: base_p,
                            });
                        }
                    } else {
                        while m != 0 {
                            let b = m.trailing_zeros();
                            m &= m - 1;
                            let x = base_x.saturating_add(b);
                            if x < width && y_ok {
                                out.push(Event {
                                    t_us: t,
                                    x: x as u16,
                                    y,
                                    p: base_p,
                                });
                            } else if let Err(e) = self.bad_event(ctx, off(), x, y, have_y, "VECT")
                            {
                                err = Some(e);
                                break;
                            }
                        }
                        if err.is_some() {
                            break;
                        }
                    }
                    base_x = base_x.saturating_add(step);
                }
                0x8 => {
                    let h = w & 0xfff;
                    if h > self.time_high {
                        self.time_high = h;
                        high_base = self.time_of(h, 0);
                        t = high_base;
                    } else if h == self.time_high {
                    } else if self.time_high - h >= WRAP_THRESHOLD {
                        self.loops += 1;
                        self.time_high = h;
                        high_base = self.time_of(h, 0);
                        t = high_base;
                    } else {
                        let (prev, now) = (self.time_high, h);
                        check!(ctx.problem(Problem::TimeBackwards, off(), || {
                            format!("EVT_TIME_HIGH goes back from {prev:#05x} to {now:#05x}")
                        }));
                    }
                }
                0x1 => {
                    is_cd = false;
                    y_ok = false;
                    other += 1;
                }
                0x7 | 0xA | 0xE | 0xF => other += 1,
                _ => {
                    check!(ctx.problem(Problem::CorruptWord, off(), || {
                        format!("word {w:#06x} has undefined EVT 3.0 type {kind:#x}")
                    }));
                }
            }
        }
        ctx.stats.other += other;
        self.t = t;
        self.y = y;
        self.y_ok = y_ok;
        self.is_cd = is_cd;
        self.have_y = have_y;
        self.base_x = base_x;
        self.base_p = base_p;
        if let Some(e) = err {
            return Err(e);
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
