//! The event-driven engine: integer time (ps), a deterministic event queue, cores as
//! servers with busy-until clocks, and a mesh with XY routing and link contention.
//!
//! # Modes (from the chip file's `timing.mode` and the chip family)
//!
//! - **Asynchronous, chip rule** (DynapCNN / Speck, [`DynapRule::Chip`]): every input event
//!   is served by its core on arrival: `message_in + synops x synop` (plus `spike` and
//!   `message_out` per output spike); each target neuron fires at most once per event and
//!   keeps the surplus. Output spikes leave when the event's service ends.
//! - **Asynchronous, sinabs rule** ([`DynapRule::Sinabs`]) and **layer sequential** (Akida):
//!   a layer integrates all the events of a time step, then fires once (sinabs multi-spike,
//!   or Akida pooling + activation) when every source layer has fired and every packet sent
//!   to it has been served. Layers are pipelined by data flow, not by a clock.
//! - **Time stepped** (Loihi): at each step start every core updates all its neurons (using
//!   what arrived during the previous step: one step of delay per Dense), spikes travel and
//!   are integrated; when every core is idle, a barrier of `barrier_interp_ns(tiles)` ends
//!   the step.
//!
//! Input events are injected at the cores of the layers that read the network input, with no
//! mesh hops (the sensor or host port sits at those cores). Messages to a layer split over
//! several cores are multicast to each of them; each core is charged for its own neurons.
//!
//! Latency is from the first input event to the end of the last work (time stepped: the end
//! of the last barrier). Counters are integers; [`crate::report`] turns them into energy.
//!
//! # Arithmetic vs placement
//!
//! The neuron arithmetic does not depend on the layout: of the cores an event is delivered
//! to, the first (in slot order) applies it to whole output rows of the layer, while every
//! core counts (and is charged for) the synaptic operations on its own neurons; a linear
//! layer's other cores count without walking the events. So a layer split over many cores
//! costs the host about what one core does. Layers split over cores therefore give the same potentials
//! and spikes as one core, which the tests check against [`crate::dense`].
//!
//! # Speed (criterion, `cargo bench --bench engine -- --warm-up-time 1 --measurement-time 3`)
//!
//! Measured on the shared 2-core development machine with other builds running, so
//! wall-clock figures vary between runs: the range over the final runs is given.
//!
//! | case | work | time | synaptic events/s |
//! |---|---|---|---|
//! | DynapCNN ball frame (108 px), speck2f, chip rule, full timing | 17,252 synops, 425 spikes, 4 cores | 38-48 us | 360-460 M |
//! | Loihi 2 ball, 20 steps | 2.03 M synops, 17,851 spikes, 399 k neuron updates, 5 cores | 1.2-1.5 ms | 1.4-1.7 G |
//! | synthetic 950 k synapses (1024-512-512-256-128 LIF), 100 steps | 47.4 M synops | 7.2-9.4 ms | 5.0-6.6 G |
//!
//! A run simulates on one host thread (rayon only spreads independent frames), so these are
//! per-host-core rates. What makes them: a conv event walks one contiguous run of neurons per
//! reached output row (kernels regrouped by `kx mod stride`, receptive fields tabulated per
//! input position), the row kernels are written so that the baseline x86-64 target vectorises
//! them, and a run's buffers are reused by the next run of the same engine. The synthetic case
//! is bound by vector adds of weight rows, the Loihi case largely by the per-neuron LIF step
//! (64-bit arithmetic that SSE2 does not vectorise). Peak
//! memory of a Loihi 2 ball test run (engine and dense reference together): 27 MB.

use serde::Serialize;

use crate::chip::{ChipSpec, TimingMode};
use crate::model::{Network, Tiling};
use crate::neuron::{hardware_groups, Arith, HwNet, HwNeuron, NeuronError};
use crate::report::{FrameStats, RunReport};

mod akida_cost;
pub mod core;
mod fan;
pub mod mesh;
mod program;
pub mod queue;
mod sim;
mod stream;

pub use queue::{Phase, Ps, Queue};
pub use sim::Carry;
pub use stream::RunStream;

pub use crate::io::{Frame, FrameError, LayerTrace, StepTrace, MAX_INPUT_COUNT};

/// Why a run could not happen. All variants are fatal for the run.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// The network cannot be computed with the chip's arithmetic.
    #[error(transparent)]
    Neuron(#[from] NeuronError),
    /// The layout does not fit the network or the chip.
    #[error("layout: {0}")]
    Layout(String),
    /// An input frame does not fit the network.
    #[error("input: {0}")]
    Input(String),
    /// An input frame's values do not fill its shape.
    #[error("input: {0}")]
    Frame(#[from] FrameError),
    /// The chip's timing mode does not go with its family's arithmetic.
    #[error("chip `{chip}`: {reason}")]
    Mode {
        /// Chip name.
        chip: String,
        /// What does not fit.
        reason: String,
    },
}

/// Where one hardware layer runs.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct GroupLayout {
    /// Model layer indices, the weight layer first (as [`hardware_groups`] folds them).
    pub layers: Vec<usize>,
    /// Core ids (DynapCNN cores, Akida NPs, Loihi neuro cores).
    pub cores: Vec<usize>,
    /// Loihi: output neuron `i` (C order) lives on `cores[i / neurons_per_core]`. Akida splits
    /// output channels evenly over `cores`; DynapCNN uses `cores[0]`.
    pub neurons_per_core: usize,
    /// Loihi convolutions cut into spatial tiles: tile `k` (see [`Tiling`]) lives on
    /// `cores[k]`, and `neurons_per_core` is not read.
    pub tile: Option<Tiling>,
}

/// Where every hardware layer runs: the engine's view of a placement.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Layout {
    /// One entry per hardware layer, in order.
    pub groups: Vec<GroupLayout>,
}

impl Layout {
    /// One core per hardware layer, cores 0, 1, 2, ...
    pub fn trivial(net: &Network) -> Result<Layout, EngineError> {
        let groups = hardware_groups(net)?
            .into_iter()
            .enumerate()
            .map(|(g, layers)| GroupLayout {
                layers,
                cores: vec![g],
                neurons_per_core: usize::MAX,
                tile: None,
            })
            .collect();
        Ok(Layout { groups })
    }

    /// Consecutive cores from 0; a Loihi layer takes as many cores as its neurons need at
    /// the chip's `neurons_per_core`, every other layer one core.
    pub fn sequential(chip: &ChipSpec, net: &Network) -> Result<Layout, EngineError> {
        let npc = match &chip.family {
            crate::chip::Family::Loihi(l) => l.neurons_per_core.max(1),
            _ => usize::MAX,
        };
        let mut next = 0;
        let mut groups = Vec::new();
        for layers in hardware_groups(net)? {
            let n = net.layers[layers[0]].out_shape.len();
            let k = if npc == usize::MAX {
                1
            } else {
                n.div_ceil(npc)
            };
            groups.push(GroupLayout {
                layers,
                cores: (next..next + k).collect(),
                neurons_per_core: npc,
                tile: None,
            });
            next += k;
        }
        Ok(Layout { groups })
    }
}

/// Which IF rule DynapCNN layers follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DynapRule {
    /// The chip: at most one spike per neuron per input event, surplus kept.
    Chip,
    /// sinabs's training-time rule: `floor(v / thr)` spikes per time step.
    Sinabs,
}

