//! Synaptic input for the modes that integrate before they update (the sinabs rule, Akida's
//! layers, Loihi's steps): a batch of events is added into the layer's accumulator, and the
//! core is charged for the synaptic operations its own neurons saw.

#[cfg(target_arch = "x86_64")]
use super::Avx2;
use super::{Msg, Portable, Sim};
use crate::engine::fan::Fan;
use crate::engine::program::{Geo, PLayer};
use crate::engine::queue::Ps;
use crate::engine::Mode;
use crate::neuron::Arith;

/// `row += scale(w)` (wrapping), element by element.
///
/// In blocks of [`ADD_BLOCK`] (then one of half that, then single elements) whose sums
/// are all computed before any is stored: the compiler cannot see that the accumulator and
/// the weights never overlap through the closures around this loop, and a plain loop stays
/// scalar. Rows are a few positions times the output channels (8 to 64 on the shipped
/// networks), so the half block takes most of what the full ones leave.
#[inline]
fn add_row(row: &mut [i32], w: &[i32], scale: impl Fn(i32) -> i32) {
    let mut rc = row.chunks_exact_mut(ADD_BLOCK);
    let mut wc = w.chunks_exact(ADD_BLOCK);
    for (a, x) in (&mut rc).zip(&mut wc) {
        add_block::<ADD_BLOCK>(a, x, &scale);
    }
    let (row, w) = (rc.into_remainder(), wc.remainder());
    let mut rc = row.chunks_exact_mut(ADD_BLOCK / 2);
    let mut wc = w.chunks_exact(ADD_BLOCK / 2);
    for (a, x) in (&mut rc).zip(&mut wc) {
        add_block::<{ ADD_BLOCK / 2 }>(a, x, &scale);
    }
    for (a, &x) in rc.into_remainder().iter_mut().zip(wc.remainder()) {
        *a = a.wrapping_add(scale(x));
    }
}

/// One block of [`add_row`]: `a` and `x` hold `N` elements each.
#[inline(always)]
fn add_block<const N: usize>(a: &mut [i32], x: &[i32], scale: &impl Fn(i32) -> i32) {
    if let (Ok(a), Ok(x)) = (<&mut [i32; N]>::try_from(a), <&[i32; N]>::try_from(x)) {
        let sum: [i32; N] = std::array::from_fn(|k| a[k].wrapping_add(scale(x[k])));
        *a = sum;
    }
}

/// Neurons per full block of [`add_row`]: four SSE vectors.
const ADD_BLOCK: usize = 16;

/// [`add_row`] over 16-bit weights, `row += scale(w)`: with `scale` a 16-bit product that
/// cannot overflow (the caller checks), one `pmullw` per four products where 32-bit ones
/// take five instructions without SSE4.1 (callgrind: 2.1 instructions a synaptic operation
/// instead of 3.0; written as the 32-bit product of the sign-extended operands, LLVM
/// emulates the 32-bit multiply again).
#[inline]
fn add_row16(row: &mut [i32], w: &[i16], scale: impl Fn(i16) -> i32) {
    let mut rc = row.chunks_exact_mut(ADD_BLOCK16);
    let mut wc = w.chunks_exact(ADD_BLOCK16);
    for (a, x) in (&mut rc).zip(&mut wc) {
        let sum: [i32; ADD_BLOCK16] = std::array::from_fn(|k| a[k].wrapping_add(scale(x[k])));
        a.copy_from_slice(&sum);
    }
    for (a, &x) in rc.into_remainder().iter_mut().zip(wc.remainder()) {
        *a = a.wrapping_add(scale(x));
    }
}

/// Neurons per block of [`add_row16`]: two SSE vectors of 16-bit weights.
const ADD_BLOCK16: usize = 16;

/// Whether `w * val` computed in 16 bits is the 32-bit product for every weight of `p`:
/// |w| <= wmax16 and |val| * wmax16 fits 16 bits (then the 16-bit rows are exact).
#[inline(always)]
fn fits16(p: &PLayer, val: i32) -> bool {
    p.wmax16 != u32::MAX && u64::from(val.unsigned_abs()) * u64::from(p.wmax16) <= i16::MAX as u64
}

/// One span of a grouped convolution's event of value `val`: `n` positions from `pos`, each
/// adding the group's channels `g0..g1` (weights from `wb`, `wf` a position, the group's
/// first at `c0`).
#[inline(always)]
fn add_grouped_span(
    acc: &mut [i32],
    ws: &[i32],
    f: usize,
    (pos, n, wb): (usize, usize, usize),
    (g0, g1): (usize, usize),
    (wf, c0): (usize, usize),
    val: i32,
) {
    if g1 - g0 == 1 {
        // Depthwise: one neuron per position.
        for i in 0..n {
            let q = (pos + i) * f + g0;
            acc[q] = acc[q].wrapping_add(ws[wb + i * wf + c0].wrapping_mul(val));
        }
    } else {
        for i in 0..n {
            let q = (pos + i) * f;
            let w0 = wb + i * wf + c0;
            let w = &ws[w0..w0 + (g1 - g0)];
            add_row(&mut acc[q + g0..q + g1], w, |x| x.wrapping_mul(val));
        }
    }
}

