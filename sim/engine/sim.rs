//! One inference: the event loop over the compiled layers, shared by every run mode.
//!
//! This file holds what the modes share: the layer state, the queue's event loop, the input
//! injection, the delivery of a layer's output over the mesh, the per-step traces and the
//! report. Each mode's own rules live in a module of its own: [`chip`] (the DynapCNN chip
//! rule), [`dataflow`] (the sinabs rule and Akida's layers), [`stepped`] (Loihi's steps);
//! [`accumulate`] is the synaptic input of the two that integrate before they update.

mod accumulate;
mod chip;
mod dataflow;
mod stepped;

use super::core::{CoreServer, Counts};
use super::fan::Fan;
use super::mesh::{MeshModel, Path, Route};
use super::program::{Geo, PLayer};
use super::queue::{Phase, Ps, Queue};
use super::{Engine, FrameResult, Mode, Stimulus};
use crate::chip::{ConvSynapses, Family};
use crate::io::{LayerTrace, StepTrace};
use crate::neuron::dynapcnn::ROW_SLACK;
use crate::neuron::{Arith, HwLayer, HwNet, HwNeuron};
use crate::report::{CoreStat, FrameStats, LayerStat, LinkStat, SynapseKind};
#[cfg(test)]
pub(super) use accumulate::counted_at_send;
use accumulate::Tally;
use chip::Pending;

use crate::io::MAX_INPUT_COUNT as MAX_COUNT;

/// The AVX2 token where the CPU has it (checked at run time by `pulp`) for the engine's
/// kernels ([`stepped::lif_pass`], the rows of the synaptic input); `None` in a test thread
/// that asked for the portable kernels ([`force_portable`]).
#[cfg(target_arch = "x86_64")]
#[inline]
fn avx2() -> Option<pulp::x86::V3> {
    #[cfg(test)]
    if PORTABLE.with(|p| p.get()) {
        return None;
    }
    pulp::x86::V3::try_new()
}

/// The kernels' portable flavour (the compiler's code for the baseline SSE2), one of the
/// two tokens the engine's kernel traits are implemented for (`accumulate`'s rows,
/// `stepped`'s LIF step).
#[derive(Clone, Copy)]
struct Portable;

/// The kernels' AVX2 flavour: holds `pulp`'s token, so the CPU has AVX2 (checked at run
/// time, [`avx2`]) and the intrinsics are safe to call. The portable build cannot use them
/// (no `-C target-cpu`).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Avx2(pulp::x86::V3);

