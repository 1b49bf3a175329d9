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

/// Words per block of the fast loop: a block with a problem is decoded again, exactly.
const BLOCK: usize = 1024;

/// EVT 2.0 decoder state.
pub(crate) struct Evt2Decoder {
    width: u32,
    height: u32,
    started: bool,
    time_high: u32,
    loops: u64,
    /// Time of the last event, for the monotonicity check.
    last_t: u64,
    /// Blocks to decode with the exact loop before trying the fast one again.
    skip_fast: u32,
    /// Consecutive blocks the fast loop gave up on (capped), setting `skip_fast`.
    fast_misses: u32,
    /// Blocks the fast loop decoded, and the exact one.
    #[cfg(test)]
    blocks: (u64, u64),
}

/// What the fast loop's words other than CD events change: the time base (TIME_HIGH) and
/// the count of words without events.
struct Rare {
    time_high: u32,
    loops: u64,
    base: u64,
    other: u64,
    /// A word the exact loop must see: a TIME_HIGH going back (an error or a wrap), an
    /// undefined type.
    odd: bool,
}

impl Rare {
    /// A word other than a CD event in the fast loop. Out of line and cold, so that the
    /// loop over the events keeps its registers.
    #[cold]
    #[inline(never)]
    fn word(&mut self, w: u32) {
        match w >> 28 {
            0x8 => {
                let h = w & 0x0fff_ffff;
                self.odd |= h < self.time_high;
                self.time_high = h;
                self.base = (self.loops << 34) + (u64::from(h) << 6);
            }
            0xA | 0xE | 0xF => self.other += 1,
            _ => self.odd = true,
        }
    }
}

/// The state of [`Run::events`], the loop over a run of CD events.
struct Run {
    width: u32,
    height: u32,
    /// Keeps bit 31 while every pixel is on the sensor (`x - width` and `y - height`
    /// negative).
    inside: u32,
    /// Gets bit 63 once a time goes back (`t - last` negative: times stay far below 2^63).
    back: u64,
    last: u64,
    base: u64,
}

/// The number of CD events (type 0 or 1: words below 2^29) at the start of `words`.
///
/// Eight words at a time by their OR, which reaches 2^29 exactly when one of them does: a
/// loop without an early exit inside, which LLVM vectorises; the word itself is searched
/// only in the group that holds it.
fn cd_run_len(words: &[[u8; 4]]) -> usize {
    let (groups, _) = words.as_chunks::<8>();
    let first = groups
        .iter()
        .position(|g| g.iter().fold(0, |a, c| a | u32::from_le_bytes(*c)) >= 0x2000_0000)
        .map_or(groups.len() * 8, |g| g * 8);
    words[first..]
        .iter()
        .position(|c| u32::from_le_bytes(*c) >= 0x2000_0000)
        .map_or(words.len(), |k| first + k)
}

/// The checks of a run of CD events: `inside` keeps bit 31 while every pixel is on the
/// `width` x `height` sensor (`x - width` and `y - height` negative), and `down` says
/// whether a word's time low bits fall below the word's before. Loops without a branch
/// but their own, which LLVM vectorises; inlined into the caller's target-feature context.
#[inline(always)]
fn run_checks(words: &[[u8; 4]], width: u32, height: u32) -> (u32, bool) {
    let word = |c: &[u8; 4]| u32::from_le_bytes(*c);
    let low = |c: &[u8; 4]| (word(c) >> 22) & 63;
    let inside = words.iter().fold(!0u32, |a, c| {
        let w = word(c);
        a & ((w >> 11) & 0x7ff).wrapping_sub(width) & (w & 0x7ff).wrapping_sub(height)
    });
    let down = words
        .iter()
        .zip(words.get(1..).unwrap_or(&[]))
        .fold(false, |d, (c, e)| d | (low(e) < low(c)));
    (inside, down)
}