/// `row += w * val` over 32-bit weights; a unit event adds the weights as they are.
#[inline(always)]
fn add_row_times(row: &mut [i32], w: &[i32], val: i32) {
    if val == 1 {
        add_row(row, w, |x| x);
    } else {
        add_row(row, w, |x| x.wrapping_mul(val));
    }
}

/// `row += w * v` over 16-bit weights whose products with `v` fit 16 bits (the caller
/// checks); a unit event widens the weights as they are.
#[inline(always)]
fn add_row16_times(row: &mut [i32], w: &[i16], v: i16) {
    if v == 1 {
        add_row16(row, w, i32::from);
    } else {
        add_row16(row, w, |x| i32::from(x.wrapping_mul(v)));
    }
}

/// `row += w` over 32-bit weights: a unit event's row (every Loihi spike and input).
trait Unit32: Copy {
    fn add1(self, row: &mut [i32], w: &[i32]);
}

impl Unit32 for Portable {
    #[inline(always)]
    fn add1(self, row: &mut [i32], w: &[i32]) {
        add_row(row, w, |x| x);
    }
}

#[cfg(target_arch = "x86_64")]
impl Unit32 for Avx2 {
    /// Eight lanes per `vpaddd` where SSE2 takes two, on rows of whole blocks of eight on
    /// the shipped Loihi networks (rows are positions times 8 to 128 channels).
    #[inline(always)]
    fn add1(self, row: &mut [i32], w: &[i32]) {
        use std::arch::x86_64::__m256i;
        let simd = self.0;
        let n = row.len().min(w.len());
        let (row, w) = (&mut row[..n], &w[..n]);
        let (rc, rr) = pulp::as_arrays_mut::<8, i32>(row);
        let (wc, wr) = pulp::as_arrays::<8, i32>(w);
        // Rows of up to eight vectors (positions times channels, most of them) unrolled
        // whole: a jump on the length instead of a loop's bookkeeping per vector.
        match rc.len() {
            1 => add8::<1>(simd, rc, wc),
            2 => add8::<2>(simd, rc, wc),
            3 => add8::<3>(simd, rc, wc),
            4 => add8::<4>(simd, rc, wc),
            5 => add8::<5>(simd, rc, wc),
            6 => add8::<6>(simd, rc, wc),
            7 => add8::<7>(simd, rc, wc),
            8 => add8::<8>(simd, rc, wc),
            _ => {
                for (a, x) in rc.iter_mut().zip(wc) {
                    let (a0, x0): (__m256i, __m256i) = (pulp::cast(*a), pulp::cast(*x));
                    *a = pulp::cast(simd.avx2._mm256_add_epi32(a0, x0));
                }
            }
        }
        for (a, &x) in rr.iter_mut().zip(wr) {
            *a = a.wrapping_add(x);
        }
    }
}

/// `a += x` over exactly `N` vectors of eight lanes (nothing if either is not `N` long).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn add8<const N: usize>(simd: pulp::x86::V3, a: &mut [[i32; 8]], x: &[[i32; 8]]) {
    use std::arch::x86_64::__m256i;
    if let (Ok(a), Ok(x)) = (
        <&mut [[i32; 8]; N]>::try_from(a),
        <&[[i32; 8]; N]>::try_from(x),
    ) {
        for j in 0..N {
            let (a0, x0): (__m256i, __m256i) = (pulp::cast(a[j]), pulp::cast(x[j]));
            a[j] = pulp::cast(simd.avx2._mm256_add_epi32(a0, x0));
        }
    }
}

/// The events of `events` that slot `s` of layer `p` leads (the first slot each reaches,
/// by `fan`), added into `acc` by [`add_event_with`]. A unit event's rows run on AVX2 where the
/// CPU has it (checked at run time by `pulp`): the sums are the same integers either way.
fn add_led(p: &PLayer, acc: &mut [i32], events: &[Msg], fan: &Fan, s: usize) {
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = super::avx2() {
        // The whole loop in the token's target-feature context, so that the kernel inlines.
        return simd.vectorize(
            #[inline(always)]
            || add_led_with(Avx2(simd), p, acc, events, fan, s),
        );
    }
    add_led_with(Portable, p, acc, events, fan, s)
}

/// [`add_led`] with a unit event's rows on `k`.
#[inline(always)]
fn add_led_with(k: impl Unit32, p: &PLayer, acc: &mut [i32], ev: &[Msg], fan: &Fan, s: usize) {
    match fan {
        Fan::All if s != 0 => {}
        Fan::All => ev
            .iter()
            .for_each(|&(i, v)| add_event_with(k, p, acc, i as usize, v)),
        Fan::Some { .. } => {
            for &(idx, val) in ev {
                if fan
                    .slots(idx as usize)
                    .is_some_and(|ss| ss[0] as usize == s)
                {
                    add_event_with(k, p, acc, idx as usize, val);
                }
            }
        }
    }
}

