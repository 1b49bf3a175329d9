//! What a user runs end to end, as library calls the CLI and the Python package share:
//! chips and models by name or path, inputs (a `.npy` frame sequence or ROI frames cut from a
//! recording), mapping then simulating, and detection scoring against ground truth.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use crate::chip::{self, ChipSpec, Family};
use crate::engine::{
    DynapRule, Engine, Frame, GroupLayout, InitState, Layout, Leak, RunOptions, Stimulus,
};
use crate::map::{self, AkidaMode, InputSource, MapOptions, Placement};
use crate::model::{self, Network, Shape};
use crate::neuron::hardware_groups;
use crate::report::{InferenceReport, RunReport};
use crate::trace::framing::{Framer, FramerConfig, Tracker};
use crate::trace::truth::GroundTruth;
use crate::trace::{OpenOptions, Reader};

mod source;
pub use source::FrameSource;

/// The shipped ball models and the chip each was designed for, with trained weights: the
/// default job (`run`, `compare`, `table`, `track`). The random-weight models stay for
/// mapping examples.
pub const DEFAULT_PAIRS: &[(&str, &str)] = &[
    ("speck2f", "models/ball-dynapcnn-trained.toml"),
    ("akd1000", "models/ball-akida-trained.toml"),
    ("loihi2", "models/ball-loihi2-trained.toml"),
];

/// The shipped trained ball detector of a chip's family ([`DEFAULT_PAIRS`]: DynapCNN /
/// Speck, Akida, Loihi): the model `run` and `plot` take when no `--model` is given.
pub fn default_model(chip: &ChipSpec) -> &'static str {
    let i = match chip.family {
        Family::Dynapcnn(_) => 0,
        Family::Akida(_) => 1,
        Family::Loihi(_) => 2,
    };
    DEFAULT_PAIRS[i].1
}

/// Resolves a model, input or ground-truth path: as given, else relative to the shipped
/// repository (so the defaults work from any working directory).
pub fn resolve_path(p: &Path) -> PathBuf {
    if p.exists() || p.is_absolute() {
        return p.to_path_buf();
    }
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join(p);
    if shipped.exists() {
        shipped
    } else {
        p.to_path_buf()
    }
}

/// Loads a chip by name or path, with context for the error chain.
pub fn load_chip(name: &str) -> anyhow::Result<ChipSpec> {
    chip::load(name).with_context(|| format!("cannot load chip `{name}`"))
}

/// A chip's key facts as `neurochip chips --json` lists them.
pub fn chip_summary(c: &ChipSpec) -> serde_json::Value {
    serde_json::json!({
        "name": c.name, "family": c.family.name(), "vendor": c.vendor,
        "description": c.description, "cores": c.core_count(),
        "timing_mode": c.timing.mode, "weight_bits": c.quantization.weight_bits,
        "file": c.source,
    })
}

/// Loads a model file, with context for the error chain.
pub fn load_model(p: &Path) -> anyhow::Result<Network> {
    load_model_dt(p, None)
}

/// [`load_model`] with the NIR time step in seconds (`--dt`), see [`model::load_dt`].
pub fn load_model_dt(p: &Path, dt: Option<f64>) -> anyhow::Result<Network> {
    let path = resolve_path(p);
    model::load_dt(&path, dt).with_context(|| format!("cannot load model `{}`", p.display()))
}

/// [`load_model_dt`] for `map` ([`model::load_resources`]): also the NIR LIF nodes whose
/// decays are undetermined (their time constants need `--dt`).
pub fn load_model_resources(p: &Path, dt: Option<f64>) -> anyhow::Result<(Network, Vec<String>)> {
    let path = resolve_path(p);
    model::load_resources(&path, dt).with_context(|| format!("cannot load model `{}`", p.display()))
}

/// What `map --json` prints for one placement (the Python package's `map` returns the
/// same): the placement, `dt_s` (the NIR time step the model was read with; null: time
/// constants in steps), `memory_budget` (the text output's budget table) and, only where
/// some are, `lif_decays_undetermined` (the NIR LIF nodes whose time constants did not
/// convert, mapped without their decays: see [`load_model_resources`]).
pub fn map_report(
    chip: &ChipSpec,
    p: &Placement,
    dt: Option<f64>,
    undetermined: &[String],
) -> serde_json::Result<serde_json::Value> {
    let mut v = serde_json::to_value(p)?;
    v["dt_s"] = serde_json::json!(dt);
    v["memory_budget"] = serde_json::to_value(map::advice::budget(chip, p))?;
    if !undetermined.is_empty() {
        v["lif_decays_undetermined"] = serde_json::json!(undetermined);
    }
    Ok(v)
}

/// The shipped trace the default job runs on, and its ground truth.
pub const DEFAULT_TRACE: &str = "traces/rally.raw";
/// Ground truth of [`DEFAULT_TRACE`].
pub const DEFAULT_GT: &str = "traces/rally_gt.csv";