/// Which DynapCNN / Speck layers leak: on each slow-clock tick their bias is added to all
/// their neurons (the chip's `leak_enable`, per layer).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Leak {
    /// No layer leaks: biases are not applied by the chip rule (the chip's default).
    #[default]
    Off,
    /// Every layer with a bias leaks.
    All,
    /// The named hardware layers (their weight layers' names) leak.
    Layers(Vec<String>),
}

/// How the neuron states start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InitState {
    /// At rest (0), as a host that writes zero initial values.
    #[default]
    Zero,
    /// Uniform in `[min_v, threshold)` per neuron, drawn from the run seed (sinabs #148:
    /// what a chip holds when nobody writes its states).
    Random,
}

/// Run settings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunOptions {
    /// Time steps per inference (each frame is presented at every step). Akida runs 1.
    pub steps: usize,
    /// Recorded in the report (the engine itself draws no random numbers).
    pub seed: u64,
    /// DynapCNN IF rule.
    pub dynapcnn_rule: DynapRule,
    /// Real time one frame stands for, us: the window of the offered synop rate and, with
    /// `spread_inputs`, the span the frame's events are spread over.
    pub frame_us: f64,
    /// Present a frame's events evenly over `frame_us` (a sensor stream) instead of all at
    /// once (a burst).
    pub spread_inputs: bool,
    /// DynapCNN / Speck: run the frames as one stream through the same neuron states (and
    /// core queues), as the chip does, instead of independent inferences from rest. Frames
    /// are then simulated one after another.
    pub carry_state: bool,
    /// How the states start (the first frame's, or every frame's without `carry_state`).
    pub init_state: InitState,
    /// DynapCNN chip rule: the layers whose bias leaks on the slow clock.
    pub leak: Leak,
    /// DynapCNN: slow-clock frequency, Hz (default: the chip file's).
    pub slow_clock_hz: Option<f64>,
    /// DynapCNN chip rule: input congestion balancer on every layer (default: the chip
    /// file's).
    pub congestion_balancer: Option<bool>,
    /// DynapCNN chip rule: output decimator, 1 of `2^k` spikes passed (default: the chip
    /// file's).
    pub decimate: Option<u32>,
    /// Akida: time every inference spends reprogramming NPs between the hardware passes
    /// of a multi-pass sequence (`resources.passes[].reload_clocks`), added to its latency.
    pub pass_reload_ps: u64,
    /// Record each core's busy periods during the run's first inference
    /// (`inferences[0].core_busy`, the `plot run` timeline). Off: nothing is recorded.
    pub busy_timeline: bool,
    /// DynapCNN / Speck: where the input events come from. With the DVS, a pooling of the
    /// network input runs on the DVS layer (see [`crate::neuron::DvsPool`]); from the host
    /// such a network is refused.
    pub input_source: crate::map::InputSource,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            steps: 1,
            seed: 0,
            dynapcnn_rule: DynapRule::Chip,
            frame_us: 1000.0,
            spread_inputs: false,
            carry_state: false,
            init_state: InitState::Zero,
            leak: Leak::Off,
            slow_clock_hz: None,
            congestion_balancer: None,
            decimate: None,
            pass_reload_ps: 0,
            busy_timeline: false,
            input_source: crate::map::InputSource::Host,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Mode {
    Chip,
    Dataflow,
    Stepped,
}

/// The `max_terms` step model's constants (see [`crate::chip::StepModel::MaxTerms`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct StepTerms {
    /// One synapse-memory word read, ps.
    pub mem_read: Ps,
    /// Bits of one stored weight.
    pub weight_bits: u64,
    /// Bits of one synapse-memory word.
    pub word_bits: u64,
}

impl StepTerms {
    /// Words `bits` bits take, rounded up (a shift for the usual power-of-two word: this
    /// runs once per delivered event).
    #[inline]
    pub fn words(&self, bits: u64) -> u64 {
        if self.word_bits.is_power_of_two() {
            (bits + self.word_bits - 1) >> self.word_bits.trailing_zeros()
        } else {
            bits.div_ceil(self.word_bits)
        }
    }
}

/// What bound a time step under the `max_terms` model, in the order ties are broken.
pub const STEP_TERMS: [&str; 4] = ["dendrite", "synaptic_ops", "synaptic_memory", "link"];

/// Timing constants in ps.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tm {
    pub synop: Ps,
    pub neuron: Ps,
    pub spike: Ps,
    pub msg_in: Ps,
    pub msg_out: Ps,
    pub barrier: Ps,
    /// DynapCNN: one neuron's share of a leak tick.
    pub leak: Ps,
}

fn ps(ns: f64) -> Ps {
    (ns * 1000.0).round().max(0.0) as Ps
}

/// What one inference produced: its counts and, on request, per-layer traces.
#[derive(Debug, Clone)]
pub struct FrameResult {
    /// Counters and timing.
    pub stats: FrameStats,
    /// Per hardware layer spikes / state (empty unless asked for).
    pub traces: Vec<LayerTrace>,
    /// Per hardware layer, its state after every step where asked for (None elsewhere;
    /// empty when no layer was traced).
    pub step_traces: Vec<Option<StepTrace>>,
    /// Per core of the layout, when it worked (empty unless recorded: the first inference
    /// of a run with [`RunOptions::busy_timeline`]).
    pub busy: Vec<CoreBusy>,
}

/// When one core worked during one inference.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CoreBusy {
    /// Core id.
    pub core: usize,
    /// Busy periods `[begin, end)`, ps from the inference's start: sorted, disjoint, within
    /// its latency. A stream's first period may be earlier frames' work still queued.
    pub periods: Vec<(Ps, Ps)>,
}

/// What one inference reads.
#[derive(Debug, Clone, Copy)]
pub enum Stimulus<'a> {
    /// The same frame at every one of the engine's steps (a static image, or one 1 ms
    /// window presented for several steps).
    Repeat(&'a Frame),
    /// Frame `t` at step `t`: as many steps as frames (a recording's consecutive windows,
    /// or a Lava / sinabs input sequence).
    Steps(&'a [Frame]),
}

impl Stimulus<'_> {
    fn frames(&self) -> &[Frame] {
        match self {
            Stimulus::Repeat(f) => std::slice::from_ref(*f),
            Stimulus::Steps(fs) => fs,
        }
    }
}

/// A network compiled for a chip and a layout, ready to run frames.
#[derive(Debug, Clone)]
pub struct Engine {
    chip: ChipSpec,
    hw: HwNet,
    prog: Vec<program::PLayer>,
    mode: Mode,
    mode_name: &'static str,
    steps: usize,
    opts: RunOptions,
    tm: Tm,
    mesh: mesh::MeshModel,
    /// Per hardware layer, per slot: where its spikes go, with the mesh route.
    dests: Vec<Vec<Vec<Dest>>>,
    /// Time stepped (Loihi): a spike goes only to the destination cores it reaches, and
    /// each core of a split layer is charged for its own neurons.
    targeted: bool,
    /// Per hardware layer: which of its slots each input reaches.
    fans: Vec<fan::Fan>,
    /// Per hardware layer: the neurons and synapse-memory words each input reaches on
    /// each slot (`None`: worked out per event).
    reach: Vec<Option<fan::Reach>>,
    /// The `max_terms` step model, when the chip times steps that way.
    step_terms: Option<StepTerms>,
    /// Per hardware layer: its core updates all its neurons at once (hard-coded LIF on a
    /// chip with `lif_update = "parallel"`), so an update costs one neuron time.
    parallel_update: Vec<bool>,
    /// Chip rule: whether a slot's output for a whole batch may be queued as one batch per
    /// destination (see [`coalescible`]).
    coalesce: bool,
    /// Layer-by-layer dataflow: count each batch once for all the slots of its consumer
    /// layer as it is sent (`Sim::tallies`) instead of once per slot as served. Always on;
    /// the tests switch it off to check the two give the same report.
    tally: bool,
    cores: Vec<usize>,
    model_seed: Option<u64>,
    /// How the network's output is read (x / y or class).
    readout: crate::model::Readout,
    warnings: Vec<String>,
    scratch: ScratchPool,
    /// The chip's overload and leak behaviour (DynapCNN chip rule).
    chip_rule: ChipRule,
    /// Akida: per hardware layer, per slot, what one input event costs the NP in NP
    /// clocks (empty on other chips, whose cores pay `tm.synop` per synaptic operation).
    akida_cost: Vec<Vec<akida_cost::EventCost>>,
    /// Akida: one NP clock, ps.
    np_clock: Ps,
}

