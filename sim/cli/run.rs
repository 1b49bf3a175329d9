//! `neurochip run` and `neurochip compare`: map, then simulate on the event-driven engine.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use super::map::{load_chip, load_model, resolve_model, table, DEFAULT_PAIRS};
use super::Outcome;
use neurochip::chip::{ChipSpec, Family};
use neurochip::engine::{self, DynapRule, Frame, GroupLayout, Layout, RunOptions};
use neurochip::map::{self, AkidaMode, MapOptions, Placement};
use neurochip::model::{Network, Shape};
use neurochip::neuron::hardware_groups;
use neurochip::report::RunReport;
use neurochip::trace::framing::{Framer, FramerConfig, Tracker};
use neurochip::trace::truth::GroundTruth;
use neurochip::trace::{OpenOptions, Reader};

/// The shipped trace the default job runs on, and its ground truth.
pub const DEFAULT_TRACE: &str = "traces/rally.raw";
/// Ground truth of [`DEFAULT_TRACE`].
pub const DEFAULT_GT: &str = "traces/rally_gt.csv";

/// Arguments of `neurochip run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Chip name or chip file.
    #[arg(long, default_value = "speck2f")]
    pub chip: String,
    /// Model file.
    #[arg(long, default_value = "models/ball-dynapcnn-trained.toml")]
    pub model: PathBuf,
    /// Input: a `.npy` binary frame (H x W) or frame sequence (N x H x W), or an event
    /// recording (`.raw`, `.dat`, `.csv`, `.aedat4`) cut into 1 ms ROI frames.
    #[arg(long, default_value = DEFAULT_TRACE)]
    pub input: PathBuf,
    /// Ground truth CSV (`t_us,x_px,y_px,...`) for a recording: the ROI follows it and the
    /// pixel error of the output is reported. Default: `traces/rally_gt.csv` for the
    /// shipped rally, none otherwise (the ROI then follows the set pixels' centroid).
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Frames to take from a recording (empty windows are skipped).
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    /// Time steps per inference (default: 20 on Loihi, 1 elsewhere).
    #[arg(long)]
    pub steps: Option<usize>,
    /// DynapCNN neuron rule: `chip` (one spike per input event) or `sinabs` (multi-spike).
    #[arg(long, value_parser = ["chip", "sinabs"], default_value = "chip")]
    pub dynapcnn_rule: String,
    /// Akida mapping mode.
    #[arg(long, value_parser = ["minimal", "all-nps"], default_value = "all-nps")]
    pub akida_mode: String,
    /// Seed recorded in the report.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Worker threads for independent frames (the report is identical for any count).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `neurochip compare`.