/// One input frame with where it came from.
#[derive(Debug, Clone)]
pub struct Input {
    /// The frame.
    pub frame: Frame,
    /// Sensor position of the frame's top-left pixel, for recordings.
    pub origin: Option<(u16, u16)>,
    /// Window start, us, for recordings.
    pub t_start_us: Option<u64>,
    /// Camera pixels per frame pixel along each axis (1 but for DVS front-end frames of a
    /// camera larger than the DVS, or DVS-layer pooling): scores answers in camera pixels.
    pub scale: u32,
}

/// Reads a ground-truth CSV, errors naming the file and line.
pub fn load_truth(path: &Path) -> anyhow::Result<GroundTruth> {
    Ok(GroundTruth::load(path)?)
}

/// The ground truth for `input`: `gt` if given, the shipped rally's own for the shipped rally.
pub fn default_gt(input: &Path, gt: &Option<PathBuf>) -> Option<PathBuf> {
    match gt {
        Some(g) => Some(resolve_path(g)),
        None if input == Path::new(DEFAULT_TRACE) => Some(resolve_path(Path::new(DEFAULT_GT))),
        None => None,
    }
}

/// How many frames `run` takes from `input` unless told: all of a `.npy` (its frames are
/// the user's own), 20 windows of a recording.
pub fn default_frames(input: &Path) -> usize {
    let npy = input
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    if npy {
        usize::MAX
    } else {
        20
    }
}

/// Reads the inputs: frames from a `.npy` or ROI frames cut from a recording (the 1 ms
/// windows with events in them, and with the ball in view where ground truth is given), as
/// the host writes them into the first core; see [`load_inputs_from`] for the DVS.
pub fn load_inputs(
    input: &Path,
    gt: Option<&Path>,
    max_frames: usize,
    shape: Shape,
) -> anyhow::Result<Vec<Input>> {
    load_inputs_from(input, gt, max_frames, shape, InputSource::Host, 1)
}

/// Reads the steps of one inference: the frames of a `.npy`, or from a recording the 1 ms
/// windows that follow each other from the first one [`load_inputs`] would take, empty
/// windows included (time goes on between events). Host input.
pub fn load_step_inputs(
    input: &Path,
    gt: Option<&Path>,
    steps: usize,
    shape: Shape,
) -> anyhow::Result<Vec<Input>> {
    load_step_inputs_from(input, gt, steps, shape, InputSource::Host, 1)
}

/// [`load_step_inputs`] for input from `source`: with the DVS, each step's window goes
/// through the DVS front end as [`load_inputs_from`] describes (binning, DVS pooling, the
/// crop, events counted, polarity channels); the steps follow each other from the first
/// window with an event (and the ball in view, given ground truth), empty windows included.
pub fn load_step_inputs_from(
    input: &Path,
    gt: Option<&Path>,
    steps: usize,
    shape: Shape,
    source: InputSource,
    dvs_pool: usize,
) -> anyhow::Result<Vec<Input>> {
    cut_inputs(input, gt, steps, shape, true, source, dvs_pool)
}

/// Side of the Speck DVS, pixels (sinabs docs: the DVS is 128 x 128).
pub const DVS_SIDE: usize = 128;

/// Camera pixels binned into one DVS pixel: the smallest integer `k` that brings the
/// camera's larger side to the DVS's 128 (1 for a camera no larger than the DVS).
pub fn dvs_binning(width: u16, height: u16) -> usize {
    (width.max(height) as usize).div_ceil(DVS_SIDE).max(1)
}

/// [`load_inputs`] for input from `source`. Recordings:
///
/// - host, one-channel model: binary 1 ms ROI frames, polarities merged (the paper's
///   frames, cut by the host);
/// - host, two-channel model: the same ROI, one binary map per polarity (channel 0 OFF,
///   1 ON);
/// - DVS: the recording as Speck's sensor would deliver it: the camera binned to the
///   DVS's 128 x 128 by [`dvs_binning`] (event `(x, y)` to `(x / k, y / k)`, the field of
///   view kept), then the DVS layer's sum pooling `dvs_pool` (1, 2 or 4), then the model's
///   input window of that image, centred on the ground truth (else the image's centre) and
///   clamped to it, by the DVS layer's crop; every event counts (no binarisation), one
///   channel per polarity for a two-channel model, merged for one.
///
/// `.npy` inputs are taken as they are.
pub fn load_inputs_from(
    input: &Path,
    gt: Option<&Path>,
    max_frames: usize,
    shape: Shape,
    source: InputSource,
    dvs_pool: usize,
) -> anyhow::Result<Vec<Input>> {
    cut_inputs(input, gt, max_frames, shape, false, source, dvs_pool)
}

fn cut_inputs(
    input: &Path,
    gt: Option<&Path>,
    max_frames: usize,
    shape: Shape,
    consecutive: bool,
    source: InputSource,
    dvs_pool: usize,
) -> anyhow::Result<Vec<Input>> {
    FrameSource::open_as(input, gt, max_frames, shape, consecutive, source, dvs_pool)?.drain()
}