/// What the DynapCNN chip rule does besides integrating events: the slow-clock leak, the
/// input congestion balancer and the output decimator (the sinabs rule shares the leak).
#[derive(Debug, Clone, Default)]
pub(crate) struct ChipRule {
    /// Slow-clock period, ps (0: no leak anywhere).
    pub tick: Ps,
    /// Per hardware layer: its bias for every neuron (channel-last, plus [`ROW_SLACK`]
    /// slack) when the layer leaks; empty otherwise.
    ///
    /// [`ROW_SLACK`]: crate::neuron::dynapcnn::ROW_SLACK
    pub leak_w: Vec<Vec<i16>>,
    /// Drop input events that arrive while the core is busy.
    pub balancer: bool,
    /// Pass 1 of `2^decimate` output spikes.
    pub decimate: u32,
}

impl ChipRule {
    fn new(
        chip: &ChipSpec,
        hw: &HwNet,
        opts: &RunOptions,
        warnings: &mut Vec<String>,
    ) -> Result<ChipRule, EngineError> {
        let crate::chip::Family::Dynapcnn(d) = &chip.family else {
            return Ok(ChipRule::default());
        };
        let hz = opts.slow_clock_hz.unwrap_or(d.slow_clock_hz);
        if !(hz.is_finite() && hz > 0.0) {
            return Err(EngineError::Input(format!(
                "slow clock of {hz} Hz: it must be positive"
            )));
        }
        let names: Vec<&str> = hw.layers.iter().map(|l| l.name.as_str()).collect();
        if let Leak::Layers(want) = &opts.leak {
            if let Some(bad) = want.iter().find(|w| !names.contains(&w.as_str())) {
                return Err(EngineError::Input(format!(
                    "leak: no hardware layer `{bad}` (layers: {})",
                    names.join(", ")
                )));
            }
        }
        let mut leak_w = Vec::with_capacity(hw.layers.len());
        for l in &hw.layers {
            let on = match &opts.leak {
                Leak::Off => false,
                Leak::All => true,
                Leak::Layers(v) => v.contains(&l.name),
            };
            let has_bias = l.bias.iter().any(|&b| b != 0);
            if !on || !has_bias {
                if on && matches!(opts.leak, Leak::Layers(_)) {
                    warnings.push(format!(
                        "layer `{}`: leak enabled but the layer has no bias: nothing leaks",
                        l.name
                    ));
                }
                leak_w.push(Vec::new());
                continue;
            }
            let f = l.out_shape.c;
            let n = l.neurons();
            let mut w = Vec::with_capacity(n + crate::neuron::dynapcnn::ROW_SLACK);
            for q in 0..n {
                let b = l.bias[q % f];
                w.push(i16::try_from(b).map_err(|_| {
                    EngineError::Layout(format!(
                        "hardware layer `{}`: bias {b} does not fit the 16-bit state",
                        l.name
                    ))
                })?);
            }
            w.extend([0; crate::neuron::dynapcnn::ROW_SLACK]);
            leak_w.push(w);
        }
        let leaks = leak_w.iter().any(|w| !w.is_empty());
        Ok(ChipRule {
            tick: if leaks { ps(1e9 / hz) } else { 0 },
            leak_w,
            balancer: opts
                .congestion_balancer
                .unwrap_or(d.input_congestion_balancer),
            decimate: opts.decimate.unwrap_or(d.output_decimator_interval).min(16),
        })
    }
}

/// One destination of a slot's spikes: slot `slot` of hardware layer `layer`, reached over
/// `path` (worked out once, not per packet burst).
#[derive(Debug, Clone)]
struct Dest {
    layer: usize,
    slot: usize,
    path: mesh::Path,
}

/// Whether chip-rule output may travel coalesced: a slot's packets from one served batch go
/// to each destination as one queued batch that lists each event's arrival, instead of one
/// queued batch per event.
///
/// The destination starts each event no earlier than its arrival, so its own results are
/// the same either way; what coalescing changes is when, in simulation order, a core
/// serves its input relative to other cores. That is invisible exactly when every slot
/// has one source (the frame for input layers) and a core of its own, and no mesh link
/// carries packets from two source slots: then no core's input interleaves with another
/// stream, and each link sees one sender's packets in that sender's order.
fn coalescible(hw: &HwNet, prog: &[program::PLayer], dests: &[Vec<Vec<Dest>>]) -> bool {
    let mut sources: Vec<Vec<usize>> = prog.iter().map(|p| vec![0; p.slots.len()]).collect();
    for (l, h) in hw.layers.iter().enumerate() {
        if h.inputs.is_empty() {
            sources[l].iter_mut().for_each(|n| *n += 1);
        }
    }
    let mut core_slots = std::collections::HashMap::new();
    let mut link_sender = std::collections::HashMap::new();
    for (l, p) in prog.iter().enumerate() {
        for (s, slot) in p.slots.iter().enumerate() {
            *core_slots.entry(slot.core).or_insert(0) += 1;
            for d in &dests[l][s] {
                sources[d.layer][d.slot] += 1;
                for link in d.path.links() {
                    if *link_sender.entry(link).or_insert((l, s)) != (l, s) {
                        return false;
                    }
                }
            }
        }
    }
    core_slots.values().all(|&n| n == 1) && sources.iter().flatten().all(|&n| n == 1)
}

/// Run buffers kept between [`Engine::simulate`] calls: one per run in flight (a run takes one
/// and gives it back), so parallel runs never share one. Buffers are reset before use: results
/// do not depend on which run had them before.
#[derive(Default)]
struct ScratchPool(std::sync::Mutex<Vec<sim::Scratch>>);

impl ScratchPool {
    fn take(&self) -> sim::Scratch {
        self.lock().pop().unwrap_or_default()
    }