#[cfg(test)]
thread_local! {
    static PORTABLE: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
    static SERVED: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Tests: this thread's time-stepped runs send every batch with its events, integrated and
/// counted as each is served (`true`), instead of integrated and counted as they are sent
/// where the engine can ([`Sim::integrate_sent`], `false`).
#[cfg(test)]
pub(super) fn force_served(on: bool) {
    SERVED.with(|p| p.set(on));
}

/// Tests: the kernels of this thread's runs take the portable path (`true`) or the
/// CPU's best (`false`); returns whether the CPU has AVX2, i.e. whether the two differ.
#[cfg(test)]
pub(super) fn force_portable(on: bool) -> bool {
    PORTABLE.with(|p| p.set(on));
    #[cfg(target_arch = "x86_64")]
    return pulp::x86::V3::try_new().is_some();
    #[cfg(not(target_arch = "x86_64"))]
    false
}

#[cfg(test)]
pub(super) use chip::{force_general, force_per_event};

/// An event value: spike count (DynapCNN), 1 (Loihi), activation or potential (Akida).
type Msg = (u32, i32);

enum Ev {
    /// Packets arriving at slot `slot` of layer `layer`.
    Batch {
        layer: usize,
        slot: usize,
        events: Vec<Msg>,
        /// Chip rule: runs of `events` that arrived together, `(arrival, end index)`;
        /// empty when all arrived at the batch's time (see [`Sim::serve_chip`]).
        groups: Vec<(Ps, u32)>,
        /// What the batch costs this slot, counted once for all the consumer layer's slots
        /// when it was sent ([`Sim::tally`]); `None`: counted while it is served.
        tally: Option<Tally>,
    },
    /// A layer updates its neurons.
    Fire { layer: usize },
    /// DynapCNN chip rule: a slow-clock tick adds the layer's bias to all its neurons.
    Leak { layer: usize },
}

#[derive(Default)]
struct LayerState {
    /// Input integrated for the coming update (channel-last `p * F + f`).
    acc: Vec<i32>,
    /// Loihi: what arrives during this step, for the next one.
    acc_next: Vec<i32>,
    v: Vec<i32>,
    /// DynapCNN chip rule: the membrane state in the chip's 16-bit words.
    v16: Vec<i16>,
    u: Vec<i32>,
    /// Akida: last potentials.
    pot: Vec<i64>,
    /// Spikes per neuron (channel-last).
    spikes: Vec<u32>,
    /// Output values per post-pool position (C order), summed over steps.
    out_sum: Vec<i64>,
    /// Scratch for sum pooling.
    pooled: Vec<i32>,
    pooled_slot: Vec<u32>,
    sources_left: usize,
    pending: usize,
    fired: bool,
    slot_counts: Vec<Counts>,
    slot_busy: Vec<Ps>,
    /// When the layer's cores last finished work for it.
    done: Ps,
    /// Output decimator: spikes the layer has produced so far (carried between frames with
    /// the state).
    decimator: u64,
}

/// `v` as `vec![T::default(); n]`, in its own allocation.
fn zeroed<T: Clone + Default>(v: &mut Vec<T>, n: usize) {
    v.clear();
    v.resize(n, T::default());
}

impl LayerState {
    /// At rest, sized for layer `hw` (program `p`) of `eng`; unused buffers empty.
    ///
    /// The chip rule keeps spike counts and output sums only where they are read (traces,
    /// the network's output): zeroing them for every layer was most of a frame's set-up.
    fn reset(&mut self, eng: &Engine, hw: &HwLayer, p: &PLayer, traces: bool, output: bool) {
        let (arith, chip) = (eng.hw.arith, eng.mode == Mode::Chip);
        let n = hw.neurons();
        let on = |on: bool| if on { n } else { 0 };
        let pooled = if hw.pool.is_some() && arith == Arith::Dynapcnn && !chip {
            hw.post_shape.len()
        } else {
            0
        };
        zeroed(&mut self.acc, on(!chip));
        zeroed(&mut self.acc_next, on(eng.mode == Mode::Stepped));
        zeroed(&mut self.v, on(arith != Arith::Akida && !chip));
        // Slack for the last block of a row (see `ROW_SLACK`).
        zeroed(&mut self.v16, if chip { n + ROW_SLACK } else { 0 });
        zeroed(&mut self.u, on(arith == Arith::Loihi));
        // Akida's potentials are kept where a trace reads them or a pool reads them more
        // than once; elsewhere the update pass reads the accumulator directly. Its output
        // sums likewise only where they are read (traces, the network's output).
        zeroed(
            &mut self.pot,
            on(arith == Arith::Akida && (traces || hw.pool.is_some())),
        );
        let kept = (!chip && arith != Arith::Akida) || traces;
        zeroed(&mut self.spikes, on(arith != Arith::Akida && kept));
        zeroed(
            &mut self.out_sum,
            if kept || output {
                hw.post_shape.len()
            } else {
                0
            },
        );
        zeroed(&mut self.pooled, pooled);
        zeroed(&mut self.pooled_slot, pooled);
        zeroed(&mut self.slot_counts, p.slots.len());
        zeroed(&mut self.slot_busy, p.slots.len());
        self.sources_left = 0;
        self.pending = 0;
        self.fired = false;
        self.done = 0;
        self.decimator = 0;
    }
}

/// The buffers of a run, handed from one run of an engine to the next so that a frame does
/// not allocate its state, queue and scratch vectors again.
#[derive(Default)]
pub(super) struct Scratch {
    q: Queue<Ev>,
    cores: Vec<CoreServer>,
    mesh: Option<MeshModel>,
    ls: Vec<LayerState>,
    spk: Vec<u32>,
    out: Vec<(u32, i32, u32)>,
    pool: Vec<Vec<Msg>>,
    gpool: Vec<Vec<(Ps, u32)>>,
    pend: Vec<Pending>,
    tg: Vec<(u32, u32)>,
    room: Vec<Msg>,
    buckets: Vec<Vec<Msg>>,
}

#[cfg(test)]
impl Scratch {
    /// Recycled packet vectors and run lists held.
    pub(super) fn pooled(&self) -> usize {
        self.pool.len() + self.gpool.len()
    }
}

pub(super) struct Sim<'a> {
    eng: &'a Engine,
    q: Queue<Ev>,
    cores: Vec<CoreServer>,
    mesh: MeshModel,
    ls: Vec<LayerState>,
    input_events: u64,
    traces: bool,
    /// Scratch: one input event's output spikes (channel-last neuron indices).
    spk: Vec<u32>,
    out: Vec<(u32, i32, u32)>,
    /// Recycled batch vectors (saves an allocation per packet burst).
    pool: Vec<Vec<Msg>>,
    /// Recycled run lists of coalesced batches.
    gpool: Vec<Vec<(Ps, u32)>>,
    /// Chip rule: per destination of the slot being served, its output not yet queued.
    pend: Vec<Pending>,
    /// Scratch: the output rows one event reaches.
    tg: Vec<(u32, u32)>,
    /// Scratch: a chip-rule batch's output packets (see `chip::time_single`, which keeps
    /// its length from batch to batch: what lies past the packets sent is room).
    room: Vec<Msg>,
    /// Scratch: per destination slot, the spikes of one targeted send.
    buckets: Vec<Vec<Msg>>,
    /// Scratch: per slot of a consumer layer, what the batch being sent costs it.
    tally: Vec<Tally>,
    /// Scratch: per group of a grouped consumer layer, the batch's reached positions and
    /// events (see [`Self::tallies`]).
    gtally: Vec<(u64, u64)>,
    /// Time-stepped with event-timed steps (no step model): per core id, its receive
    /// (synaptic input) timeline, apart from its send (neuron update and spike) timeline in
    /// `cores`; empty in the other modes.
    recv: Vec<CoreServer>,
    /// `max_terms` step model: per core id, this step's dendrite, synaptic-operation and
    /// synapse-memory time (ps).
    terms: Vec<[Ps; 3]>,
    /// Each link's busy time at the start of the step.
    link_prev: Vec<Ps>,
    /// Per step, the term that bound it (`max_terms` model).
    bounds: Vec<&'static str>,
    /// Per hardware layer, its per-step trace when asked for.
    rec: Vec<Option<Recorder>>,
    /// Real time of this frame's start in the stream, ps (places the slow-clock ticks).
    origin: Ps,
    /// Frame periods of real time the inference stands for: 1 for a frame repeated over
    /// its steps, one per step for per-step input.
    windows: u64,
    /// Per core id, its busy periods `[begin, end)` so far, when recorded
    /// ([`Self::record_busy`]); empty otherwise, and then nothing is recorded.
    busy: Vec<Vec<(Ps, Ps)>>,
    /// Carried backlog of the busiest core at the frame's start.
    queue_delay: Ps,
    /// End of the last step and barriers passed, once [`Self::run_steps`] is done.
    now: Ps,
    barriers: u64,
    steps_run: usize,
    /// Chip rule: coalesce output batches in this run (the engine's choice, unless leak
    /// ticks fall into the frame: a tick must see exactly the events that arrived before).
    coalesce: bool,
    /// Sinabs rule with leak: per hardware layer, the slow-clock ticks in the current step
    /// (`None`: its bias comes once a step; empty: no layer leaks). See `begin_wave`.
    leak_ticks: Vec<Option<u64>>,
}