/// Training examples from a recording and its ground truth: the ROI frames [`load_inputs`]
/// cuts (the ROI following the truth), each with the ball centre in frame pixels. Frames
/// whose centre lies outside the ROI are left out.
pub fn training_samples(
    input: &Path,
    gt: &Path,
    max_frames: usize,
    shape: Shape,
) -> anyhow::Result<Vec<crate::train::Sample>> {
    let inputs = load_inputs(input, Some(gt), max_frames, shape)?;
    let truth = load_truth(&resolve_path(gt))?;
    let size = (shape.w as f64, shape.h as f64);
    Ok(inputs
        .iter()
        .filter_map(|inp| {
            let (ox, oy) = inp.origin?;
            let (gx, gy) = truth.at(inp.t_start_us? + 500)?;
            let (x, y) = (gx - ox as f64, gy - oy as f64);
            ((0.0..size.0).contains(&x) && (0.0..size.1).contains(&y)).then(|| {
                crate::train::Sample {
                    input: inp.frame.data.iter().map(|&v| v as f32).collect(),
                    target: [x as f32, y as f32],
                }
            })
        })
        .collect())
}

/// How a network did on a simulated chip over a recording with ground truth.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ChipCheck {
    /// Whether the chip takes the network.
    pub ok: bool,
    /// Mean detection error over answered frames, px.
    pub error_px: Option<f64>,
    /// Frames without an answer.
    pub silent_frames: usize,
}

/// Detection error of `net` simulated on `chip` over a recording with ground truth, every
/// frame an independent inference (state reset per frame).
pub fn simulated_error_px(
    chip: &ChipSpec,
    net: &Network,
    input: &Path,
    gt: &Path,
    max_frames: usize,
    rule: DynapRule,
) -> anyhow::Result<ChipCheck> {
    simulated_error_px_steps(chip, net, input, gt, max_frames, rule, None)
}

/// [`simulated_error_px`] at `steps` time steps per inference (None: [`default_steps`]);
/// on DynapCNN a step is one presentation of the frame's events ([`paper_steps`]).
pub fn simulated_error_px_steps(
    chip: &ChipSpec,
    net: &Network,
    input: &Path,
    gt: &Path,
    max_frames: usize,
    rule: DynapRule,
    steps: Option<usize>,
) -> anyhow::Result<ChipCheck> {
    let inputs = load_inputs(input, Some(gt), max_frames, net.input)?;
    let truth = load_truth(&resolve_path(gt))?;
    // Independent inferences, as the float network it is compared with sees the frames.
    let opts = SimOptions {
        steps,
        rule,
        reset_per_frame: true,
        ..SimOptions::default()
    };
    let o = simulate(chip, net, &inputs, Some(&truth), &opts)?;
    Ok(ChipCheck {
        ok: o.placement.ok,
        error_px: o.detection.as_ref().and_then(|d| d.mean_error_px),
        silent_frames: o.detection.as_ref().map_or(0, |d| d.silent_frames),
    })
}

