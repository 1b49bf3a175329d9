//! Loihi's time-stepped mode (`time_stepped`): at each step every layer updates from what
//! arrived during the previous one, and the step ends at a barrier (or, with the
//! `max_terms` step model, after its longest term).
//!
//! With event-timed steps each core has two timelines, as Davies et al. 2018 (section
//! "Neuromorphic core") and SANA-FE's Loihi model describe it: a send timeline that updates
//! the core's neurons in compartment order, each spike leaving as its neuron fires, and a
//! receive timeline that integrates arriving spikes into the next step's input; the two
//! overlap, and the step's barrier waits for both.

#[cfg(target_arch = "x86_64")]
use super::Avx2;
use super::{Ev, LayerState, Msg, Portable, Sim};
use crate::engine::program::PLayer;
use crate::engine::queue::{Phase, Ps};
use crate::engine::STEP_TERMS;
use crate::neuron::loihi::{self, LifParams};

impl Sim<'_> {
    /// A new step at `start`: what arrived during the last one becomes this one's input, and
    /// every layer updates.
    pub(super) fn begin_step(&mut self, start: Ps) {
        for (l, st) in self.ls.iter_mut().enumerate() {
            std::mem::swap(&mut st.acc, &mut st.acc_next);
            self.q.push(start, Phase::Update, Ev::Fire { layer: l });
        }
    }

    /// When core `c`'s work so far ends: the later of its send and receive timelines.
    pub(super) fn core_end(&self, c: usize) -> Ps {
        let r = self.recv.get(c).map_or(0, |k| k.busy_until);
        self.cores[c].busy_until.max(r)
    }

    /// Sends the spikes `events` (C-order neurons) of slot `s` of layer `l`, whose update
    /// pass began at `begin`, each as its neuron fires: the core updates its neurons in
    /// compartment order, each update, spike and message taking the chip's times, so the
    /// neuron of rank `k` is done after `k + 1` updates and the spikes and messages up to
    /// its own. A spatial tile's compartments are taken in C order within the tile
    /// (channel, row, column of the tile's box: ASSUMPTION, the order a core holds them in
    /// is not public), so a tile's spikes leave in that order.
    pub(super) fn send_as_fired(&mut self, l: usize, s: usize, begin: Ps, mut events: Vec<Msg>) {
        let eng = self.eng;
        let (hw, tm) = (&eng.hw.layers[l], eng.tm);
        let p = &eng.prog[l];
        let slot = p.slots[s];
        // Sorted by rank: C order over the layer is C order within a tile's box too.
        events.sort_unstable_by_key(|e| e.0);
        let (mut spikes, mut msgs) = (0u64, 0u64);
        for &(idx, v) in &events {
            let rank = if eng.parallel_update[l] {
                0
            } else {
                match slot.tile {
                    None => (idx as usize).saturating_sub(slot.lo) as u64,
                    Some(b) => {
                        let o = p.out_shape;
                        let i = idx as usize;
                        let (c, y, x) = (i / (o.h * o.w), (i / o.w) % o.h, i % o.w);
                        (((c - b.c0) * (b.y1 - b.y0) + (y - b.y0)) * (b.x1 - b.x0) + (x - b.x0))
                            as u64
                    }
                }
            };
            spikes += 1;
            msgs += hw
                .outputs
                .iter()
                .map(|&h| eng.fans[h].messages(&[(idx, v)], eng.prog[h].slots.len()))
                .sum::<u64>();
            let depart = begin + (rank + 1) * tm.neuron + spikes * tm.spike + msgs * tm.msg_out;
            let mut one = self.pool.pop().unwrap_or_default();
            one.push((idx, v));
            self.send(l, s, depart, one, 1);
        }
        events.clear();
        self.pool.push(events);
    }

    /// Ends the step that began at `start` and whose cores finished at `end`: every core
    /// waits at the barrier; returns when the next step starts.
    pub(super) fn end_step(&mut self, start: Ps, end: Ps) -> Ps {
        let end = match self.eng.step_terms {
            Some(_) => start + self.step_length(),
            None => end,
        };
        for &c in &self.eng.cores {
            let busy = self.core_end(c);
            let k = &mut self.cores[c];
            k.barrier_wait_ps += end.saturating_sub(busy.max(start));
            k.counts.barrier_waits += 1;
            // The step model ends the step at `end`: no core's work runs past it.
            k.busy_until = k.busy_until.min(end);
        }
        self.barriers += 1;
        end + self.eng.tm.barrier
    }

    /// The `max_terms` step length: the largest of the busiest core's dendrite,
    /// synaptic-operation and synapse-memory times and the busiest link's message time
    /// (ties to the first in [`STEP_TERMS`]); records the bound and clears the terms.
    fn step_length(&mut self) -> Ps {
        let mut t = [0; 4];
        for &c in &self.eng.cores {
            for (k, x) in self.terms[c].iter_mut().enumerate() {
                t[k] = t[k].max(*x);
                *x = 0;
            }
        }
        t[3] = self.mesh.busiest_since(&mut self.link_prev);
        let mut best = 0;
        for k in 1..4 {
            if t[k] > t[best] {
                best = k;
            }
        }
        self.bounds.push(STEP_TERMS[best]);
        t[best]
    }
}