    fn give(&self, s: sim::Scratch) {
        self.lock().push(s);
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Vec<sim::Scratch>> {
        // A run that panicked left nothing half-written in the pool: carry on.
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// A clone starts with no buffers of its own.
impl Clone for ScratchPool {
    fn clone(&self) -> Self {
        ScratchPool::default()
    }
}

impl std::fmt::Debug for ScratchPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ScratchPool")
    }
}

impl Engine {
    /// Folds, quantises and lays out `net` for `chip`.
    pub fn new(
        chip: &ChipSpec,
        net: &Network,
        layout: &Layout,
        opts: &RunOptions,
    ) -> Result<Engine, EngineError> {
        let hw = HwNet::build_for(chip, net, opts.input_source)?;
        let mode_err = |reason: &str| EngineError::Mode {
            chip: chip.name.clone(),
            reason: reason.to_string(),
        };
        let (mode, mode_name) = match (chip.timing.mode, hw.arith) {
            (TimingMode::TimeStepped, Arith::Loihi) => (Mode::Stepped, "time_stepped"),
            (_, Arith::Loihi) => {
                return Err(mode_err("Loihi arithmetic needs time_stepped timing"))
            }
            (TimingMode::TimeStepped, _) => {
                return Err(mode_err("time_stepped timing needs Loihi arithmetic"))
            }
            (TimingMode::LayerSequential, _) => (Mode::Dataflow, "layer_sequential"),
            (TimingMode::Asynchronous, Arith::Akida) => (Mode::Dataflow, "asynchronous_layers"),
            (TimingMode::Asynchronous, Arith::Dynapcnn) => match opts.dynapcnn_rule {
                DynapRule::Chip => (Mode::Chip, "asynchronous_chip_rule"),
                DynapRule::Sinabs => (Mode::Dataflow, "asynchronous_sinabs_rule"),
            },
        };
        if layout.groups.len() != hw.layers.len() {
            return Err(EngineError::Layout(format!(
                "{} groups for {} hardware layers",
                layout.groups.len(),
                hw.layers.len()
            )));
        }
        let ncores = chip.core_count();
        let mut prog = Vec::with_capacity(hw.layers.len());
        for (l, g) in hw.layers.iter().zip(&layout.groups) {
            if g.layers != l.layers {
                return Err(EngineError::Layout(format!(
                    "group for `{}` lists layers {:?}, the network folds {:?}",
                    l.name, g.layers, l.layers
                )));
            }
            if let Some(&c) = g.cores.iter().find(|&&c| c >= ncores) {
                return Err(EngineError::Layout(format!(
                    "core {c} of `{}` does not exist ({} has {ncores})",
                    l.name, chip.name
                )));
            }
            prog.push(program::PLayer::new(l, g, hw.arith)?);
        }
        let mut cores: Vec<usize> = prog
            .iter()
            .flat_map(|p| p.slots.iter().map(|s| s.core))
            .collect();
        cores.sort_unstable();
        cores.dedup();
        let mut tiles: Vec<usize> = cores
            .iter()
            .map(|&c| c / chip.mesh.cores_per_node.max(1))
            .collect();
        tiles.dedup();
        let t = &chip.timing;
        // DynapCNN: a core cannot serve synaptic operations faster than its ceiling, so
        // an offered rate above it queues (and, with carried state, the queue reaches into
        // the next frames) instead of only being flagged.
        let synop_ns = match (&chip.family, t.max_synops_per_s_per_core) {
            (crate::chip::Family::Dynapcnn(_), c) if c > 0.0 => t.synop_ns.max(1e9 / c),
            _ => t.synop_ns,
        };
        let tm = Tm {
            synop: ps(synop_ns),
            neuron: ps(t.neuron_update_ns),
            spike: ps(t.spike_ns),
            msg_in: ps(t.message_in_ns),
            msg_out: ps(t.message_out_ns),
            barrier: ps(t.barrier_interp_ns(tiles.len())),
            leak: match &chip.family {
                crate::chip::Family::Dynapcnn(d) => ps(d.leak_update_ns),
                _ => 0,
            },
        };
        let akida_cost = match &chip.family {
            crate::chip::Family::Akida(a) if hw.arith == Arith::Akida => {
                akida_cost::event_costs(a, net, &hw, &prog, net.hrc_input())
            }
            _ => Vec::new(),
        };
        let np_clock = if t.clock_mhz > 0.0 {
            ps(1e3 / t.clock_mhz)
        } else {
            0
        };
        let mut warnings = Vec::new();
        let mut steps = opts.steps.max(1);
        if hw.arith == Arith::Akida && steps != 1 {
            warnings.push(format!(
                "Akida layers are stateless: {steps} steps requested, 1 run"
            ));
            steps = 1;
        }
        let chip_rule = if mode == Mode::Chip {
            let r = ChipRule::new(chip, &hw, opts, &mut warnings)?;
            for (l, w) in hw.layers.iter().zip(&r.leak_w) {
                if w.is_empty() && l.bias.iter().any(|&b| b != 0) {
                    warnings.push(format!(
                        "layer `{}`: bias not applied: its leak is off (the chip adds a bias only as a leak on the slow clock; --leak)",
                        l.name
                    ));
                }
            }
            r
        } else if hw.arith == Arith::Dynapcnn {
            // The sinabs rule: the leak as the chip file and options set it (which layers,
            // the slow clock; `leak::sinabs_ticks`); the balancer and the decimator act on
            // the chip rule's events only.
            ChipRule {
                balancer: false,
                decimate: 0,
                ..ChipRule::new(chip, &hw, opts, &mut warnings)?
            }
        } else {
            ChipRule::default()
        };
        if let Some(l) = hw
            .layers
            .iter()
            // A depthwise layer read only by its pointwise half is one Akida separable
            // layer: its potentials stay inside the CNP.
            .find(|l| {
                matches!(l.neuron, HwNeuron::None)
                    && !l.outputs.is_empty()
                    && !(l.groups > 1 && l.groups == l.in_shape.c && l.outputs.len() == 1)
            })
        {
            warnings.push(format!(
                "layer `{}` has no activation: raw potentials are sent as event values",
                l.name
            ));
        }
        let mesh = mesh::MeshModel::new(&chip.mesh, ps(t.hop_ew_ns), ps(t.hop_ns_ns));
        let dests: Vec<Vec<Vec<Dest>>> = hw
            .layers
            .iter()
            .zip(&prog)
            .map(|(l, p)| {
                p.slots
                    .iter()
                    .map(|from| {
                        l.outputs
                            .iter()
                            .flat_map(|&h| {
                                prog[h]
                                    .slots
                                    .iter()
                                    .enumerate()
                                    .map(move |(hs, to)| (h, hs, to))
                            })
                            .map(|(h, hs, to)| Dest {
                                layer: h,
                                slot: hs,
                                path: mesh.path(from.core, to.core),
                            })
                            .collect()
                    })
                    .collect()
            })
            .collect();
        // The balancer's drops depend on when each event arrives relative to the core's
        // work, and batches coalesced per served batch are served in one go: keep them
        // apart. (Leak ticks switch coalescing off per frame, see `Sim::run`.)
        let coalesce = mode == Mode::Chip && !chip_rule.balancer && coalescible(&hw, &prog, &dests);
        let targeted = mode == Mode::Stepped;
        let (step_terms, lif_parallel) = match &chip.family {
            crate::chip::Family::Loihi(l) => (
                (l.step_model == crate::chip::StepModel::MaxTerms).then(|| StepTerms {
                    mem_read: ps(l.synmem_read_ns),
                    weight_bits: chip.quantization.weight_bits as u64,
                    word_bits: l.synapse_word_bits.max(1),
                }),
                l.lif_update == crate::chip::LifUpdate::Parallel,
            ),
            _ => (None, false),
        };
        let parallel_update = hw
            .layers
            .iter()
            .map(|l| lif_parallel && matches!(l.neuron, HwNeuron::Lif(_)))
            .collect();
        let words = step_terms.map(|st| move |reach: u64| st.words(reach * st.weight_bits));
        let words = words.as_ref().map(|w| w as &dyn Fn(u64) -> u64);
        let reach: Vec<Option<fan::Reach>> = hw
            .layers
            .iter()
            .zip(&prog)
            .map(|(l, p)| fan::Reach::of(p, l.in_shape.len(), l.in_shape.h * l.in_shape.w, words))
            .collect();
        let fans = hw
            .layers
            .iter()
            .zip(&prog)
            .zip(&reach)
            .map(|((l, p), r)| fan::Fan::of(p, l.in_shape.len(), targeted, r.as_ref()))
            .collect();
        Ok(Engine {
            chip: chip.clone(),
            hw,
            prog,
            mode,
            mode_name,
            steps,
            opts: opts.clone(),
            tm,
            mesh,
            dests,
            targeted,
            fans,
            reach,
            step_terms,
            parallel_update,
            coalesce,
            tally: true,
            cores,
            model_seed: net.seed,
            readout: net.readout,
            warnings,
            scratch: ScratchPool::default(),
            chip_rule,
            akida_cost,
            np_clock,
        })
    }