impl Run {
    /// Appends the events of `words`, all CD events (type 0 or 1), to `out`.
    ///
    /// Two passes: the checks first (pixels on the sensor, times not going back: within a
    /// run the time is the base plus the word's 6 low bits, so it goes back exactly where
    /// those bits fall, or where the run's first time is below the last event's), folded
    /// into `inside` and `back` by loops that LLVM vectorises ([`run_checks`], in AVX2
    /// where the CPU has it); then one `extend` over the
    /// words, which writes each event once with neither zeroing nor a capacity check. In
    /// one fused pass, the state a closure shares with `extend`'s loop lived in memory.
    #[inline(never)]
    fn events(&mut self, words: &[[u8; 4]], out: &mut Vec<Event>) {
        let (Some(first), Some(end)) = (words.first(), words.last()) else {
            return;
        };
        let (width, height, base) = (self.width, self.height, self.base);
        let word = |c: &[u8; 4]| u32::from_le_bytes(*c);
        let low = |c: &[u8; 4]| (word(c) >> 22) & 63;
        #[cfg(target_arch = "x86_64")]
        let (inside, down) = match pulp::x86::V3::try_new() {
            Some(simd) => simd.vectorize(|| run_checks(words, width, height)),
            None => run_checks(words, width, height),
        };
        #[cfg(not(target_arch = "x86_64"))]
        let (inside, down) = run_checks(words, width, height);
        self.inside &= inside;
        self.back |= (base + u64::from(low(first))).wrapping_sub(self.last);
        self.back |= u64::from(down) << 63;
        self.last = base + u64::from(low(end));
        out.extend(words.iter().map(move |c| {
            let w = word(c);
            Event {
                t_us: base + u64::from((w >> 22) & 63),
                x: ((w >> 11) & 0x7ff) as u16,
                y: (w & 0x7ff) as u16,
                p: (w >> 28) as u8,
            }
        }));
    }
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
            skip_fast: 0,
            fast_misses: 0,
            #[cfg(test)]
            blocks: (0, 0),
        }
    }

    fn base(&self) -> u64 {
        (self.loops << 34) + ((self.time_high as u64) << 6)
    }

    /// Decodes whole words of `data` (file offset `offset`), returns the bytes consumed.
    ///
    /// Once the stream has started, words go through [`Self::decode_fast`] a block at a
    /// time; a block it does not accept (a problem, a TIME_HIGH wrap, an undefined word) is
    /// decoded again by [`Self::decode_exact`], which reports the problem at its exact
    /// offset. Both give the same events and counters for every block the fast loop
    /// accepts (`tests::trace_evt2_fast_loop_agrees_with_the_exact_one`).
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
        for (b, block) in data[..n].chunks(4 * BLOCK).enumerate() {
            let at = offset + (b * 4 * BLOCK) as u64;
            // A block that needed the exact loop makes the next ones skip the fast loop for
            // a while, so that a damaged file read leniently is not decoded twice.
            if !self.started || self.skip_fast > 0 {
                self.skip_fast = self.skip_fast.saturating_sub(1);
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
            #[cfg(test)]
            {
                self.blocks.1 += 1;
            }
            self.decode_exact(block, at, ctx, out)?;
        }
        if eof && data.len() > n {
            ctx.problem(Problem::Truncated, offset + n as u64, || {
                "file ends inside a 32-bit EVT 2.0 word".to_string()
            })?;
            return Ok(data.len());
        }
        Ok(n)
    }

    /// The fast loop over one block of at most [`BLOCK`] words of a started stream: appends
    /// its events to `out` and returns the count of non-CD words, or returns `None`, with
    /// the decoder and `out` untouched, when the block needs [`Self::decode_exact`].
    ///
    /// One pass with no error branch: the checks on every event (pixel on the sensor, time
    /// not going back) are folded into sign bits that are tested once, after the block.
    /// The events between two other words (a TIME_HIGH comes every 64 us, a thousand
    /// events apart in a busy scene) go through [`Run::events`], a loop with nothing else
    /// in it, found by [`cd_run_len`]; the other words go to [`Rare::word`], out of line.
    /// The words are read in place from `block` and the events appended to `out`, which is
    /// cut back when the block is given up: a block with any word the exact loop would
    /// treat differently (an error, a wrap of TIME_HIGH, an undefined type).
    #[inline(never)]
    fn decode_fast(&mut self, block: &[u8], out: &mut Vec<Event>) -> Option<u64> {
        let (width, height) = (self.width, self.height);
        let mut rare = Rare {
            time_high: self.time_high,
            loops: self.loops,
            base: self.base(),
            other: 0,
            odd: false,
        };
        let (words, _) = block.as_chunks::<4>();
        let words = &words[..words.len().min(BLOCK)];
        let before = out.len();
        let mut run = Run {
            width,
            height,
            inside: !0,
            back: 0,
            last: self.last_t,
            base: rare.base,
        };
        let mut rest = words;
        while !rest.is_empty() {
            let k = cd_run_len(rest);
            run.events(&rest[..k], out);
            if let Some(c) = rest.get(k) {
                rare.word(u32::from_le_bytes(*c));
                run.base = rare.base;
                rest = &rest[k + 1..];
            } else {
                rest = &[];
            }
        }
        let Run {
            inside, back, last, ..
        } = run;
        // `back` holds only while every time is below 2^63: far from any wrap count a real
        // file reaches (`loops`), and else the exact loop decides.
        if rare.odd || inside >> 31 == 0 || back >> 63 != 0 || self.loops >= 1 << 28 {
            out.truncate(before);
            return None;
        }
        self.time_high = rare.time_high;
        self.last_t = last;
        Some(rare.other)
    }

    /// The exact loop, word by word: decodes the whole words `data` (file offset
    /// `offset`) and reports every problem at its word.
    fn decode_exact(
        &mut self,
        data: &[u8],
        offset: u64,
        ctx: &mut Ctx,
        out: &mut Vec<Event>,
    ) -> Result<(), TraceError> {
        let mut base = self.base();
        for (k, c) in data.chunks_exact(4).enumerate() {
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
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Events, the error (offset, problem), `other`, problem counts, blocks of the fast
    /// loop and of the exact one.
    type Run = (
        Vec<Event>,
        Option<(u64, Problem)>,
        u64,
        [u64; 5],
        (u64, u64),
    );

    const G: Geometry = Geometry {
        width: 64,
        height: 48,
    };

    /// Decodes `bytes` as a [`super::super::Reader`] does, `chunk` bytes at most a call
    /// (the undecoded tail goes into the next), with the fast loop or the exact one only.
    fn run(bytes: &[u8], lenient: bool, fast: bool, chunk: usize) -> Run {
        run_on(bytes, G, lenient, fast, chunk)
    }

    /// [`run`] on a sensor of geometry `g`.
    fn run_on(bytes: &[u8], g: Geometry, lenient: bool, fast: bool, chunk: usize) -> Run {
        let mut d = Evt2Decoder::new(g);
        if !fast {
            d.skip_fast = u32::MAX;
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

    /// A stream from `(what, value)` tokens: mostly events in time order and TIME_HIGHs
    /// that move on, with `odd` in 1000 tokens anything (a wrap, time going back, a
    /// column off the sensor, an undefined word, a cut-off last word).
    fn stream(tokens: &[(u16, u32)], odd: u16, cut: bool) -> Vec<u8> {
        let (mut high, mut low) = (5u32, 0u32);
        let mut words = vec![0x8000_0000 | high];
        for &(what, v) in tokens {
            let what = if what % 1000 < odd {
                what % 9
            } else {
                9 + what % 10
            };
            let cd = |low: u32, x: u32, y: u32| ((v & 1) << 28) | (low << 22) | (x << 11) | y;
            words.push(match what {
                0 => 0x8000_0000 | (high + 0x0f00_0000) & 0x0fff_ffff,
                1 => 0x8000_0000 | high.saturating_sub(1 + v % 3),
                2 => cd(v % 64, (v >> 8) % 64, (v >> 16) % 48),
                3 => cd(low, 64 + (v >> 8) % 8, (v >> 16) % 48),
                4 => cd(low, (v >> 8) % 64, 48 + (v >> 16) % 8),
                5 => v,
                6 => [0x5000_0000, 0x2000_0001, 0xb000_0000][v as usize % 3],
                7 => cd(low, 2047, 2047),
                8 => 0x8000_0000 | v & 0x0fff_ffff,
                9..=11 => {
                    (high, low) = (high + 1 + v % 2, 0);
                    0x8000_0000 | high
                }
                12 => [0xa000_0000 | v >> 4, 0xe000_0000, 0xf000_0000 | v >> 4][v as usize % 3],
                _ => {
                    low = (low + v % 3).min(63);
                    cd(low, (v >> 8) % 64, (v >> 16) % 48)
                }
            });
        }
        let mut bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        if cut {
            bytes.pop();
        }
        bytes
    }

    /// The grouped search for the end of a run of CD events, against a plain search, with
    /// the first other word (each type above 1) anywhere in runs of every length around
    /// the group size, and with none.
    #[test]
    fn cd_run_len_finds_the_first_word_that_is_not_a_cd_event() {
        for len in 0..40 {
            for stop in (0..=len).rev() {
                for kind in [0x2u32, 0x8, 0xa, 0xf] {
                    let words: Vec<[u8; 4]> = (0..len)
                        .map(|i| {
                            let w = if i == stop {
                                kind << 28
                            } else {
                                (i as u32 % 2) << 28
                            };
                            (w | (0x0fff_ffff & 0x9e37_79b9u32.wrapping_mul(i as u32)))
                                .to_le_bytes()
                        })
                        .collect();
                    let plain = words
                        .iter()
                        .position(|c| u32::from_le_bytes(*c) >> 28 > 1)
                        .unwrap_or(len);
                    assert_eq!(cd_run_len(&words), plain, "len {len}, stop {stop}");
                }
            }
        }
    }

    /// A run's checks give the same answer in the AVX2 context as compiled for the
    /// baseline, on runs with one word off the sensor or back in time at each place.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn run_checks_agree_in_avx2_and_portable_code() {
        let Some(simd) = pulp::x86::V3::try_new() else {
            return;
        };
        let mut rand = crate::trace::testdata::xorshift(11);
        for len in [0usize, 1, 2, 7, 8, 9, 33, 1024] {
            for bad in 0..len.clamp(1, 40) {
                let words: Vec<[u8; 4]> = (0..len)
                    .map(|i| {
                        let (mut x, mut y, mut low) =
                            (rand() as u32 % 64, rand() as u32 % 48, 10 + i as u32 / 20);
                        if i == bad {
                            match rand() % 3 {
                                0 => x = 64 + rand() as u32 % 8,
                                1 => y = 48,
                                _ if i > 0 => low = 0,
                                _ => x = 100,
                            }
                        }
                        (low.min(63) << 22 | x << 11 | y).to_le_bytes()
                    })
                    .collect();
                let plain = run_checks(&words, 64, 48);
                let wide = simd.vectorize(|| run_checks(&words, 64, 48));
                assert_eq!(plain, wide, "len {len}, bad {bad}");
                let ok = plain.0 >> 31 != 0 && !plain.1;
                assert_eq!(ok, len == 0, "len {len}, bad {bad}: {plain:?}");
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]
        #[test]
        fn trace_evt2_fast_loop_agrees_with_the_exact_one(
            tokens in proptest::collection::vec((0u16..1000, any::<u32>()), 0..4000),
            odd in prop_oneof![Just(0u16), Just(1), Just(5), Just(50)],
            cut: bool,
            chunk in prop_oneof![Just(1usize << 18), Just(4 * BLOCK), 5usize..9000],
            garbage in 0usize..3,
        ) {
            let mut bytes = vec![0x11u8; 4 * garbage];
            bytes.extend(stream(&tokens, odd, cut));
            for lenient in [false, true] {
                let exact = run(&bytes, lenient, false, chunk);
                let fast = run(&bytes, lenient, true, chunk);
                prop_assert_eq!(exact.4 .0, 0);
                prop_assert_eq!(fast.1, exact.1, "error, lenient {}", lenient);
                prop_assert_eq!(fast.2, exact.2, "other, lenient {}", lenient);
                prop_assert_eq!(fast.3, exact.3, "problems, lenient {}", lenient);
                prop_assert!(fast.0 == exact.0, "events differ, lenient {}", lenient);
                if odd == 0 && !cut && garbage == 0 {
                    // A clean stream goes through the fast loop alone (its first block
                    // starts the stream in the exact one).
                    prop_assert_eq!(fast.1, None);
                    prop_assert_eq!(fast.4 .1, 1, "{:?} blocks fast, exact", fast.4);
                }
            }
        }
    }

    /// The real Gen3 recording, whole and in slices with a few words broken in each: the
    /// fast loop gives the exact loop's events, first error (offset and kind), lenient
    /// problem counts and `other` count, and takes nearly every block of the clean file.
    #[test]
    fn trace_evt2_fast_loop_agrees_with_the_exact_one_on_the_gen3_recording() {
        let Some(body) = crate::trace::testdata::shared_recording_body("gen3_640x480_evt2.raw")
        else {
            return;
        };
        let words: Vec<u32> = body
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let g = Geometry {
            width: 640,
            height: 480,
        };
        let bytes = |w: &[u32]| -> Vec<u8> { w.iter().flat_map(|w| w.to_le_bytes()).collect() };
        let chunk = super::super::CHUNK;
        let exact = run_on(&bytes(&words), g, false, false, chunk);
        let fast = run_on(&bytes(&words), g, false, true, chunk);
        assert_eq!(exact.1, None);
        assert!(exact.0.len() > 400_000, "{} events", exact.0.len());
        assert!(fast.0 == exact.0, "events differ on the whole recording");
        assert_eq!((fast.2, fast.3), (exact.2, exact.3));
        let (f, e) = fast.4;
        assert!(e * 100 <= f, "{f} blocks fast, {e} exact");
        let mut rand = crate::trace::testdata::xorshift(0x2545_f491_4f6c_dd1d);
        let highs: Vec<usize> = (0..words.len())
            .filter(|&i| words[i] >> 28 == 0x8)
            .collect();
        for round in 0..60 {
            let from = highs[rand() as usize % highs.len()];
            let mut w = words[from..(from + 6000).min(words.len())].to_vec();
            for _ in 0..round % 4 {
                let i = 1 + rand() as usize % (w.len() - 1);
                let v = rand() as u32;
                w[i] = match rand() % 6 {
                    // A TIME_HIGH a little back, a wrap, a CD event off the sensor or early
                    // in its period, an undefined type, anything.
                    0 => 0x8000_0000 | (w[i] & 0x0fff_ffff).saturating_sub(1 + v % 3),
                    1 => 0x8000_0000 | (v & 0x0fff_ffff),
                    2 => (v & 0x1000_0000) | ((640 + v % 8) << 11) | ((v >> 8) % 480),
                    3 => w[i] & !(63 << 22),
                    4 => 0x5000_0000 | (v & 0x0fff_ffff),
                    _ => v,
                };
            }
            let b = bytes(&w);
            for lenient in [false, true] {
                let exact = run_on(&b, g, lenient, false, chunk);
                let fast = run_on(&b, g, lenient, true, chunk);
                assert_eq!(fast.1, exact.1, "round {round}, lenient {lenient}");
                assert_eq!((fast.2, fast.3), (exact.2, exact.3), "round {round}");
                assert!(fast.0 == exact.0, "events differ, round {round}");
            }
        }
    }
}
