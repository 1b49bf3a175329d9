//! The DynapCNN chip rule (`asynchronous_chip_rule`): every input event is served on its own
//! as it reaches the core, each neuron fires at most once per event, and the output leaves
//! event by event (coalesced into one batch per destination where the layout allows). The
//! slow-clock leak ticks live here too: only this mode has them.

#[cfg(target_arch = "x86_64")]
use super::Avx2;
use super::{mark_period, Ev, LayerState, Msg, Portable, Sim};
use crate::engine::core::Counts;
use crate::engine::mesh::Path;
use crate::engine::program::{Geo, PLayer, NO_TARGET};
use crate::engine::queue::{Phase, Ps};
use crate::engine::{Mode, Tm};
use crate::neuron::dynapcnn::{Rule16, SpikeSink};

/// A chip-rule slot's output for one destination, not yet queued (see [`Sim::emit`]).
#[derive(Default)]
pub(super) struct Pending {
    events: Vec<Msg>,
    groups: Vec<(Ps, u32)>,
}

/// A chip-rule row kernel: [`Rule16::row`]'s update of `len` neurons of `v` by the weights
/// `w`, the firing ones pushed to `spk` as `base + k` in order; `v` and `w` hold `len`
/// rounded up to the kernel's block, at most
/// [`ROW_SLACK`](crate::neuron::dynapcnn::ROW_SLACK) past `len`.
trait ChipRow: Copy {
    /// The layer's rule as this kernel applies it, worked out once per batch.
    type Rule: Copy;
    fn prepare(self, rule: &Rule16) -> Self::Rule;
    /// Runs `f` where this kernel's instructions are enabled (AVX2: in `pulp`'s
    /// target-feature context, so that the kernel inlines into `f`).
    fn run<R>(self, f: impl FnOnce() -> R) -> R;
    fn row(
        self,
        r: &Self::Rule,
        v: &mut [i16],
        w: &[i16],
        len: usize,
        base: u32,
        spk: &mut impl SpikeSink,
    );
    /// One whole block of 16 neurons of a row (no lane past its end): [`Self::row`] with
    /// `len = 16` on exactly 16 states and weights, for a loop that cut the row into
    /// blocks once.
    fn block16(
        self,
        r: &Self::Rule,
        x: &mut [i16; 16],
        w: &[i16; 16],
        base: u32,
        spk: &mut impl SpikeSink,
    );
    /// [`Self::row`] for `len <= 16` (a convolution's row: its positions times its
    /// channels), where a kernel can take the row as one block.
    #[inline(always)]
    fn short_row(
        self,
        r: &Self::Rule,
        v: &mut [i16],
        w: &[i16],
        len: usize,
        base: u32,
        spk: &mut impl SpikeSink,
    ) {
        self.row(r, v, w, len, base, spk);
    }
}

/// The portable kernel: [`Rule16::row`], eight lanes per SSE2 vector.
impl ChipRow for Portable {
    type Rule = Rule16;
    #[inline(always)]
    fn prepare(self, rule: &Rule16) -> Rule16 {
        *rule
    }
    #[inline(always)]
    fn run<R>(self, f: impl FnOnce() -> R) -> R {
        f()
    }
    #[inline(always)]
    fn row(
        self,
        r: &Rule16,
        v: &mut [i16],
        w: &[i16],
        len: usize,
        base: u32,
        spk: &mut impl SpikeSink,
    ) {
        r.row(v, w, len, base, spk);
    }
    #[inline(always)]
    fn block16(
        self,
        r: &Rule16,
        x: &mut [i16; 16],
        w: &[i16; 16],
        base: u32,
        spk: &mut impl SpikeSink,
    ) {
        r.row(x, w, 16, base, spk);
    }
}

/// [`Rule16`]'s constants broadcast to AVX2 vectors of 16 lanes.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Rule256 {
    thr: std::arch::x86_64::__m256i,
    fire: std::arch::x86_64::__m256i,
    min_v: std::arch::x86_64::__m256i,
    sub: std::arch::x86_64::__m256i,
    keep: std::arch::x86_64::__m256i,
}

/// `LIVE16[j]`: all ones in the first `j` of 16 lanes (the last, partial block of a row).
#[cfg(target_arch = "x86_64")]
const LIVE16: [[i16; 16]; 17] = {
    let mut t = [[0; 16]; 17];
    let mut j = 0;
    while j <= 16 {
        let mut k = 0;
        while k < j {
            t[j][k] = -1;
            k += 1;
        }
        j += 1;
    }
    t
};

/// AVX2: sixteen neurons per vector, the same lane arithmetic as [`Rule16::row`] (a
/// saturating add, the threshold compare, the reset select, the `min_v` floor), and the
/// firing lanes read off one byte mask. Rows are 4 to 12 neurons on the shipped
/// convolutions and 64 or 128 on the linear layers: one vector or a few, where SSE2 takes
/// two or twice as many.
#[cfg(target_arch = "x86_64")]
impl ChipRow for Avx2 {
    type Rule = Rule256;
    #[inline(always)]
    fn run<R>(self, f: impl FnOnce() -> R) -> R {
        self.0.vectorize(f)
    }
    #[inline(always)]
    fn prepare(self, rule: &Rule16) -> Rule256 {
        let avx = self.0.avx;
        let (thr, fire, min_v, sub, keep) = rule.lanes();
        Rule256 {
            thr: avx._mm256_set1_epi16(thr),
            fire: avx._mm256_set1_epi16(fire),
            min_v: avx._mm256_set1_epi16(min_v),
            sub: avx._mm256_set1_epi16(sub),
            keep: avx._mm256_set1_epi16(keep),
        }
    }

    #[inline(always)]
    fn row(
        self,
        r: &Rule256,
        v: &mut [i16],
        w: &[i16],
        len: usize,
        base: u32,
        spk: &mut impl SpikeSink,
    ) {
        let (full, tail) = (len / 16, len % 16);
        let n = (full + (tail > 0) as usize) * 16;
        let (v, w) = (&mut v[..n], &w[..n]);
        let (vb, _) = pulp::as_arrays_mut::<16, i16>(v);
        let (wb, _) = pulp::as_arrays::<16, i16>(w);
        let mut o = base;
        for (x, wi) in vb[..full].iter_mut().zip(&wb[..full]) {
            let m = block256(self.0, r, x, wi, None);
            if m != 0 {
                lanes_of(m, o, spk);
            }
            o += 16;
        }
        if let (true, Some(x), Some(wi)) = (tail > 0, vb.last_mut(), wb.last()) {
            let m = block256(self.0, r, x, wi, Some(pulp::cast(LIVE16[tail])));
            if m != 0 {
                lanes_of(m, o, spk);
            }
        }
    }