/// Neurons per block of [`lif_pass`]'s rest test: two SSE vectors of each state array.
const LIF_BLOCK: usize = 8;

/// Whether every element of `a`, `u` and `v` is zero: one OR over blocks whose length the
/// compiler knows, so that it becomes vector ORs and one test.
#[inline(always)]
fn at_rest(a: &[i32; LIF_BLOCK], u: &[i32; LIF_BLOCK], v: &[i32; LIF_BLOCK]) -> bool {
    let mut m = [0i32; LIF_BLOCK / 2];
    for k in 0..LIF_BLOCK / 2 {
        let h = k + LIF_BLOCK / 2;
        m[k] = a[k] | u[k] | v[k] | a[h] | u[h] | v[h];
    }
    (m[0] | m[1]) | (m[2] | m[3]) == 0
}

/// Neurons per group of blocks that [`lif_pass`] tests at once for rest.
const LIF_GROUP: usize = 4 * LIF_BLOCK;

/// Whether every element of `a`, `u` and `v` (each [`LIF_GROUP`] long) is zero: ORs into
/// four lanes, so that it becomes a few vector ORs and one test.
#[inline(always)]
fn group_at_rest(a: &[i32], u: &[i32], v: &[i32]) -> bool {
    let (Ok(a), Ok(u), Ok(v)) = (
        <&[i32; LIF_GROUP]>::try_from(a),
        <&[i32; LIF_GROUP]>::try_from(u),
        <&[i32; LIF_GROUP]>::try_from(v),
    ) else {
        return false;
    };
    let mut m = [0i32; 4];
    for o in (0..LIF_GROUP).step_by(4) {
        m = std::array::from_fn(|j| m[j] | a[o + j] | u[o + j] | v[o + j]);
    }
    (m[0] | m[1]) | (m[2] | m[3]) == 0
}

/// [`lif_pass`] over the neurons `base..base + a.len()` (state slices `a`, `u`, `v`;
/// per-neuron bias `bias` where it varies): spikes to `out` with their slot, active
/// neurons counted into `slot_active`. `ri` is the index into `runs` of the run that holds
/// the last neuron seen (neurons come in increasing order).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lif_block(
    base: usize,
    a: &mut [i32],
    u: &mut [i32],
    v: &mut [i32],
    bias: Option<&[i64]>,
    params: &LifParams,
    runs: &[(u32, u32)],
    ri: &mut usize,
    out: &mut Vec<(u32, i32, u32)>,
    slot_active: &mut [u64],
) {
    for (j, ((a, u), v)) in a.iter_mut().zip(u).zip(v).enumerate() {
        let nb = bias.map_or(params.bias, |b| b[j]);
        if (*a | *u | *v) == 0 && nb == 0 {
            continue;
        }
        let k = base + j;
        while runs[*ri].0 as usize <= k {
            *ri += 1;
        }
        let sl = runs[*ri].1;
        slot_active[sl as usize] += 1;
        let x = loihi::weight_exp_shift(*a as i64, params.weight_exp);
        *a = 0;
        let p = LifParams {
            bias: nb,
            ..*params
        };
        if loihi::lif_step(u, v, x, &p) {
            out.push((k as u32, 1, sl));
        }
    }
}

