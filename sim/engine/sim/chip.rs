//! The DynapCNN chip rule (`asynchronous_chip_rule`): every input event is served on its own
//! as it reaches the core, each neuron fires at most once per event, and the output leaves
//! event by event (coalesced into one batch per destination where the layout allows). The
//! slow-clock leak ticks live here too: only this mode has them.

use super::{Ev, Msg, Sim};
use crate::engine::core::Counts;
use crate::engine::program::PLayer;
use crate::engine::queue::{Phase, Ps};
use crate::engine::Mode;
use crate::neuron::dynapcnn::Rule16;

/// A chip-rule slot's output for one destination, not yet queued (see [`Sim::emit`]).
#[derive(Default)]
pub(super) struct Pending {
    events: Vec<Msg>,
    groups: Vec<(Ps, u32)>,
}

/// One event of the chip rule at input position `idx`: every neuron of slot `s` it reaches
/// integrates it, and the ones that fire go to `spk` as channel-last indices `pos * F + f`,
/// in target order. Returns the synaptic operations.
fn chip_integrate(
    p: &PLayer,
    s: usize,
    v: &mut [i16],
    idx: usize,
    rule: &Rule16,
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
            rule.row(&mut v[q..], &ws[wb - r * dw..], len, q as u32, spk);
        }
        return len * rows;
    }
    p.targets_into(idx, tg);
    for &(pos, wb) in tg.iter() {
        let (pos, wb) = (pos as usize, wb as usize);
        let (f0, f1) = p.frange(s, pos);
        let q = pos * f + f0;
        rule.row(&mut v[q..], &p.wt16[wb + f0..], f1 - f0, q as u32, spk);
        syn += f1 - f0;
    }
    syn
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
        let tm = eng.tm;
        let dests = &eng.dests[l][s];
        let fan = dests.len() as u64;
        let mut clock = self.cores[slot.core].busy_until;
        let mut busy = 0;
        let mut spk = std::mem::take(&mut self.spk);
        let mut tg = std::mem::take(&mut self.tg);
        let mut out: Vec<Msg> = self.pool.pop().unwrap_or_default();
        // Counted here and stored once per batch.
        let mut n = Counts::default();
        let whole = [(t, events.len() as u32)];
        let groups = if groups.is_empty() {
            &whole[..]
        } else {
            groups
        };
        let (balancer, decimate) = (eng.chip_rule.balancer, eng.chip_rule.decimate);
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
                    let st = &mut self.ls[l];
                    let syn =
                        chip_integrate(p, s, &mut st.v16, idx as usize, rule, &mut tg, &mut spk);
                    for &q in &spk {
                        if let Some(n) = st.spikes.get_mut(q as usize) {
                            *n += 1;
                        }
                        if decimate > 0 {
                            st.decimator += 1;
                            if st.decimator & ((1 << decimate) - 1) != 0 {
                                n.decimated_spikes += 1;
                                continue;
                            }
                        }
                        for &t in p.post_of(q as usize) {
                            if let Some(n) = st.out_sum.get_mut(t as usize) {
                                *n += 1;
                            }
                            out.push((t, 1));
                        }
                    }
                    let msgs = out.len() as u64 * fan;
                    clock += tm.msg_in
                        + syn as u64 * tm.synop
                        + spk.len() as u64 * tm.spike
                        + msgs * tm.msg_out;
                    n.synops += syn as u64;
                    n.spikes += spk.len() as u64;
                    n.messages_in += 1;
                    if !out.is_empty() && fan > 0 {
                        self.emit(l, s, clock, &out);
                    }
                    out.clear();
                }
            }
            busy += clock - begin;
            self.mark_busy(slot.core, begin, clock);
            from = to as usize;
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
        self.pool.push(out);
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
                if let Some(x) = st.spikes.get_mut(q as usize) {
                    *x += 1;
                }
                if decimate > 0 {
                    st.decimator += 1;
                    if st.decimator & ((1 << decimate) - 1) != 0 {
                        c.decimated_spikes += 1;
                        continue;
                    }
                }
                for &tq in p.post_of(q as usize) {
                    if let Some(x) = st.out_sum.get_mut(tq as usize) {
                        *x += 1;
                    }
                    out.push((tq, 1));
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
