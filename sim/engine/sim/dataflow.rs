//! Layer-by-layer dataflow (`asynchronous_sinabs_rule`, `layer_sequential`,
//! `asynchronous_layers`): a layer updates once every source has delivered and every batch
//! sent to it has been served, then hands its output on. The sinabs rule's integrate-and-fire
//! pass and Akida's activation and pooling pass are this mode's neuron updates.
//!
//! With the slow-clock leak on (the chip file's clock, `--leak`), a leaking sinabs-rule
//! layer takes its bias once per tick instead of once per step, at the chip rule's tick
//! times: the chip rule serves each tick as an event of its own, but a step has no event
//! order inside it, so each tick is folded into the step whose slice of the frame's window
//! it falls in ([`dynapcnn::ticks_in_step`]), as the dense reference does
//! ([`crate::dense::Leak`]).

use super::{Ev, LayerState, Sim};
use crate::engine::program::{post_targets, PLayer};
use crate::engine::queue::{Phase, Ps};
use crate::engine::Mode;
use crate::neuron::dynapcnn::{self, IfParams};
use crate::neuron::HwLayer;

impl Sim<'_> {
    /// Step `step` of `steps` begins: every layer waits for all its sources again, and
    /// each leaking layer learns the slow-clock ticks in the step.
    pub(super) fn begin_wave(&mut self, step: usize, steps: usize) {
        for (st, hw) in self.ls.iter_mut().zip(&self.eng.hw.layers) {
            st.sources_left = hw.inputs.len().max(1);
            st.pending = 0;
            st.fired = false;
        }
        let rule = &self.eng.chip_rule;
        self.leak_ticks.clear();
        if rule.tick > 0 {
            // A frame repeated over its steps: the steps divide its window; per-step
            // input: each step is a window of its own (`self.windows` of them).
            let span = (self.eng.opts.frame_us * 1e6) as Ps * self.windows;
            let k = dynapcnn::ticks_in_step(self.origin, span, rule.tick, step, steps);
            let leaks = rule.leak_w.iter().map(|w| (!w.is_empty()).then_some(k));
            self.leak_ticks.extend(leaks);
        }
    }

    /// One of layer `l`'s sources (the host's input or a layer before it) has sent all it
    /// will send this step.
    pub(super) fn source_done(&mut self, l: usize, now: Ps) {
        self.ls[l].sources_left -= 1;
        self.check_ready(l, now);
    }

    /// Layer `l`'s cores have served one of the batches sent to it.
    pub(super) fn served(&mut self, l: usize, now: Ps) {
        self.ls[l].pending -= 1;
        self.check_ready(l, now);
    }

    /// Queues layer `l`'s update once nothing more can reach it this step, when its cores
    /// are free.
    fn check_ready(&mut self, l: usize, now: Ps) {
        let st = &self.ls[l];
        if self.eng.mode != Mode::Dataflow || st.fired || st.sources_left > 0 || st.pending > 0 {
            return;
        }
        let t = self.eng.prog[l]
            .slots
            .iter()
            .map(|s| self.cores[s.core].busy_until)
            .max()
            .unwrap_or(now)
            .max(now);
        self.ls[l].fired = true;
        self.q.push(t, Phase::Update, Ev::Fire { layer: l });
    }
}

/// The sinabs rule's update of an integrate-and-fire layer: input plus bias (once, or for
/// a leaking layer once per slow-clock tick of the step, `leak_ticks`), then the neuron's
/// step; spikes (sum-pooled where the layer pools) go to `out` as
/// `(post-pool index, count, slot)`.
pub(super) fn if_pass(
    hw: &HwLayer,
    p: &PLayer,
    params: IfParams,
    leak_ticks: Option<u64>,
    st: &mut LayerState,
    out: &mut Vec<(u32, i32, u32)>,
    slot_spikes: &mut [u64],
) {
    let (f, np) = (p.f, p.p);
    for pos in 0..np {
        for o in 0..f {
            let q = pos * f + o;
            let b = match leak_ticks {
                Some(k) => dynapcnn::leak_input(hw.bias[o], k),
                None => hw.bias[o],
            };
            let x = st.acc[q].saturating_add(b);
            st.acc[q] = 0;
            let n = dynapcnn::step(&mut st.v[q], x, &params);
            if n > 0 {
                st.spikes[q] += n;
                let sl = p.slot_of(o * np + pos);
                slot_spikes[sl] += n as u64;
                if st.pooled.is_empty() {
                    let qq = o * np + pos;
                    st.out_sum[qq] += n as i64;
                    out.push((qq as u32, n as i32, sl as u32));
                } else {
                    let (pooled, ps_) = (&mut st.pooled, &mut st.pooled_slot);
                    post_targets(hw, o, pos, |qq| {
                        pooled[qq] += n as i32;
                        ps_[qq] = sl as u32;
                    });
                }
            }
        }
    }
    if !st.pooled.is_empty() {
        for (qq, x) in st.pooled.iter_mut().enumerate() {
            if *x > 0 {
                st.out_sum[qq] += *x as i64;
                out.push((qq as u32, *x, st.pooled_slot[qq]));
                *x = 0;
            }
        }
    }
}