/// Adds one event at input `idx` of value `val` into `acc`, every neuron it reaches (the
/// whole layer's rows, whichever slots hold them); not for grouped convolutions. A unit
/// event's rows go to `k`.
#[inline(always)]
fn add_event_with(k: impl Unit32, p: &PLayer, acc: &mut [i32], idx: usize, val: i32) {
    let f = p.f;
    let (pos, n, wb, rows, dpos, dw) = p.spans(idx);
    let len = n * f;
    // 16-bit products where they are exact: |w| <= wmax16 and |val| * wmax16 fits 16 bits,
    // so `w * val` computed in 16 bits is the 32-bit product. A unit event (every Loihi
    // spike) adds the 32-bit weights as they are: no product, and no widening of 16-bit
    // ones (two instructions per four lanes without SSE4.1).
    let small = fits16(p, val);
    if val == 1 {
        let ws = p.span_weights();
        // Row r at (pos + r dpos) f with weights at wb - r dw, stepped rather than multiplied.
        let (mut q, mut w0) = (pos * f, wb);
        for _ in 0..rows {
            k.add1(&mut acc[q..q + len], &ws[w0..w0 + len]);
            q += dpos * f;
            w0 = w0.wrapping_sub(dw);
        }
    } else if small {
        let ws = p.span_weights16();
        let v = val as i16;
        for r in 0..rows {
            let (q, w0) = ((pos + r * dpos) * f, wb - r * dw);
            add_row16(&mut acc[q..q + len], &ws[w0..w0 + len], |x| {
                i32::from(x.wrapping_mul(v))
            });
        }
    } else {
        let ws = p.span_weights();
        for r in 0..rows {
            let (q, w0) = ((pos + r * dpos) * f, wb - r * dw);
            add_row(&mut acc[q..q + len], &ws[w0..w0 + len], |x| {
                x.wrapping_mul(val)
            });
        }
    }
}

/// What one batch costs one slot of its consumer layer: the synaptic operations its
/// neurons see, the events that reach its filters (each costs an Akida NP weight reads),
/// the messages it stands for and the synapse-memory words it reads (`max_terms` step
/// model; 0 otherwise).
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Tally {
    pub(super) syn: u64,
    pub(super) hits: u64,
    pub(super) packets: u64,
    pub(super) reads: u64,
}

/// `row += w * v` over 16-bit weights whose products with `v` fit 16 bits (the caller
/// checks), as [`add_row16`] computes it.
trait Row16: Copy {
    fn add(self, row: &mut [i32], w: &[i16], v: i16);
}

/// The portable kernel: [`add_row16`], which LLVM vectorises for the baseline SSE2.
impl Row16 for Portable {
    #[inline(always)]
    fn add(self, row: &mut [i32], w: &[i16], v: i16) {
        add_row16_times(row, w, v);
    }
}

/// AVX2: 16 products per `vpmullw`, widened by `vpmovsxwd`; the portable build's SSE2 code
/// takes about two instructions a synaptic operation where this takes about half of one.
#[cfg(target_arch = "x86_64")]
impl Row16 for Avx2 {
    #[inline(always)]
    fn add(self, row: &mut [i32], w: &[i16], v: i16) {
        use std::arch::x86_64::__m256i;
        let simd = self.0;
        let n = row.len().min(w.len());
        let (row, w) = (&mut row[..n], &w[..n]);
        let (rc, rr) = pulp::as_arrays_mut::<16, i32>(row);
        let (wc, wr) = pulp::as_arrays::<16, i16>(w);
        let vv = simd.avx._mm256_set1_epi16(v);
        for (a, x) in rc.iter_mut().zip(wc) {
            let x: __m256i = pulp::cast(*x);
            // Exact in 16 bits: |v| * max|w| <= i16::MAX (the caller's bound).
            let prod = if v == 1 {
                x
            } else {
                simd.avx2._mm256_mullo_epi16(x, vv)
            };
            let lo = simd
                .avx2
                ._mm256_cvtepi16_epi32(simd.avx._mm256_castsi256_si128(prod));
            let hi = simd
                .avx2
                ._mm256_cvtepi16_epi32(simd.avx2._mm256_extracti128_si256::<1>(prod));
            let [a0, a1]: [__m256i; 2] = pulp::cast(*a);
            let sum = [
                simd.avx2._mm256_add_epi32(a0, lo),
                simd.avx2._mm256_add_epi32(a1, hi),
            ];
            *a = pulp::cast(sum);
        }
        for (a, &x) in rr.iter_mut().zip(wr) {
            *a = a.wrapping_add(i32::from(x.wrapping_mul(v)));
        }
    }
}