    #[inline(always)]
    fn block16(
        self,
        r: &Rule256,
        x: &mut [i16; 16],
        w: &[i16; 16],
        base: u32,
        spk: &mut impl SpikeSink,
    ) {
        let m = block256(self.0, r, x, w, None);
        if m != 0 {
            lanes_of(m, base, spk);
        }
    }

    /// One masked block, with one bounds check each for the states and the weights.
    #[inline(always)]
    fn short_row(
        self,
        r: &Rule256,
        v: &mut [i16],
        w: &[i16],
        len: usize,
        base: u32,
        spk: &mut impl SpikeSink,
    ) {
        // Every state and weight row has `ROW_SLACK` words of slack past its end. Short of
        // it is a bug: a panic, not a fall-back to the general row, whose set-up the
        // compiler then hoisted into every short row's caller (callgrind).
        let (Some(x), Some(wi)) = (v.first_chunk_mut::<16>(), w.first_chunk::<16>()) else {
            panic!(
                "chip-rule row without its slack: {} states, {} weights",
                v.len(),
                w.len()
            );
        };
        let m = block256(self.0, r, x, wi, Some(pulp::cast(LIVE16[len.min(16)])));
        if m != 0 {
            lanes_of(m, base, spk);
        }
    }
}

/// One block of [`Avx2`]'s row: the rule on every lane, then `live` (when given) keeps the
/// lanes past the row as they were; returns the firing lanes, two mask bits each. A function
/// rather than a closure: it must inline into the target-feature context, or every
/// intrinsic becomes a call.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn block256(
    simd: pulp::x86::V3,
    r: &Rule256,
    x: &mut [i16; 16],
    wi: &[i16; 16],
    live: Option<std::arch::x86_64::__m256i>,
) -> u32 {
    use std::arch::x86_64::__m256i;
    let a = simd.avx2;
    let (x0, w0): (__m256i, __m256i) = (pulp::cast(*x), pulp::cast(*wi));
    let s = a._mm256_adds_epi16(x0, w0);
    // Fires where `s >= thr` (not `thr > s`), unless the threshold is out of reach.
    let mut f = a._mm256_andnot_si256(a._mm256_cmpgt_epi16(r.thr, s), r.fire);
    if let Some(on) = live {
        f = a._mm256_and_si256(f, on);
    }
    let reset = a._mm256_and_si256(a._mm256_sub_epi16(s, r.sub), r.keep);
    let mut y = a._mm256_max_epi16(a._mm256_blendv_epi8(s, reset, f), r.min_v);
    if let Some(on) = live {
        y = a._mm256_blendv_epi8(x0, y, on);
    }
    *x = pulp::cast(y);
    a._mm256_movemask_epi8(f) as u32
}

/// Pushes `base + k` for each 16-bit lane `k` set in the byte mask `m` (two bits a lane),
/// in lane order.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn lanes_of(m: u32, base: u32, spk: &mut impl SpikeSink) {
    let mut m = m & 0x5555_5555;
    while m != 0 {
        spk.push(base + (m.trailing_zeros() >> 1));
        m &= m - 1;
    }
}

/// Neuron `q` of a layer fired: counted in `spikes`, passed through the output decimator
/// (with `decimate` > 0 one spike in 2^`decimate` goes out), and when it goes out sent to
/// each of its targets `post` (each counted in `out_sum`) as one event in `out`. Returns
/// false for a spike the decimator dropped. The one rule for every chip-rule path: the
/// per-event and two-pass batches and the leak ticks.
#[inline(always)]
fn fire_out(
    q: u32,
    spikes: &mut [u32],
    decimator: &mut u64,
    decimate: u32,
    post: &[u32],
    out_sum: &mut [i64],
    out: &mut Vec<Msg>,
) -> bool {
    if let Some(x) = spikes.get_mut(q as usize) {
        *x += 1;
    }
    if decimate > 0 {
        *decimator += 1;
        if *decimator & ((1 << decimate) - 1) != 0 {
            return false;
        }
    }
    for &t in post {
        if let Some(x) = out_sum.get_mut(t as usize) {
            *x += 1;
        }
        out.push((t, 1));
    }
    true
}

/// One event of the chip rule at input position `idx`: every neuron of slot `s` it reaches
/// integrates it (rows on kernel `k`), and the ones that fire go to `spk` as channel-last
/// indices `pos * F + f`, in target order. Returns the synaptic operations.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn chip_integrate<K: ChipRow>(
    k: K,
    rule: &K::Rule,
    p: &PLayer,
    s: usize,
    v: &mut [i16],
    idx: usize,
    tg: &mut Vec<(u32, u32)>,
    spk: &mut Vec<u32>,
) -> usize {
    let f = p.f;
    let mut syn = 0;
    if p.full {
        // Whole output rows: one long run of neurons per reached row (see `for_spans`).
        // A plain loop over the rows rather than `for_spans`'s callback, so that the rule's
        // set-up is hoisted out of the rows of one event.
        let ws = p.span_weights16();
        let (pos, n, wb, rows, dpos, dw) = p.spans(idx);
        let len = n * f;
        for r in 0..rows {
            let q = (pos + r * dpos) * f;
            k.row(rule, &mut v[q..], &ws[wb - r * dw..], len, q as u32, spk);
        }
        return len * rows;
    }
    p.targets_into(idx, tg);
    for &(pos, wb) in tg.iter() {
        let (pos, wb) = (pos as usize, wb as usize);
        let (f0, f1) = p.frange(s, pos);
        let q = pos * f + f0;
        k.row(
            rule,
            &mut v[q..],
            &p.wt16[wb + f0..],
            f1 - f0,
            q as u32,
            spk,
        );
        syn += f1 - f0;
    }
    syn
}

/// What a chip-rule batch's event loop reads besides the events: the timing constants, the
/// slot's destinations and the chip's balancer and decimator settings.
#[derive(Clone, Copy)]
struct BatchRule {
    tm: Tm,
    fan: u64,
    balancer: bool,
    decimate: u32,
}