/// A whole `.npy` in memory (Fortran-order files, whose frames are not contiguous;
/// [`FrameSource`] reads C-order ones a frame at a time).
fn load_npy(path: &Path, shape: Shape) -> anyhow::Result<Vec<Input>> {
    let f = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let npy = npyz::NpyFile::new(std::io::BufReader::new(f))
        .with_context(|| format!("{}: not a valid .npy file", path.display()))?;
    let dims: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    // The layout is checked before the data is read: a wrong shape is a clear error even
    // for a file too large to hold.
    frame_layout(&dims, shape).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let fortran = npy.order() == npyz::Order::Fortran;
    let ctx = || format!("{}: truncated or corrupt data", path.display());
    let values: Vec<f64> = match npy.dtype() {
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 4 => {
            npy.into_vec::<f32>()
                .with_context(ctx)?
                .into_iter()
                .map(f64::from)
                .collect()
        }
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float => {
            npy.into_vec::<f64>().with_context(ctx)?
        }
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Bool => npy
            .into_vec::<bool>()?
            .into_iter()
            .map(|b| b as u8 as f64)
            .collect(),
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Uint && t.size_field() == 1 => {
            npy.into_vec::<u8>()
                .with_context(ctx)?
                .into_iter()
                .map(f64::from)
                .collect()
        }
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Int && t.size_field() == 8 => npy
            .into_vec::<i64>()?
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Int && t.size_field() == 4 => npy
            .into_vec::<i32>()
            .with_context(ctx)?
            .into_iter()
            .map(f64::from)
            .collect(),
        d => anyhow::bail!(
            "{}: unsupported dtype {d:?} (use bool, uint8, int32/64 or float)",
            path.display()
        ),
    };
    // A header's `fortran_order: True` stores the array column-major: reorder to C order,
    // the order frames are read in (without this they came out transposed).
    let values = if fortran {
        crate::model::weights::fortran_to_c(&values, &dims)
    } else {
        values
    };
    inputs_from_values(&values, &dims, shape)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

/// How an array of `dims` holds frames of `shape`: (frames, values per frame).
///
/// H x W and N x H x W for one-channel models; C x H x W (one frame) and N x C x H x W for
/// any; N x 1 x H x W too; and for a flat input (C x 1 x 1, as NIR's `Input [n]`), C and
/// N x C.
pub fn frame_layout(dims: &[usize], shape: Shape) -> Result<(usize, usize), String> {
    let (c, h, w) = (shape.c, shape.h, shape.w);
    let flat = h == 1 && w == 1;
    let n = match dims {
        [k] if flat && *k == c => 1,
        [k, ch] if flat && *ch == c && c > 1 => *k,
        [y, x] if c == 1 && [*y, *x] == [h, w] => 1,
        [k, y, x] if [*y, *x] == [h, w] && (c == 1 || *k == c) => {
            // Three axes: frames of one channel, or one frame of C channels.
            if c == 1 {
                *k
            } else {
                1
            }
        }
        [k, ch, y, x] if [*ch, *y, *x] == [c, h, w] => *k,
        _ => {
            let want = if c == 1 {
                format!("{h} x {w} or N x {h} x {w}")
            } else {
                format!("{c} x {h} x {w} or N x {c} x {h} x {w}")
            };
            let got: Vec<String> = dims.iter().map(|d| d.to_string()).collect();
            return Err(format!(
                "frames are {}, the model takes {shape} ({want})",
                got.join("x")
            ));
        }
    };
    if n == 0 || n > 1 << 20 {
        return Err(format!("{n} frames"));
    }
    Ok((n, shape.len()))
}

/// Frames of `shape` from values laid out as `dims` (see [`frame_layout`]): event counts or
/// pixel values, non-negative and finite, rounded to integers.
pub fn inputs_from_values(
    values: &[f64],
    dims: &[usize],
    shape: Shape,
) -> Result<Vec<Input>, String> {
    let (n, len) = frame_layout(dims, shape)?;
    if values.len() != n * len {
        return Err(format!("truncated: {} of {} values", values.len(), n * len));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite() || *v < 0.0) {
        return Err(format!(
            "value {} at flat index {i} is not a non-negative event count",
            values[i]
        ));
    }
    values
        .chunks(len)
        .map(|chunk| {
            let data = chunk
                .iter()
                .map(|&v| v.round().min(u32::MAX as f64) as u32)
                .collect();
            Ok(Input {
                frame: Frame::new(shape, data).map_err(|e| e.to_string())?,
                origin: None,
                t_start_us: None,
                scale: 1,
            })
        })
        .collect()
}

/// The engine's layout for a placement: each hardware layer on the cores the mapper
/// chose. Akida's HRC sits on the first NP slot left free.
pub fn layout_of(chip: &ChipSpec, net: &Network, p: &Placement) -> anyhow::Result<Layout> {
    // The engine needs a mesh position for the HRC; it is modelled on the first NP slot
    // the placement leaves free (ASSUMPTION: the HRC's real position is not published).
    let used: std::collections::BTreeSet<usize> = p
        .layers
        .iter()
        .flat_map(|g| g.cores.iter().copied())
        .collect();
    let spare = (0..chip.core_count())
        .find(|c| !used.contains(c))
        .unwrap_or(0);
    let mut groups = Vec::new();
    for layers in hardware_groups(net)? {
        let gp = p
            .layers
            .iter()
            // A fused Akida separable layer holds both halves (pointwise first).
            .find(|g| g.layers.first() == layers.first() || g.layers.contains(&layers[0]))
            .ok_or_else(|| {
                anyhow::anyhow!("no placement for layer `{}`", net.layers[layers[0]].name)
            })?;
        let cores = if gp.cores.is_empty() {
            vec![spare]
        } else {
            gp.cores.clone()
        };
        groups.push(GroupLayout {
            layers,
            cores,
            neurons_per_core: gp.neurons_per_core.max(1),
            tile: gp.tile,
        });
    }
    Ok(Layout { groups })
}

/// Akida: what reprogramming the NPs between hardware passes adds to every inference, ps
/// (0 for a placement of one pass per sequence, and on other chips).
pub fn pass_reload_ps(chip: &ChipSpec, p: &Placement) -> u64 {
    let clocks = p
        .resources
        .passes
        .as_deref()
        .map_or(0, map::akida_passes::reload_clocks);
    if clocks == 0 || chip.timing.clock_mhz <= 0.0 {
        return 0;
    }
    (clocks as f64 * 1e6 / chip.timing.clock_mhz).round() as u64
}

/// Default steps per inference: Loihi runs the paper's 20, the others one.
pub fn default_steps(chip: &ChipSpec) -> usize {
    match chip.family {
        Family::Loihi(_) => 20,
        _ => 1,
    }
}

/// Time steps the seed paper ran each chip and rule with (Table II, "8 (1)" for DynapCNN:
/// 8 steps on the chip, 1 step of multi-spike neurons in sinabs; Akida 1; Loihi 2 20):
/// what `compare` and `table` use per row, so that each row is the paper's protocol.
///
/// On the asynchronous chip a step is one presentation of the frame's events: N steps
/// present the 1 ms frame's events N times back to back, each once the chip has drained
/// the one before (as sinabs's frame-to-event conversion of a frame repeated over N time
/// bins feeds the chip). The chip has no clock, so a step adds its work to the latency;
/// with the chip rule each presentation lets a neuron fire once more per event.
pub fn paper_steps(chip: &ChipSpec, rule: DynapRule) -> usize {
    match (&chip.family, rule) {
        (Family::Dynapcnn(_), DynapRule::Chip) => 8,
        (Family::Dynapcnn(_), DynapRule::Sinabs) => 1,
        (Family::Akida(_), _) => 1,
        (Family::Loihi(_), _) => 20,
    }
}

/// Detection error in sensor pixels, where ground truth exists.
#[derive(Debug, Clone, Serialize)]
pub struct Detection {
    /// Frames with a visible ball in the ground truth and an answer from the detector.
    pub frames: usize,
    /// Mean distance between the output (argmax x, y in the ROI) and the true centre, px,
    /// over those frames.
    pub mean_error_px: Option<f64>,
    /// Frames with a visible ball where the output was silent (no spike in the x or the y
    /// population): no answer, so not in the mean (an argmax of zeros would score the
    /// ROI's corner).
    pub silent_frames: usize,
    /// Per frame, px (null where there is no truth or no answer).
    pub errors_px: Vec<Option<f64>>,
}

/// Whether both populations of a ball readout spiked.
pub fn answered(counts: &[i64]) -> bool {
    let (x, y) = counts.split_at(counts.len() / 2);
    x.iter().any(|&c| c > 0) && y.iter().any(|&c| c > 0)
}

/// Scores each inference's output (argmax x, y in its ROI) against the ground truth.
pub fn detection(inputs: &[Input], report: &RunReport, truth: &GroundTruth) -> Detection {
    let mut d = DetectionSum::default();
    for (inp, inf) in inputs.iter().zip(&report.inferences) {
        d.push(inp, inf, truth);
    }
    d.finish()
}

/// [`Detection`] gathered one inference at a time (a streamed run scores each inference
/// as it is made); the same figures as [`detection`] over the same inferences.
#[derive(Debug, Clone, Default)]
pub struct DetectionSum {
    silent: usize,
    errors: Vec<Option<f64>>,
}

impl DetectionSum {
    /// Scores the inference `inf` of input `inp`; returns its error, px.
    pub fn push(&mut self, inp: &Input, inf: &InferenceReport, truth: &GroundTruth) -> Option<f64> {
        let e = self.score(inp, inf, truth);
        self.errors.push(e);
        e
    }

    fn score(&mut self, inp: &Input, inf: &InferenceReport, truth: &GroundTruth) -> Option<f64> {
        let (ox, oy) = inp.origin?;
        let (gx, gy) = truth.at(inp.t_start_us? + 500)?;
        if !answered(&inf.output.counts) {
            self.silent += 1;
            return None;
        }
        let (x, y) = (inf.output.x?, inf.output.y?);
        // Pixel x of the ROI covers [x0 + x, x0 + x + 1) frame pixels of `scale` camera
        // pixels each: its centre is + 0.5.
        let sc = inp.scale.max(1) as f64;
        Some((ox as f64 + (x as f64 + 0.5) * sc - gx).hypot(oy as f64 + (y as f64 + 0.5) * sc - gy))
    }

    /// The detection over every inference pushed.
    pub fn finish(self) -> Detection {
        let got: Vec<f64> = self.errors.iter().flatten().copied().collect();
        Detection {
            frames: got.len(),
            mean_error_px: (!got.is_empty()).then(|| got.iter().sum::<f64>() / got.len() as f64),
            silent_frames: self.silent,
            errors_px: self.errors,
        }
    }
}

/// What mapping and running one chip / model pair produced.
pub struct Simulated {
    /// The placement.
    pub placement: Placement,
    /// The run, when the network maps.
    pub report: Option<RunReport>,
    /// Detection error, when ground truth exists.
    pub detection: Option<Detection>,
}

/// How [`simulate`] runs: the settings `run`, `compare`, `table` and the Python package
/// choose between.
#[derive(Debug, Clone, PartialEq)]
pub struct SimOptions {
    /// Time steps per inference (None: [`default_steps`] of the chip).
    pub steps: Option<usize>,
    /// DynapCNN neuron rule.
    pub rule: DynapRule,
    /// Akida mapping mode.
    pub akida_mode: AkidaMode,
    /// Seed recorded in the report (and of random initial states).
    pub seed: u64,
    /// The inputs are the steps of ONE inference (frame t at step t) rather than
    /// independent inferences that each repeat their frame at every step.
    pub input_steps: bool,
    /// Which hardware layers report their state after every step.
    pub trace: Trace,
    /// DynapCNN / Speck: where the input events come from.
    pub input_source: InputSource,
    /// DynapCNN / Speck: every frame an independent inference from its initial state (a
    /// host rewriting the states), instead of the chip's one stream through the same states.
    pub reset_per_frame: bool,
    /// DynapCNN / Speck: initial neuron states.
    pub init_state: InitState,
    /// DynapCNN chip rule: layers whose bias leaks on the slow clock.
    pub leak: Leak,
    /// DynapCNN: slow-clock frequency override, Hz.
    pub slow_clock_hz: Option<f64>,
    /// DynapCNN chip rule: input congestion balancer override.
    pub congestion_balancer: Option<bool>,
    /// DynapCNN chip rule: output decimator override (1 of `2^k` spikes).
    pub decimate: Option<u32>,
    /// Record each core's busy periods during the first inference
    /// (`inferences[0].core_busy`; the `plot run` timeline).
    pub busy_timeline: bool,
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            steps: None,
            rule: DynapRule::Chip,
            akida_mode: AkidaMode::AllNps,
            seed: 0,
            input_steps: false,
            trace: Trace::Off,
            input_source: InputSource::Host,
            reset_per_frame: false,
            init_state: InitState::Zero,
            leak: Leak::Off,
            slow_clock_hz: None,
            congestion_balancer: None,
            decimate: None,
            busy_timeline: false,
        }
    }
}

