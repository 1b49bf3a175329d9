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

/// Events one block can give: twelve a word at most (VECT_12), to a power of two.
const SCRATCH: usize = 16 * BLOCK;

/// A word without CD events: OTHERS, CONTINUED_4, CONTINUED_12, EXT_TRIGGER.
#[inline(always)]
fn is_other(w: u16) -> bool {
    let t = w >> 12;
    t == 0x7 || t == 0xA || t >= 0xE
}

/// Clears in `keep`, from chunk `from` of 64 words on, the bits of the words of `words` that
/// the fast loop skips ([`is_other`], or equal to the TIME_HIGH word `high`), and sets the
/// others; returns the count of [`is_other`] words there and of all skipped ones. Written so
/// that it compiles to vector instructions.
fn skips(
    words: &[u16; BLOCK + 4],
    high: u16,
    from: usize,
    keep: &mut [u64; BLOCK / 64],
) -> (u64, u64) {
    let mut skip = [0u8; BLOCK];
    let (mut others, mut skipped) = (0u16, 0u16);
    for (s, &w) in skip[64 * from..].iter_mut().zip(&words[64 * from..BLOCK]) {
        let other = is_other(w);
        let skip = other | (w == high);
        others += u16::from(other);
        skipped += u16::from(skip);
        *s = u8::from(skip);
    }
    for (m, s) in keep.iter_mut().zip(skip.chunks_exact(64)).skip(from) {
        let mut bits = 0;
        for (j, s) in s.chunks_exact(8).enumerate() {
            let mut eight = [0u8; 8];
            eight.copy_from_slice(s);
            // Byte i (0 or 1) to bit 56 + i.
            bits |=
                (u64::from_le_bytes(eight).wrapping_mul(0x0102_0408_1020_4080) >> 56) << (8 * j);
        }
        *m = !bits;
    }
    (u64::from(others), u64::from(skipped))
}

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
    /// Whether a VECT_BASE_X came yet: a vector before any has no column to start from.
    have_base: bool,
    time_high: u16,
    loops: u64,
    t: u64,
    /// Blocks to decode with the exact loop before trying the fast one again.
    skip_fast: u32,
    /// Consecutive blocks the fast loop gave up on (capped), setting `skip_fast`.
    fast_misses: u32,
    /// The events of the block in the fast loop.
    scratch: Box<[Event; SCRATCH]>,
    /// The last block of the fast loop had enough words to skip to make [`skips`] worth it
    /// for the next one.
    scan: bool,
    /// Blocks the fast loop decoded, and the exact one.
    #[cfg(test)]
    blocks: (u64, u64),
    /// Makes the fast loop always or never look for words to skip.
    #[cfg(test)]
    force_scan: Option<bool>,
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
            have_base: false,
            time_high: 0,
            loops: 0,
            t: 0,
            skip_fast: 0,
            fast_misses: 0,
            scratch: vec![Event::default(); SCRATCH]
                .into_boxed_slice()
                .try_into()
                .expect("SCRATCH events"),
            scan: true,
            #[cfg(test)]
            blocks: (0, 0),
            #[cfg(test)]
            force_scan: None,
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
    /// block the fast loop accepts (the `tests::trace_evt3_fast_loop_agrees_with_the_exact_one`
    /// tests compare them, on random streams and on the EVK4 recording).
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
                #[cfg(test)]
                {
                    self.blocks.0 += 1;
                }
                self.fast_misses = 0;
                continue;
            } else {
                self.fast_misses = (self.fast_misses + 1).min(6);
                self.skip_fast = (1 << self.fast_misses) - 1;
            }
            out.truncate(start);
            #[cfg(test)]
            {
                self.blocks.1 += 1;
            }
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
    /// In the EVK4 recording an event is nearly always ADDR_Y, ADDR_X, most often after a
    /// TIME_LOW; between events come, as they fall, TIME_HIGHs (one every 16 us, nearly all
    /// repeating the current one: 14 % of the words) and runs of OTHERS and CONTINUED words
    /// (10 %). A branch on "is the next word one of those" mispredicts about once an event,
    /// so [`skips`] marks them for the whole block first (counting the second kind) and the
    /// loop goes from one word it has to look at to the next with `trailing_zeros`. (Where
    /// the block before had next to none of them, as in dense scenes, it looks at every
    /// word instead.) The first word of a group dispatches, and the rest of the group (the
    /// row after a TIME_LOW, the ADDR_X or VECT_BASE_X and vector after a row) is taken
    /// directly, behind branches that mostly go the same way. Nothing is reported here: an
    /// error, but also a TIME_HIGH wrap or an event that is dropped rather than reported
    /// (one of an exposure-measurement row) sends the block to the exact loop instead.
    fn decode_fast(&mut self, block: &[u8], out: &mut Vec<Event>) -> Option<u64> {
        // With the time base this small no sum below can saturate or overflow, so plain
        // additions give what `time_of`'s saturating ones give.
        if self.time_base_us >= 1 << 62 || self.loops >= 1 << 30 {
            return None;
        }
        // The block's words, then words of an undefined type, which no look-ahead takes.
        let n = (block.len() / 2).min(BLOCK);
        let mut words = [0x9000u16; BLOCK + 4];
        for (w, c) in words.iter_mut().zip(block.chunks_exact(2)) {
            *w = u16::from_le_bytes([c[0], c[1]]);
        }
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
        let mut have_base = self.have_base;
        let mut other = 0u64;
        let mut k = 0;
        // The block's events go to `events` (`len < SCRATCH`: the mask changes nothing but
        // spares the bounds check), then to `out` in one copy.
        let events = &mut *self.scratch;
        let mut len = 0;
        macro_rules! emit {
            ($x:expr, $p:expr) => {{
                events[len & (SCRATCH - 1)] = Event {
                    t_us: t,
                    x: $x,
                    y,
                    p: $p,
                };
                len += 1;
            }};
        }
        // The event of the EVT_ADDR_X word `w`; out of range or without a CD row it goes to
        // the exact loop, which decides whether that is an error or a count.
        macro_rules! addr_x {
            ($w:expr) => {{
                let w: u16 = $w;
                let x = w & 0x7ff;
                if !(y_ok && u32::from(x) < width) {
                    return None;
                }
                emit!(x, ((w >> 11) & 1) as u8);
            }};
        }
        // The events of the vector word `w` from `base_x`; with a lane outside the sensor
        // the block goes to the exact loop.
        macro_rules! vector {
            ($w:expr) => {{
                let w: u16 = $w;
                let (m, step) = if w >> 12 == 0x4 {
                    (w & 0xfff, 12)
                } else {
                    (w & 0xff, 8)
                };
                if !is_cd {
                    other += 1;
                } else if !have_base {
                    // An error or a count: the exact loop decides.
                    return None;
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
                        emit!((base_x + b) as u16, base_p);
                    }
                }
                base_x = base_x.saturating_add(step);
            }};
        }
        // An EVT_ADDR_Y `w`, then what nearly always comes next: an EVT_ADDR_X, or a
        // VECT_BASE_X and a vector.
        macro_rules! row {
            ($w:expr) => {{
                let w: u16 = $w;
                y = w & 0x7ff;
                y_ok = y < height;
                seen_y = true;
                is_cd = true;
                let (a, b) = (words[k], words[k + 1]);
                if a >> 12 == 0x2 {
                    addr_x!(a);
                    k += 1;
                } else if a >> 12 == 0x3 && (b >> 12).wrapping_sub(0x4) < 2 {
                    base_x = u32::from(a & 0x7ff);
                    base_p = ((a >> 11) & 1) as u8;
                    have_base = true;
                    vector!(b);
                    k += 2;
                }
            }};
        }
        // Words the loop below skips: TIME_HIGHs that repeat the current one (the sensor
        // sends one every 16 us) and words without CD events, counted here. Whether one
        // comes next varies without a pattern: a branch on it would mispredict. Where the
        // last block had few (dense scenes) finding them costs more than it saves: then the
        // loop takes every word and counts those it could have skipped.
        let mut keep = [!0u64; BLOCK / 64];
        // Whether it looks for them: a pure matter of speed, the loop takes those words too.
        let scan = self.scan;
        #[cfg(test)]
        let scan = self.force_scan.unwrap_or(scan);
        let mut skipped = 0;
        if scan {
            let (others, s) = skips(&words, 0x8000 | time_high, 0, &mut keep);
            (other, skipped) = (other + others, s);
        }
        // No word from `n` on.
        if n < BLOCK {
            keep[n >> 6] &= (1 << (n & 63)) - 1;
        }
        // One word `w`, the first of a group (a `break` when the mask of the chunk changed).
        macro_rules! group {
            ($w:expr) => {{
                let w: u16 = $w;
                let kind = w >> 12;
                if kind == 0x6 {
                    let nt = high_base + u64::from(w & 0xfff);
                    if nt < t {
                        return None;
                    }
                    t = nt;
                    // Nearly always a row next.
                    let a = words[k];
                    if a >> 12 == 0x0 {
                        k += 1;
                        row!(a);
                    }
                } else if kind == 0x0 {
                    row!(w);
                } else {
                    match kind {
                        0x8 => {
                            let h = w & 0xfff;
                            if h == time_high {
                                skipped += 1;
                            } else if h < time_high {
                                return None;
                            } else {
                                time_high = h;
                                high_base = epoch + (u64::from(h) << 12);
                                t = high_base;
                                if scan {
                                    // Skip the new current TIME_HIGH from here on.
                                    skips(&words, w, k >> 6, &mut keep);
                                    if n < BLOCK {
                                        keep[n >> 6] &= (1 << (n & 63)) - 1;
                                    }
                                    break;
                                }
                            }
                        }
                        0x2 => addr_x!(w),
                        0x3 => {
                            base_x = u32::from(w & 0x7ff);
                            base_p = ((w >> 11) & 1) as u8;
                            have_base = true;
                        }
                        0x4 | 0x5 => vector!(w),
                        0x1 => {
                            is_cd = false;
                            y_ok = false;
                            other += 1;
                        }
                        0x7 | 0xA | 0xE | 0xF => {
                            other += 1;
                            skipped += 1;
                        }
                        _ => return None,
                    }
                }
            }};
        }
        while k < n {
            let chunk = k >> 6;
            let end = ((chunk + 1) << 6).min(n);
            let kept = keep[chunk];
            if kept == !0 {
                // Nothing to skip in the chunk (but the mask may change on the way).
                while k < end {
                    let w = words[k];
                    k += 1;
                    group!(w);
                }
            } else {
                // From word to word that is not skipped.
                while k < end {
                    let rest = kept >> (k & 63);
                    if rest == 0 {
                        k = end;
                        break;
                    }
                    k += rest.trailing_zeros() as usize;
                    let w = words[k];
                    k += 1;
                    group!(w);
                }
            }
        }
        out.extend_from_slice(&events[..len]);
        // The EVK4 recording skips a quarter of its words, the dense synthetic scene none.
        self.scan = skipped as usize * 32 > n;
        self.t = t;
        self.y = y;
        self.y_ok = y_ok;
        self.is_cd = is_cd;
        self.base_x = base_x;
        self.base_p = base_p;
        self.have_base = have_base;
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
        let mut have_base = self.have_base;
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
                    have_base = true;
                }
                0x4 | 0x5 => {
                    let (mut m, step) = if kind == 0x4 {
                        (w & 0xfff, 12)
                    } else {
                        (w & 0xff, 8)
                    };
                    if !is_cd {
                        other += 1;
                    } else if !have_base {
                        let name = if kind == 0x4 { "VECT_12" } else { "VECT_8" };
                        check!(ctx.problem(Problem::CorruptWord, off(), || {
                            format!("{name} before any VECT_BASE_X (no column to start from)")
                        }));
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
        self.have_base = have_base;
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
        let mut rand = crate::trace::testdata::xorshift(0x9e37_79b9_7f4a_7c15);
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
                if rare > 0 && r.is_multiple_of(rare) {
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
    /// Events, the error (offset, problem), `other`, problem counts, blocks of the fast loop
    /// and of the exact one.
    type Run = (
        Vec<Event>,
        Option<(u64, Problem)>,
        u64,
        [u64; 5],
        (u64, u64),
    );

    /// Which loops decode a block.
    #[derive(Clone, Copy, Debug)]
    enum Mode {
        /// The exact one only.
        Exact,
        /// The fast one where it can, looking for words to skip as it sees fit, always or
        /// never.
        Fast(Option<bool>),
    }

    /// Decodes the EVT 3.0 words `bytes` as a [`super::super::Reader`] does, `chunk` bytes
    /// at most a call (the undecoded tail goes into the next).
    fn run_chunked(bytes: &[u8], g: Geometry, lenient: bool, mode: Mode, chunk: usize) -> Run {
        let mut d = Evt3Decoder::new(g, 1 << 30);
        match mode {
            Mode::Exact => d.skip_fast = u32::MAX,
            Mode::Fast(scan) => d.force_scan = scan,
        }
        let mut ctx = Ctx {
            path: "t.raw".into(),
            lenient,
            stats: Default::default(),
        };
        let (mut out, mut at, mut err) = (Vec::new(), 0, None);
        while at < bytes.len() {
            let end = (at + chunk).min(bytes.len());
            let eof = end == bytes.len();
            match d.decode(&bytes[at..end], 300 + at as u64, eof, &mut ctx, &mut out) {
                Ok(0) if eof => break,
                Ok(used) => at += used,
                Err(e) => {
                    err = Some((e.offset(), e.problem().expect("a data error")));
                    break;
                }
            }
        }
        (out, err, ctx.stats.other, ctx.stats.problems, d.blocks)
    }

    /// The loops, strict and lenient, agree on `words`; returns the (adaptive) fast loop's
    /// lenient run.
    #[track_caller]
    fn agree(words: &[u16], g: Geometry, chunk: usize, what: &str) -> Run {
        let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        let mut last = None;
        for lenient in [false, true] {
            let exact = run_chunked(&bytes, g, lenient, Mode::Exact, chunk);
            assert_eq!(exact.4 .0, 0, "{what}");
            for scan in [Some(false), Some(true), None] {
                let fast = run_chunked(&bytes, g, lenient, Mode::Fast(scan), chunk);
                let what = format!("{what} lenient {lenient} scan {scan:?}");
                assert_eq!(fast.1, exact.1, "{what}: error");
                assert_eq!(fast.2, exact.2, "{what}: other");
                assert_eq!(fast.3, exact.3, "{what}: problems");
                assert!(fast.0 == exact.0, "{what}: events differ");
                last = Some(fast);
            }
        }
        last.expect("runs")
    }

    use crate::trace::testdata::xorshift;

    #[test]
    fn trace_evt3_fast_loop_agrees_with_the_exact_one_on_the_evk4_recording() {
        let Some(body) = crate::trace::testdata::shared_recording_body("evk4_imx636_evt3.raw")
        else {
            return;
        };
        let words: Vec<u16> = body
            .chunks_exact(2)
            .map(|c| u16::from_le_bytes([c[0], c[1]]))
            .collect();
        let g = Geometry::EVK4;
        // The whole recording: the fast loop takes nearly every block.
        let (events, err, ..) = agree(&words, g, super::super::CHUNK, "whole");
        assert_eq!((events.len(), err), (1_218_618, None));
        let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        let (fast, exact) = run_chunked(&bytes, g, false, Mode::Fast(None), super::super::CHUNK).4;
        assert!(exact * 1000 <= fast, "{fast} blocks fast, {exact} exact");
        // Slices of it, from a TIME_HIGH, with a few words broken in each.
        let mut rand = xorshift(0x2545_f491_4f6c_dd1d);
        let highs: Vec<usize> = (0..words.len())
            .filter(|&i| words[i] >> 12 == 0x8)
            .collect();
        for round in 0..60 {
            let from = highs[rand() as usize % highs.len()];
            let mut w = words[from..(from + 6000).min(words.len())].to_vec();
            for _ in 0..round % 4 {
                let i = 1 + rand() as usize % (w.len() - 1);
                let v = rand() as u16;
                w[i] = match rand() % 9 {
                    // A TIME_HIGH, TIME_LOW, row or column off by a little or a lot.
                    0 => 0x8000 | (w[i].wrapping_sub(v % 3) & 0xfff),
                    1 => 0x8000 | (v & 0xfff),
                    2 => 0x6000 | (v & 0xfff),
                    3 => 715 + v % 8,
                    4 => 0x2000 | (v & 0x800) | (1275 + v % 8),
                    // A vector, maybe across the sensor's edge; an exposure-measurement row.
                    5 => [0x3000 | (1268 + v % 12), 0x4000 | (v & 0xfff)][v as usize % 2],
                    6 => 0x1000 | (v & 0xfff),
                    _ => v,
                };
            }
            agree(
                &w,
                g,
                64 + rand() as usize % 3000,
                &format!("slice {round}"),
            );
        }
    }

    #[test]
    fn trace_evt3_fast_loop_agrees_with_the_exact_one_on_evk4_like_streams() {
        let mut rand = xorshift(0x853c_49e6_748f_ea9b);
        for round in 0..300 {
            // A sensor 64x48 or EVK4.
            let g = if round % 3 == 0 {
                Geometry::EVK4
            } else {
                Geometry {
                    width: 64,
                    height: 48,
                }
            };
            let (width, height) = (u64::from(g.width), u64::from(g.height));
            // Clean streams, which the fast loop must take whole, then ones where a group now
            // and then has something wrong or unusual.
            let odds = [0, 0, 1500, 150, 25][round % 5];
            let dense = round % 4 < 2;
            let mut high = (rand() % 0x800) as u16;
            let mut low = 0;
            let mut words = vec![0x8000 | high];
            let len = 1 + rand() as usize % 5000;
            while words.len() < len {
                let r = rand();
                let odd = if odds > 0 && rand().is_multiple_of(odds) {
                    1 + (r >> 8) % 9
                } else {
                    0
                };
                // The heartbeat: TIME_HIGHs that repeat the current one.
                for _ in 0..[0, 0, 0, 1, 1, 2, 3, 7][r as usize % 8] {
                    words.push(0x8000 | high);
                }
                // The time moves on (a step, a jump); or wraps, or goes back.
                let step = match (r >> 3) % 64 {
                    _ if odd == 1 => 0x900,
                    _ if odd == 2 => 0xfff,
                    0..=2 if high < 0xfff => 1,
                    3 if high < 0x800 => 0x700,
                    _ => 0,
                };
                if step > 0 {
                    (high, low) = ((high + step) & 0xfff, 0);
                    words.push(0x8000 | high);
                }
                // Rate counters and triggers.
                if (r >> 9).is_multiple_of(16) {
                    let n = 1 + (r >> 13) as usize % 9;
                    let others = [0xe000, 0xf123, 0xf456, 0x7008, 0xa001];
                    words.extend(others.iter().cycle().take(n));
                }
                // A time low, rising (or not).
                if (r >> 17) % 8 < 6 || odd == 3 {
                    low = if odd == 3 {
                        (r >> 20) % 0x1000
                    } else {
                        (low + (r >> 20) % 4).min(0xfff)
                    };
                    words.push(0x6000 | low as u16);
                }
                // A row (outside the sensor, of exposure measurements), then columns or
                // vectors (one across the sensor's edge).
                let y = if odd == 4 { height } else { (r >> 38) % height };
                words.push(if odd == 5 { 0x1000 } else { 0 } | y as u16);
                let p = ((r >> 47) & 1) as u16;
                for _ in 0..1 + (r >> 48) % 3 {
                    let x = if odd == 6 {
                        width
                    } else {
                        rand() % (width - 12)
                    };
                    if dense && x % 3 != 0 {
                        let x = if odd == 7 { width - 5 } else { x };
                        words.push(0x3000 | p << 11 | x as u16);
                        let m = rand() as u16;
                        words.push(if m & 1 == 0 {
                            0x4000 | m >> 4
                        } else {
                            0x5000 | m >> 8
                        });
                    } else {
                        words.push(0x2000 | p << 11 | x as u16);
                    }
                }
                if odd == 8 {
                    words.push(rand() as u16);
                }
            }
            let chunk = [
                1 << 18,
                2 * BLOCK,
                2 * BLOCK + 2,
                100,
                2 + rand() as usize % 5000,
            ][round % 5];
            let (_, err, .., (fast, exact)) = agree(&words, g, chunk, &format!("round {round}"));
            if odds == 0 {
                assert_eq!((err, exact), (None, 0), "round {round}: {fast} blocks fast");
            }
        }
    }
}