/// The buffers one chip-rule batch works in, borrowed apart from the rest of the run so
/// that its event loop keeps them in registers.
struct BatchIo<'b> {
    st: &'b mut LayerState,
    tg: &'b mut Vec<(u32, u32)>,
    spk: &'b mut Vec<u32>,
    /// Every event's output packets, in order, up to the last one `sent` lists; past
    /// it, what [`time_single`] left as room (the other loops clear it first and push).
    out: &'b mut Vec<Msg>,
    /// Per event with output (when it has destinations): when it leaves, and the end of
    /// its packets in `out`.
    sent: &'b mut Vec<(Ps, u32)>,
    /// The core's recorded busy periods, when they are recorded.
    busy: Option<&'b mut Vec<(Ps, Ps)>>,
    /// The core's clock: where the batch starts, then where it ends.
    clock: Ps,
    /// Time the batch kept the core busy.
    worked: Ps,
    n: Counts,
}

/// The chip rule's event loop over one batch (see [`Sim::serve_chip`]) with rows on kernel
/// `k`. The output is only collected (`io.out`, `io.sent`): nothing in the loop reads the
/// mesh or the queue, so [`Sim::serve_chip`] routes and queues it afterwards, in the same
/// order as when each event's output was sent as it was made.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn serve_events<K: ChipRow>(
    k: K,
    p: &PLayer,
    s: usize,
    rule: &Rule16,
    c: BatchRule,
    events: &[Msg],
    groups: &[(Ps, u32)],
    io: &mut BatchIo<'_>,
) {
    let rk = k.prepare(rule);
    let BatchRule {
        tm,
        fan,
        balancer,
        decimate,
    } = c;
    let st = &mut *io.st;
    let (tg, spk, out, sent) = (&mut *io.tg, &mut *io.spk, &mut *io.out, &mut *io.sent);
    out.clear();
    let mut n = Counts::default();
    let mut clock = io.clock;
    let mut from = 0;
    for &(arrival, to) in groups {
        clock = clock.max(arrival);
        let begin = clock;
        for &(idx, val) in &events[from..to as usize] {
            for _ in 0..val.max(0) {
                if balancer && clock > arrival {
                    // The congestion balancer drops what arrives while the core works.
                    n.dropped_events += 1;
                    continue;
                }
                spk.clear();
                let syn = chip_integrate(k, &rk, p, s, &mut st.v16, idx as usize, tg, spk);
                let start = out.len();
                for &q in spk.iter() {
                    let post = p.post_of(q as usize);
                    if !fire_out(
                        q,
                        &mut st.spikes,
                        &mut st.decimator,
                        decimate,
                        post,
                        &mut st.out_sum,
                        out,
                    ) {
                        n.decimated_spikes += 1;
                    }
                }
                let made = (out.len() - start) as u64;
                clock += tm.msg_in
                    + syn as u64 * tm.synop
                    + spk.len() as u64 * tm.spike
                    + made * fan * tm.msg_out;
                n.synops += syn as u64;
                n.spikes += spk.len() as u64;
                n.messages_in += 1;
                if made > 0 && fan > 0 {
                    sent.push((clock, out.len() as u32));
                } else {
                    out.truncate(start);
                }
            }
        }
        io.worked += clock - begin;
        if let Some(v) = io.busy.as_deref_mut() {
            mark_period(v, begin, clock);
        }
        from = to as usize;
    }
    io.clock = clock;
    io.n.add(&n);
}

/// Spikes written into a buffer given room beforehand ([`Fired::room`], for as many
/// spikes as an event can make): the row loops then hold no growth path, whose call had the
/// compiler keep their counters on the stack.
struct Fired {
    /// `buf[..n]` the spikes so far, the rest room.
    buf: Vec<u32>,
    n: usize,
}

impl SpikeSink for Fired {
    #[inline(always)]
    fn push(&mut self, q: u32) {
        // In bounds after `room` (a bound check's panic, not a growth call, otherwise).
        self.buf[self.n] = q;
        self.n += 1;
    }
}

impl Fired {
    /// Makes room for `k` more spikes.
    #[inline(always)]
    fn room(&mut self, k: usize) {
        if self.buf.len() - self.n < k {
            self.grow(k);
        }
    }

    #[cold]
    #[inline(never)]
    fn grow(&mut self, k: usize) {
        let want = (self.n + k).max(2 * self.buf.len());
        self.buf.resize(want, 0);
    }
}

/// The arithmetic of a whole batch on a slot holding its whole layer (see [`PLayer::full`]),
/// first of the two passes of the batch ([`time_batch`] is the second): every event (each
/// of its `val` repetitions) in order, its rows on kernel `k`, its firing neurons appended
/// to `spk`; per repetition, `(synaptic operations, end of its spikes in spk)` to `recs`.
/// Without the congestion balancer nothing here depends on time, so the timing pass can
/// come after it. A convolution's and a linear layer's loops are each their own function
/// ([`integrate_conv`], [`integrate_linear`]): together in one, they spilled each other's
/// counters.
#[inline(always)]
fn integrate_batch<K: ChipRow>(
    k: K,
    rule: &Rule16,
    p: &PLayer,
    v: &mut [i16],
    events: &[Msg],
    spk: &mut Vec<u32>,
    recs: &mut Vec<(u32, u32)>,
) -> Spiked {
    // One record per repetition, written in place (no growth path in the loops). Both
    // buffers keep their length from batch to batch: clearing and refilling them was a
    // `memset` a batch. `odd` is zero where every event is one repetition. Two reductions,
    // not one fold of both: each vectorises, the fold of a pair did not (callgrind).
    let reps: usize = events.iter().map(|e| e.1.max(0) as usize).sum();
    let odd = events.iter().fold(0i32, |o, e| o | (e.1 ^ 1));
    if recs.len() < reps {
        recs.resize(reps, (0, 0));
    }
    let recs = &mut recs[..reps];
    let mut fired = Fired {
        buf: std::mem::take(spk),
        n: 0,
    };
    match p.conv_spans() {
        // Every row one vector (every convolution of the shipped networks).
        Some(steps) if p.rf_n_max * p.f <= 16 && !general_forced() => {
            integrate_short_conv(k, rule, p, steps, v, events, &mut fired, recs)
        }
        Some(steps) => integrate_conv(k, rule, p, steps, v, events, &mut fired, recs),
        // Rows of whole vectors (64 and 128 neurons on the shipped networks).
        None if p.f.is_multiple_of(16) && !general_forced() => {
            integrate_blocks(k, rule, p, v, events, &mut fired, recs)
        }
        None => integrate_linear(k, rule, p, v, events, &mut fired, recs),
    }
    let n = fired.n;
    *spk = fired.buf;
    Spiked { n, unit: odd == 0 }
}