/// Which hardware layers report per-step traces (`inferences[i].layers[j].trace`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum Trace {
    /// None.
    #[default]
    Off,
    /// Every hardware layer.
    All,
    /// The hardware layers of these names (their weight layers' names).
    Layers(Vec<String>),
}

/// Maps `net` onto `chip` and, when it fits, runs every input as an inference and scores the
/// output against `truth`.
pub fn simulate(
    chip: &ChipSpec,
    net: &Network,
    inputs: &[Input],
    truth: Option<&GroundTruth>,
    o: &SimOptions,
) -> anyhow::Result<Simulated> {
    simulate_with_progress(chip, net, inputs, truth, o, &mut |_| {})
}

/// [`simulate`], telling `progress` how many inputs are done after each batch of them (a
/// progress bar's position). The inputs go through the engine in batches of
/// [`STREAM_BATCH`], which gives the same report to the bit as one batch.
pub fn simulate_with_progress(
    chip: &ChipSpec,
    net: &Network,
    inputs: &[Input],
    truth: Option<&GroundTruth>,
    o: &SimOptions,
    progress: &mut dyn FnMut(usize),
) -> anyhow::Result<Simulated> {
    let (placement, eng, mask) = match prepare(chip, net, o, inputs.len())? {
        Ok(p) => p,
        Err(placement) => {
            return Ok(Simulated {
                placement,
                report: None,
                detection: None,
            })
        }
    };
    let frames: Vec<Frame> = inputs.iter().map(|i| i.frame.clone()).collect();
    let stimuli: Vec<Stimulus<'_>> = if o.input_steps {
        vec![Stimulus::Steps(&frames)]
    } else {
        frames.iter().map(Stimulus::Repeat).collect()
    };
    let mut run = eng.stream(&mask);
    let mut infs = Vec::with_capacity(stimuli.len());
    for chunk in stimuli.chunks(STREAM_BATCH) {
        infs.extend(run.push(chunk)?);
        progress(if o.input_steps {
            inputs.len()
        } else {
            infs.len()
        });
    }
    let report = run.finish(infs);
    // One inference over many windows has no one ROI to score its answer in.
    let detection = truth
        .filter(|_| !o.input_steps)
        .map(|t| detection(inputs, &report, t));
    Ok(Simulated {
        placement,
        report: Some(report),
        detection,
    })
}