/// A traced layer's rows so far and the running totals its next row is the change of.
struct Recorder {
    trace: StepTrace,
    /// Spikes per neuron up to the last recorded step (channel-last, as the state).
    spikes: Vec<u32>,
    /// Output values per post-pool position up to the last recorded step.
    out: Vec<i64>,
    /// Synaptic operations up to the last recorded step.
    synops: u64,
}

/// What a DynapCNN run leaves behind for the next frame of a stream
/// ([`RunOptions::carry_state`](super::RunOptions::carry_state)): every layer's membrane
/// states and output-decimator count, and how far each core's queue reaches past the
/// frame's end.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Carry {
    layers: Vec<LayerCarry>,
    /// `(core, busy until)`, ps from the next frame's start.
    backlog: Vec<(usize, Ps)>,
}

#[derive(Debug, Clone, Default, PartialEq, Eq)]
struct LayerCarry {
    v16: Vec<i16>,
    v: Vec<i32>,
    decimator: u64,
}

impl Carry {
    /// Whether no neuron holds a non-zero state.
    pub fn at_rest(&self) -> bool {
        self.layers
            .iter()
            .all(|l| l.v16.iter().all(|&x| x == 0) && l.v.iter().all(|&x| x == 0))
    }
}

/// [`Sim::mark_busy`] on one core's recorded periods `v`: `[begin, end)` appended, or
/// joined to the last period where it touches it.
#[inline]
fn mark_period(v: &mut Vec<(Ps, Ps)>, begin: Ps, end: Ps) {
    if end <= begin {
        return;
    }
    match v.last_mut() {
        Some(last) if begin <= last.1 && begin >= last.0 => last.1 = last.1.max(end),
        _ => v.push((begin, end)),
    }
}

/// The non-zero elements of a frame as `(index, value)` events, values as `arith` reads them.
fn input_events(hw: &HwNet, data: &[u32]) -> Vec<Msg> {
    let (arith, input_max) = (hw.arith, hw.input_max);
    let pooled;
    let data = match &hw.dvs_pool {
        Some(p) => {
            pooled = p.apply(hw.input, data);
            &pooled[..]
        }
        None => data,
    };
    let value = |v: u32| match arith {
        Arith::Dynapcnn => v.min(MAX_COUNT) as i32,
        Arith::Loihi => 1,
        Arith::Akida => v.min(input_max) as i32,
    };
    // Frames are sparse: skip all-zero blocks on one vectorised test (the OR of a block
    // whose length the compiler knows, so that it unrolls into vector ORs).
    const BLOCK: usize = 64;
    let mut out = Vec::new();
    for (b, blk) in data.chunks(BLOCK).enumerate() {
        let zero = match <&[u32; BLOCK]>::try_from(blk) {
            Ok(a) => a.iter().fold(0, |a, &v| a | v) == 0,
            Err(_) => blk.iter().all(|&v| v == 0),
        };
        if zero {
            continue;
        }
        for (i, &v) in blk.iter().enumerate().filter(|(_, &v)| v != 0) {
            out.push(((b * BLOCK + i) as u32, value(v)));
        }
    }
    out
}

/// The connectivity kind a layer's synaptic events are charged as: a linear layer is dense;
/// a convolution is `conv` where the chip shares its kernel, `sparse` where it stores it
/// per synapse (Loihi 1 as nengo-loihi maps it, see `chip::ConvSynapses`).
fn synapse_kind(eng: &Engine, p: &PLayer) -> SynapseKind {
    match (&p.geo, &eng.chip.family) {
        (Geo::Linear { .. }, _) => SynapseKind::Dense,
        (Geo::Conv { .. }, Family::Loihi(lo)) if lo.conv_synapses == ConvSynapses::PerSynapse => {
            SynapseKind::Sparse
        }
        (Geo::Conv { .. }, _) => SynapseKind::Conv,
    }
}

