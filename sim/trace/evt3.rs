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

/// Words per block of the fast loop: a block with a problem is decoded again, exactly.
const BLOCK: usize = 512;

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
    /// Blocks to decode with the exact loop before trying the fast one again.
    skip_fast: u32,
    /// Consecutive blocks the fast loop gave up on (capped), setting `skip_fast`.
    fast_misses: u32,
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
            skip_fast: 0,
            fast_misses: 0,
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
    ///
    /// Words go through [`Self::decode_fast`] a block at a time; a block that holds
    /// anything the fast loop does not handle (an error, a TIME_HIGH wrap, a time base near
    /// overflow) is thrown away and decoded again by [`Self::decode_exact`], which reports
    /// the problem at its exact offset. Both give the same events and counters for every
    /// block the fast loop accepts (`tests::trace_evt3_fast_loop_agrees_with_the_exact_one`
    /// compares them).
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
        for (b, block) in words[i..].chunks(2 * BLOCK).enumerate() {
            let start = out.len();
            // A block that needed the exact loop makes the next ones skip the fast loop for
            // a while, so that streams it keeps giving up on (a damaged file read
            // leniently, exposure-measurement rows) are not decoded twice.
            if self.skip_fast > 0 {
                self.skip_fast -= 1;
            } else if let Some(other) = self.decode_fast(block, out) {
                ctx.stats.other += other;
                self.fast_misses = 0;
                continue;
            } else {
                self.fast_misses = (self.fast_misses + 1).min(6);
                self.skip_fast = (1 << self.fast_misses) - 1;
            }
            out.truncate(start);
            let at = offset + (i + b * 2 * BLOCK) as u64;
            self.decode_exact(block, at, ctx, out)?;
        }
        if eof && data.len() > n {
            ctx.problem(Problem::Truncated, offset + n as u64, || {
                "file ends inside a 16-bit EVT 3.0 word".to_string()
            })?;
            return Ok(data.len());
        }
        Ok(n)
    }

    /// The fast loop over one block of at most `BLOCK` whole words: appends its events to
    /// `out` and returns the count of non-CD words, or returns `None`, with the decoder
    /// untouched (but `out` maybe extended), when the block needs [`Self::decode_exact`].
    ///
    /// In the real recordings nearly every event is TIME_LOW, ADDR_Y, ADDR_X or ADDR_Y,
    /// ADDR_X, with TIME_HIGHs between events, mostly just before a TIME_LOW. A `match` per
    /// word mispredicts on most of them; here the first word of such a group dispatches and
    /// the rest of the group is taken directly, behind branches that mostly go the same
    /// way. Nothing is reported here: an error, but also a TIME_HIGH wrap or an event that
    /// is dropped rather than reported (one of an exposure-measurement row) sends the block
    /// to the exact loop instead.
    fn decode_fast(&mut self, block: &[u8], out: &mut Vec<Event>) -> Option<u64> {
        // With the time base this small no sum below can saturate or overflow, so plain
        // additions give what `time_of`'s saturating ones give.
        if self.time_base_us >= 1 << 62 || self.loops >= 1 << 30 {
            return None;
        }
        let mut words = [0u16; BLOCK];
        let n = block.len() / 2;
        for (w, c) in words.iter_mut().zip(block.chunks_exact(2)) {
            *w = u16::from_le_bytes([c[0], c[1]]);
        }
        let words = &words[..n];
        let (width, height) = (self.width, self.height);
        let epoch = self.time_of(0, 0);
        let mut high_base = self.time_of(self.time_high, 0);
        let mut time_high = self.time_high;
        let mut t = self.t;
        let mut y = self.y;
        let mut y_ok = self.y_ok;
        let mut seen_y = false;
        let mut is_cd = self.is_cd;
        let mut base_x = self.base_x;
        let mut base_p = self.base_p;
        let mut other = 0u64;
        let mut k = 0;
        // The event of the EVT_ADDR_X word `w`, or `None` when it is out of range or has no
        // CD row: the exact loop decides whether that is an error or a count.
        let addr_x = |w: u16, t: u64, y: u16, y_ok: bool| {
            let x = w & 0x7ff;
            (y_ok && u32::from(x) < width).then_some(Event {
                t_us: t,
                x,
                y,
                p: ((w >> 11) & 1) as u8,
            })
        };
        while let Some(&first) = words.get(k) {
            k += 1;
            let mut w = first;
            if w >> 12 == 0x8 {
                let h = w & 0xfff;
                if h > time_high {
                    time_high = h;
                    high_base = epoch + (u64::from(h) << 12);
                    t = high_base;
                } else if h < time_high {
                    return None;
                }
                // Most often TIME_LOW next: go on with it and the group after it.
                match words.get(k) {
                    Some(&low) if low >> 12 == 0x6 => {
                        k += 1;
                        w = low;
                    }
                    _ => continue,
                }
            }
            match w >> 12 {
                0x6 => {
                    let nt = high_base + u64::from(w & 0xfff);
                    if nt < t {
                        return None;
                    }
                    t = nt;
                    // Nearly always ADDR_Y, ADDR_X next.
                    if let [a, b, ..] = words[k..] {
                        if a >> 12 == 0x0 && b >> 12 == 0x2 {
                            y = a & 0x7ff;
                            y_ok = y < height;
                            seen_y = true;
                            is_cd = true;
                            out.push(addr_x(b, t, y, y_ok)?);
                            k += 2;
                        }
                    }
                }
                0x0 => {
                    y = w & 0x7ff;
                    y_ok = y < height;
                    seen_y = true;
                    is_cd = true;
                    // Nearly always ADDR_X next.
                    if let Some(&b) = words.get(k) {
                        if b >> 12 == 0x2 {
                            out.push(addr_x(b, t, y, y_ok)?);
                            k += 1;
                        }
                    }
                }
                0x2 => out.push(addr_x(w, t, y, y_ok)?),
                0x3 => {
                    base_x = u32::from(w & 0x7ff);
                    base_p = ((w >> 11) & 1) as u8;
                }
                0x4 | 0x5 => {
                    let (m, step) = if w >> 12 == 0x4 {
                        (w & 0xfff, 12)
                    } else {
                        (w & 0xff, 8)
                    };
                    if !is_cd {
                        other += 1;
                    } else {
                        // Every lane must fall inside the sensor.
                        let room = if y_ok {
                            width.saturating_sub(base_x)
                        } else {
                            0
                        };
                        if room < 16 && m >> room != 0 {
                            return None;
                        }
                        let mut m = m;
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
                    }
                    base_x = base_x.saturating_add(step);
                }
                0x1 => {
                    is_cd = false;
                    y_ok = false;
                    other += 1;
                }
                0x7 | 0xA | 0xE | 0xF => other += 1,
                _ => return None,
            }
        }
        self.t = t;
        self.y = y;
        self.y_ok = y_ok;
        self.is_cd = is_cd;
        self.base_x = base_x;
        self.base_p = base_p;
        self.have_y |= seen_y;
        self.time_high = time_high;
        Some(other)
    }

    /// The exact loop, word by word: decodes whole words of `words` (file offset `offset`)
    /// and reports every problem at its word.
    fn decode_exact(
        &mut self,
        words: &[u8],
        offset: u64,
        ctx: &mut Ctx,
        out: &mut Vec<Event>,
    ) -> Result<(), TraceError> {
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
        for (k, c) in words.chunks_exact(2).enumerate() {
            let w = u16::from_le_bytes([c[0], c[1]]);
            let kind = w >> 12;
            let off = || offset + 2 * k as u64;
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
        match err {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Events, the error's offset, `other`, problem counts, and blocks the fast loop gave
    /// up on.
    type Outcome = (Vec<Event>, Result<(), u64>, u64, [u64; 5], u32);

    /// Decodes `words` in one call, with the fast loop or only the exact one.
    fn run(words: &[u16], lenient: bool, fast: bool) -> Outcome {
        let mut d = Evt3Decoder::new(
            Geometry {
                width: 64,
                height: 48,
            },
            7,
        );
        if !fast {
            d.skip_fast = u32::MAX;
        }
        let mut ctx = Ctx {
            path: "t.raw".into(),
            lenient,
            stats: Default::default(),
        };
        let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        let mut out = Vec::new();
        let r = d.decode(&bytes, 100, true, &mut ctx, &mut out);
        (
            out,
            r.map(|_| ()).map_err(|e| e.offset()),
            ctx.stats.other,
            ctx.stats.problems,
            d.fast_misses,
        )
    }

    #[test]
    fn trace_evt3_fast_loop_agrees_with_the_exact_one() {
        let mut s = 0x9e37_79b9_7f4a_7c15u64;
        let mut rand = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for round in 0..400 {
            // Clean streams of the common types, then ones with now and then anything.
            let rare = [0u64, 0, 2, 50, 1000][round % 5];
            let clean = rare == 0;
            let jumps = round % 5 == 1;
            let (mut high, mut low) = (0u16, 0u16);
            let n = 1 + (rand() % 3000) as usize;
            let mut words: Vec<u16> = vec![0x8000, 0x0001];
            words.extend((0..n).flat_map(|_| {
                let r = rand();
                if rare > 0 && r % rare == 0 {
                    return vec![(r >> 8) as u16];
                }
                let v = (r >> 16) as u16;
                let w = match r % 10 {
                    0..=2 if clean => {
                        low = (low + (v & 3)).min(0xfff);
                        0x6000 | low
                    }
                    0..=2 => 0x6000 | (v & 0xfff),
                    3 | 4 => v % if clean { 48 } else { 50 },
                    5 | 6 => 0x2000 | (v & 0x800) | (v % if clean { 64 } else { 66 }),
                    // Now and then a jump: forward, a wrap, or (an error) back.
                    7 if jumps && v.is_multiple_of(16) => {
                        high = (high + [0x700, 0x900, 0xf00][v as usize / 16 % 3]) & 0xfff;
                        low = 0;
                        0x8000 | high
                    }
                    7 => {
                        if v & 1 == 1 {
                            (high, low) = ((high + 1) & 0xfff, 0);
                        }
                        0x8000 | high
                    }
                    // A vector base and two vectors, all inside the sensor.
                    8 if clean => return vec![0x3805, 0x4fff, 0x50ff],
                    9 if clean => [0xe000, 0xf000, 0x7000][v as usize % 3],
                    _ => [0xe000, 0xf000, 0x7000, 0x3805, 0x4fff, 0x50ff][v as usize % 6],
                };
                vec![w]
            }));
            if clean && !jumps {
                // The stream must have gone through the fast loop alone.
                let (.., misses) = run(&words, false, true);
                assert_eq!(misses, 0, "round {round}");
            }
            for lenient in [false, true] {
                let (fast, exact) = (run(&words, lenient, true), run(&words, lenient, false));
                assert_eq!(
                    (fast.0, fast.1, fast.2, fast.3),
                    (exact.0, exact.1, exact.2, exact.3),
                    "round {round} lenient {lenient}"
                );
            }
        }
    }
}