/// Frames a streamed run takes from its source at a time: enough to keep every worker
/// thread busy, few enough that memory stays flat (a 64 x 64 frame is 16 KB).
const STREAM_BATCH: usize = 256;

/// [`simulate`] over the frames of `source`, taken a batch at a time as the engine
/// consumes them, the report and the detection summed as it goes, so that memory stays
/// flat however long the input. `on_inference` sees each inference's report (with its
/// traces) as it is made; the report's `inferences` holds them too only with `keep`.
/// Every other figure is the same to the bit as [`simulate`] over the drained source
/// (`tests/it/stream.rs`).
///
/// The steps of one inference (`input_steps`) are one stimulus: they are read whole.
pub fn simulate_streamed(
    chip: &ChipSpec,
    net: &Network,
    source: &mut FrameSource,
    truth: Option<&GroundTruth>,
    o: &SimOptions,
    keep: bool,
    on_inference: &mut dyn FnMut(&InferenceReport) -> anyhow::Result<()>,
) -> anyhow::Result<Simulated> {
    // Bad input is reported before a rejection, as when the input is read whole.
    let mut batch = Vec::new();
    source.next_batch(STREAM_BATCH, &mut batch)?;
    if o.input_steps {
        while source.next_batch(STREAM_BATCH, &mut batch)? > 0 {}
        let mut sim = simulate(chip, net, &batch, truth, o)?;
        if let Some(r) = sim.report.as_mut() {
            for inf in &r.inferences {
                on_inference(inf)?;
            }
            if !keep {
                r.inferences.clear();
            }
        }
        return Ok(sim);
    }
    let (placement, eng, mask) = match prepare(chip, net, o, 0)? {
        Ok(p) => p,
        Err(placement) => {
            return Ok(Simulated {
                placement,
                report: None,
                detection: None,
            })
        }
    };
    let mut run = eng.stream(&mask);
    let mut kept = Vec::new();
    let mut scores = truth.map(|_| DetectionSum::default());
    while !batch.is_empty() {
        let stimuli: Vec<Stimulus<'_>> = batch.iter().map(|i| Stimulus::Repeat(&i.frame)).collect();
        let infs = run.push(&stimuli)?;
        for (inp, inf) in batch.iter().zip(infs) {
            if let (Some(d), Some(t)) = (scores.as_mut(), truth) {
                d.push(inp, &inf, t);
            }
            on_inference(&inf)?;
            if keep {
                kept.push(inf);
            }
        }
        batch.clear();
        source.next_batch(STREAM_BATCH, &mut batch)?;
    }
    Ok(Simulated {
        placement,
        report: Some(run.finish(kept)),
        detection: scores.map(DetectionSum::finish),
    })
}