impl<'a> Sim<'a> {
    /// A run of `eng` at rest, in the buffers of `scratch` (from an earlier run of the same
    /// engine, or new): every one is reset to what a fresh one would hold.
    ///
    /// `traces` asks for every layer's final state ([`LayerTrace`]); `step_trace[l]` for
    /// layer `l`'s state after every step ([`StepTrace`]; empty: none).
    pub fn new(eng: &'a Engine, traces: bool, step_trace: &[bool], scratch: Scratch) -> Sim<'a> {
        let Scratch {
            mut q,
            mut cores,
            mesh,
            mut ls,
            spk,
            out,
            pool,
            gpool,
            pend,
            tg,
            room,
            buckets,
        } = scratch;
        q.clear();
        zeroed(&mut cores, eng.chip.core_count());
        let mesh = match mesh {
            Some(mut m) => {
                m.reset();
                m
            }
            None => eng.mesh.clone(),
        };
        ls.resize_with(eng.prog.len(), LayerState::default);
        let traced = |l: usize| step_trace.get(l).copied().unwrap_or(false);
        for (l, ((st, hw), p)) in ls.iter_mut().zip(&eng.hw.layers).zip(&eng.prog).enumerate() {
            st.reset(eng, hw, p, traces || traced(l), eng.hw.outputs.contains(&l));
        }
        let rec = (0..eng.prog.len())
            .map(|l| {
                traced(l).then(|| Recorder {
                    trace: StepTrace::new(eng.hw.layers[l].neurons(), ls[l].out_sum.len()),
                    spikes: vec![0; ls[l].spikes.len()],
                    out: vec![0; ls[l].out_sum.len()],
                    synops: 0,
                })
            })
            .collect();
        Sim {
            eng,
            q,
            cores,
            mesh,
            ls,
            input_events: 0,
            traces,
            spk,
            out,
            pool,
            gpool,
            pend,
            tg,
            room,
            rec,
            buckets,
            tally: Vec::new(),
            gtally: Vec::new(),
            origin: 0,
            windows: 1,
            busy: Vec::new(),
            coalesce: eng.coalesce,
            leak_ticks: Vec::new(),
            now: 0,
            barriers: 0,
            queue_delay: 0,
            steps_run: 0,
            terms: vec![
                [0; 3];
                if eng.step_terms.is_some() {
                    eng.chip.core_count()
                } else {
                    0
                }
            ],
            link_prev: Vec::new(),
            bounds: Vec::new(),
            recv: vec![
                CoreServer::default();
                if eng.mode == Mode::Stepped && eng.step_terms.is_none() {
                    eng.chip.core_count()
                } else {
                    0
                }
            ],
        }
    }

    /// Places this frame at `origin` ps of real time in the stream.
    pub fn at(mut self, origin: Ps) -> Self {
        self.origin = origin;
        self
    }

    /// Records every core's busy periods (for [`FrameResult::busy`]); call before
    /// [`Self::resume`], whose carried queue is the first.
    pub fn record_busy(mut self) -> Self {
        self.busy = vec![Vec::new(); self.eng.chip.core_count()];
        self
    }

    /// Core `core` worked over `[begin, end)`: appended to its busy periods when they are
    /// recorded, joined to the last one where they touch (work queued back to back).
    #[inline]
    fn mark_busy(&mut self, core: usize, begin: Ps, end: Ps) {
        if let Some(v) = self.busy.get_mut(core) {
            mark_period(v, begin, end);
        }
    }

    /// The recorded busy periods of the layout's cores, sorted, overlaps joined (a Loihi
    /// core's receive and send timelines overlap) and clipped to `[0, latency]` (a step
    /// model may end a step before the work it charged).
    fn busy_periods(&self, latency: Ps) -> Vec<super::CoreBusy> {
        if self.busy.is_empty() {
            return Vec::new();
        }
        self.eng
            .cores
            .iter()
            .map(|&c| {
                let mut v = self.busy[c].clone();
                v.sort_unstable();
                let mut out: Vec<(Ps, Ps)> = Vec::with_capacity(v.len());
                for (b, e) in v {
                    let (b, e) = (b.min(latency), e.min(latency));
                    if e <= b {
                        continue;
                    }
                    match out.last_mut() {
                        Some(last) if b <= last.1 => last.1 = last.1.max(e),
                        _ => out.push((b, e)),
                    }
                }
                super::CoreBusy {
                    core: c,
                    periods: out,
                }
            })
            .collect()
    }

    /// Starts from `carry` (the state a previous frame left) instead of rest.
    pub fn resume(mut self, carry: &Carry) -> Self {
        for (st, c) in self.ls.iter_mut().zip(&carry.layers) {
            if st.v16.len() == c.v16.len() {
                st.v16.copy_from_slice(&c.v16);
            }
            if st.v.len() == c.v.len() {
                st.v.copy_from_slice(&c.v);
            }
            st.decimator = c.decimator;
        }
        for &(core, until) in &carry.backlog {
            if let Some(k) = self.cores.get_mut(core) {
                k.busy_until = until;
                self.queue_delay = self.queue_delay.max(until);
                // The earlier frames' work still queued at the core.
                self.mark_busy(core, 0, until);
            }
        }
        self
    }

    /// Starts every DynapCNN neuron at a random state, uniform in `[min_v, threshold)`,
    /// from a ChaCha8 stream seeded by `seed`.
    pub fn randomise(mut self, seed: u64) -> Self {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        for (st, hw) in self.ls.iter_mut().zip(&self.eng.hw.layers) {
            let HwNeuron::If(p) = hw.neuron else {
                continue;
            };
            let (lo, hi) = (p.min_v.max(-32768), p.threshold.min(32767).max(p.min_v + 1));
            let n = hw.neurons();
            for x in st.v16.iter_mut().take(n) {
                *x = rng.random_range(lo..hi) as i16;
            }
            for x in st.v.iter_mut().take(n) {
                *x = rng.random_range(lo..hi);
            }
        }
        self
    }

    /// The state to hand to the next frame, `window` ps later, once this run has drained.
    fn carry(&self, window: Ps) -> Carry {
        Carry {
            layers: self
                .ls
                .iter()
                .map(|st| LayerCarry {
                    v16: st.v16.clone(),
                    v: st.v.clone(),
                    decimator: st.decimator,
                })
                .collect(),
            backlog: self
                .eng
                .cores
                .iter()
                .map(|&c| (c, self.cores[c].busy_until.saturating_sub(window)))
                .filter(|&(_, t)| t > 0)
                .collect(),
        }
    }

    /// [`Self::run`], also returning the state the frame leaves (for the next one).
    pub fn run_carry(mut self, stimulus: Stimulus<'_>) -> (FrameResult, Scratch, Carry) {
        self.run_steps(stimulus);
        // The next inference starts after the real time this one stands for.
        let window = (self.eng.opts.frame_us * 1e6) as Ps * self.windows;
        let carry = self.carry(window);
        let (r, s) = self.finish_run();
        (r, s, carry)
    }

    fn counts_as_events(&self) -> bool {
        self.eng.hw.arith == Arith::Dynapcnn
    }

    /// Messages a batch stands for.
    fn packets(&self, events: &[Msg]) -> u64 {
        if self.counts_as_events() {
            events.iter().map(|e| e.1.max(0) as u64).sum()
        } else {
            events.len() as u64
        }
    }

    pub fn run(mut self, stimulus: Stimulus<'_>) -> (FrameResult, Scratch) {
        self.run_steps(stimulus);
        self.finish_run()
    }

    /// Ends a run whose steps [`Self::run_steps`] simulated.
    fn finish_run(self) -> (FrameResult, Scratch) {
        let (now, barriers, steps) = (self.now, self.barriers, self.steps_run);
        self.finish(now, barriers, steps)
    }

    /// Simulates every step of `stimulus`; [`Self::finish_run`] reports.
    fn run_steps(&mut self, stimulus: Stimulus<'_>) {
        let (steps, mut input) = match stimulus {
            Stimulus::Repeat(f) => (self.eng.steps, input_events(&self.eng.hw, &f.data)),
            Stimulus::Steps(fs) => (fs.len(), Vec::new()),
        };
        // Per-step input: step t stands for real-time window t of the inference (frame t
        // of a recording's consecutive windows), not for a slice of one frame.
        let per_step = matches!(stimulus, Stimulus::Steps(_));
        self.windows = if per_step { steps as u64 } else { 1 };
        let mut now: Ps = 0;
        self.barriers = 0;
        for step in 0..steps {
            if let Stimulus::Steps(fs) = stimulus {
                input = input_events(&self.eng.hw, &fs[step].data);
            }
            let start = now;
            match self.eng.mode {
                Mode::Stepped => self.begin_step(start),
                Mode::Dataflow => self.begin_wave(step, steps),
                // Queued before the step's input: a tick at the slice's start is served
                // before its events.
                Mode::Chip => self.queue_ticks(step, steps, start),
            }
            self.inject(start, &input);
            self.drain();
            let end = self
                .eng
                .cores
                .iter()
                .map(|&c| self.core_end(c))
                .max()
                .unwrap_or(start)
                .max(start);
            now = if self.eng.mode == Mode::Stepped {
                self.end_step(start, end)
            } else {
                end
            };
            self.record();
        }
        self.now = now;
        self.steps_run = steps;
    }

    /// Appends each traced layer's row for the step just ended.
    fn record(&mut self) {
        for (l, rec) in self.rec.iter_mut().enumerate() {
            let Some(r) = rec else { continue };
            let st = &self.ls[l];
            let p = &self.eng.prog[l];
            let (f, np) = (p.f, p.p);
            // Channel-last indices `pos * f + o` in C order (channel, then position): a
            // strided walk, not a division per neuron.
            let corder = move || (0..f).flat_map(move |o| (0..np).map(move |pos| pos * f + o));
            let t = &mut r.trace;
            t.steps += 1;
            if !st.spikes.is_empty() {
                t.spikes
                    .extend(corder().map(|q| st.spikes[q] - r.spikes[q]));
                r.spikes.copy_from_slice(&st.spikes);
            }
            if !st.pot.is_empty() {
                t.v.extend(corder().map(|q| st.pot[q]));
            } else if !st.v16.is_empty() {
                t.v.extend(corder().map(|q| st.v16[q] as i64));
            } else {
                t.v.extend(corder().map(|q| st.v[q] as i64));
            }
            if !st.u.is_empty() {
                t.u.extend(corder().map(|q| st.u[q] as i64));
            }
            let syn: u64 = st.slot_counts.iter().map(|c| c.synops).sum();
            t.synops.push(syn - r.synops);
            r.synops = syn;
            t.events_out
                .extend(st.out_sum.iter().zip(&r.out).map(|(a, b)| a - b));
            r.out.copy_from_slice(&st.out_sum);
        }
    }

    fn inject(&mut self, start: Ps, input: &[Msg]) {
        let eng = self.eng;
        let total = self.packets(input);
        self.input_events += total;
        let spacing = if eng.opts.spread_inputs && total > 0 {
            (eng.opts.frame_us * 1e6) as Ps / total
        } else {
            0
        };
        for (l, hw) in eng.hw.layers.iter().enumerate() {
            if !hw.inputs.is_empty() {
                continue;
            }
            // Counted once for every slot, whose batches then carry no events but the
            // arithmetic's (see `Self::tally`).
            let tallied = spacing == 0 && !input.is_empty() && self.tallying();
            if tallied {
                self.tallies(l, input);
            }
            if spacing == 0 && !input.is_empty() && self.counted_at_send(l) {
                // Time-stepped: integrated now, each slot's batch of the spikes that reach
                // it counted (see `integrate_sent`).
                self.integrate_sent(l, input);
                for s in 0..eng.prog[l].slots.len() {
                    let k = self.tally[s];
                    if k.packets == 0 {
                        continue;
                    }
                    self.q.push(
                        start,
                        Phase::Deliver,
                        Ev::Batch {
                            layer: l,
                            slot: s,
                            events: Vec::new(),
                            groups: Vec::new(),
                            tally: Some(k),
                        },
                    );
                    self.ls[l].pending += 1;
                }
                continue;
            }
            for s in 0..eng.prog[l].slots.len() {
                if spacing > 0 {
                    // One packet per event: a pixel's count becomes that many events.
                    let unit = self.counts_as_events();
                    let mut t = start;
                    for &(idx, val) in input {
                        let (n, v) = if unit { (val.max(0), 1) } else { (1, val) };
                        for _ in 0..n {
                            let mut events = self.pool.pop().unwrap_or_default();
                            events.push((idx, v));
                            self.q.push(
                                t,
                                Phase::Deliver,
                                Ev::Batch {
                                    layer: l,
                                    slot: s,
                                    events,
                                    groups: Vec::new(),
                                    tally: None,
                                },
                            );
                            self.ls[l].pending += 1;
                            t += spacing;
                        }
                    }
                } else if tallied {
                    let events = if s == 0 {
                        let mut events = self.pool.pop().unwrap_or_default();
                        events.extend_from_slice(input);
                        events
                    } else {
                        Vec::new()
                    };
                    self.q.push(
                        start,
                        Phase::Deliver,
                        Ev::Batch {
                            layer: l,
                            slot: s,
                            events,
                            groups: Vec::new(),
                            tally: Some(self.tally[s]),
                        },
                    );
                    self.ls[l].pending += 1;
                } else if !input.is_empty() {
                    // Batches go back to the pool once served: take them from it too.
                    let mut events = self.pool.pop().unwrap_or_default();
                    let fan = &eng.fans[l];
                    if eng.targeted && !matches!(fan, Fan::All) {
                        // The host sends each input spike to the cores it reaches.
                        events.extend(input.iter().filter(|e| {
                            fan.slots(e.0 as usize)
                                .is_some_and(|hs| hs.contains(&(s as u32)))
                        }));
                        if events.is_empty() {
                            self.pool.push(events);
                            continue;
                        }
                    } else {
                        events.extend_from_slice(input);
                    }
                    self.q.push(
                        start,
                        Phase::Deliver,
                        Ev::Batch {
                            layer: l,
                            slot: s,
                            events,
                            groups: Vec::new(),
                            tally: None,
                        },
                    );
                    self.ls[l].pending += 1;
                }
            }
            if eng.mode == Mode::Dataflow {
                self.source_done(l, start);
            }
        }
    }

    fn drain(&mut self) {
        while let Some((t, _, ev)) = self.q.pop() {
            match ev {
                Ev::Batch {
                    layer,
                    slot,
                    mut events,
                    mut groups,
                    tally,
                } => {
                    if self.eng.mode == Mode::Chip {
                        self.serve_chip(t, layer, slot, &events, &groups);
                    } else {
                        self.serve_acc(t, layer, slot, &events, tally);
                    }
                    // A tallied batch's other slots carry no vector.
                    if events.capacity() > 0 {
                        events.clear();
                        self.pool.push(events);
                    }
                    if groups.capacity() > 0 {
                        groups.clear();
                        self.gpool.push(groups);
                    }
                }
                Ev::Fire { layer } => self.fire(t, layer),
                Ev::Leak { layer } => self.leak(t, layer),
            }
        }
    }

    /// Charges `packets` messages from slot `s` of layer `l`, leaving at `depart`, to the
    /// mesh along `path` and to the slot's counters; returns their arrival.
    #[inline]
    fn route(&mut self, l: usize, s: usize, path: &Path, depart: Ps, packets: u64) -> Ps {
        let r = self.mesh.send_path(path, depart, packets);
        self.charge(l, s, r, packets)
    }

    /// Charges a route `r` of `packets` messages from slot `s` of layer `l` to the slot's
    /// counters; returns their arrival.
    #[inline]
    fn charge(&mut self, l: usize, s: usize, r: Route, packets: u64) -> Ps {
        let sc = &mut self.ls[l].slot_counts[s];
        sc.messages_out += packets;
        sc.hops_ew += r.hops_ew;
        sc.hops_ns += r.hops_ns;
        r.arrival
    }

    /// Sends `events` (standing for `packets` messages) from slot `s` of layer `l`, leaving
    /// at `depart`, to every core of every consumer layer. The last destination gets the
    /// vector itself, the others copies.
    fn send(&mut self, l: usize, s: usize, depart: Ps, events: Vec<Msg>, packets: u64) {
        let eng = self.eng;
        if eng.targeted {
            self.send_targeted(l, s, depart, events);
            return;
        }
        // Akida multicasts a layer's output: BrainChip's patents (US 11,227,210;
        // US 11,704,549) give each NP an inbound filter that keeps what its neurons need
        // from what it receives, so a source NP's burst travels its XY routes as a tree
        // and a link shared by several destinations' routes carries it once.
        let multicast = !eng.akida_cost.is_empty();
        let mut seen: Vec<(u32, Ps)> = Vec::new();
        let dests = &eng.dests[l][s];
        // Tallied: each consumer layer's batches are counted at its first slot (dests hold
        // a layer's slots in order), and only that slot, which does the arithmetic, gets
        // the events; the last such destination gets the vector itself.
        let tallied = self.tallying();
        let last = if tallied {
            dests.iter().rposition(|d| d.slot == 0)
        } else {
            dests.len().checked_sub(1)
        };
        let mut events = Some(events);
        for (k, d) in dests.iter().enumerate() {
            let r = if multicast {
                self.mesh.send_tree(&d.path, depart, packets, &mut seen)
            } else {
                self.mesh.send_path(&d.path, depart, packets)
            };
            let arrival = self.charge(l, s, r, packets);
            let mut tally = None;
            if tallied {
                if d.slot == 0 {
                    let ev = events.as_deref().unwrap_or_default();
                    self.tallies(d.layer, ev);
                }
                tally = self.tally.get(d.slot).copied();
            }
            let batch = match &events {
                _ if tally.is_some() && d.slot != 0 => Vec::new(),
                Some(_) if Some(k) == last => events.take().unwrap_or_default(),
                Some(ev) => {
                    let mut b = self.pool.pop().unwrap_or_default();
                    b.extend_from_slice(ev);
                    b
                }
                None => Vec::new(),
            };
            self.q.push(
                arrival,
                Phase::Deliver,
                Ev::Batch {
                    layer: d.layer,
                    slot: d.slot,
                    events: batch,
                    groups: Vec::new(),
                    tally,
                },
            );
            if eng.mode == Mode::Dataflow {
                self.ls[d.layer].pending += 1;
            }
        }
        if let Some(mut ev) = events {
            ev.clear();
            self.pool.push(ev);
        }
    }

    /// [`Self::send`] where each spike goes once to each destination core it reaches
    /// (the engine's [`Fan`] tables), in consumer then slot order.
    fn send_targeted(&mut self, l: usize, s: usize, depart: Ps, events: Vec<Msg>) {
        let eng = self.eng;
        let mut base = 0;
        let mut buckets = std::mem::take(&mut self.buckets);
        for &h in &eng.hw.layers[l].outputs {
            let nh = eng.prog[h].slots.len();
            if self.counted_at_send(h) {
                // Integrated now; each slot's batch carries its counts only.
                self.integrate_sent(h, &events);
                for hs in 0..nh {
                    let k = self.tally[hs];
                    if k.packets == 0 {
                        continue;
                    }
                    let path = &eng.dests[l][s][base + hs].path;
                    let arrival = self.route(l, s, path, depart, k.packets);
                    self.q.push(
                        arrival,
                        Phase::Deliver,
                        Ev::Batch {
                            layer: h,
                            slot: hs,
                            events: Vec::new(),
                            groups: Vec::new(),
                            tally: Some(k),
                        },
                    );
                }
                base += nh;
                continue;
            }
            buckets.resize_with(buckets.len().max(nh), Vec::new);
            match &eng.fans[h] {
                Fan::All => {
                    for b in &mut buckets[..nh] {
                        b.extend_from_slice(&events);
                    }
                }
                Fan::Some { off, slots } => {
                    // The table read once per event, outside the pushes (which the
                    // compiler cannot tell apart from the engine's tables).
                    let bk = &mut buckets[..nh];
                    for &(idx, v) in &events {
                        let i = idx as usize;
                        for &k in &slots[off[i] as usize..off[i + 1] as usize] {
                            bk[k as usize].push((idx, v));
                        }
                    }
                }
            }
            for (hs, b) in buckets.iter_mut().enumerate().take(nh) {
                if b.is_empty() {
                    continue;
                }
                let mut batch = self.pool.pop().unwrap_or_default();
                std::mem::swap(&mut batch, b);
                let path = &eng.dests[l][s][base + hs].path;
                let arrival = self.route(l, s, path, depart, batch.len() as u64);
                self.q.push(
                    arrival,
                    Phase::Deliver,
                    Ev::Batch {
                        layer: h,
                        slot: hs,
                        events: batch,
                        groups: Vec::new(),
                        tally: None,
                    },
                );
            }
            base += nh;
        }
        self.buckets = buckets;
        let mut events = events;
        events.clear();
        self.pool.push(events);
    }

    /// A layer updates its neurons (sinabs rule, Akida, Loihi step).
    fn fire(&mut self, t: Ps, l: usize) {
        let eng = self.eng;
        let hw = &eng.hw.layers[l];
        let p = &eng.prog[l];
        let nslots = p.slots.len();
        let mut out = std::mem::take(&mut self.out);
        out.clear();
        let mut slot_spikes = vec![0u64; nslots];
        let ticks = self.leak_ticks.get(l).copied().flatten();
        let mut slot_active = vec![0u64; nslots];
        let st = &mut self.ls[l];
        // The neuron update is the mode's own; what leaves the cores is shared.
        match hw.neuron {
            HwNeuron::If(params) => {
                dataflow::if_pass(hw, p, params, ticks, st, &mut out, &mut slot_spikes)
            }
            HwNeuron::Lif(params) => {
                let b = &p.lif_bias;
                stepped::lif_pass(
                    p,
                    params,
                    b,
                    st,
                    &mut out,
                    &mut slot_spikes,
                    &mut slot_active,
                )
            }
            HwNeuron::Akida(_) | HwNeuron::None => {
                dataflow::akida_pass(hw, p, st, &mut out, &mut slot_spikes)
            }
        }
        let tm = eng.tm;
        let fan: u64 = hw
            .outputs
            .iter()
            .map(|&h| eng.prog[h].slots.len() as u64)
            .sum();
        let targeted = eng.targeted;
        let counts = self.counts_as_events();
        // Each slot's events, in `out`'s order, in one pass over it. From the pool: a batch
        // is returned to it once served, so fresh vectors here would grow it every send.
        let mut per: Vec<Vec<Msg>> = (0..nslots)
            .map(|_| self.pool.pop().unwrap_or_default())
            .collect();
        if let [only] = per.as_mut_slice() {
            only.extend(out.iter().map(|e| (e.0, e.1)));
        } else {
            for e in &out {
                per[e.2 as usize].push((e.0, e.1));
            }
        }
        for (s, (&slot, &nspk)) in p.slots.iter().zip(&slot_spikes).enumerate() {
            let mine = std::mem::take(&mut per[s]);
            let packets = if counts {
                mine.iter().map(|e| e.1.max(0) as u64).sum()
            } else {
                mine.len() as u64
            };
            let n = slot.neurons() as u64;
            let msgs = if targeted {
                hw.outputs
                    .iter()
                    .map(|&h| eng.fans[h].messages(&mine, eng.prog[h].slots.len()))
                    .sum()
            } else {
                packets * fan
            };
            // A hard-coded LIF core updates all its neurons at once.
            let updates = if eng.parallel_update[l] { n.min(1) } else { n };
            // Sinabs rule with leak: each slow-clock tick is a pass over the slot's
            // neurons, timed and priced as the chip rule's.
            let leak_updates = n * ticks.unwrap_or(0);
            let service =
                updates * tm.neuron + leak_updates * tm.leak + nspk * tm.spike + msgs * tm.msg_out;
            if eng.step_terms.is_some() {
                self.terms[slot.core][0] += service;
            }
            let begin = self.cores[slot.core].serve(t, service);
            let depart = self.cores[slot.core].busy_until;
            self.mark_busy(slot.core, begin, depart);
            let st = &mut self.ls[l];
            st.slot_busy[s] += service;
            st.done = st.done.max(depart);
            let sc = &mut st.slot_counts[s];
            sc.neuron_updates += n + leak_updates;
            sc.leak_updates += leak_updates;
            sc.spikes += nspk;
            sc.neurons_active += slot_active[s];
            if mine.is_empty() {
                self.pool.push(mine);
            } else if !self.recv.is_empty() {
                self.send_as_fired(l, s, begin, mine);
            } else {
                self.send(l, s, depart, mine, packets);
            }
        }
        self.out = out;
        if eng.mode == Mode::Dataflow {
            for &h in &hw.outputs {
                self.source_done(h, t);
            }
        }
    }

    fn finish(self, latency: Ps, barriers: u64, steps: usize) -> (FrameResult, Scratch) {
        let eng = self.eng;
        let busy = self.busy_periods(latency);
        let mut layers = Vec::with_capacity(eng.prog.len());
        let mut cores: Vec<CoreStat> = eng
            .cores
            .iter()
            .map(|&id| CoreStat {
                id,
                layer: usize::MAX,
                counts: Counts::default(),
                // Both timelines' work (time-stepped: receive and send may overlap).
                busy_ps: self.cores[id].busy_ps + self.recv.get(id).map_or(0, |k| k.busy_ps),
                barrier_wait_ps: self.cores[id].barrier_wait_ps,
            })
            .collect();
        for (l, p) in eng.prog.iter().enumerate() {
            let st = &self.ls[l];
            let mut c = Counts::default();
            let mut busy = 0;
            for (s, slot) in p.slots.iter().enumerate() {
                c.add(&st.slot_counts[s]);
                busy += st.slot_busy[s];
                if let Ok(k) = cores.binary_search_by_key(&slot.core, |k| k.id) {
                    cores[k].counts.add(&st.slot_counts[s]);
                    if cores[k].layer == usize::MAX {
                        cores[k].layer = l;
                    }
                }
            }
            let mut ids: Vec<usize> = p.slots.iter().map(|s| s.core).collect();
            ids.dedup();
            layers.push(LayerStat {
                name: eng.hw.layers[l].name.clone(),
                synapse_kind: synapse_kind(eng, p),
                cores: ids,
                counts: c,
                busy_ps: busy,
                done_ps: st.done,
            });
        }
        for k in &mut cores {
            k.counts.barrier_waits = self.cores[k.id].counts.barrier_waits;
        }
        let links = self
            .mesh
            .used_links()
            .into_iter()
            .map(|(node, dir, counts)| LinkStat { node, dir, counts })
            .collect();
        let output = eng
            .hw
            .outputs
            .first()
            .map(|&o| self.ls[o].out_sum.clone())
            .unwrap_or_default();
        let traces = if self.traces {
            eng.prog
                .iter()
                .zip(&self.ls)
                .map(|(p, st)| {
                    let n = p.f * p.p;
                    let corder = |v: &dyn Fn(usize) -> i64| -> Vec<i64> {
                        (0..n).map(|i| v((i % p.p) * p.f + i / p.p)).collect()
                    };
                    let spikes = if st.spikes.is_empty() {
                        Vec::new()
                    } else {
                        corder(&|q| st.spikes[q] as i64)
                            .into_iter()
                            .map(|x| x as u64)
                            .collect()
                    };
                    let state = if !st.pot.is_empty() {
                        corder(&|q| st.pot[q])
                    } else if !st.v16.is_empty() {
                        corder(&|q| st.v16[q] as i64)
                    } else {
                        corder(&|q| st.v[q] as i64)
                    };
                    let current = if st.u.is_empty() {
                        Vec::new()
                    } else {
                        corder(&|q| st.u[q] as i64)
                    };
                    LayerTrace {
                        spikes,
                        state,
                        current,
                        output: st.out_sum.clone(),
                    }
                })
                .collect()
        } else {
            Vec::new()
        };
        let result = FrameResult {
            stats: FrameStats {
                latency_ps: latency,
                steps,
                barriers,
                input_events: self.input_events,
                cores,
                layers,
                links,
                output,
                warnings: Vec::new(),
                queue_delay_ps: self.queue_delay,
                steps_bound_by: self.bounds.clone(),
                period_ps: (eng.opts.frame_us * 1e6) as Ps * self.windows,
            },
            traces,
            step_traces: self.rec.into_iter().map(|r| r.map(|r| r.trace)).collect(),
            busy,
        };
        let scratch = Scratch {
            q: self.q,
            cores: self.cores,
            mesh: Some(self.mesh),
            ls: self.ls,
            spk: self.spk,
            out: self.out,
            pool: self.pool,
            gpool: self.gpool,
            pend: self.pend,
            tg: self.tg,
            room: self.room,
            buckets: self.buckets,
        };
        (result, scratch)
    }
}
