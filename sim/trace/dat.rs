//! Prophesee legacy `.dat`: a `%` text header, then one byte of event type and one of event
//! size (8), then 8-byte little-endian records: a 32-bit timestamp (us) and a 32-bit word
//! with x in bits 13..0, y in 27..14 and polarity in 31..28.

use super::{Ctx, Event, Geometry, Problem, TraceError};

/// Records per block of the fast loop: a block with a problem is decoded again, exactly.
const BLOCK: usize = 1024;

/// Legacy `.dat` decoder state.
pub(crate) struct DatDecoder {
    width: u32,
    height: u32,
    started: bool,
    loops: u64,
    last_ts: u32,
    last_t: u64,
    /// Blocks to decode with the exact loop before trying the fast one again.
    skip_fast: u32,
    /// Consecutive blocks the fast loop gave up on (capped), setting `skip_fast`.
    fast_misses: u32,
    /// Blocks the fast loop decoded, and the exact one.
    #[cfg(test)]
    blocks: (u64, u64),
}

/// Whether every record of `records` (at least one) is an event the exact loop takes as it
/// is: inside the `width` x `height` sensor, polarity 0 or 1, time not below the one before
/// (`last_ts` before the first) nor wrapping. Folded into sign bits and flags over the whole
/// block (`inside` keeps bit 31 while every `x - width`, `y - height` and `p - 2` is
/// negative), with no branch but the loops', so that LLVM vectorises them; inlined into
/// the caller's target-feature context.
#[inline(always)]
fn checks(records: &[[u8; 8]], width: u32, height: u32, last_ts: u32) -> bool {
    let ts = |c: &[u8; 8]| u64::from_le_bytes(*c) as u32;
    let inside = records.iter().fold(!0u32, |a, c| {
        let w = (u64::from_le_bytes(*c) >> 32) as u32;
        let (x, y, p) = (w & 0x3fff, (w >> 14) & 0x3fff, w >> 28);
        a & x.wrapping_sub(width) & y.wrapping_sub(height) & p.wrapping_sub(2)
    });
    let back = records.first().is_some_and(|c| ts(c) < last_ts)
        || records
            .iter()
            .zip(&records[1..])
            .fold(false, |b, (c, d)| b | (ts(d) < ts(c)));
    inside >> 31 != 0 && !back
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
            skip_fast: 0,
            fast_misses: 0,
            #[cfg(test)]
            blocks: (0, 0),
        }
    }

    /// Decodes whole records of `data` (file offset `offset`), returns the bytes consumed.
    ///
    /// Records go through [`Self::decode_fast`] a block at a time; a block it does not
    /// accept (a problem, a wrap of the 32-bit time) is decoded again by
    /// [`Self::decode_exact`], which reports the problem at its exact offset. Both give the
    /// same events and counters for every block the fast loop accepts
    /// (`tests::trace_dat_fast_loop_agrees_with_the_exact_one`).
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
        for (b, block) in body[..n].chunks(8 * BLOCK).enumerate() {
            // A block that needed the exact loop makes the next ones skip the fast loop for
            // a while, so that a damaged file read leniently is not decoded twice.
            if self.skip_fast > 0 {
                self.skip_fast -= 1;
            } else if self.decode_fast(block, out) {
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
            let at = offset + (start + b * 8 * BLOCK) as u64;
            self.decode_exact(block, at, ctx, out)?;
        }
        if eof && body.len() > n {
            ctx.problem(Problem::Truncated, offset + (start + n) as u64, || {
                "file ends inside an 8-byte record".to_string()
            })?;
            return Ok(data.len());
        }
        Ok(start + n)
    }

    /// The fast loop over one block of whole records: when every record is an event the
    /// exact loop takes as it is (inside the sensor, polarity 0 or 1, time not going back
    /// nor wrapping), appends them all to `out` and returns true; otherwise returns false
    /// with the decoder and `out` untouched.
    ///
    /// Two passes with no branch but the loops': the checks first ([`checks`], in AVX2
    /// where the CPU has it), then, for a block that passes, the events appended by one
    /// `extend` over the records, which writes each once with neither zeroing nor a
    /// capacity check. Each pass's state stays in registers: in one fused pass, the state
    /// a closure shares with `extend`'s loop lived in memory.
    #[inline(never)]
    fn decode_fast(&mut self, block: &[u8], out: &mut Vec<Event>) -> bool {
        let (width, height) = (self.width, self.height);
        // Each record is one 64-bit load: the time in the low half, the word in the high.
        let (records, _) = block.as_chunks::<8>();
        let Some(end) = records.last() else {
            return true;
        };
        // The checks in AVX2 where the CPU has it (run time, `pulp`): the loops are the
        // same, LLVM vectorises them twice as wide.
        #[cfg(target_arch = "x86_64")]
        let ok = match pulp::x86::V3::try_new() {
            Some(simd) => simd.vectorize(|| checks(records, width, height, self.last_ts)),
            None => checks(records, width, height, self.last_ts),
        };
        #[cfg(not(target_arch = "x86_64"))]
        let ok = checks(records, width, height, self.last_ts);
        if !ok {
            return false;
        }
        // No wrap in the block (checked above): every time is this epoch plus the 32-bit
        // timestamp.
        let epoch = self.loops << 32;
        out.extend(records.iter().map(move |c| {
            let r = u64::from_le_bytes(*c);
            let w = (r >> 32) as u32;
            Event {
                t_us: epoch + (r & 0xffff_ffff),
                x: (w & 0x3fff) as u16,
                y: ((w >> 14) & 0x3fff) as u16,
                p: (w >> 28) as u8,
            }
        }));
        let last = u64::from_le_bytes(*end) as u32;
        self.last_ts = last;
        self.last_t = epoch + u64::from(last);
        true
    }

    /// The exact loop, record by record: decodes the whole records `body` (file offset
    /// `offset`) and reports every problem at its record.
    fn decode_exact(
        &mut self,
        body: &[u8],
        offset: u64,
        ctx: &mut Ctx,
        out: &mut Vec<Event>,
    ) -> Result<(), TraceError> {
        for (k, c) in body.chunks_exact(8).enumerate() {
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
            let off = offset + 8 * k as u64;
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
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Events, the error (offset, problem), problem counts, blocks of the fast loop and of
    /// the exact one.
    type Run = (Vec<Event>, Option<(u64, Problem)>, [u64; 5], (u64, u64));

    const G: Geometry = Geometry {
        width: 64,
        height: 48,
    };

    /// Decodes `bytes` (type and size bytes, then records) as a [`super::super::Reader`]
    /// does, `chunk` bytes at most a call, with the fast loop or the exact one only.
    fn run(bytes: &[u8], lenient: bool, fast: bool, chunk: usize) -> Run {
        run_on(bytes, G, lenient, fast, chunk)
    }

    /// [`run`] on a sensor of geometry `g`.
    fn run_on(bytes: &[u8], g: Geometry, lenient: bool, fast: bool, chunk: usize) -> Run {
        let mut d = DatDecoder::new(g);
        if !fast {
            d.skip_fast = u32::MAX;
        }
        let mut ctx = Ctx {
            path: "t.dat".into(),
            lenient,
            stats: Default::default(),
        };
        let (mut out, mut at, mut end, mut err) = (Vec::new(), 0, 0, None);
        while at < bytes.len() {
            // As the reader does: the undecoded tail stays, and the next read appends `chunk`
            // bytes to it (a window shorter than a record would otherwise come back forever).
            end = (end.max(at) + chunk).min(bytes.len());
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
        (out, err, ctx.stats.problems, d.blocks)
    }

    /// Records from `(what, value)` tokens: mostly events in time order, with `odd` in
    /// 1000 tokens anything (a wrap, time going back, a pixel off the sensor, a bad
    /// polarity, random bits).
    fn stream(tokens: &[(u16, u32)], odd: u16, start_ts: u32) -> Vec<u8> {
        let mut ts = start_ts;
        let mut bytes = vec![0x0c, 8];
        for &(what, v) in tokens {
            let what = if what < odd { what % 7 } else { 7 };
            let (x, y, p) = ((v >> 8) % 64, (v >> 16) % 48, v & 1);
            let (t, x, y, p) = match what {
                0 => (ts.wrapping_add(0x9000_0000), x, y, p),
                1 => (ts.saturating_sub(1 + v % 5), x, y, p),
                2 => (ts, 64 + x % 8, y, p),
                3 => (ts, x, 48 + y % 8, p),
                4 => (ts, x, y, 2 + v % 14),
                5 => (v, v, v >> 14, v >> 28),
                6 => (ts, 0x3fff, 0x3fff, 1),
                _ => {
                    ts = ts.saturating_add(v % 4);
                    (ts, x, y, p)
                }
            };
            bytes.extend(t.to_le_bytes());
            bytes.extend((x & 0x3fff | (y & 0x3fff) << 14 | p << 28).to_le_bytes());
        }
        bytes
    }

    /// The block checks give the same answer in the AVX2 context as compiled for the
    /// baseline, on blocks with one record broken at each place.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn dat_checks_agree_in_avx2_and_portable_code() {
        let Some(simd) = pulp::x86::V3::try_new() else {
            return;
        };
        let mut rand = crate::trace::testdata::xorshift(7);
        for len in [1usize, 2, 7, 8, 9, 33, 1024] {
            for bad in 0..len.min(40) {
                let mut t = 100u32;
                let records: Vec<[u8; 8]> = (0..len)
                    .map(|i| {
                        t += (rand() % 3) as u32;
                        let (mut x, mut y, mut p) = (rand() as u32 % 64, rand() as u32 % 48, 1);
                        let mut ts = t;
                        if i == bad {
                            match rand() % 4 {
                                0 => x = 64,
                                1 => y = 48,
                                2 => p = 2,
                                _ => ts = if i == 0 { 50 } else { t - 5 },
                            }
                        }
                        (u64::from(ts) | u64::from(x | y << 14 | p << 28) << 32).to_le_bytes()
                    })
                    .collect();
                let plain = checks(&records, 64, 48, 90);
                let wide = simd.vectorize(|| checks(&records, 64, 48, 90));
                assert_eq!(plain, wide, "len {len}, bad {bad}");
                assert!(
                    !plain || len == 0,
                    "len {len}, bad {bad}: the broken record passed"
                );
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]
        #[test]
        fn trace_dat_fast_loop_agrees_with_the_exact_one(
            tokens in proptest::collection::vec((0u16..1000, any::<u32>()), 0..4000),
            odd in prop_oneof![Just(0u16), Just(1), Just(5), Just(50)],
            cut in 0usize..8,
            chunk in prop_oneof![Just(1usize << 18), Just(8 * BLOCK), 3usize..9000],
            start_ts in prop_oneof![Just(0u32), Just(u32::MAX - 3000), any::<u32>()],
        ) {
            let mut bytes = stream(&tokens, odd, start_ts);
            bytes.truncate(bytes.len() - cut.min(bytes.len() - 2));
            for lenient in [false, true] {
                let exact = run(&bytes, lenient, false, chunk);
                let fast = run(&bytes, lenient, true, chunk);
                prop_assert_eq!(exact.3 .0, 0);
                prop_assert_eq!(fast.1, exact.1, "error, lenient {}", lenient);
                prop_assert_eq!(fast.2, exact.2, "problems, lenient {}", lenient);
                prop_assert!(fast.0 == exact.0, "events differ, lenient {}", lenient);
                if odd == 0 && cut == 0 {
                    // A clean stream goes through the fast loop alone.
                    prop_assert_eq!(fast.1, None);
                    prop_assert_eq!(fast.3 .1, 0, "{:?} blocks fast, exact", fast.3);
                }
            }
        }
    }

    /// The real EVK4 `.dat` recording, whole and in slices with a few records broken in
    /// each: the fast loop gives the exact loop's events, first error (offset and kind) and
    /// lenient problem counts, and takes every block of the clean file.
    #[test]
    fn trace_dat_fast_loop_agrees_with_the_exact_one_on_the_evk4_recording() {
        let Some(body) =
            crate::trace::testdata::shared_recording_body("evk4_imx636_same_recording.dat")
        else {
            return;
        };
        // The type and size bytes, then the records as (timestamp, word).
        let head = [body[0], body[1]];
        let records: Vec<(u32, u32)> = body[2..]
            .chunks_exact(8)
            .map(|c| {
                (
                    u32::from_le_bytes([c[0], c[1], c[2], c[3]]),
                    u32::from_le_bytes([c[4], c[5], c[6], c[7]]),
                )
            })
            .collect();
        let bytes = |r: &[(u32, u32)]| -> Vec<u8> {
            let mut b = head.to_vec();
            for &(t, w) in r {
                b.extend(t.to_le_bytes());
                b.extend(w.to_le_bytes());
            }
            b
        };
        let g = Geometry::EVK4;
        let chunk = super::super::CHUNK;
        let exact = run_on(&bytes(&records), g, false, false, chunk);
        let fast = run_on(&bytes(&records), g, false, true, chunk);
        assert_eq!(exact.1, None);
        assert_eq!(exact.0.len(), records.len());
        assert!(fast.0 == exact.0, "events differ on the whole recording");
        assert_eq!(fast.2, exact.2);
        assert_eq!(fast.3 .1, 0, "{:?} blocks fast, exact", fast.3);
        let mut rand = crate::trace::testdata::xorshift(0x2545_f491_4f6c_dd1d);
        for round in 0..60 {
            let from = rand() as usize % records.len();
            let mut r = records[from..(from + 6000).min(records.len())].to_vec();
            for _ in 0..round % 4 {
                let i = rand() as usize % r.len();
                let v = rand() as u32;
                let (t, w) = r[i];
                r[i] = match rand() % 6 {
                    // Time a little back, a wrap, a pixel off the sensor, a bad polarity,
                    // anything.
                    0 => (t.saturating_sub(1 + v % 3), w),
                    1 => (t.wrapping_add(0x9000_0000), w),
                    2 => (t, (w & !0x3fff) | (1280 + v % 8)),
                    3 => (t, (w & 0x0fff_ffff) | ((2 + v % 14) << 28)),
                    4 => (t, (w & !(0x3fff << 14)) | ((720 + v % 8) << 14)),
                    _ => (v, rand() as u32),
                };
            }
            let b = bytes(&r);
            for lenient in [false, true] {
                let exact = run_on(&b, g, lenient, false, chunk);
                let fast = run_on(&b, g, lenient, true, chunk);
                assert_eq!(fast.1, exact.1, "round {round}, lenient {lenient}");
                assert_eq!(fast.2, exact.2, "round {round}");
                assert!(fast.0 == exact.0, "events differ, round {round}");
            }
        }
    }
}