    /// The network as the chip computes it.
    pub fn hw(&self) -> &HwNet {
        &self.hw
    }

    /// The settings the engine was built with.
    pub fn options(&self) -> &RunOptions {
        &self.opts
    }

    /// Time steps each inference runs.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The cores a spike arriving at input `input` (C order over the layer's input map) of
    /// hardware layer `layer` is delivered to: once to each core holding a neuron it has a
    /// synapse to (time stepped), or to every core of the layer (other modes).
    pub fn destination_cores(&self, layer: usize, input: usize) -> Vec<usize> {
        let p = &self.prog[layer];
        match self.fans[layer].slots(input) {
            Some(s) => s.iter().map(|&k| p.slots[k as usize].core).collect(),
            None => p.slots.iter().map(|s| s.core).collect(),
        }
    }

    /// The engine mode's name as reported.
    pub fn mode_name(&self) -> &'static str {
        self.mode_name
    }

    /// Runs one inference (state starts at rest). `traces` also returns every layer's spike
    /// counts and final state, for comparison with [`crate::dense`].
    pub fn simulate(&self, frame: &Frame, traces: bool) -> Result<FrameResult, EngineError> {
        self.simulate_traced(Stimulus::Repeat(frame), traces, &[])
    }

    /// Runs one inference of `stimulus` (state starts at rest). `traces` also returns every
    /// layer's final state; `step_trace[l]` records hardware layer `l`'s spikes, state,
    /// synaptic operations and output after every step (an empty slice records none).
    /// Tracing changes no other figure of the result.
    pub fn simulate_traced(
        &self,
        stimulus: Stimulus<'_>,
        traces: bool,
        step_trace: &[bool],
    ) -> Result<FrameResult, EngineError> {
        self.check_stimulus(stimulus)?;
        let scratch = self.scratch.take();
        let (mut result, scratch) = sim::Sim::new(self, traces, step_trace, scratch).run(stimulus);
        self.scratch.give(scratch);
        result.stats.latency_ps += self.opts.pass_reload_ps;
        Ok(result)
    }

    /// Hardware layer indices of `names` (every layer when `names` is None) as a per-layer
    /// mask for [`Engine::simulate_traced`]; an unknown name is an error listing the layers.
    pub fn trace_mask(&self, names: Option<&[String]>) -> Result<Vec<bool>, EngineError> {
        let layers = &self.hw.layers;
        let Some(names) = names else {
            return Ok(vec![true; layers.len()]);
        };
        let mut mask = vec![false; layers.len()];
        for n in names {
            let i = layers.iter().position(|l| &l.name == n).ok_or_else(|| {
                let known: Vec<&str> = layers.iter().map(|l| l.name.as_str()).collect();
                EngineError::Input(format!(
                    "no hardware layer `{n}` to trace (layers: {})",
                    known.join(", ")
                ))
            })?;
            mask[i] = true;
        }
        Ok(mask)
    }

    /// Why `stimulus` cannot run, if it cannot.
    fn check_stimulus(&self, stimulus: Stimulus<'_>) -> Result<(), EngineError> {
        let frames = stimulus.frames();
        if frames.is_empty() {
            return Err(EngineError::Input("no input steps".into()));
        }
        if let Some(f) = frames.iter().find(|f| f.shape != self.hw.input) {
            return Err(EngineError::Input(format!(
                "frame is {}, the network reads {}",
                f.shape, self.hw.input
            )));
        }
        if matches!(stimulus, Stimulus::Steps(_))
            && self.hw.arith == Arith::Akida
            && frames.len() != 1
        {
            return Err(EngineError::Input(format!(
                "{} input steps: Akida layers are stateless and run one step per inference (give the frames as independent inferences)",
                frames.len()
            )));
        }
        Ok(())
    }

    /// Whether frames run as one stream through carried state (DynapCNN and
    /// [`RunOptions::carry_state`]).
    pub fn carries_state(&self) -> bool {
        self.opts.carry_state && self.hw.arith == Arith::Dynapcnn
    }

    /// Runs frame number `index` of a stream, starting from `from` (the state the previous
    /// frame left; `None`: rest, or random states with [`InitState::Random`]), and returns
    /// the state it leaves. The index places the frame in real time (`index x frame_us`:
    /// where the slow-clock ticks fall) and seeds its random initial state. A stream of
    /// per-step inferences, each several windows long, is placed by [`Engine::stream`].
    pub fn simulate_from(
        &self,
        frame: &Frame,
        traces: bool,
        index: u64,
        from: Option<&Carry>,
    ) -> Result<(FrameResult, Carry), EngineError> {
        self.simulate_stream(Stimulus::Repeat(frame), traces, &[], index, from)
    }

    /// [`Self::simulate_from`] for any stimulus, with per-step traces as
    /// [`Self::simulate_traced`] records them. `index` counts frame periods here: the
    /// inference starts at real time `index x frame_us` (a per-step inference of N steps
    /// covers N of them, so the next one of its stream starts N further on).
    pub fn simulate_stream(
        &self,
        stimulus: Stimulus<'_>,
        traces: bool,
        step_trace: &[bool],
        index: u64,
        from: Option<&Carry>,
    ) -> Result<(FrameResult, Carry), EngineError> {
        let origin = index * self.frame_period();
        self.simulate_recorded(stimulus, traces, step_trace, index, origin, from, false)
    }

    /// The real time one frame period (one window, one step of per-step input) stands for.
    fn frame_period(&self) -> Ps {
        (self.opts.frame_us * 1e6) as Ps
    }

    /// The real time `stimulus` stands for: one frame period for a frame repeated over its
    /// steps, one per step for per-step input. The next inference of a stream starts that
    /// much later.
    pub fn span(&self, stimulus: Stimulus<'_>) -> Ps {
        let windows = match stimulus {
            Stimulus::Repeat(_) => 1,
            Stimulus::Steps(fs) => fs.len() as u64,
        };
        self.frame_period() * windows
    }