/// The whole layer's arithmetic for `events` (no counting): what slot 0 does for every slot
/// of a tallied batch ([`Sim::tallies`]), the same sums as [`Sim::serve_acc`]'s walk. The
/// 16-bit rows run on AVX2 where the CPU has it: the sums are the same integers either way.
fn accumulate(p: &PLayer, acc: &mut [i32], events: &[Msg]) {
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = super::avx2() {
        // The whole loop in the token's target-feature context, so that the kernel inlines.
        return simd.vectorize(
            #[inline(always)]
            || accumulate_with(Avx2(simd), p, acc, events),
        );
    }
    accumulate_with(Portable, p, acc, events)
}

/// [`accumulate`] with the 16-bit rows on `k`.
#[inline(always)]
fn accumulate_with(k: impl Row16, p: &PLayer, acc: &mut [i32], events: &[Msg]) {
    let f = p.f;
    if let (Some((cpg, 1, _)), Some((ow, step)), 1) = (p.grouped, p.conv_spans(), p.wf) {
        // Depthwise-like (one output channel per group, compact tables): an event adds its
        // channel's kernel taps to one neuron per reached position, with the channel and
        // the rows looked up once per event.
        let ws = p.span_weights();
        for &(idx, val) in events {
            let (c, r) = p.rf_chan_at(idx as usize);
            let o = if cpg == 1 { c } else { c / cpg };
            let n = r.n as usize;
            let (mut q, mut w0) = (r.pos as usize * f + o, r.w as usize);
            for _ in 0..r.rows {
                for (k, &w) in ws[w0..w0 + n].iter().enumerate() {
                    let a = &mut acc[q + k * f];
                    *a = a.wrapping_add(w.wrapping_mul(val));
                }
                q += ow * f;
                w0 = w0.wrapping_sub(step);
            }
        }
        return;
    }
    if p.grouped.is_some() {
        let ws = p.span_weights();
        for &(idx, val) in events {
            let (g0, g1) = p.group_of(idx as usize);
            let (wf, c0) = if p.gcompact { (p.wf, 0) } else { (f, g0) };
            p.for_spans(idx as usize, |pos, n, wb| {
                add_grouped_span(acc, ws, f, (pos, n, wb), (g0, g1), (wf, c0), val);
            });
        }
        return;
    }
    if let (Some((ow, step)), Some(vmax)) = (p.conv_spans(), p.val_max16()) {
        // A convolution with 16-bit tables: the span table, the steps and the 16-bit bound
        // looked up once for the batch, not per event (as `for_spans` and `fits16` would).
        let (ws16, ws) = (p.span_weights16(), p.span_weights());
        let dq = ow * f;
        for &(idx, val) in events {
            let r = p.rf_at(idx as usize);
            let len = r.n as usize * f;
            let (mut q, mut w0) = (r.pos as usize * f, r.w as usize);
            if val.unsigned_abs() <= vmax {
                let v = val as i16;
                for _ in 0..r.rows {
                    k.add(&mut acc[q..q + len], &ws16[w0..w0 + len], v);
                    q += dq;
                    w0 = w0.wrapping_sub(step);
                }
            } else {
                for _ in 0..r.rows {
                    add_row_times(&mut acc[q..q + len], &ws[w0..w0 + len], val);
                    q += dq;
                    w0 = w0.wrapping_sub(step);
                }
            }
        }
        return;
    }
    for &(idx, val) in events {
        let small = fits16(p, val);
        if small {
            let ws = p.span_weights16();
            let v = val as i16;
            p.for_spans(idx as usize, |pos, n, wb| {
                let len = n * f;
                k.add(&mut acc[pos * f..pos * f + len], &ws[wb..wb + len], v);
            });
        } else {
            let ws = p.span_weights();
            p.for_spans(idx as usize, |pos, n, wb| {
                let len = n * f;
                let row = &mut acc[pos * f..pos * f + len];
                let w = &ws[wb..wb + len];
                add_row_times(row, w, val);
            });
        }
    }
}

/// Over `events`: the neurons each reaches (`reached`) times its multiplicity (`mult`),
/// summed, and the events that reach any. Generic over `mult`, so that each rule's loop
/// keeps its sums in registers.
#[inline(always)]
fn reached_sums(
    events: &[Msg],
    reached: impl Fn(u32) -> u64,
    mult: impl Fn(i32) -> u64,
) -> (u64, u64) {
    let (mut sum, mut hit) = (0u64, 0u64);
    for &(idx, val) in events {
        let nr = reached(idx);
        sum += nr * mult(val);
        hit += u64::from(nr > 0);
    }
    (sum, hit)
}

/// Over `events`, from the reach table `rt` on slot `s`: synaptic operations (neurons
/// reached times `mult`), events reaching any neuron, synapse-memory words read.
#[inline(always)]
fn table_sums(
    rt: &crate::engine::fan::Reach,
    events: &[Msg],
    s: usize,
    mult: impl Fn(i32) -> u64,
) -> (u64, u64, u64) {
    let (mut syn, mut hits, mut reads) = (0u64, 0u64, 0u64);
    for &(idx, val) in events {
        let (reach, rd) = rt.at(idx as usize, s);
        syn += u64::from(reach) * mult(val);
        hits += u64::from(reach > 0);
        reads += u64::from(rd);
    }
    (syn, hits, reads)
}