/// The block of neurons `base..base + 8` that [`loihi::lif_step8`] stepped: its `active`
/// lanes counted into their slots' `slot_active`, its `fired` lanes to `out`, in order.
/// `ri` as in [`lif_block`].
#[inline(always)]
fn attribute(
    base: usize,
    fired: u32,
    active: u32,
    runs: &[(u32, u32)],
    ri: &mut usize,
    out: &mut Vec<(u32, i32, u32)>,
    slot_active: &mut [u64],
) {
    if active == 0 {
        return;
    }
    // The block's lanes run by run (one run for most blocks; a layer split by C-order
    // chunks changes slot every few neurons of the channel-last state).
    let end = base + LIF_BLOCK;
    let mut lo = base;
    while lo < end {
        while runs[*ri].0 as usize <= lo {
            *ri += 1;
        }
        let (hi, sl) = ((runs[*ri].0 as usize).min(end), runs[*ri].1);
        let mask = ((1u32 << (hi - lo)) - 1) << (lo - base);
        slot_active[sl as usize] += (active & mask).count_ones() as u64;
        let mut f = fired & mask;
        while f != 0 {
            out.push((base as u32 + f.trailing_zeros(), 1, sl));
            f &= f - 1;
        }
        lo = hi;
    }
}

/// Loihi's update of a LIF layer: one pass over the state, then the spikes (to `out` as
/// `(C-order index, 1, slot)`); counts per slot the neurons that were not idle at rest
/// (`slot_active`: a read of an idle neuron costs less energy than an update).
///
/// `bias` is the effective bias per neuron (channel-last, as the state) where it varies
/// over the layer, empty where `params.bias` applies to every neuron.
///
/// Where the CPU has AVX2 (checked at run time by `pulp`), the whole pass is compiled for
/// it: the compiler's vector code for the 8-lane kernel and the rest tests then works on
/// one 256-bit register per array, with 32-bit multiplies (`vpmulld`), where the portable
/// build (no `-C target-cpu`) has SSE2's two registers and emulated multiplies. Integer
/// arithmetic throughout, so the results are the same either way.
pub(super) fn lif_pass(
    p: &PLayer,
    params: LifParams,
    bias: &[i64],
    st: &mut LayerState,
    out: &mut Vec<(u32, i32, u32)>,
    slot_spikes: &mut [u64],
    slot_active: &mut [u64],
) {
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = super::avx2() {
        // The whole pass in the token's target-feature context, so that its helpers inline.
        return simd.vectorize(
            #[inline(always)]
            || {
                lif_pass_with(
                    Avx2(simd),
                    p,
                    params,
                    bias,
                    st,
                    out,
                    slot_spikes,
                    slot_active,
                )
            },
        );
    }
    lif_pass_with(Portable, p, params, bias, st, out, slot_spikes, slot_active)
}

/// One 8-lane LIF step, as [`loihi::lif_step8`] computes it.
trait Step8: Copy {
    fn step(
        self,
        a: &mut [i32; LIF_BLOCK],
        u: &mut [i32; LIF_BLOCK],
        v: &mut [i32; LIF_BLOCK],
        bias: &[i32; LIF_BLOCK],
        k: &loihi::Lif8,
    ) -> Option<(u32, u32)>;
}

/// The portable kernel: [`loihi::lif_step8`], the compiler's vector code for SSE2.
impl Step8 for Portable {
    #[inline(always)]
    fn step(
        self,
        a: &mut [i32; LIF_BLOCK],
        u: &mut [i32; LIF_BLOCK],
        v: &mut [i32; LIF_BLOCK],
        bias: &[i32; LIF_BLOCK],
        k: &loihi::Lif8,
    ) -> Option<(u32, u32)> {
        loihi::lif_step8(a, u, v, bias, k)
    }
}