    /// [`Self::simulate_stream`] for inference `index` (the seed of its random initial
    /// state) starting at real time `origin` ps of the stream, recording every core's busy
    /// periods ([`FrameResult::busy`]) when `busy` is set.
    #[allow(clippy::too_many_arguments)]
    pub fn simulate_recorded(
        &self,
        stimulus: Stimulus<'_>,
        traces: bool,
        step_trace: &[bool],
        index: u64,
        origin: Ps,
        from: Option<&Carry>,
        busy: bool,
    ) -> Result<(FrameResult, Carry), EngineError> {
        self.check_stimulus(stimulus)?;
        let scratch = self.scratch.take();
        let mut sim = sim::Sim::new(self, traces, step_trace, scratch).at(origin);
        if busy {
            sim = sim.record_busy();
        }
        sim = match from {
            Some(c) => sim.resume(c),
            None if self.opts.init_state == InitState::Random => {
                // One stream per frame and seed: the same whatever thread runs it.
                sim.randomise(self.opts.seed ^ index.wrapping_mul(0x9e37_79b9_7f4a_7c15))
            }
            None => sim,
        };
        let (mut result, scratch, carry) = sim.run_carry(stimulus);
        self.scratch.give(scratch);
        result.stats.latency_ps += self.opts.pass_reload_ps;
        Ok((result, carry))
    }

    /// Runs every frame and builds the report: as independent inferences (in parallel over
    /// frames, reduced in input order), or, when [`Self::carries_state`], one after another
    /// through the same states.
    pub fn run(&self, inputs: &[Frame]) -> Result<RunReport, EngineError> {
        let stimuli: Vec<Stimulus<'_>> = inputs.iter().map(Stimulus::Repeat).collect();
        self.run_traced(&stimuli, &[])
    }

    /// Runs every stimulus as an independent inference (in parallel, reduced in input
    /// order) and builds the report; the layers `step_trace` marks carry their per-step
    /// trace in `inferences[i].layers[j].trace`. [`Engine::stream`] does the same a batch
    /// at a time.
    pub fn run_traced(
        &self,
        inputs: &[Stimulus<'_>],
        step_trace: &[bool],
    ) -> Result<RunReport, EngineError> {
        let mut run = self.stream(step_trace);
        let inferences = run.push(inputs)?;
        Ok(run.finish(inferences))
    }
}

/// Runs `inputs` (independent inferences) of `net` on `chip` laid out by `layout`.
pub fn run(
    chip: &ChipSpec,
    net: &Network,
    layout: &Layout,
    inputs: &[Frame],
    opts: &RunOptions,
) -> Result<RunReport, EngineError> {
    Engine::new(chip, net, layout, opts)?.run(inputs)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Frames reuse one set of run buffers: after the first frame, the recycled packet
    /// vectors must not grow with every frame (they once did, by one per Loihi send).
    #[test]
    fn run_buffers_do_not_grow_frame_by_frame() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let cases = [
            ("loihi2", "ball-loihi2", false),
            ("speck2f", "ball-dynapcnn", false),
            ("speck2f", "ball-dynapcnn", true),
        ];
        for (chip, model, spread_inputs) in cases {
            let chip = crate::chip::load_path(&root.join(format!("chips/{chip}.toml"))).unwrap();
            let net = crate::model::load(&root.join(format!("models/{model}.toml"))).unwrap();
            let layout = Layout::sequential(&chip, &net).unwrap();
            let opts = RunOptions {
                steps: 5,
                spread_inputs,
                ..RunOptions::default()
            };
            let eng = Engine::new(&chip, &net, &layout, &opts).unwrap();
            let data = (0..net.input.len()).map(|i| (i % 7 == 0) as u32).collect();
            let frame = Frame::new(net.input, data).unwrap();
            let pooled = |eng: &Engine| eng.scratch.lock()[0].pooled();
            eng.simulate(&frame, false).unwrap();
            let after_one = pooled(&eng);
            for _ in 0..5 {
                eng.simulate(&frame, false).unwrap();
            }
            assert_eq!(pooled(&eng), after_one, "{}", chip.name);
        }
    }

