//! Synaptic input for the modes that integrate before they update (the sinabs rule, Akida's
//! layers, Loihi's steps): a batch of events is added into the layer's accumulator, and the
//! core is charged for the synaptic operations its own neurons saw.

use super::{Msg, Sim};
use crate::engine::program::Geo;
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

impl Sim<'_> {
    /// Integrates a batch into the layer's accumulator (all modes but the chip rule).
    pub(super) fn serve_acc(&mut self, t: Ps, l: usize, s: usize, events: &[Msg]) {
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
                // A slot of whole channels meets the same channels at every position.
                let mine = uniform.map(|(f0, f1)| f1.min(g1).saturating_sub(f0.max(g0)));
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
                        for i in 0..n {
                            let q = (pos + i) * f;
                            let row = &mut acc[q + g0..q + g1];
                            let w = &ws[wb + i * f + g0..wb + i * f + g1];
                            add_row(row, w, |x| x.wrapping_mul(val));
                        }
                    }
                });
            } else if s == leader {
                let ws = p.span_weights();
                p.for_spans(idx as usize, |pos, n, wb| {
                    let len = n * f;
                    let row = &mut acc[pos * f..pos * f + len];
                    let w = &ws[wb..wb + len];
                    if val == 1 {
                        add_row(row, w, |x| x);
                    } else {
                        add_row(row, w, |x| x.wrapping_mul(val));
                    }
                    reach += p.reach(s, pos, n);
                });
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