#[derive(Debug, clap::Args)]
pub struct CompareArgs {
    /// Input for every chip (as `run --input`).
    #[arg(long, default_value = DEFAULT_TRACE)]
    pub input: PathBuf,
    /// Ground truth for a recording.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Frames to take from a recording.
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// One input frame with where it came from.
pub struct Input {
    /// The frame.
    pub frame: Frame,
    /// Sensor position of the frame's top-left pixel, for recordings.
    pub origin: Option<(u16, u16)>,
    /// Window start, us, for recordings.
    pub t_start_us: Option<u64>,
}

/// Reads a ground-truth CSV, errors naming the file and line.
pub(super) fn load_truth(path: &Path) -> anyhow::Result<GroundTruth> {
    Ok(GroundTruth::load(path)?)
}

pub(super) fn default_gt(input: &Path, gt: &Option<PathBuf>) -> Option<PathBuf> {
    match gt {
        Some(g) => Some(resolve_model(g)),
        None if input == Path::new(DEFAULT_TRACE) => Some(resolve_model(Path::new(DEFAULT_GT))),
        None => None,
    }
}

/// Reads the inputs: frames from a `.npy` or ROI frames cut from a recording.
pub fn load_inputs(
    input: &Path,
    gt: Option<&Path>,
    max_frames: usize,
    shape: Shape,
) -> anyhow::Result<Vec<Input>> {
    let path = resolve_model(input);
    let is_npy = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    if is_npy {
        return load_npy(&path, shape);
    }
    let mut r = Reader::open(&path, &OpenOptions::default())
        .with_context(|| format!("cannot read {}", path.display()))?;
    let g = r.geometry().ok_or_else(|| {
        anyhow::anyhow!(
            "{}: the recording does not state its geometry",
            path.display()
        )
    })?;
    anyhow::ensure!(
        shape.h == shape.w && shape.c == 1,
        "the model's input {shape} is not a square single-channel frame"
    );
    let tracker = match gt {
        Some(p) => Tracker::from_gt_csv(p)
            .with_context(|| format!("cannot read ground truth {}", p.display()))?,
        None => Tracker::Centroid,
    };
    let truth = gt.map(load_truth).transpose()?;
    let start = truth
        .as_ref()
        .and_then(|t| t.first_visible())
        .map(|(x, y)| (x as f32, y as f32))
        .unwrap_or((g.width as f32 / 2.0, g.height as f32 / 2.0));
    // With ground truth, only windows where the ball is in view are inferences worth
    // running (the paper's test frames all show the ball).
    let wanted = |f: &neurochip::trace::framing::Frame| match &truth {
        Some(t) => t.at(f.t_start_us + f.window_us / 2).is_some() && f.set_pixels() > 0,
        None => f.set_pixels() > 0,
    };
    let cfg = FramerConfig {
        window_us: 1000,
        size: shape.h as u16,
        geometry: g,
        start_center: start,
        t_start_us: None,
    };
    let mut framer = Framer::new(cfg);
    let mut out: Vec<Input> = Vec::new();
    let mut failed: Option<anyhow::Error> = None;
    let done = std::cell::Cell::new(false);
    let mut on_frame = |f: &neurochip::trace::framing::Frame| -> Option<(f32, f32)> {
        if out.len() < max_frames && wanted(f) && failed.is_none() {
            match Frame::new(shape, f.pixels.iter().map(|&p| p as u32).collect()) {
                Ok(frame) => out.push(Input {
                    frame,
                    origin: Some((f.roi.x0, f.roi.y0)),
                    t_start_us: Some(f.t_start_us),
                }),
                Err(e) => failed = Some(e.into()),
            }
        }
        done.set(out.len() >= max_frames || failed.is_some());
        tracker.estimate(f)
    };
    let mut batch = Vec::with_capacity(1 << 16);
    while r.read_batch(&mut batch)? > 0 {
        framer.push_events(&batch, &mut on_frame);
        batch.clear();
        if framer.frames_done() as usize > max_frames * 1000 {
            // Far more windows than wanted without enough active ones: stop reading.
            break;
        }
        if done.get() {
            break;
        }
    }
    framer.finish(&mut on_frame);
    if let Some(e) = failed {
        return Err(e);
    }
    anyhow::ensure!(
        !out.is_empty(),
        "{}: no event fell into any frame",
        path.display()
    );
    Ok(out)
}

/// Training examples from a recording and its ground truth: the ROI frames [`load_inputs`]
/// cuts (the ROI following the truth), each with the ball centre in frame pixels. Frames
/// whose centre lies outside the ROI are left out.
pub fn training_samples(
    input: &Path,
    gt: &Path,
    max_frames: usize,
    shape: Shape,
) -> anyhow::Result<Vec<neurochip::train::Sample>> {
    let inputs = load_inputs(input, Some(gt), max_frames, shape)?;
    let truth = load_truth(&resolve_model(gt))?;
    let size = (shape.w as f64, shape.h as f64);
    Ok(inputs
        .iter()
        .filter_map(|inp| {
            let (ox, oy) = inp.origin?;
            let (gx, gy) = truth.at(inp.t_start_us? + 500)?;
            let (x, y) = (gx - ox as f64, gy - oy as f64);
            ((0.0..size.0).contains(&x) && (0.0..size.1).contains(&y)).then(|| {
                neurochip::train::Sample {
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

/// Detection error of `net` simulated on `chip` over a recording with ground truth.
pub fn simulated_error_px(
    chip: &ChipSpec,
    net: &Network,
    input: &Path,
    gt: &Path,
    max_frames: usize,
    rule: DynapRule,
) -> anyhow::Result<ChipCheck> {
    let inputs = load_inputs(input, Some(gt), max_frames, net.input)?;
    let truth = load_truth(&resolve_model(gt))?;
    let o = simulate(
        chip,
        net,
        &inputs,
        Some(&truth),
        None,
        rule,
        AkidaMode::AllNps,
        0,
    )?;
    Ok(ChipCheck {
        ok: o.placement.ok,
        error_px: o.detection.as_ref().and_then(|d| d.mean_error_px),
        silent_frames: o.detection.as_ref().map_or(0, |d| d.silent_frames),
    })
}

fn load_npy(path: &Path, shape: Shape) -> anyhow::Result<Vec<Input>> {
    let f = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let npy = npyz::NpyFile::new(std::io::BufReader::new(f))
        .with_context(|| format!("{}: not a valid .npy file", path.display()))?;
    let dims: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let (n, h, w) = match dims.as_slice() {
        [h, w] => (1, *h, *w),
        [n, h, w] => (*n, *h, *w),
        [n, 1, h, w] => (*n, *h, *w),
        other => anyhow::bail!(
            "{}: frames must be H x W or N x H x W, not {other:?}",
            path.display()
        ),
    };
    anyhow::ensure!(
        h == shape.h && w == shape.w && shape.c == 1,
        "{}: frames are {h}x{w}, the model takes {shape}",
        path.display()
    );
    anyhow::ensure!(n > 0 && n <= 1 << 20, "{}: {n} frames", path.display());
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
    anyhow::ensure!(
        values.len() == n * h * w,
        "{}: truncated: {} of {} values",
        path.display(),
        values.len(),
        n * h * w
    );
    if let Some(i) = values.iter().position(|v| !v.is_finite() || *v < 0.0) {
        anyhow::bail!(
            "{}: value {} at flat index {i} is not a non-negative event count",
            path.display(),
            values[i]
        );
    }
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let data = values[k * h * w..(k + 1) * h * w]
            .iter()
            .map(|&v| v.round().min(u32::MAX as f64) as u32)
            .collect();
        out.push(Input {
            frame: Frame::new(shape, data)?,
            origin: None,
            t_start_us: None,
        });
    }
    Ok(out)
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
            .find(|g| g.layers.first() == layers.first())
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
        });
    }
    Ok(Layout { groups })
}

/// Default steps per inference: Loihi runs the paper's 20, the others one.
fn default_steps(chip: &ChipSpec) -> usize {
    match chip.family {
        Family::Loihi(_) => 20,
        _ => 1,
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
fn answered(counts: &[i64]) -> bool {
    let (x, y) = counts.split_at(counts.len() / 2);
    x.iter().any(|&c| c > 0) && y.iter().any(|&c| c > 0)
}

fn detection(inputs: &[Input], report: &RunReport, truth: &GroundTruth) -> Detection {
    let mut silent = 0;
    let errors: Vec<Option<f64>> = inputs
        .iter()
        .zip(&report.inferences)
        .map(|(inp, inf)| {
            let (ox, oy) = inp.origin?;
            let (gx, gy) = truth.at(inp.t_start_us? + 500)?;
            if !answered(&inf.output.counts) {
                silent += 1;
                return None;
            }
            let (x, y) = (inf.output.x?, inf.output.y?);
            // Pixel x of the ROI covers [x0 + x, x0 + x + 1): its centre is + 0.5.
            Some((ox as f64 + x as f64 + 0.5 - gx).hypot(oy as f64 + y as f64 + 0.5 - gy))
        })
        .collect();
    let got: Vec<f64> = errors.iter().flatten().copied().collect();
    Detection {
        frames: got.len(),
        mean_error_px: (!got.is_empty()).then(|| got.iter().sum::<f64>() / got.len() as f64),
        silent_frames: silent,
        errors_px: errors,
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

#[allow(clippy::too_many_arguments)]
pub(super) fn simulate(
    chip: &ChipSpec,
    net: &Network,
    inputs: &[Input],
    truth: Option<&GroundTruth>,
    steps: Option<usize>,
    rule: DynapRule,
    mode: AkidaMode,
    seed: u64,
) -> anyhow::Result<Simulated> {
    let placement = map::map(chip, net, &MapOptions { akida_mode: mode });
    if !placement.ok {
        return Ok(Simulated {
            placement,
            report: None,
            detection: None,
        });
    }
    let layout = layout_of(chip, net, &placement)?;
    let opts = RunOptions {
        steps: steps.unwrap_or_else(|| default_steps(chip)),
        seed,
        dynapcnn_rule: rule,
        ..RunOptions::default()
    };
    let frames: Vec<Frame> = inputs.iter().map(|i| i.frame.clone()).collect();
    let report = engine::run(chip, net, &layout, &frames, &opts)?;
    let detection = truth.map(|t| detection(inputs, &report, t));
    Ok(Simulated {
        placement,
        report: Some(report),
        detection,
    })
}

pub fn run_run(a: RunArgs) -> anyhow::Result<Outcome> {
    if let Some(n) = a.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global()
            .ok();
    }
    let chip = load_chip(&a.chip)?;
    let net = load_model(&a.model)?;
    let gt = default_gt(&a.input, &a.gt);
    let inputs = load_inputs(&a.input, gt.as_deref(), a.frames.max(1), net.input)?;
    let truth = gt.as_deref().map(load_truth).transpose()?;
    let rule = if a.dynapcnn_rule == "sinabs" {
        DynapRule::Sinabs
    } else {
        DynapRule::Chip
    };
    let mode = if a.akida_mode == "minimal" {
        AkidaMode::Minimal
    } else {
        AkidaMode::AllNps
    };
    let o = simulate(
        &chip,
        &net,
        &inputs,
        truth.as_ref(),
        a.steps,
        rule,
        mode,
        a.seed,
    )?;
    let Some(report) = &o.report else {
        if a.json {
            println!("{}", serde_json::to_string_pretty(&o.placement)?);
        } else {
            print!("{}", table(&o.placement));
        }
        return Ok(Outcome::Rejected);
    };
    if a.json {
        let mut v = serde_json::to_value(report)?;
        v["input"] = serde_json::json!(a.input);
        v["placement"] = serde_json::to_value(&o.placement)?;
        v["detection"] = serde_json::to_value(&o.detection)?;
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        print!("{}", run_table(report, &o, &a.input));
    }
    Ok(Outcome::Ok)
}

fn run_table(r: &RunReport, o: &Simulated, input: &Path) -> String {
    let n = r.inferences_run.max(1) as f64;
    let mut s = format!(
        "{} on {} ({}), {} inference(s) of {} step(s) from {}\n",
        r.model,
        r.chip.name,
        r.mode,
        r.inferences_run,
        r.steps,
        input.display()
    );
    s += &format!("  latency per inference   {:>10.3} us", r.latency_us / n);
    if let Some(c) = r.latency_cycles {
        s += &format!("  ({} NP clock cycles in all)", c);
    }
    s += "\n";
    s += &format!("  synaptic operations     {:>10}\n", r.synops);
    s += &format!("  spikes                  {:>10}\n", r.spikes);
    s += &format!("  neuron updates          {:>10}\n", r.neuron_updates);
    s += &format!(
        "  messages / hops         {:>10} / {}\n",
        r.messages, r.hops
    );
    s += &format!(
        "  energy per inference    {:>10.4} uJ (synapse {:.4}, neuron {:.4}, network {:.4}, static {:.4})\n",
        r.energy_uj / n,
        r.energy.synapse_uj / n,
        r.energy.neuron_uj / n,
        r.energy.network_uj / n,
        r.energy.static_uj / n
    );
    s += &format!("  average power           {:>10.4} mW\n", r.power_mw);
    if let (Some(x), Some(y)) = (r.output.x, r.output.y) {
        s += &format!("  last output (x, y)      {:>10}\n", format!("({x}, {y})"));
    }
    if let Some(d) = &o.detection {
        let silent = match d.silent_frames {
            0 => String::new(),
            n => format!(" ({n} silent frames without an answer)"),
        };
        match d.mean_error_px {
            Some(e) => {
                s += &format!(
                    "  detection error         {:>10.2} px mean over {} frames{silent}\n",
                    e, d.frames
                )
            }
            None if d.silent_frames > 0 => {
                s += &format!("  detection error                n/a: no answer{silent}\n")
            }
            None => {}
        }
    }
    s += "  per layer:\n";
    for l in &r.layers {
        s += &format!(
            "    {:<10} synops {:>9}  spikes {:>7}  busy {:>10.3} us  utilisation {:>5.1}%\n",
            l.name,
            l.counts.synops,
            l.counts.spikes,
            l.busy_us,
            100.0 * l.utilisation
        );
    }
    for w in &r.warnings {
        s += &format!("  warning: {w}\n");
    }
    s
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

/// One row of `neurochip compare`.
#[derive(Debug, Serialize)]
pub struct CompareRow {
    /// Chip.
    pub chip: String,
    /// Model.
    pub model: String,
    /// Whether the model maps.
    pub ok: bool,
    /// Time steps per inference.
    pub steps: usize,
    /// Predicted inference time, ms (mean over inputs).
    pub inference_ms: Option<f64>,
    /// Predicted energy per inference, uJ.
    pub energy_uj: Option<f64>,
    /// Predicted average power, mW.
    pub power_mw: Option<f64>,
    /// Synaptic operations per inference.
    pub synops: Option<f64>,
    /// The paper's inference time, ms.
    pub paper_inference_ms: f64,
    /// The paper's power, mW.
    pub paper_power_mw: f64,
    /// Predicted / paper inference time.
    pub time_ratio: Option<f64>,
    /// Predicted / paper power.
    pub power_ratio: Option<f64>,
    /// Where the paper's numbers come from.
    pub paper_note: String,
}

pub fn run_compare(a: CompareArgs) -> anyhow::Result<Outcome> {
    let gt = default_gt(&a.input, &a.gt);
    let truth = gt.as_deref().map(load_truth).transpose()?;
    let mut rows = Vec::new();
    for (chip_name, model_file) in DEFAULT_PAIRS {
        let chip = load_chip(chip_name)?;
        let net = load_model(Path::new(model_file))?;
        let inputs = load_inputs(&a.input, gt.as_deref(), a.frames.max(1), net.input)?;
        let o = simulate(
            &chip,
            &net,
            &inputs,
            truth.as_ref(),
            None,
            DynapRule::Chip,
            AkidaMode::AllNps,
            0,
        )?;
        let (_, t, p, note) = PAPER
            .iter()
            .find(|r| r.0 == *chip_name)
            .copied()
            .unwrap_or(("", f64::NAN, f64::NAN, ""));
        let r = o.report.as_ref();
        let n = r.map(|r| r.inferences_run.max(1) as f64).unwrap_or(1.0);
        let ms = r.map(|r| r.latency_us / n / 1000.0);
        let pw = r.map(|r| r.power_mw);
        rows.push(CompareRow {
            chip: chip.name.clone(),
            model: net.name.clone(),
            ok: o.placement.ok,
            steps: r.map(|r| r.steps).unwrap_or(0),
            inference_ms: ms,
            energy_uj: r.map(|r| r.energy_uj / n),
            power_mw: pw,
            synops: r.map(|r| r.synops as f64 / n),
            paper_inference_ms: t,
            paper_power_mw: p,
            time_ratio: ms.map(|m| m / t),
            power_ratio: pw.map(|x| x / p),
            paper_note: note.to_string(),
        });
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        let f =
            |v: Option<f64>, d: usize| v.map(|x| format!("{x:.d$}")).unwrap_or_else(|| "-".into());
        println!(
            "{:<9} {:>5} {:>12} {:>12} {:>10} {:>12} {:>10} {:>8} {:>8}",
            "chip",
            "steps",
            "time [ms]",
            "energy [uJ]",
            "power [mW]",
            "paper [ms]",
            "paper [mW]",
            "t ratio",
            "P ratio"
        );
        for r in &rows {
            println!(
                "{:<9} {:>5} {:>12} {:>12} {:>10} {:>12.2} {:>10.1} {:>8} {:>8}",
                r.chip,
                r.steps,
                f(r.inference_ms, 4),
                f(r.energy_uj, 4),
                f(r.power_mw, 3),
                r.paper_inference_ms,
                r.paper_power_mw,
                f(r.time_ratio, 3),
                f(r.power_ratio, 3)
            );
        }
        println!("paper: Ziegler et al., Tables II-III (inference time on chip; power measured or from specs).");
        println!("speck2f runs neurochip's trained DynapCNN weights (models/ball-dynapcnn-trained.toml); the Akida and Loihi 2 models carry seeded random weights, not the paper's trained ones: their activity, and so time and energy, differ.");
    }
    Ok(if rows.iter().all(|r| r.ok) {
        Outcome::Ok
    } else {
        Outcome::Rejected
    })
}