    /// The Loihi kernels' AVX2 paths (the LIF pass, the unit-event rows of the synaptic
    /// input) give exactly what the portable ones give: every count, time and energy of
    /// the frame, and every layer's spikes and state, on the trained Loihi 2 ball network's
    /// 5-core and mapped layouts, over frames that make every layer spike.
    #[test]
    fn loihi_avx2_kernels_equal_the_portable_ones() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let chip = crate::chip::load_path(&root.join("chips/loihi2.toml")).unwrap();
        let net = crate::model::load(&root.join("models/ball-loihi2-trained.toml")).unwrap();
        let p = crate::map::map(&chip, &net, &crate::map::MapOptions::default());
        assert!(p.ok, "{:?}", p.violations);
        let layouts = [
            Layout::sequential(&chip, &net).unwrap(),
            crate::experiment::layout_of(&chip, &net, &p).unwrap(),
        ];
        let (h, w) = (net.input.h, net.input.w);
        let mut spiked = vec![0u64; 0];
        for layout in layouts {
            let opts = RunOptions {
                steps: 20,
                ..RunOptions::default()
            };
            let eng = Engine::new(&chip, &net, &layout, &opts).unwrap();
            for (cy, cx, r) in [
                (30.0f64, 34.0f64, 3.0f64),
                (12.0, 50.0, 5.0),
                (40.0, 10.0, 8.0),
            ] {
                let px: Vec<bool> = (0..h * w)
                    .map(|i| {
                        let (y, x) = ((i / w) as f64, (i % w) as f64);
                        (y - cy).hypot(x - cx) <= r || (i * 7919) % 97 == 0
                    })
                    .collect();
                let frame = Frame::from_binary(h, w, &px).unwrap();
                let has_avx2 = sim::force_portable(true);
                let portable = eng.simulate(&frame, true);
                sim::force_portable(false);
                let best = eng.simulate(&frame, true);
                let (portable, best) = (portable.unwrap(), best.unwrap());
                assert_eq!(
                    format!("{portable:?}"),
                    format!("{best:?}"),
                    "avx2 {has_avx2}"
                );
                spiked.resize(portable.stats.layers.len(), 0);
                for (k, l) in portable.stats.layers.iter().enumerate() {
                    spiked[k] += l.counts.spikes;
                }
            }
        }
        // Not vacuous: every layer spiked in some frame.
        assert!(spiked.iter().all(|&s| s > 0), "{spiked:?}");
    }

    /// Time-stepped batches integrated and counted as they are sent give exactly what
    /// batches carrying their events, integrated and counted as each is served, give:
    /// every count, time and energy of the frame, every layer's spikes and state, and
    /// every step's trace. On the trained Loihi 2 ball network (20 steps, as it runs) on its
    /// 5-core and mapped layouts (spatial tiles), and on Loihi 1 (event-timed steps, each
    /// spike sent as it fires; C-order chunks), over frames that make every layer spike.
    #[test]
    fn counted_sends_equal_served_batches() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let net = crate::model::load(&root.join("models/ball-loihi2-trained.toml")).unwrap();
        let (h, w) = (net.input.h, net.input.w);
        let (mut counted, mut split, mut spiked) = (0, 0, Vec::<u64>::new());
        for chip in ["loihi2", "loihi"] {
            let chip = crate::chip::load_path(&root.join(format!("chips/{chip}.toml"))).unwrap();
            // Loihi 1's axons do not take fc1's fan-in on one core: its 5-core layout only
            // (which splits each layer by C-order chunks of 1,024 neurons).
            let p = crate::map::map(&chip, &net, &crate::map::MapOptions::default());
            assert!(p.ok || chip.name == "loihi", "{:?}", p.violations);
            let mut layouts = vec![Layout::sequential(&chip, &net).unwrap()];
            if p.ok {
                layouts.push(crate::experiment::layout_of(&chip, &net, &p).unwrap());
            }
            for layout in layouts {
                let opts = RunOptions {
                    steps: 20,
                    ..RunOptions::default()
                };
                let eng = Engine::new(&chip, &net, &layout, &opts).unwrap();
                for (l, pl) in eng.prog.iter().enumerate() {
                    if sim::counted_at_send(&eng, l) {
                        counted += 1;
                        split += usize::from(pl.slots.len() > 1);
                    }
                }
                let all = eng.trace_mask(None).unwrap();
                for (cy, cx, r) in [(30.0f64, 34.0f64, 3.0f64), (40.0, 10.0, 8.0)] {
                    let px: Vec<bool> = (0..h * w)
                        .map(|i| {
                            let (y, x) = ((i / w) as f64, (i % w) as f64);
                            (y - cy).hypot(x - cx) <= r || (i * 7919) % 97 == 0
                        })
                        .collect();
                    let frame = Frame::from_binary(h, w, &px).unwrap();
                    let run = |served: bool| {
                        sim::force_served(served);
                        let r = eng.simulate_traced(Stimulus::Repeat(&frame), true, &all);
                        sim::force_served(false);
                        r.unwrap()
                    };
                    let (served, sent) = (run(true), run(false));
                    assert_eq!(format!("{served:?}"), format!("{sent:?}"), "{}", chip.name);
                    spiked.resize(served.stats.layers.len(), 0);
                    for (k, l) in served.stats.layers.iter().enumerate() {
                        spiked[k] += l.counts.spikes;
                    }
                }
            }
        }
        // Not vacuous: most layers counted as sent, split ones among them, all spiking.
        assert!(
            counted >= 12 && split >= 4,
            "{counted} counted, {split} split"
        );
        assert!(spiked.iter().all(|&s| s > 0), "{spiked:?}");
    }

    /// The reach table's entry of every input and slot equals the walk over the event's
    /// spans it replaces (neurons of the slot reached; their weights in whole words plus
    /// the axon's entry), on each family's ball network, on sequential and mapped layouts
    /// (Loihi 2's spatial tiles, C-order chunks, Akida's filter splits), every channel of
    /// each input position included.
    #[test]
    fn reach_tables_equal_the_walk_over_each_event() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let (mut tabled, mut split, mut singles) = (0, 0, 0);
        for (chip, model) in [
            ("loihi2", "ball-loihi2"),
            ("loihi", "ball-loihi2"),
            ("speck2f", "ball-dynapcnn"),
            ("akd1000", "ball-akida"),
        ] {
            let chip = crate::chip::load_path(&root.join(format!("chips/{chip}.toml"))).unwrap();
            let net = crate::model::load(&root.join(format!("models/{model}.toml"))).unwrap();
            let p = crate::map::map(&chip, &net, &crate::map::MapOptions::default());
            let mut layouts = vec![Layout::sequential(&chip, &net).unwrap()];
            if p.ok {
                layouts.push(crate::experiment::layout_of(&chip, &net, &p).unwrap());
            }
            for layout in layouts {
                let eng = Engine::new(&chip, &net, &layout, &RunOptions::default()).unwrap();
                for (l, (pl, hw)) in eng.prog.iter().zip(&eng.hw.layers).enumerate() {
                    let Some(rt) = &eng.reach[l] else { continue };
                    tabled += 1;
                    let mut multi = false;
                    for idx in 0..hw.in_shape.len() {
                        let mut slots_reached = 0;
                        for s in 0..pl.slots.len() {
                            let mut reach = 0usize;
                            pl.for_spans(idx, |pos, n, _| reach += pl.reach(s, pos, n));
                            let reads = match &eng.step_terms {
                                Some(st) if reach > 0 => {
                                    st.words(reach as u64 * st.weight_bits) + 1
                                }
                                _ => 0,
                            };
                            let want = (reach as u32, reads as u32);
                            assert_eq!(
                                rt.at(idx, s),
                                want,
                                "{} {} input {idx} slot {s}",
                                chip.name,
                                hw.name
                            );
                            slots_reached += usize::from(reach > 0);
                        }
                        // The row, its non-zero entries and the single row of a table
                        // whose inputs all share one are the same entries.
                        let row: Vec<(u32, u32)> =
                            (0..pl.slots.len()).map(|s| rt.at(idx, s)).collect();
                        assert_eq!(rt.row(idx), &row[..]);
                        let hits: Vec<(u32, u32, u32)> = rt
                            .hits(idx)
                            .iter()
                            .map(|h| (h.slot, h.reach, h.reads))
                            .collect();
                        let nonzero: Vec<(u32, u32, u32)> = (0..pl.slots.len())
                            .filter(|&s| row[s].0 > 0)
                            .map(|s| (s as u32, row[s].0, row[s].1))
                            .collect();
                        assert_eq!(hits, nonzero, "{} {} input {idx}", chip.name, hw.name);
                        if let Some(single) = rt.single_row() {
                            assert_eq!(single, &row[..]);
                            singles += 1;
                        }
                        multi |= slots_reached > 1;
                    }
                    split += usize::from(multi);
                }
            }
        }
        // Not vacuous: tables on most layers, and some whose inputs reach several slots.
        assert!(
            tabled >= 10 && split >= 2 && singles > 0,
            "{tabled} layers with a table, {split} split, {singles} inputs of single rows"
        );
    }

    /// The ball network on speck2f, with its layers on `cores` (one per layer; a layer given
    /// two cores is split over them).
    fn speck_ball(cores: &[&[usize]], opts: &RunOptions) -> Engine {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let chip = crate::chip::load_path(&root.join("chips/speck2f.toml")).unwrap();
        let net = crate::model::load(&root.join("models/ball-dynapcnn.toml")).unwrap();
        let mut layout = Layout::sequential(&chip, &net).unwrap();
        for (g, c) in layout.groups.iter_mut().zip(cores) {
            g.cores = c.to_vec();
            g.tile = None;
            // conv2 has 4 x 13 x 13 neurons: 400 per core splits it over two.
            g.neurons_per_core = if c.len() > 1 { 400 } else { usize::MAX };
        }
        Engine::new(&chip, &net, &layout, opts).unwrap()
    }

    /// The DynapCNN chip rule's batch paths agree: AVX2 and portable rows, and the two-pass
    /// batch (arithmetic, then timing) against the event-by-event loop, give the same report
    /// to the picosecond and the same states and spikes in every layer (and so do the
    /// two-pass batch's general loops and its specialised ones, traced and untraced); on the trained
    /// network's mapped layout (also with biases that leak on slow-clock ticks, which makes
    /// the batches uncoalesced, and output decimation) and on a layout with a layer split
    /// over two cores, with multi-count input, over frames that make every layer spike.
    #[test]
    fn dynapcnn_batch_paths_equal_each_other() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let chip = crate::chip::load_path(&root.join("chips/speck2f.toml")).unwrap();
        let net = crate::model::load(&root.join("models/ball-dynapcnn-trained.toml")).unwrap();
        let p = crate::map::map(&chip, &net, &crate::map::MapOptions::default());
        assert!(p.ok, "{:?}", p.violations);
        let mapped = crate::experiment::layout_of(&chip, &net, &p).unwrap();
        let leaky = RunOptions {
            leak: Leak::All,
            slow_clock_hz: Some(2e4),
            decimate: Some(1),
            steps: 2,
            ..RunOptions::default()
        };
        // The trained layers have no biases: these leak (as the engine bench's leak case).
        let mut biased = net.clone();
        for l in &mut biased.layers {
            let out = match &mut l.op {
                crate::model::Op::Conv2d(cv) => {
                    cv.bias = true;
                    cv.out_channels
                }
                crate::model::Op::Linear(lin) => {
                    lin.bias = true;
                    lin.out_features
                }
                _ => continue,
            };
            l.bias = Some(vec![-0.02; out]);
        }
        let engines = [
            Engine::new(&chip, &net, &mapped, &RunOptions::default()).unwrap(),
            Engine::new(&chip, &biased, &mapped, &leaky).unwrap(),
            speck_ball(&[&[0], &[1, 2], &[3], &[4]], &RunOptions::default()),
        ];
        let mut spiked = vec![0u64; engines[0].prog.len()];
        let mut leaked = 0;
        for eng in &engines {
            for (k, (cy, cx, r)) in [
                (30.0f64, 34.0f64, 4.0f64),
                (12.0, 50.0, 9.0),
                (40.0, 10.0, 14.0),
            ]
            .into_iter()
            .enumerate()
            {
                let (h, w) = (eng.hw.input.h, eng.hw.input.w);
                let data = (0..h * w)
                    .map(|i| {
                        let (y, x) = ((i / w) as f64, (i % w) as f64);
                        let on = (y - cy).hypot(x - cx) <= r || (i * 7919) % 89 == 0;
                        u32::from(on) * (1 + (i as u32 + k as u32) % 3)
                    })
                    .collect();
                let frame = Frame::new(eng.hw.input, data).unwrap();
                // Traced, every layer counts spikes per neuron; untraced, only the output
                // layer sums its output (`time_single`'s two variants).
                for traced in [true, false] {
                    let mut runs = Vec::new();
                    for portable in [true, false] {
                        for (per_event, general) in [(true, false), (false, true), (false, false)] {
                            sim::force_portable(portable);
                            sim::force_per_event(per_event);
                            sim::force_general(general);
                            runs.push(format!("{:?}", eng.simulate(&frame, traced).unwrap()));
                        }
                    }
                    sim::force_portable(false);
                    sim::force_per_event(false);
                    sim::force_general(false);
                    for r in &runs[1..] {
                        assert_eq!(&runs[0], r, "traced {traced}");
                    }
                }
                let res = eng.simulate(&frame, false).unwrap();
                for (s, l) in spiked.iter_mut().zip(&res.stats.layers) {
                    *s += l.counts.spikes;
                    leaked += l.counts.leak_updates;
                }
            }
        }
        // Not vacuous: every layer spiked in some frame, and leak ticks ran; the
        // specialised loops apply to every layer (one target a neuron, one-vector rows).
        assert!(spiked.iter().all(|&s| s > 0), "{spiked:?}");
        assert!(leaked > 0);
        for p in &engines[0].prog {
            assert!(!p.post1.is_empty());
            assert!(p.conv_spans().is_none() || (1..=16).contains(&(p.rf_n_max * p.f)));
        }
    }

    /// Coalesced chip-rule output (one queued batch per served batch and destination) gives
    /// the same results, to the picosecond, as one queued batch per event; and the engine
    /// coalesces only where that holds.
    #[test]
    fn coalesced_batches_change_nothing() {
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        for (steps, spread_inputs) in [(1, false), (3, false), (2, true)] {
            let opts = RunOptions {
                steps,
                spread_inputs,
                ..RunOptions::default()
            };
            let mut eng = speck_ball(&[&[0], &[1], &[2], &[3]], &opts);
            assert!(eng.coalesce);
            for density in [3, 10, 40] {
                // Counts of 1 to 3 per set pixel: several events per input position.
                let data = (0..64 * 64)
                    .map(|_| {
                        let r = next();
                        if r % 100 < density {
                            1 + (r >> 32) as u32 % 3
                        } else {
                            0
                        }
                    })
                    .collect();
                let frame = Frame::new(eng.hw.input, data).unwrap();
                eng.coalesce = true;
                let a = eng.simulate(&frame, true).unwrap();
                eng.coalesce = false;
                let b = eng.simulate(&frame, true).unwrap();
                assert_eq!(a.stats, b.stats, "steps {steps}, density {density}");
                assert_eq!(a.traces, b.traces, "steps {steps}, density {density}");
            }
        }
        let opts = RunOptions::default();
        // Two slots feed fc1: its input interleaves two streams.
        assert!(!speck_ball(&[&[0], &[1, 2], &[3], &[4]], &opts).coalesce);
        // conv1 -> conv2 (cores 0 -> 2) and fc1 -> fc2 (1 -> 5) both cross node 1's east link.
        assert!(!speck_ball(&[&[0], &[2], &[1], &[5]], &opts).coalesce);
        assert!(speck_ball(&[&[0], &[2], &[1], &[4]], &opts).coalesce);
    }

    /// Batches tallied as they are sent (one count for every slot of the consumer layer,
    /// only slot 0 receiving the events) give the same report, to the picosecond, and the
    /// same states as each slot counting its own copy as it is served: on the mapper's
    /// Akida layouts of DS-CNN and VWW (grouped and dense layers over several NPs of whole
    /// channels), and on a sinabs-rule layout whose slots cut a layer's channels
    /// mid-position (the walk per slot) with multi-count events.
    #[test]
    fn tallied_batches_change_nothing() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let chip = crate::chip::load_path(&root.join("chips/akd1000.toml")).unwrap();
        for model in ["ds-cnn-kws", "vww-akidanet-0.25-96"] {
            let net = crate::model::load(&root.join(format!("models/zoo/{model}.toml"))).unwrap();
            let placement = crate::map::map(&chip, &net, &crate::map::MapOptions::default());
            let layout = crate::experiment::layout_of(&chip, &net, &placement).unwrap();
            let opts = RunOptions {
                steps: crate::experiment::default_steps(&chip),
                ..RunOptions::default()
            };
            let mut eng = Engine::new(&chip, &net, &layout, &opts).unwrap();
            assert_eq!(eng.mode, Mode::Dataflow);
            let data = (0..net.input.len())
                .map(|i| ((i * 2_654_435_761) >> 24) as u32 % 256)
                .collect();
            let frame = Frame::new(net.input, data).unwrap();
            eng.tally = true;
            let a = eng.simulate(&frame, true).unwrap();
            eng.tally = false;
            let b = eng.simulate(&frame, true).unwrap();
            assert!(
                a.stats.layers.iter().all(|l| l.counts.synops > 0),
                "{model}"
            );
            assert_eq!(a.stats, b.stats, "{model}");
            assert_eq!(a.traces, b.traces, "{model}");
        }
        let opts = RunOptions {
            steps: 2,
            dynapcnn_rule: DynapRule::Sinabs,
            ..RunOptions::default()
        };
        let mut eng = speck_ball(&[&[0], &[1, 2], &[3, 4], &[5]], &opts);
        assert!(eng.prog.iter().any(|p| p.funi.iter().any(Option::is_none)));
        let data = (0..64 * 64).map(|i| (i % 5 == 0) as u32 * (1 + i % 3) as u32);
        let frame = Frame::new(eng.hw.input, data.collect()).unwrap();
        eng.tally = true;
        let a = eng.simulate(&frame, true).unwrap();
        eng.tally = false;
        let b = eng.simulate(&frame, true).unwrap();
        // conv2, split mid-channel over cores 1 and 2, must see input (the untrained
        // network's later layers may stay silent).
        assert!(a.stats.layers[..2].iter().all(|l| l.counts.synops > 0));
        assert_eq!(a.stats, b.stats);
        assert_eq!(a.traces, b.traces);
    }
}