/// What [`integrate_batch`] leaves for [`time_batch`] besides its records and spikes.
#[derive(Clone, Copy)]
struct Spiked {
    /// The batch's spikes: the first `n` of the spike buffer (the rest is room).
    n: usize,
    /// Every event is one repetition: a group's records are its events.
    unit: bool,
}

/// [`integrate_batch`] on a convolution: a few short rows per event (`steps`: the position
/// and weight steps from one row to the next), one vector each where they fit.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn integrate_conv<K: ChipRow>(
    k: K,
    rule: &Rule16,
    p: &PLayer,
    (dpos, dw): (usize, usize),
    v: &mut [i16],
    events: &[Msg],
    fired: &mut Fired,
    recs: &mut [(u32, u32)],
) {
    // `move`: the scalars are copied into the closure, not read through references to
    // the caller's, which the loop reloaded from memory on every row.
    k.run(
        #[inline(always)]
        move || {
            let rk = k.prepare(rule);
            let f = p.f;
            let ws = p.span_weights16();
            let dq = dpos * f;
            let mut rec = 0;
            for &(idx, val) in events {
                if val <= 0 {
                    continue;
                }
                let r = p.rf_at(idx as usize);
                let (pos, rows) = (r.pos as usize, r.rows as usize);
                let len = r.n as usize * f;
                for _ in 0..val {
                    fired.room(len * rows);
                    let (mut q, mut wo) = (pos * f, r.w as usize);
                    if len <= 16 {
                        for _ in 0..rows {
                            k.short_row(&rk, &mut v[q..], &ws[wo..], len, q as u32, fired);
                            q += dq;
                            wo = wo.wrapping_sub(dw);
                        }
                    } else {
                        long_rows(k, &rk, v, ws, (q, wo), (dq, dw), rows, len, fired);
                    }
                    recs[rec] = ((len * rows) as u32, fired.n as u32);
                    rec += 1;
                }
            }
        },
    )
}

/// [`integrate_conv`] on a convolution whose every row fits one vector (at most 16
/// neurons: [`PLayer::rf_n_max`] positions times the channels): the same rows in the same
/// order, as short rows, with no branch to [`long_rows`] in the loop, whose set-up the
/// compiler hoisted into every event of the general loop.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn integrate_short_conv<K: ChipRow>(
    k: K,
    rule: &Rule16,
    p: &PLayer,
    (dpos, dw): (usize, usize),
    v: &mut [i16],
    events: &[Msg],
    fired: &mut Fired,
    recs: &mut [(u32, u32)],
) {
    // `move`: the scalars are copied into the closure, not read through references to
    // the caller's, which the loop reloaded from memory on every row.
    k.run(
        #[inline(always)]
        move || {
            let rk = k.prepare(rule);
            let f = p.f;
            let ws = p.span_weights16();
            let dq = dpos * f;
            let mut recs = recs.iter_mut();
            for &(idx, val) in events {
                if val <= 0 {
                    continue;
                }
                let r = p.rf_at(idx as usize);
                let (q0, w0, rows) = (r.pos as usize * f, r.w as usize, r.rows as usize);
                let len = r.n as usize * f;
                let syn = len * rows;
                for _ in 0..val {
                    fired.room(syn);
                    let (mut q, mut wo) = (q0, w0);
                    for _ in 0..rows {
                        k.short_row(&rk, &mut v[q..], &ws[wo..], len, q as u32, fired);
                        q += dq;
                        wo = wo.wrapping_sub(dw);
                    }
                    // One record per repetition (`integrate_batch` counted them).
                    if let Some(x) = recs.next() {
                        *x = (syn as u32, fired.n as u32);
                    }
                }
            }
        },
    )
}

/// [`integrate_conv`]'s rows of an event whose rows are longer than one vector (none on
/// the shipped networks): out of line, so that the short rows' loop does not carry the
/// general row's set-up.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn long_rows<K: ChipRow>(
    k: K,
    rk: &K::Rule,
    v: &mut [i16],
    ws: &[i16],
    (mut q, mut wo): (usize, usize),
    (dq, dw): (usize, usize),
    rows: usize,
    len: usize,
    fired: &mut Fired,
) {
    // `move`: the scalars are copied into the closure, not read through references to
    // the caller's, which the loop reloaded from memory on every row.
    k.run(
        #[inline(always)]
        move || {
            for _ in 0..rows {
                k.row(rk, &mut v[q..], &ws[wo..], len, q as u32, fired);
                q += dq;
                wo = wo.wrapping_sub(dw);
            }
        },
    )
}

/// [`integrate_batch`] on a linear layer: one row of every neuron per event.
#[inline(never)]
fn integrate_linear<K: ChipRow>(
    k: K,
    rule: &Rule16,
    p: &PLayer,
    v: &mut [i16],
    events: &[Msg],
    fired: &mut Fired,
    recs: &mut [(u32, u32)],
) {
    // `move`: the scalars are copied into the closure, not read through references to
    // the caller's, which the loop reloaded from memory on every row.
    k.run(
        #[inline(always)]
        move || {
            let rk = k.prepare(rule);
            let f = p.f;
            let ws = p.span_weights16();
            let mut rec = 0;
            for &(idx, val) in events {
                let (_, _, wb, _, _, _) = p.spans(idx as usize);
                for _ in 0..val.max(0) {
                    fired.room(f);
                    k.row(&rk, v, &ws[wb..], f, 0, fired);
                    recs[rec] = (f as u32, fired.n as u32);
                    rec += 1;
                }
            }
        },
    )
}