/// The engine [`simulate_streamed`] runs frames through for `o` (mapped placement, steps,
/// carried state and chip-rule settings exactly as there), or None when the network does
/// not map: for callers and benches that time the engine alone on a run's own frames
/// (`benches/run.rs`, issue 15), apart from the framing and the report.
pub fn run_engine(
    chip: &ChipSpec,
    net: &Network,
    o: &SimOptions,
) -> anyhow::Result<Option<Engine>> {
    Ok(prepare(chip, net, o, 0)?.ok().map(|(_, eng, _)| eng))
}

/// The placement and, when the network maps, the engine and its trace mask for a run of
/// `o` (`steps_given`: the input's steps, for `input_steps`).
#[allow(clippy::type_complexity)]
fn prepare(
    chip: &ChipSpec,
    net: &Network,
    o: &SimOptions,
    steps_given: usize,
) -> anyhow::Result<Result<(Placement, Engine, Vec<bool>), Placement>> {
    let placement = map::map(
        chip,
        net,
        &MapOptions {
            akida_mode: o.akida_mode,
            input_source: o.input_source,
        },
    );
    if !placement.ok {
        return Ok(Err(placement));
    }
    let layout = layout_of(chip, net, &placement)?;
    let steps = match (o.input_steps, o.steps) {
        (true, Some(s)) if s != steps_given => anyhow::bail!(
            "--steps {s} with --input-steps: the input has {steps_given} steps (leave --steps out)"
        ),
        (true, _) => steps_given,
        (false, s) => s.unwrap_or_else(|| default_steps(chip)),
    };
    let opts = RunOptions {
        steps,
        seed: o.seed,
        dynapcnn_rule: o.rule,
        // The chip never resets its neurons between inputs: a stream by default.
        carry_state: !o.reset_per_frame,
        init_state: o.init_state,
        leak: o.leak.clone(),
        slow_clock_hz: o.slow_clock_hz,
        congestion_balancer: o.congestion_balancer,
        decimate: o.decimate,
        pass_reload_ps: pass_reload_ps(chip, &placement),
        busy_timeline: o.busy_timeline,
        input_source: o.input_source,
        ..RunOptions::default()
    };
    let eng = Engine::new(chip, net, &layout, &opts)?;
    let mask = match &o.trace {
        Trace::Off => Vec::new(),
        Trace::All => eng.trace_mask(None)?,
        Trace::Layers(names) => eng.trace_mask(Some(names))?,
    };
    Ok(Ok((placement, eng, mask)))
}

/// The seed paper's measured inference time (ms) and power (mW) per chip (Tables II and
/// III); shown beside the predictions, never used to set constants.
pub const PAPER: &[(&str, f64, f64, &str)] = &[
    (
        "speck2f",
        0.82,
        5.0,
        "DynapCNN: 0.82 +- 0.24 ms; ~5 mW from specs",
    ),
    (
        "akd1000",
        0.89,
        4.5,
        "Akida: 0.89 +- 0.28 ms; ~4.5 mW measured",
    ),
    (
        "loihi2",
        0.62,
        100.0,
        "Loihi 2: 0.62 +- 0.01 ms (20 steps); ~100 mW from specs",
    ),
];

/// Writes every per-step trace of `report` as `.npy` arrays in `dir` (created if missing),
/// one file per inference, layer and field: `<inference>_<layer>_<field>.npy`, each
/// `[steps][width]` (`synops`: `[steps]`; spikes uint32, synops uint64, the rest int64),
/// and takes the traces out of the report, leaving each traced layer the paths it was
/// written to (`trace_files`, field -> path).
///
/// With `keep`, the traces stay in the report as well.
pub fn write_traces(report: &mut RunReport, dir: &Path, keep: bool) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for inf in &mut report.inferences {
        for layer in &mut inf.layers {
            let Some(t) = (if keep {
                layer.trace.clone()
            } else {
                layer.trace.take()
            }) else {
                continue;
            };
            let mut files = std::collections::BTreeMap::new();
            let stem = format!("{}_{}", inf.index, layer.name);
            let rows = |w: usize| vec![t.steps as u64, w as u64];
            let mut put = |field: &str, path: PathBuf| {
                files.insert(field.to_string(), path);
            };
            if !t.spikes.is_empty() {
                put(
                    "spikes",
                    write_npy(dir, &stem, "spikes", &rows(t.neurons), &t.spikes)?,
                );
            }
            put("v", write_npy(dir, &stem, "v", &rows(t.neurons), &t.v)?);
            if !t.u.is_empty() {
                put("u", write_npy(dir, &stem, "u", &rows(t.neurons), &t.u)?);
            }
            put(
                "synops",
                write_npy(dir, &stem, "synops", &[t.steps as u64], &t.synops)?,
            );
            put(
                "events_out",
                write_npy(dir, &stem, "events_out", &rows(t.outputs), &t.events_out)?,
            );
            layer.trace_files = Some(files);
        }
    }
    Ok(())
}