/// Akida's update of a layer: potentials, then pooling and the activation; non-zero
/// activations go to `out` as `(post-pool index, value, slot)`, channel by channel.
pub(super) fn akida_pass(
    hw: &HwLayer,
    p: &PLayer,
    st: &mut LayerState,
    out: &mut Vec<(u32, i32, u32)>,
    slot_spikes: &mut [u64],
) {
    let (f, np) = (p.f, p.p);
    let (ph, pw) = (hw.post_shape.h, hw.post_shape.w);
    let ow = hw.out_shape.w;
    let plain = hw.pool.is_none() && ph * pw == np;
    if plain && st.pot.is_empty() {
        // No pool and no trace: each potential is read once, straight from the
        // accumulator, with the channel's activation, bias and slot looked up once.
        let sums = !st.out_sum.is_empty();
        for o in 0..f {
            let act = hw.activation(o);
            let b = hw.bias[o] as i64;
            let sl0 = p.channel_slot(o);
            let base = o * np;
            if let (Some(act), Some(sl), false) = (act, sl0, sums) {
                // The common case (an activation, a slot of whole channels, no sums kept):
                // neurons below the threshold cost a load, a store and a comparison.
                let mut spikes = 0u64;
                for pos in 0..np {
                    let x = std::mem::take(&mut st.acc[pos * f + o]) as i64 + b;
                    if act.below(x) {
                        continue;
                    }
                    // 0 ..= 15: fits the event's value.
                    let a = act.apply_above(x);
                    if a != 0 {
                        spikes += 1;
                        out.push(((base + pos) as u32, a as i32, sl as u32));
                    }
                }
                slot_spikes[sl] += spikes;
                continue;
            }
            if let (None, Some(sl), false) = (act, sl0, sums) {
                // No activation (a depthwise layer's potentials pass to its pointwise one).
                let mut spikes = 0u64;
                for pos in 0..np {
                    let x = std::mem::take(&mut st.acc[pos * f + o]) as i64 + b;
                    if x != 0 {
                        spikes += 1;
                        let a = x.clamp(i32::MIN as i64, i32::MAX as i64) as i32;
                        out.push(((base + pos) as u32, a, sl as u32));
                    }
                }
                slot_spikes[sl] += spikes;
                continue;
            }
            for pos in 0..np {
                let x = std::mem::take(&mut st.acc[pos * f + o]);
                let a = act.map_or(x as i64 + b, |c| c.apply(x as i64 + b));
                let qq = base + pos;
                if let Some(s) = st.out_sum.get_mut(qq) {
                    *s += a;
                }
                if a != 0 {
                    let sl = sl0.unwrap_or_else(|| p.slot_of(qq));
                    slot_spikes[sl] += 1;
                    out.push((
                        qq as u32,
                        a.clamp(i32::MIN as i64, i32::MAX as i64) as i32,
                        sl as u32,
                    ));
                }
            }
        }
        return;
    }
    for pos in 0..np {
        for o in 0..f {
            let q = pos * f + o;
            st.pot[q] = st.acc[q] as i64 + hw.bias[o] as i64;
            st.acc[q] = 0;
        }
    }
    for o in 0..f {
        let act = hw.activation(o);
        let sl0 = p.channel_slot(o);
        for py in 0..ph {
            for px in 0..pw {
                let (val, first) = match &hw.pool {
                    None => (st.pot[(py * ow + px) * f + o], py * ow + px),
                    Some(pl) if !pl.max => {
                        // Global average pooling: the sum of the potentials.
                        let sum = (0..np).map(|q| st.pot[q * f + o]).sum::<i64>();
                        (sum, 0)
                    }
                    Some(pl) => {
                        let mut best = i64::MIN;
                        let mut first = usize::MAX;
                        for dy in 0..pl.kernel[0] {
                            let y = (py * pl.stride[0] + dy).checked_sub(pl.pad[0]);
                            let Some(y) = y.filter(|&y| y < hw.out_shape.h) else {
                                continue;
                            };
                            for dx in 0..pl.kernel[1] {
                                let x = (px * pl.stride[1] + dx).checked_sub(pl.pad[1]);
                                let Some(x) = x.filter(|&x| x < ow) else {
                                    continue;
                                };
                                best = best.max(st.pot[(y * ow + x) * f + o]);
                                first = first.min(y * ow + x);
                            }
                        }
                        (best, first)
                    }
                };
                if first == usize::MAX {
                    continue;
                }
                let a = act.map_or(val, |c| c.apply(val));
                let qq = (o * ph + py) * pw + px;
                if let Some(s) = st.out_sum.get_mut(qq) {
                    *s += a;
                }
                if a != 0 {
                    let sl = sl0.unwrap_or_else(|| p.slot_of(o * np + first));
                    slot_spikes[sl] += 1;
                    out.push((
                        qq as u32,
                        a.clamp(i32::MIN as i64, i32::MAX as i64) as i32,
                        sl as u32,
                    ));
                }
            }
        }
    }
}