/// [`integrate_linear`] on a layer of whole 16-neuron blocks (`f` a multiple of 16): the
/// states cut into blocks once per batch, each event's weight row once per event, so that
/// an event costs its blocks and a table load, not a general row's set-up.
#[inline(never)]
fn integrate_blocks<K: ChipRow>(
    k: K,
    rule: &Rule16,
    p: &PLayer,
    v: &mut [i16],
    events: &[Msg],
    fired: &mut Fired,
    recs: &mut [(u32, u32)],
) {
    let Geo::Linear { col } = &p.geo else {
        unreachable!("integrate_blocks on a convolution");
    };
    k.run(
        #[inline(always)]
        move || {
            let rk = k.prepare(rule);
            let f = p.f;
            let ws = p.span_weights16();
            let (vb, _) = v[..f].as_chunks_mut::<16>();
            let mut recs = recs.iter_mut();
            for &(idx, val) in events {
                if val <= 0 {
                    continue;
                }
                let wb = col[idx as usize] as usize * f;
                let (wr, _) = ws[wb..wb + f].as_chunks::<16>();
                for _ in 0..val {
                    fired.room(f);
                    let mut base = 0;
                    for (x, w) in vb.iter_mut().zip(wr) {
                        k.block16(&rk, x, w, base, fired);
                        base += 16;
                    }
                    // One record per repetition (`integrate_batch` counted them).
                    if let Some(x) = recs.next() {
                        *x = (f as u32, fired.n as u32);
                    }
                }
            }
        },
    )
}

/// The second pass of a batch whose arithmetic [`integrate_batch`] did (its records in
/// `io.tg`, its spikes in `io.spk`, `sp` saying how many): the timing and the output event
/// by event, what [`serve_events`] computes, in the same order. The arithmetic's loops then
/// hold only what they read, and this one only what it counts.
#[inline(never)]
fn time_batch(
    p: &PLayer,
    c: BatchRule,
    sp: Spiked,
    events: &[Msg],
    groups: &[(Ps, u32)],
    io: &mut BatchIo<'_>,
) {
    if c.decimate == 0 && !p.post1.is_empty() && !general_forced() {
        let st = &*io.st;
        return if st.spikes.is_empty() && st.out_sum.is_empty() {
            time_single::<false>(&p.post1, c, sp, events, groups, io)
        } else {
            time_single::<true>(&p.post1, c, sp, events, groups, io)
        };
    }
    let BatchRule {
        tm, fan, decimate, ..
    } = c;
    let LayerState {
        spikes,
        out_sum,
        decimator,
        ..
    } = &mut *io.st;
    let (recs, spk, out, sent) = (&*io.tg, &io.spk[..sp.n], &mut *io.out, &mut *io.sent);
    out.clear();
    let (post_off, post_tg) = (&p.post_off[..], &p.post_tg[..]);
    let post = |q: u32| {
        let q = q as usize;
        &post_tg[post_off[q] as usize..post_off[q + 1] as usize]
    };
    let mut n = Counts::default();
    let mut clock = io.clock;
    let (mut from, mut rec, mut prev) = (0, 0, 0);
    for &(arrival, to) in groups {
        clock = clock.max(arrival);
        let begin = clock;
        let reps = group_reps(sp.unit, &events[from..to as usize]);
        for &(syn, end) in &recs[rec..rec + reps] {
            let fired = &spk[prev as usize..end as usize];
            prev = end;
            let start = out.len();
            for &q in fired {
                if !fire_out(q, spikes, decimator, decimate, post(q), out_sum, out) {
                    n.decimated_spikes += 1;
                }
            }
            let made = (out.len() - start) as u64;
            clock += tm.msg_in
                + u64::from(syn) * tm.synop
                + fired.len() as u64 * tm.spike
                + made * fan * tm.msg_out;
            n.synops += u64::from(syn);
            if made > 0 && fan > 0 {
                sent.push((clock, out.len() as u32));
            } else {
                out.truncate(start);
            }
        }
        rec += reps;
        io.worked += clock - begin;
        if let Some(v) = io.busy.as_deref_mut() {
            mark_period(v, begin, clock);
        }
        from = to as usize;
    }
    n.spikes = sp.n as u64;
    n.messages_in = rec as u64;
    io.clock = clock;
    io.n.add(&n);
}

/// The records (repetitions) of one arrival group's `events`.
#[inline(always)]
fn group_reps(unit: bool, events: &[Msg]) -> usize {
    if unit {
        events.len()
    } else {
        events.iter().map(|e| e.1.max(0) as usize).sum()
    }
}

/// [`time_batch`] without the output decimator on a layer whose neurons have at most one
/// target each ([`PLayer::post1`]): the same spikes, counts, output and timing as
/// [`fire_out`] per spike, with one table load a spike and the packets written into room
/// for all the batch's spikes (a packet kept only where the spike has a target). The
/// packets go to `io.out[..]` up to the last one `io.sent` lists; the rest of `io.out` is
/// room, kept for the next batch (resizing it every batch was a `memset`). `COUNT`: the
/// layer keeps per-neuron spike counts or output sums (traced, or an output layer);
/// without, the loop holds neither.
#[inline(never)]
fn time_single<const COUNT: bool>(
    post1: &[u32],
    c: BatchRule,
    sp: Spiked,
    events: &[Msg],
    groups: &[(Ps, u32)],
    io: &mut BatchIo<'_>,
) {
    let BatchRule { tm, fan, .. } = c;
    let LayerState {
        spikes, out_sum, ..
    } = &mut *io.st;
    let (recs, spk, sent) = (&*io.tg, &io.spk[..sp.n], &mut *io.sent);
    let out = &mut *io.out;
    if out.len() < spk.len() {
        out.resize(spk.len(), (0, 0));
    }
    let room = &mut out[..];
    // The cost of a packet out, and of an event without spikes.
    let (per_packet, quiet) = (fan * tm.msg_out, tm.msg_in);
    let (mut synops, mut worked) = (0u64, 0);
    let mut clock = io.clock;
    // `room[..m]` the packets so far.
    let (mut m, mut from, mut rec, mut prev) = (0, 0, 0, 0);
    for &(arrival, to) in groups {
        clock = clock.max(arrival);
        let begin = clock;
        let reps = group_reps(sp.unit, &events[from..to as usize]);
        for &(syn, end) in &recs[rec..rec + reps] {
            synops += u64::from(syn);
            clock += quiet + u64::from(syn) * tm.synop;
            if end == prev {
                continue;
            }
            let fired = &spk[prev as usize..end as usize];
            prev = end;
            let start = m;
            for &q in fired {
                let t = post1[q as usize];
                if COUNT {
                    if let Some(x) = spikes.get_mut(q as usize) {
                        *x += 1;
                    }
                    if let Some(x) = out_sum.get_mut(t as usize) {
                        *x += 1;
                    }
                }
                // Written always, kept only for a target: no branch on the target.
                room[m] = (t, 1);
                m += usize::from(t != NO_TARGET);
            }
            let made = (m - start) as u64;
            clock += fired.len() as u64 * tm.spike + made * per_packet;
            if made > 0 && fan > 0 {
                sent.push((clock, m as u32));
            } else {
                m = start;
            }
        }
        rec += reps;
        worked += clock - begin;
        if let Some(v) = io.busy.as_deref_mut() {
            mark_period(v, begin, clock);
        }
        from = to as usize;
    }
    io.worked += worked;
    io.clock = clock;
    io.n.add(&Counts {
        synops,
        spikes: sp.n as u64,
        messages_in: rec as u64,
        ..Counts::default()
    });
}