/// Writes one array as `dir/<stem>_<field>.npy`; returns its path.
fn write_npy<T: npyz::AutoSerialize + Copy>(
    dir: &Path,
    stem: &str,
    field: &str,
    shape: &[u64],
    data: &[T],
) -> anyhow::Result<PathBuf> {
    use npyz::WriterBuilder;
    let path = dir.join(format!("{stem}_{field}.npy"));
    let ctx = || format!("cannot write {}", path.display());
    // Built in memory (the trace is there already) and written in one call, so that a
    // full disk is an error rather than a short file behind a dropped writer.
    let mut bytes = Vec::new();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .writer(&mut bytes)
        .begin_nd()
        .with_context(ctx)?;
    w.extend(data.iter().copied()).with_context(ctx)?;
    w.finish().with_context(ctx)?;
    std::fs::write(&path, bytes).with_context(ctx)?;
    Ok(path)
}

/// How [`read_frames`] cuts a recording: what `neurochip trace frames` takes.
#[derive(Debug, Clone)]
pub struct FrameCut {
    /// Window length, us.
    pub window_us: u64,
    /// Frame side, px.
    pub size: u16,
    /// Start centre of the ROI in sensor pixels (default: the sensor's centre).
    pub start: Option<(f32, f32)>,
    /// How the ROI moves from window to window.
    pub tracker: Tracker,
    /// At most this many windows (None: the whole recording).
    pub max_frames: Option<usize>,
}

impl Default for FrameCut {
    fn default() -> Self {
        FrameCut {
            window_us: 1000,
            size: 64,
            start: None,
            tracker: Tracker::Centroid,
            max_frames: None,
        }
    }
}

/// Every window of a recording as a binary ROI frame, in memory (`trace frames` streams
/// the same to a `.npy` file).
pub fn read_frames(
    path: &Path,
    open: &OpenOptions,
    cut: &FrameCut,
) -> anyhow::Result<Vec<crate::trace::framing::Frame>> {
    anyhow::ensure!(cut.window_us > 0, "the window must be positive");
    anyhow::ensure!(
        (1..=1024).contains(&cut.size),
        "the frame size must be 1..=1024"
    );
    let mut r = Reader::open(path, open)?;
    let g = r
        .geometry()
        .ok_or_else(|| anyhow::anyhow!("{}: no geometry: give the sensor size", path.display()))?;
    let cfg = FramerConfig {
        window_us: cut.window_us,
        size: cut.size,
        geometry: g,
        start_center: cut
            .start
            .unwrap_or((g.width as f32 / 2.0, g.height as f32 / 2.0)),
        t_start_us: None,
    };
    let limit = cut.max_frames.unwrap_or(usize::MAX);
    let mut framer = Framer::new(cfg);
    let mut out = Vec::new();
    let mut on_frame = |f: &crate::trace::framing::Frame| {
        if out.len() < limit {
            out.push(f.clone());
        }
        cut.tracker.estimate(f)
    };
    let mut batch = Vec::with_capacity(1 << 16);
    while r.read_batch(&mut batch)? > 0 {
        framer.push_events(&batch, &mut on_frame);
        batch.clear();
        if framer.frames_done() as usize >= limit {
            break;
        }
    }
    framer.finish(&mut on_frame);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_layouts() {
        let one = Shape::new(1, 64, 64);
        let two = Shape::new(2, 8, 8);
        let flat = Shape::new(10, 1, 1);
        assert_eq!(frame_layout(&[64, 64], one), Ok((1, 4096)));
        assert_eq!(frame_layout(&[5, 64, 64], one), Ok((5, 4096)));
        assert_eq!(frame_layout(&[5, 1, 64, 64], one), Ok((5, 4096)));
        assert_eq!(frame_layout(&[2, 8, 8], two), Ok((1, 128)));
        assert_eq!(frame_layout(&[7, 2, 8, 8], two), Ok((7, 128)));
        assert_eq!(frame_layout(&[10], flat), Ok((1, 10)));
        assert_eq!(frame_layout(&[3, 10], flat), Ok((3, 10)));
        let e = frame_layout(&[7, 3, 8, 8], two).unwrap_err();
        assert!(e.contains("7x3x8x8") && e.contains("2 x 8 x 8"), "{e}");
        assert!(frame_layout(&[8, 8], two).is_err());
        assert!(frame_layout(&[0, 64, 64], one)
            .unwrap_err()
            .contains("0 frames"));
        let e = inputs_from_values(&[1.0; 100], &[2, 8, 8], two).unwrap_err();
        assert!(e.contains("truncated: 100 of 128"), "{e}");
        let mut v = vec![0.0; 128];
        v[77] = -1.0;
        let e = inputs_from_values(&v, &[2, 8, 8], two).unwrap_err();
        assert!(e.contains("flat index 77"), "{e}");
        v[77] = 2.6;
        let got = inputs_from_values(&v, &[1, 2, 8, 8], two).unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].frame.data[77], 3);
    }
}