/// Whether the batches `eng` sends to layer `h` are integrated and counted as they are
/// sent (see [`Sim::counted_at_send`]).
pub(in crate::engine) fn counted_at_send(eng: &crate::engine::Engine, h: usize) -> bool {
    eng.targeted
        && eng.mode == Mode::Stepped
        && eng.hw.arith != Arith::Dynapcnn
        && eng.prog[h].grouped.is_none()
        && eng.reach[h].is_some()
}

impl Sim<'_> {
    /// Whether batches are counted once per consumer layer as they are sent
    /// ([`Self::tallies`]): the layer-by-layer dataflow, where every slot receives every
    /// event and slot 0 does the whole layer's arithmetic. The time-stepped modes send each
    /// spike to the cores it reaches and count weight words per slot, as served.
    pub(super) fn tallying(&self) -> bool {
        let eng = self.eng;
        eng.tally && eng.mode == Mode::Dataflow && !eng.targeted && eng.step_terms.is_none()
    }

    /// Per slot of layer `h`, into `self.tally`: what `events` cost it, the sums of
    /// [`Self::serve_acc`]'s per-slot walk. A slot of whole channels sees, per event, the
    /// positions the event reaches times its channels (of the event's group), so the batch is
    /// walked once for all such slots, not once per slot (an AkidaNet frame's batches reach
    /// up to 12 NPs each); only slots whose channels vary with the position walk it.
    pub(super) fn tallies(&mut self, h: usize, events: &[Msg]) {
        let eng = self.eng;
        let p = &eng.prog[h];
        let counts = eng.hw.arith == Arith::Dynapcnn;
        let mult = |val: i32| if counts { val.max(0) as u64 } else { 1 };
        let reached = |idx: u32| {
            let (_, n, _, rows, _, _) = p.spans(idx as usize);
            (n * rows) as u64
        };
        let packets = self.packets(events);
        let mut tally = std::mem::take(&mut self.tally);
        tally.clear();
        tally.resize(
            p.slots.len(),
            Tally {
                packets,
                ..Tally::default()
            },
        );
        match p.grouped {
            None => {
                // Positions reached, weighted by the event's multiplicity; events reaching any.
                // The rule tested per batch, not per event: every event counts once
                // unless events carry counts.
                let (sum, hit) = if counts {
                    reached_sums(events, reached, |v| v.max(0) as u64)
                } else {
                    reached_sums(events, reached, |_| 1)
                };
                for (s, t) in tally.iter_mut().enumerate() {
                    if let Some((f0, f1)) = p.uniform_range(s) {
                        let k = (f1 - f0) as u64;
                        t.syn = sum * k;
                        t.hits = if k > 0 { hit } else { 0 };
                        continue;
                    }
                    for &(idx, val) in events {
                        let mut reach = 0;
                        p.for_spans(idx as usize, |pos, n, _| reach += p.reach(s, pos, n));
                        t.syn += reach as u64 * mult(val);
                        t.hits += u64::from(reach > 0);
                    }
                }
            }
            Some((cpg, fpg, hwin)) => {
                // The same per group: an event reaches its group's channels only.
                let mut g = std::mem::take(&mut self.gtally);
                g.clear();
                let conv = p.conv_spans().is_some();
                for &(idx, val) in events {
                    // A convolution's span entry gives the event's channel with its rows.
                    let (k, nr) = if conv {
                        let (c, r) = p.rf_chan_at(idx as usize);
                        let k = if cpg == 1 { c } else { c / cpg };
                        (k, u64::from(r.n) * u64::from(r.rows))
                    } else {
                        (idx as usize / hwin / cpg, reached(idx))
                    };
                    if k >= g.len() {
                        g.resize(k + 1, (0, 0));
                    }
                    g[k].0 += nr * mult(val);
                    g[k].1 += u64::from(nr > 0);
                }
                for (s, t) in tally.iter_mut().enumerate() {
                    if let Some((f0, f1)) = p.uniform_range(s) {
                        let top = f1.div_ceil(fpg).min(g.len());
                        for (k, &(sum, hit)) in g.iter().enumerate().take(top).skip(f0 / fpg) {
                            let mine = f1.min((k + 1) * fpg).saturating_sub(f0.max(k * fpg));
                            if mine > 0 {
                                t.syn += sum * mine as u64;
                                t.hits += hit;
                            }
                        }
                        continue;
                    }
                    for &(idx, val) in events {
                        let (g0, g1) = p.group_of(idx as usize);
                        let mut reach = 0;
                        p.for_spans(idx as usize, |pos, n, _| {
                            for i in 0..n {
                                let (a, b) = p.frange(s, pos + i);
                                reach += b.min(g1).saturating_sub(a.max(g0));
                            }
                        });
                        t.syn += reach as u64 * mult(val);
                        t.hits += u64::from(reach > 0);
                    }
                }
                self.gtally = g;
            }
        }
        self.tally = tally;
    }

    /// Whether the batches sent to layer `h` are integrated and counted as they are sent
    /// ([`Self::integrate_sent`]): time-stepped, with each spike sent to the cores it
    /// reaches, one synaptic operation per neuron reached (no spike counts) and a reach
    /// table for the counts (so not a grouped convolution, whose batches
    /// [`Self::serve_acc`] walks).
    pub(super) fn counted_at_send(&self, h: usize) -> bool {
        #[cfg(test)]
        if super::SERVED.with(|p| p.get()) {
            return false;
        }
        counted_at_send(self.eng, h)
    }

    /// Time-stepped: adds `events`, sent to layer `h`, into its next step's input, and
    /// counts into `self.tally`, per slot of `h`, what the events sent to that slot will
    /// cost it when they arrive (the sums [`Self::serve_acc`]'s table lookups give).
    ///
    /// Done as they are sent because a step's input is read only at the next step, once
    /// every batch of this one has arrived, and wrapping integer sums do not depend on the
    /// order: an event's rows are added once, however many cores it reaches, and the
    /// batches queued per slot carry only their counts. What a split layer then pays per
    /// event is one table entry per slot it reaches (the messages the chip sends), and a
    /// linear layer's whole batch one entry per slot, instead of a copy of the event per
    /// slot and a pass of every slot over its copies to find the ones it leads.
    pub(super) fn integrate_sent(&mut self, h: usize, events: &[Msg]) {
        let eng = self.eng;
        let p = &eng.prog[h];
        let mut tally = std::mem::take(&mut self.tally);
        tally.clear();
        tally.resize(p.slots.len(), Tally::default());
        if let Some(rt) = &eng.reach[h] {
            let n = events.len() as u64;
            if let (Fan::All, Some(row)) = (&eng.fans[h], rt.single_row()) {
                // A linear layer: every event goes to every slot, each the same neurons.
                for (t, &(reach, rd)) in tally.iter_mut().zip(row) {
                    *t = Tally {
                        syn: u64::from(reach) * n,
                        hits: if reach > 0 { n } else { 0 },
                        packets: n,
                        reads: u64::from(rd) * n,
                    };
                }
            } else if let Fan::All = &eng.fans[h] {
                // Every event reaches every slot (a layer split by channels): its row whole.
                let ns = tally.len();
                let tl = &mut tally[..ns];
                for &(idx, _) in events {
                    // Both `ns` long, so the loop needs no bounds checks.
                    let row = &rt.row(idx as usize)[..ns];
                    for k in 0..ns {
                        tl[k].syn += u64::from(row[k].0);
                        tl[k].reads += u64::from(row[k].1);
                    }
                }
                tally.iter_mut().for_each(|t| (t.hits, t.packets) = (n, n));
            } else {
                // An event is sent to exactly the slots it reaches (the engine's `Fan`
                // tables are built from the same entries), so each is a message and a hit.
                for &(idx, _) in events {
                    for hit in rt.hits(idx as usize) {
                        let t = &mut tally[hit.slot as usize];
                        t.syn += u64::from(hit.reach);
                        t.packets += 1;
                        t.reads += u64::from(hit.reads);
                    }
                }
                tally.iter_mut().for_each(|t| t.hits = t.packets);
            }
        }
        add_led(p, &mut self.ls[h].acc_next, events, &Fan::All, 0);
        self.tally = tally;
    }

    /// Integrates a batch into the layer's accumulator (all modes but the chip rule);
    /// `tally`: its counts for this slot, worked out as it was sent ([`Self::tallies`]),
    /// when only slot 0 does the arithmetic.
    pub(super) fn serve_acc(
        &mut self,
        t: Ps,
        l: usize,
        s: usize,
        events: &[Msg],
        tally: Option<Tally>,
    ) {
        if let Some(k) = tally {
            let eng = self.eng;
            let p = &eng.prog[l];
            // Time-stepped batches counted as sent carry no events: their arithmetic is done.
            if s == 0 && !events.is_empty() {
                accumulate(p, &mut self.ls[l].acc, events);
            }
            self.charge_served(t, l, s, k);
            return;
        }
        let eng = self.eng;
        let p = &eng.prog[l];
        let slot = p.slots[s];
        let st = &mut self.ls[l];
        let acc: &mut [i32] = if eng.mode == Mode::Stepped {
            &mut st.acc_next
        } else {
            &mut st.acc
        };
        let f = p.f;
        let counts = eng.hw.arith == Arith::Dynapcnn;
        let mut syn = 0u64;
        let mut reads = 0u64;
        // Akida: the events that reach this slot's filters (each costs it weight words).
        let mut hits = 0u64;
        let linear = matches!(p.geo, Geo::Linear { .. });
        let uniform = p.uniform_range(s);
        let fan = &eng.fans[l];
        let walked: &[Msg] = if linear && s != 0 { &[] } else { events };
        if linear && s != 0 {
            // Every input reaches every neuron of a linear layer's slot, and slot 0's copy
            // does the arithmetic (below): the counts here need no walk over the events.
            let n = slot.neurons() as u64;
            let mults: u64 = if counts {
                events.iter().map(|e| e.1.max(0) as u64).sum()
            } else {
                events.len() as u64
            };
            syn = n * mults;
            if n > 0 {
                hits = events.len() as u64;
                if let Some(st) = &eng.step_terms {
                    reads = hits * (st.words(n * st.weight_bits) + 1);
                }
            }
        }
        if let (Some(rt), None) = (&eng.reach[l], p.grouped) {
            // The counts from the engine's table, then the arithmetic of the events whose
            // first reached slot this is (see below): the same sums as the walk.
            // One synaptic operation per neuron reached (Loihi, Akida) unless events carry
            // counts (DynapCNN): the rule tested per batch, not per event.
            let (sy, hi, rs) = if counts {
                table_sums(rt, walked, s, |v| v.max(0) as u64)
            } else {
                table_sums(rt, walked, s, |_| 1)
            };
            (syn, hits, reads) = (syn + sy, hits + hi, reads + rs);
            add_led(p, acc, walked, fan, s);
        }
        let walked = if eng.reach[l].is_some() && p.grouped.is_none() {
            &[]
        } else {
            walked
        };
        for &(idx, val) in walked {
            let mult = if counts { val.max(0) as u64 } else { 1 };
            let mut reach = 0usize;
            // The arithmetic does not depend on placement: of the slots an event reaches,
            // the first one's copy updates whole rows (every reached neuron of the layer,
            // whichever core holds it); every slot, this one included, counts its own
            // neurons for its synops and service time. The sum is the same in any order.
            let leader = fan.slots(idx as usize).map_or(0, |ss| ss[0] as usize);
            if p.grouped.is_some() {
                // Grouped conv: the event reaches channels g0..g1 of each position only.
                let (g0, g1) = p.group_of(idx as usize);
                let ws = p.span_weights();
                // Compact tables hold the group's channels only, `wf` per position.
                let (wf, c0) = if p.gcompact { (p.wf, 0) } else { (f, g0) };
                // A slot of whole channels meets the same channels at every position.
                let mine = uniform.map(|(f0, f1)| f1.min(g1).saturating_sub(f0.max(g0)));
                if s != 0 {
                    if let Some(k) = mine {
                        // Counting only: the positions the event reaches times the group's
                        // channels this slot holds (none, for most slots of a depthwise
                        // layer), with no walk over the rows.
                        let (_, n, _, rows, _, _) = p.spans(idx as usize);
                        reach = n * rows * k;
                        syn += reach as u64 * mult;
                        hits += (reach > 0) as u64;
                        if let Some(st) = &eng.step_terms {
                            if reach > 0 {
                                reads += st.words(reach as u64 * st.weight_bits) + 1;
                            }
                        }
                        continue;
                    }
                }
                p.for_spans(idx as usize, |pos, n, wb| {
                    match mine {
                        Some(k) => reach += n * k,
                        None => {
                            for i in 0..n {
                                let (f0, f1) = p.frange(s, pos + i);
                                reach += f1.min(g1).saturating_sub(f0.max(g0));
                            }
                        }
                    }
                    if s == 0 {
                        add_grouped_span(acc, ws, f, (pos, n, wb), (g0, g1), (wf, c0), val);
                    }
                });
            } else if s == leader {
                // 16-bit products where they are exact: |w| <= wmax16 and |val| * wmax16
                // fits 16 bits, so `w * val` computed in 16 bits is the 32-bit product.
                let small = fits16(p, val);
                if small {
                    let ws = p.span_weights16();
                    let v = val as i16;
                    p.for_spans(idx as usize, |pos, n, wb| {
                        let len = n * f;
                        let row = &mut acc[pos * f..pos * f + len];
                        let w = &ws[wb..wb + len];
                        add_row16_times(row, w, v);
                        reach += p.reach(s, pos, n);
                    });
                } else {
                    let ws = p.span_weights();
                    p.for_spans(idx as usize, |pos, n, wb| {
                        let len = n * f;
                        let row = &mut acc[pos * f..pos * f + len];
                        let w = &ws[wb..wb + len];
                        add_row_times(row, w, val);
                        reach += p.reach(s, pos, n);
                    });
                }
            } else if let Some((f0, f1)) = uniform {
                // Whole channels: the positions the event reaches times the slot's channels.
                let (_, n, _, rows, _, _) = p.spans(idx as usize);
                reach = n * rows * (f1 - f0);
            } else {
                p.for_spans(idx as usize, |pos, n, _| reach += p.reach(s, pos, n));
            }
            syn += reach as u64 * mult;
            hits += (reach > 0) as u64;
            if let Some(st) = &eng.step_terms {
                if reach > 0 {
                    // The weights the event reads, in whole words, plus its axon's entry.
                    reads += st.words(reach as u64 * st.weight_bits) + 1;
                }
            }
        }
        let packets = self.packets(events);
        let k = Tally {
            syn,
            hits,
            packets,
            reads,
        };
        self.charge_served(t, l, s, k);
    }

    /// Charges slot `s` of layer `l` the service of a batch that arrived at `t`: what `k`
    /// counts, its weight words read included (`max_terms` step model).
    fn charge_served(&mut self, t: Ps, l: usize, s: usize, k: Tally) {
        let Tally {
            syn,
            hits,
            packets,
            reads,
        } = k;
        let eng = self.eng;
        let slot = eng.prog[l].slots[s];
        let work = match eng.akida_cost.get(l) {
            Some(c) => c[s].clocks(hits, syn) * eng.np_clock,
            None => syn * eng.tm.synop,
        };
        let service = packets * eng.tm.msg_in + work;
        if let Some(st) = &eng.step_terms {
            let k = &mut self.terms[slot.core];
            k[1] += service;
            k[2] += reads * st.mem_read;
        }
        // Time-stepped: the core's synaptic input runs on its own receive timeline.
        let core = match self.recv.get_mut(slot.core) {
            Some(k) => k,
            None => &mut self.cores[slot.core],
        };
        let begin = core.serve(t, service);
        let until = core.busy_until;
        self.mark_busy(slot.core, begin, until);
        let sc = &mut self.ls[l].slot_counts[s];
        sc.synops += syn;
        sc.messages_in += packets;
        self.ls[l].slot_busy[s] += service;
        let st = &mut self.ls[l];
        st.done = st.done.max(until);
        if eng.mode == Mode::Dataflow {
            self.served(l, t);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The unit-event row kernels (`row += w`) equal the scalar sum, over every row length
    /// from 0 to 150 (each unrolled length of the AVX2 kernel, its loop and remainders), with
    /// wrapping at the ends of i32.
    #[test]
    fn unit_rows_equal_the_scalar_sum() {
        let mut seed = 0x9e37_79b9_u64;
        let mut next = move || {
            seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            (seed >> 32) as u32 as i32
        };
        for len in 0..=150usize {
            let w: Vec<i32> = (0..len).map(|_| next()).collect();
            let start: Vec<i32> = (0..len)
                .map(|k| if k % 5 == 0 { i32::MAX - 1 } else { next() })
                .collect();
            let want: Vec<i32> = start
                .iter()
                .zip(&w)
                .map(|(a, x)| a.wrapping_add(*x))
                .collect();
            let mut a = start.clone();
            Portable.add1(&mut a, &w);
            assert_eq!(a, want, "portable, len {len}");
            #[cfg(target_arch = "x86_64")]
            if let Some(simd) = pulp::x86::V3::try_new() {
                let mut b = start;
                simd.vectorize(|| Avx2(simd).add1(&mut b, &w));
                assert_eq!(b, want, "AVX2, len {len}");
            }
        }
    }

    /// The 16-bit path is the 32-bit one wherever the caller's bound admits it
    /// (|val| * max|w| <= i16::MAX), at the bound itself included, over row lengths that
    /// leave every remainder of a block; so do the tallied arithmetic's portable kernel and,
    /// where the CPU has AVX2, its AVX2 one.
    #[test]
    fn sixteen_bit_products_equal_thirty_two_bit_ones_within_the_bound() {
        let mut seed = 0x2545_f491_u64;
        let mut next = move || {
            seed = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            (seed >> 33) as i64
        };
        for wmax in [1i32, 7, 127, 181, 255, 32767] {
            for len in [1usize, 15, 16, 17, 40, 64, 200] {
                let w32: Vec<i32> = (0..len)
                    .map(|k| match k % 3 {
                        0 => wmax,
                        1 => -wmax,
                        _ => (next() % (2 * i64::from(wmax) + 1)) as i32 - wmax,
                    })
                    .collect();
                let w16: Vec<i16> = w32.iter().map(|&x| x as i16).collect();
                let top = i16::MAX as i32 / wmax;
                for val in [1, -1, top, -top, (next() % i64::from(top)) as i32 + 1] {
                    assert!(u64::from(val.unsigned_abs()) * wmax as u64 <= i16::MAX as u64);
                    let start: Vec<i32> = (0..len).map(|_| next() as i32).collect();
                    let (mut a, mut b) = (start.clone(), start.clone());
                    add_row(&mut a, &w32, |x| x.wrapping_mul(val));
                    let v = val as i16;
                    add_row16(&mut b, &w16, |x| i32::from(x.wrapping_mul(v)));
                    assert_eq!(a, b, "wmax {wmax} len {len} val {val}");
                    let mut c = start.clone();
                    Portable.add(&mut c, &w16, v);
                    assert_eq!(a, c, "portable: wmax {wmax} len {len} val {val}");
                    // The AVX2 kernel where this CPU has it (the dispatch's other branch).
                    #[cfg(target_arch = "x86_64")]
                    if let Some(simd) = pulp::x86::V3::try_new() {
                        let mut d = start;
                        simd.vectorize(|| Avx2(simd).add(&mut d, &w16, v));
                        assert_eq!(a, d, "AVX2: wmax {wmax} len {len} val {val}");
                    }
                }
            }
        }
    }
}