/// AVX2: [`loihi::lif_step8_avx2`].
#[cfg(target_arch = "x86_64")]
impl Step8 for Avx2 {
    #[inline(always)]
    fn step(
        self,
        a: &mut [i32; LIF_BLOCK],
        u: &mut [i32; LIF_BLOCK],
        v: &mut [i32; LIF_BLOCK],
        bias: &[i32; LIF_BLOCK],
        k: &loihi::Lif8,
    ) -> Option<(u32, u32)> {
        loihi::lif_step8_avx2(self.0, a, u, v, bias, k)
    }
}

/// [`lif_pass`] with the 8-lane kernel `kern`, for whichever instruction set its caller is
/// compiled for.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn lif_pass_with(
    kern: impl Step8,
    p: &PLayer,
    params: LifParams,
    bias: &[i64],
    st: &mut LayerState,
    out: &mut Vec<(u32, i32, u32)>,
    slot_spikes: &mut [u64],
    slot_active: &mut [u64],
) {
    let (f, np) = (p.f, p.p);
    // One tight pass over the state; the few spikes are addressed afterwards. A neuron at
    // rest (u = v = 0) with no input and no bias stays at rest (same result, no
    // arithmetic; the timing model still charges the update): most of a layer is, so
    // whole blocks of them are skipped on one test, whichever slots hold them (a layer
    // split by C-order chunks alternates slots every few neurons of the channel-last
    // state). A neuron that computes finds its slot from the runs, in order.
    let n = st.acc.len();
    // All three the layer's length (as the engine sizes them), so that the per-block
    // slices below need no bounds checks of their own.
    let (acc, u, v) = (&mut st.acc[..], &mut st.u[..n], &mut st.v[..n]);
    let skip = params.bias == 0 && bias.is_empty();
    let bias = (!bias.is_empty()).then_some(bias);
    let k8 = loihi::Lif8::new(&params);
    let runs = &p.runs[..];
    let mut ri = 0usize;
    let mut base = 0usize;
    while base + LIF_BLOCK <= n {
        if skip && base.is_multiple_of(LIF_GROUP) {
            // Most of a layer rests between its few active patches: whole groups of
            // blocks are passed over on one test each.
            while base + LIF_GROUP <= n
                && group_at_rest(
                    &acc[base..base + LIF_GROUP],
                    &u[base..base + LIF_GROUP],
                    &v[base..base + LIF_GROUP],
                )
            {
                base += LIF_GROUP;
            }
            if base + LIF_BLOCK > n {
                break;
            }
        }
        let end = base + LIF_BLOCK;
        let b = bias.map(|b| &b[base..end]);
        let (a, uu, vv) = (&mut acc[base..end], &mut u[base..end], &mut v[base..end]);
        if let (Ok(a8), Ok(u8), Ok(v8)) = (
            <&mut [i32; LIF_BLOCK]>::try_from(&mut *a),
            <&mut [i32; LIF_BLOCK]>::try_from(&mut *uu),
            <&mut [i32; LIF_BLOCK]>::try_from(&mut *vv),
        ) {
            if skip && at_rest(a8, u8, v8) {
                base = end;
                continue;
            }
            let b8: [i32; LIF_BLOCK] = match b {
                // Below 2^23 in magnitude (LifParams::new checks each neuron's bias).
                Some(b) => std::array::from_fn(|j| b[j] as i32),
                None => [params.bias as i32; LIF_BLOCK],
            };
            if let Some((fired, active)) = kern.step(a8, u8, v8, &b8, &k8) {
                attribute(base, fired, active, runs, &mut ri, out, slot_active);
                base = end;
                continue;
            }
        }
        lif_block(base, a, uu, vv, b, &params, runs, &mut ri, out, slot_active);
        base = end;
    }
    let b = bias.map(|b| &b[base..]);
    let (a, uu, vv) = (&mut acc[base..], &mut u[base..], &mut v[base..]);
    lif_block(base, a, uu, vv, b, &params, runs, &mut ri, out, slot_active);
    for e in out.iter_mut() {
        let q = e.0 as usize;
        st.spikes[q] += 1;
        let qq = (q % f) * np + q / f;
        slot_spikes[e.2 as usize] += 1;
        st.out_sum[qq] += 1;
        e.0 = qq as u32;
    }
}