#[cfg(test)]
thread_local! {
    static PER_EVENT: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Tests: this thread's chip-rule batches take [`serve_events`] even where the two-pass
/// batch ([`integrate_batch`], [`time_batch`]) applies (`true`), or the engine's choice
/// (`false`).
#[cfg(test)]
pub(in crate::engine) fn force_per_event(on: bool) {
    PER_EVENT.with(|p| p.set(on));
}

#[cfg(test)]
thread_local! {
    static GENERAL: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Tests: this thread's two-pass batches take their general loops ([`integrate_conv`],
/// [`time_batch`] with [`fire_out`]) and batches' output its general routing
/// ([`Sim::emit_all`]'s loop over destinations) even where the specialised ones
/// ([`integrate_short_conv`], [`integrate_blocks`], [`time_single`], [`Sim::emit_one`])
/// apply (`true`), or the
/// engine's choice (`false`).
#[cfg(test)]
pub(in crate::engine) fn force_general(on: bool) {
    GENERAL.with(|p| p.set(on));
}

#[inline(always)]
fn general_forced() -> bool {
    #[cfg(test)]
    return GENERAL.with(|p| p.get());
    #[cfg(not(test))]
    false
}

#[inline(always)]
fn per_event_forced() -> bool {
    #[cfg(test)]
    return PER_EVENT.with(|p| p.get());
    #[cfg(not(test))]
    false
}

/// [`serve_events`] on the CPU's best kernel: AVX2 where it has it (checked at run time by
/// `pulp`; the whole loop in the token's target-feature context, so that the kernel
/// inlines), else the portable one. The states are the same integers either way.
fn serve_events_best(
    p: &PLayer,
    s: usize,
    rule: &Rule16,
    c: BatchRule,
    events: &[Msg],
    groups: &[(Ps, u32)],
    io: &mut BatchIo<'_>,
) {
    let split = p.full && !c.balancer && !per_event_forced();
    if split {
        let (v, spk, recs) = (&mut io.st.v16, &mut *io.spk, &mut *io.tg);
        #[cfg(target_arch = "x86_64")]
        if let Some(simd) = super::avx2() {
            let sp = integrate_batch(Avx2(simd), rule, p, v, events, spk, recs);
            return time_batch(p, c, sp, events, groups, io);
        }
        let sp = integrate_batch(Portable, rule, p, v, events, spk, recs);
        return time_batch(p, c, sp, events, groups, io);
    }
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = super::avx2() {
        return simd.vectorize(
            #[inline(always)]
            || serve_events(Avx2(simd), p, s, rule, c, events, groups, io),
        );
    }
    serve_events(Portable, p, s, rule, c, events, groups, io)
}

impl Sim<'_> {
    /// Queues the slow-clock ticks of step `step` of `steps` (chip rule, leaking layers),
    /// presented from simulated time `at`. The inference stands for `windows` frame periods
    /// of real time from its origin and its steps divide them in equal slices, as the sinabs
    /// rule's ticks do ([`crate::neuron::dynapcnn::ticks_in_step`]): a frame repeated over N steps gives
    /// each step an N-th of the frame, per-step input gives each step its own window. Step
    /// `s` takes the ticks at real times `k x period`, `k >= 1`, in its slice
    /// `[origin + s x span / N, origin + (s + 1) x span / N)`, each at `at` plus its offset
    /// into the slice. So a tick late in the frame falls into the last steps, as it falls
    /// late in the real time the steps stand for, instead of stretching step 0 to it.
    pub(super) fn queue_ticks(&mut self, step: usize, steps: usize, at: Ps) {
        let rule = &self.eng.chip_rule;
        if self.eng.mode != Mode::Chip || rule.tick == 0 {
            return;
        }
        let span = (self.eng.opts.frame_us * 1e6) as Ps * self.windows;
        // The slice bounds exactly as `ticks_in_step` takes them (the same ticks per step).
        let n = steps.max(1) as u128;
        let bound = |s: usize| self.origin + (s as u128 * span as u128 / n) as Ps;
        let (from, to) = (bound(step), bound(step + 1));
        let mut k = from.div_ceil(rule.tick).max(1);
        while k * rule.tick < to {
            let t = at + (k * rule.tick - from);
            for (l, w) in rule.leak_w.iter().enumerate() {
                if !w.is_empty() {
                    self.q.push(t, Phase::Deliver, Ev::Leak { layer: l });
                    self.coalesce = false;
                }
            }
            k += 1;
        }
    }

    /// The chip rule: events served one by one, each neuron fires at most once per event.
    ///
    /// `groups` splits `events` into runs that arrived together, as `(arrival, end index)`;
    /// empty means all of them arrived at `t`. The core starts a run no earlier than its
    /// arrival, so serving several runs in one call gives what serving each as its own batch
    /// gives (`coalescible` in `engine.rs` says when the engine hands them over that way).
    pub(super) fn serve_chip(
        &mut self,
        t: Ps,
        l: usize,
        s: usize,
        events: &[Msg],
        groups: &[(Ps, u32)],
    ) {
        let eng = self.eng;
        let p = &eng.prog[l];
        let slot = p.slots[s];
        let Some(rule) = &p.rule else {
            return;
        };
        let fan = eng.dests[l][s].len() as u64;
        let whole = [(t, events.len() as u32)];
        let groups = if groups.is_empty() {
            &whole[..]
        } else {
            groups
        };
        let c = BatchRule {
            tm: eng.tm,
            fan,
            balancer: eng.chip_rule.balancer,
            decimate: eng.chip_rule.decimate,
        };
        let mut spk = std::mem::take(&mut self.spk);
        let mut tg = std::mem::take(&mut self.tg);
        // Not cleared: each path starts as it needs (see `BatchIo::out`).
        let mut out = std::mem::take(&mut self.room);
        let mut sent: Vec<(Ps, u32)> = self.gpool.pop().unwrap_or_default();
        sent.clear();
        let mut io = BatchIo {
            st: &mut self.ls[l],
            tg: &mut tg,
            spk: &mut spk,
            out: &mut out,
            sent: &mut sent,
            busy: self.busy.get_mut(slot.core),
            clock: self.cores[slot.core].busy_until,
            worked: 0,
            n: Counts::default(),
        };
        serve_events_best(p, s, rule, c, events, groups, &mut io);
        let (clock, busy, mut n) = (io.clock, io.worked, io.n);
        if self.coalesce {
            self.emit_all(l, s, &sent, &out);
        } else {
            let mut from = 0;
            for &(depart, to) in &sent {
                self.emit(l, s, depart, &out[from..to as usize]);
                from = to as usize;
            }
        }
        n.neuron_updates = n.synops;
        self.flush(l, s);
        let st = &mut self.ls[l];
        st.slot_counts[s].add(&n);
        st.slot_busy[s] += busy;
        if n.messages_in > 0 {
            st.done = st.done.max(clock);
        }
        self.spk = spk;
        self.tg = tg;
        self.room = out;
        sent.clear();
        self.gpool.push(sent);
        let c = &mut self.cores[slot.core];
        c.busy_ps += busy;
        c.busy_until = clock;
        c.used = true;
    }

    /// A slow-clock tick on a leaking layer (chip rule): every neuron takes the layer's bias
    /// as if it were an event's weight (the chip's one-spike rule, surplus kept, `min_v`
    /// floor). The tick waits for the work queued at the core before it, then costs each
    /// core `leak_update` per neuron it holds, plus its spikes and messages.
    pub(super) fn leak(&mut self, t: Ps, l: usize) {
        let eng = self.eng;
        let p = &eng.prog[l];
        let Some(rule) = &p.rule else {
            return;
        };
        let w = &eng.chip_rule.leak_w[l];
        let n = p.f * p.p;
        let mut spk = std::mem::take(&mut self.spk);
        spk.clear();
        // The arithmetic is the layer's as a whole; each core is charged for its own share.
        rule.row(&mut self.ls[l].v16, w, n, 0, &mut spk);
        let tm = eng.tm;
        let decimate = eng.chip_rule.decimate;
        let mut out: Vec<Msg> = self.pool.pop().unwrap_or_default();
        for (s, slot) in p.slots.iter().enumerate() {
            out.clear();
            let st = &mut self.ls[l];
            let mut c = Counts::default();
            for &q in &spk {
                let (pos, o) = (q as usize / p.f, q as usize % p.f);
                if p.slots.len() > 1 && p.slot_of(o * p.p + pos) != s {
                    continue;
                }
                c.spikes += 1;
                let post = p.post_of(q as usize);
                if !fire_out(
                    q,
                    &mut st.spikes,
                    &mut st.decimator,
                    decimate,
                    post,
                    &mut st.out_sum,
                    &mut out,
                ) {
                    c.decimated_spikes += 1;
                }
            }
            let neurons = (slot.hi - slot.lo) as u64;
            c.neuron_updates = neurons;
            c.leak_updates = neurons;
            let fan = eng.dests[l][s].len() as u64;
            let service =
                neurons * tm.leak + c.spikes * tm.spike + out.len() as u64 * fan * tm.msg_out;
            let core = &mut self.cores[slot.core];
            let begin = core.serve(t, service);
            let depart = core.busy_until;
            self.mark_busy(slot.core, begin, depart);
            let st = &mut self.ls[l];
            st.slot_counts[s].add(&c);
            st.slot_busy[s] += service;
            st.done = st.done.max(depart);
            if !out.is_empty() && fan > 0 {
                self.emit(l, s, depart, &out);
                self.flush(l, s);
            }
        }
        out.clear();
        self.pool.push(out);
        self.spk = spk;
    }

    /// One chip-rule event's output `out` (one packet each) leaves slot `s` of layer `l` at
    /// `depart`: each destination's route is charged now, in event order, and the packets
    /// join that destination's pending batch, which [`Self::flush`] queues. Without
    /// coalescing every event's packets are queued at once, as their own batch.
    fn emit(&mut self, l: usize, s: usize, depart: Ps, out: &[Msg]) {
        let eng = self.eng;
        let packets = out.len() as u64;
        let dests = &eng.dests[l][s];
        if self.pend.len() < dests.len() {
            self.pend.resize_with(dests.len(), Pending::default);
        }
        for (k, d) in dests.iter().enumerate() {
            let arrival = self.route(l, s, &d.path, depart, packets);
            let pend = &mut self.pend[k];
            if pend.events.capacity() == 0 {
                pend.events = self.pool.pop().unwrap_or_default();
            }
            pend.events.extend_from_slice(out);
            pend.groups.push((arrival, pend.events.len() as u32));
            if !self.coalesce {
                self.flush_one(l, s, k);
            }
        }
    }

    /// [`Self::emit`] for each of a batch's events with output, coalescing: event `i`
    /// leaves at `sent[i].0` with the packets of `out` up to `sent[i].1` (from the end of
    /// the previous one's). The routes are charged in event order and, within an event, in
    /// destination order, as `emit` charges them (destinations' paths may share links); each
    /// destination's pending batch takes all of `out` at once.
    fn emit_all(&mut self, l: usize, s: usize, sent: &[(Ps, u32)], out: &[Msg]) {
        let Some(&(_, last)) = sent.last() else {
            return;
        };
        let eng = self.eng;
        let dests = &eng.dests[l][s];
        if self.pend.len() < dests.len() {
            self.pend.resize_with(dests.len(), Pending::default);
        }
        if let ([d], false) = (&dests[..], general_forced()) {
            return self.emit_one(l, s, &d.path, sent, &out[..last as usize]);
        }
        let (mut msgs, mut ew, mut ns) = (0, 0, 0);
        let mut from = 0;
        for &(depart, to) in sent {
            let packets = u64::from(to - from);
            for (k, d) in dests.iter().enumerate() {
                let r = self.mesh.send_path(&d.path, depart, packets);
                msgs += packets;
                ew += r.hops_ew;
                ns += r.hops_ns;
                let pend = &mut self.pend[k];
                // The pending events grow by all of `out` below, after the routes.
                let at = pend.events.len() as u32 + to;
                pend.groups.push((r.arrival, at));
            }
            from = to;
        }
        for pend in &mut self.pend[..dests.len()] {
            if pend.events.capacity() == 0 {
                pend.events = self.pool.pop().unwrap_or_default();
            }
            pend.events.extend_from_slice(&out[..last as usize]);
        }
        let sc = &mut self.ls[l].slot_counts[s];
        sc.messages_out += msgs;
        sc.hops_ew += ew;
        sc.hops_ns += ns;
    }

    /// [`Self::emit_all`] for a slot with one destination (every layer of the shipped
    /// DynapCNN networks), reached over `path`: the same routes charged in the same order,
    /// with the destination's pending batch looked up once, not once an event, and the hop
    /// counts summed as `emit_all` sums them (`out`: every packet sent).
    fn emit_one(&mut self, l: usize, s: usize, path: &Path, sent: &[(Ps, u32)], out: &[Msg]) {
        let pend = &mut self.pend[0];
        if pend.events.capacity() == 0 {
            pend.events = self.pool.pop().unwrap_or_default();
        }
        let at = pend.events.len() as u32;
        pend.groups.reserve(sent.len());
        let (mut ew, mut ns, mut from) = (0, 0, 0);
        for &(depart, to) in sent {
            let r = self.mesh.send_path(path, depart, u64::from(to - from));
            ew += r.hops_ew;
            ns += r.hops_ns;
            pend.groups.push((r.arrival, at + to));
            from = to;
        }
        pend.events.extend_from_slice(out);
        let sc = &mut self.ls[l].slot_counts[s];
        sc.messages_out += out.len() as u64;
        sc.hops_ew += ew;
        sc.hops_ns += ns;
    }

    /// Queues every destination's pending batch of slot `s` of layer `l`.
    fn flush(&mut self, l: usize, s: usize) {
        for k in 0..self.eng.dests[l][s].len().min(self.pend.len()) {
            self.flush_one(l, s, k);
        }
    }

    /// Queues the pending batch for destination `k` of slot `s` of layer `l`, if any, keyed
    /// by its first run's arrival.
    fn flush_one(&mut self, l: usize, s: usize, k: usize) {
        let pend = &mut self.pend[k];
        let Some(&(arrival, _)) = pend.groups.first() else {
            return;
        };
        let events = std::mem::take(&mut pend.events);
        // A batch of one run needs no run list: it all arrived at the batch's time.
        let groups = if pend.groups.len() == 1 {
            pend.groups.clear();
            Vec::new()
        } else {
            let next = self.gpool.pop().unwrap_or_default();
            std::mem::replace(&mut pend.groups, next)
        };
        let d = &self.eng.dests[l][s][k];
        self.q.push(
            arrival,
            Phase::Deliver,
            Ev::Batch {
                layer: d.layer,
                slot: d.slot,
                events,
                groups,
                tally: None,
            },
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Reset;
    use crate::neuron::dynapcnn::{event, IfParams, ROW_SLACK};
    use rand::{RngExt, SeedableRng};

    /// The row kernels (the AVX2 one whole and as one short block, the portable one) leave
    /// exactly the states [`event`] leaves neuron by neuron, the lanes past the row and the
    /// neurons before it untouched, and list the firing neurons in order: over thresholds
    /// within and beyond the 16-bit state, both resets, `min_v` floors, saturating sums and
    /// rows of 0 to 70 neurons at any offset.
    #[test]
    fn row_kernels_equal_the_rule_neuron_by_neuron() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(15);
        let mut fired = 0;
        for case in 0..3000 {
            let wide = case % 5 == 0;
            let params = IfParams {
                threshold: if case % 17 == 0 {
                    rng.random_range(32_000..40_000)
                } else {
                    rng.random_range(1..300)
                },
                min_v: if wide {
                    -32768
                } else {
                    rng.random_range(-300..=0)
                },
                reset: if case % 3 == 0 {
                    Reset::Zero
                } else {
                    Reset::Subtract
                },
                multi_spike: false,
            };
            let rule = Rule16::new(&params);
            let len = rng.random_range(0..=70usize);
            let off = rng.random_range(0..20usize);
            let base = rng.random_range(0..1000u32);
            let span = if wide {
                i16::MIN..=i16::MAX
            } else {
                -300..=300
            };
            let v0: Vec<i16> = (0..off + len + ROW_SLACK)
                .map(|_| rng.random_range(span.clone()))
                .collect();
            let w: Vec<i16> = (0..len + ROW_SLACK)
                .map(|_| rng.random_range(span.clone()))
                .collect();
            let mut want = v0.clone();
            let mut want_spk = Vec::new();
            for k in 0..len {
                let mut x = i32::from(want[off + k]);
                if event(&mut x, i32::from(w[k]), &params) {
                    want_spk.push(base + k as u32);
                }
                want[off + k] = x as i16;
            }
            fired += want_spk.len();
            let (mut v, mut spk) = (v0.clone(), Vec::new());
            Portable.row(&rule, &mut v[off..], &w, len, base, &mut spk);
            assert_eq!((&v, &spk), (&want, &want_spk), "portable, case {case}");
            #[cfg(target_arch = "x86_64")]
            if let Some(simd) = pulp::x86::V3::try_new() {
                let k = Avx2(simd);
                let r = k.prepare(&rule);
                let (mut v, mut spk) = (v0.clone(), Vec::new());
                k.row(&r, &mut v[off..], &w, len, base, &mut spk);
                assert_eq!((&v, &spk), (&want, &want_spk), "avx2, case {case}");
                if len <= 16 {
                    let (mut v, mut spk) = (v0.clone(), Vec::new());
                    k.short_row(&r, &mut v[off..], &w, len, base, &mut spk);
                    assert_eq!((&v, &spk), (&want, &want_spk), "avx2 short, case {case}");
                }
            }
        }
        // Not vacuous: many neurons fired.
        assert!(fired > 10_000, "{fired}");
    }
}
