//! `neurochip run` and `neurochip compare`: map, then simulate on the event-driven engine.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::map::table;
use super::Outcome;
use neurochip::engine::{DynapRule, InitState, Leak};
pub use neurochip::experiment::{
    default_frames, default_gt, layout_of, load_chip, load_inputs, load_model, load_model_dt,
    load_truth, simulate, simulated_error_px, training_samples, ChipCheck, Simulated,
    DEFAULT_PAIRS, DEFAULT_TRACE, PAPER,
};
use neurochip::experiment::{
    paper_steps, simulate_streamed, write_traces, FrameSource, SimOptions, Trace,
};
use neurochip::map::AkidaMode;
use neurochip::report::{InferenceReport, RunReport};

/// Arguments of `neurochip run`.
#[derive(Debug, clap::Args)]
pub struct RunArgs {
    /// Chip name or chip file.
    #[arg(long, default_value = "speck2f")]
    pub chip: String,
    /// Model file [default: the chip family's trained ball detector:
    /// models/ball-dynapcnn-trained.toml (DynapCNN, Speck), models/ball-akida-trained.toml
    /// (Akida), models/ball-loihi2-trained.toml (Loihi)].
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Input: a `.npy` binary frame (H x W) or frame sequence (N x H x W), or an event
    /// recording (`.raw`, `.dat`, `.csv`, `.aedat4`) cut into 1 ms ROI frames.
    #[arg(long, default_value = DEFAULT_TRACE)]
    pub input: PathBuf,
    /// Ground truth CSV (`t_us,x_px,y_px,...`) for a recording: the ROI follows it and the
    /// pixel error of the output is reported. Default: `traces/rally_gt.csv` for the
    /// shipped rally, none otherwise (the ROI then follows the set pixels' centroid).
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Frames to take from a recording (default 20; empty windows are skipped) or from a
    /// `.npy` sequence (its first N; default all of them).
    #[arg(long, value_parser = super::at_least_one)]
    pub frames: Option<usize>,
    /// Time steps per inference (default: 20 on Loihi, 1 elsewhere).
    #[arg(long)]
    pub steps: Option<usize>,
    /// DynapCNN neuron rule: `chip` (one spike per input event, the default) or `sinabs`
    /// (multi-spike). An error on chips of other families.
    #[arg(long, value_parser = ["chip", "sinabs"])]
    pub dynapcnn_rule: Option<String>,
    /// Akida mapping mode.
    #[arg(long, value_parser = ["minimal", "all-nps"], default_value = "all-nps")]
    pub akida_mode: String,
    /// A label recorded in the report's `seed` key, nothing more: the simulation is
    /// deterministic, and a model's random weights take the seed in its own file
    /// (reported as `model_seed`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The input's frames are the steps of ONE inference, frame t at step t: an N x H x W
    /// `.npy` runs N steps; a recording, --frames consecutive 1 ms windows from the first
    /// active one (empty windows included). --steps must then be absent or equal N.
    #[arg(long)]
    pub input_steps: bool,
    /// Report each hardware layer's state after every step, in
    /// `inferences[i].layers[j].trace`: spikes, v, u (Loihi), synops and events_out (after
    /// pooling), neurons in C x H x W order.
    #[arg(long)]
    pub trace: bool,
    /// Write the per-step traces as `.npy` files into DIR
    /// (`<inference>_<layer>_<field>.npy`), named in `trace_files` in the JSON; without
    /// --trace the arrays are left out of the JSON.
    #[arg(long, value_name = "DIR")]
    pub trace_out: Option<PathBuf>,
    /// Trace only these hardware layers (comma-separated weight-layer names); implies
    /// --trace unless --trace-out is given.
    #[arg(long, value_delimiter = ',', value_name = "LAYERS")]
    pub trace_layers: Option<Vec<String>>,
    /// Worker threads for independent frames (the report is identical for any count).
    #[arg(long)]
    pub threads: Option<usize>,
    /// NIR time step in seconds (the help text is [`super::DT_HELP`]).
    #[arg(long, value_name = "SECONDS", value_parser = super::time_step, allow_negative_numbers = true, help = super::DT_HELP)]
    pub dt: Option<f64>,
    #[command(flatten)]
    pub speck: SpeckArgs,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Keep every inference's own report in `inferences` (as `--trace` does). Without it
    /// `inferences` is empty and the run holds only its totals, so that memory stays flat
    /// however many frames it reads.
    #[arg(long)]
    pub per_inference: bool,
    /// Print one JSON object per line: each inference's report (the object
    /// `inferences[i]` holds) as it is made, then the run's report (as `--json` prints it,
    /// on one line, `inferences` empty).
    #[arg(long, conflicts_with = "json")]
    pub jsonl: bool,
}

/// DynapCNN / Speck options of `run` (and `table`).
#[derive(Debug, Clone, clap::Args)]
pub struct SpeckArgs {
    /// Where input events come from: `host` (written into the first core, any channel
    /// count the core takes; sinabs's default) or `dvs` (the chip's 128 x 128 sensor:
    /// 2 polarity channels at most; recordings are binned to it, see README).
    #[arg(long, value_parser = ["host", "dvs"], default_value = "host")]
    pub input_source: String,
    /// DVS input: the DVS layer's sum pooling (1, 2 or 4).
    #[arg(long, default_value_t = 1)]
    pub dvs_pool: usize,
    /// Every frame an independent inference from its initial state (a host rewriting
    /// the states), instead of the chip's one stream through the same neuron states.
    #[arg(long)]
    pub reset_per_frame: bool,
    /// Initial neuron states: `zero`, or `random` (uniform in [min_v, threshold), from
    /// --seed: what an unwritten chip holds, sinabs #148).
    #[arg(long, value_parser = ["zero", "random"], default_value = "zero")]
    pub init_state: String,
    /// Chip rule: layers whose bias leaks on the slow clock: `none`, `all`, or names
    /// separated by commas.
    #[arg(long, default_value = "none")]
    pub leak: String,
    /// Slow-clock frequency, Hz (default: the chip file's).
    #[arg(long)]
    pub slow_clock_hz: Option<f64>,
    /// Chip rule: switch the input congestion balancer on (drops input events that arrive
    /// while a core is busy; default: the chip file's).
    #[arg(long)]
    pub congestion_balancer: bool,
    /// Chip rule: output decimator, each layer passes 1 of 2^K spikes (default: the chip
    /// file's).
    #[arg(long, value_name = "K", value_parser = clap::value_parser!(u32).range(0..=16))]
    pub decimate: Option<u32>,
}

impl SpeckArgs {
    /// These options on top of `o`.
    pub fn apply(&self, mut o: SimOptions) -> SimOptions {
        o.input_source = super::map::input_source(&self.input_source);
        o.reset_per_frame = self.reset_per_frame;
        o.init_state = if self.init_state == "random" {
            InitState::Random
        } else {
            InitState::Zero
        };
        o.leak = match self.leak.as_str() {
            "none" => Leak::Off,
            "all" => Leak::All,
            names => Leak::Layers(
                names
                    .split(',')
                    .map(|n| n.trim().to_string())
                    .filter(|n| !n.is_empty())
                    .collect(),
            ),
        };
        o.slow_clock_hz = self.slow_clock_hz;
        o.congestion_balancer = self.congestion_balancer.then_some(true);
        o.decimate = self.decimate;
        o
    }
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
    /// Frames to take from a recording or a `.npy` sequence.
    #[arg(long, default_value_t = 20, value_parser = super::at_least_one)]
    pub frames: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// DynapCNN / Speck row: `chip` (the chip's one-spike rule at the paper's 8 steps, the
    /// default) or `sinabs` (sinabs's multi-spike rule at its 1 step).
    #[arg(long, value_parser = ["chip", "sinabs"])]
    pub dynapcnn_rule: Option<String>,
    /// DynapCNN / Speck row: every frame an independent inference from rest (a host that
    /// rewrites the states) instead of the chip's one stream through carried state.
    #[arg(long)]
    pub reset_per_frame: bool,
}

pub fn run_run(a: RunArgs) -> anyhow::Result<Outcome> {
    if let Some(n) = a.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global()
            .ok();
    }
    let chip = load_chip(&a.chip)?;
    super::check_dynapcnn_rule(a.dynapcnn_rule.as_deref(), &chip)?;
    let model = a
        .model
        .clone()
        .unwrap_or_else(|| PathBuf::from(neurochip::experiment::default_model(&chip)));
    let net = load_model_dt(&model, a.dt)?;
    let gt = default_gt(&a.input, &a.gt);
    let source = super::map::input_source(&a.speck.input_source);
    let frames = a.frames.unwrap_or_else(|| default_frames(&a.input));
    // Frames are read as the engine consumes them (issue 15).
    let mut input = if a.input_steps {
        FrameSource::open_steps(
            &a.input,
            gt.as_deref(),
            frames,
            net.input,
            source,
            a.speck.dvs_pool,
        )?
    } else {
        FrameSource::open(
            &a.input,
            gt.as_deref(),
            frames,
            net.input,
            source,
            a.speck.dvs_pool,
        )?
    };
    // A recording's source read the ground truth already (parsing it is most of opening).
    let truth = match input.truth() {
        Some(t) => Some(t.clone()),
        None => gt.as_deref().map(load_truth).transpose()?,
    };
    let trace = match (&a.trace_layers, a.trace || a.trace_out.is_some()) {
        (Some(names), _) => Trace::Layers(names.clone()),
        (None, true) => Trace::All,
        (None, false) => Trace::Off,
    };
    let rule = if a.dynapcnn_rule.as_deref() == Some("sinabs") {
        DynapRule::Sinabs
    } else {
        DynapRule::Chip
    };
    let mode = if a.akida_mode == "minimal" {
        AkidaMode::Minimal
    } else {
        AkidaMode::AllNps
    };
    let opts = a.speck.apply(SimOptions {
        steps: a.steps,
        rule,
        akida_mode: mode,
        seed: a.seed,
        input_steps: a.input_steps,
        trace,
        ..SimOptions::default()
    });
    // Per-step traces live in the inferences' reports: a traced run keeps them.
    let keep = a.per_inference || opts.trace != Trace::Off;
    let mut out = std::io::stdout().lock();
    let mut on_inference = |inf: &InferenceReport| -> anyhow::Result<()> {
        if a.jsonl {
            serde_json::to_writer(&mut out, inf)?;
            writeln!(out)?;
        }
        Ok(())
    };
    let mut o = simulate_streamed(
        &chip,
        &net,
        &mut input,
        truth.as_ref(),
        &opts,
        keep,
        &mut on_inference,
    )?;
    if let (Some(dir), Some(r)) = (&a.trace_out, o.report.as_mut()) {
        write_traces(r, dir, a.trace)?;
    }
    let Some(report) = &o.report else {
        if a.json {
            println!("{}", serde_json::to_string_pretty(&o.placement)?);
        } else if a.jsonl {
            println!("{}", serde_json::to_string(&o.placement)?);
        } else {
            print!("{}", table(&o.placement));
        }
        return Ok(Outcome::Rejected);
    };
    if a.json || a.jsonl {
        let mut v = serde_json::to_value(report)?;
        v["input"] = serde_json::json!(a.input);
        v["dt_s"] = serde_json::json!(a.dt);
        v["placement"] = serde_json::to_value(&o.placement)?;
        v["detection"] = serde_json::to_value(&o.detection)?;
        if a.jsonl {
            println!("{}", serde_json::to_string(&v)?);
        } else {
            println!("{}", serde_json::to_string_pretty(&v)?);
        }
    } else {
        print!("{}", run_table(report, &o, &a.input));
        if let Some(dt) = a.dt {
            println!(
                "  NIR time step           {dt:>10} s (time constants read as tau / dt steps)"
            );
        }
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
    if let Some(c) = r.output.class {
        s += &format!("  last output (class)     {c:>10}\n");
    } else if r.output.counts.len() >= 2 && r.output.counts.len().is_multiple_of(2) {
        let answer = match (r.output.x, r.output.y) {
            (Some(x), Some(y)) => format!("({x}, {y})"),
            _ => "no answer".to_string(),
        };
        s += &format!("  last output (x, y)      {answer:>10}\n");
    }
    // What the error was measured under: the rule, the steps and how states were treated.
    let how = match &r.state {
        Some(st) => format!(
            "{}, {} step(s), {}",
            r.mode,
            r.steps,
            if st.reset_per_frame {
                "state reset per frame"
            } else {
                "state carried between frames"
            }
        ),
        None => format!("{}, {} step(s)", r.mode, r.steps),
    };
    if let Some(d) = &o.detection {
        let silent = match d.silent_frames {
            0 => String::new(),
            n => format!(" ({n} silent frames without an answer)"),
        };
        match d.mean_error_px {
            Some(e) => {
                s += &format!(
                    "  detection error         {:>10.2} px mean over {} frames{silent} [{how}]\n",
                    e, d.frames
                )
            }
            None if d.silent_frames > 0 => {
                s += &format!("  detection error                n/a: no answer{silent} [{how}]\n")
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
    s += &step_table(r);
    for w in &r.warnings {
        s += &format!("  warning: {w}\n");
    }
    if let Some(w) = r.realtime.warning() {
        s += &format!("  warning: {w}\n");
    }
    s
}

/// One row of `neurochip compare`.
#[derive(Debug, Serialize)]
pub struct CompareRow {
    /// Chip.
    pub chip: String,
    /// Model.
    pub model: String,
    /// The model file (the chip's trained detector).
    pub model_file: String,
    /// Mean detection error over answered frames, px (null without ground truth or answer).
    pub error_px: Option<f64>,
    /// Frames with the ball in view and no answer.
    pub silent_frames: usize,
    /// Whether the model maps.
    pub ok: bool,
    /// Time steps per inference.
    pub steps: usize,
    /// Neuron rule: `chip` (the chip's own arithmetic) or `sinabs` (DynapCNN's
    /// training-time rule, `--dynapcnn-rule sinabs`).
    pub rule: &'static str,
    /// DynapCNN: `carried` (one stream through the same states, the chip's default) or
    /// `reset` (every frame from rest, `--reset-per-frame`); `reset` for the other chips
    /// (their layers start every inference at rest).
    pub state: &'static str,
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
    let sinabs = a.dynapcnn_rule.as_deref() == Some("sinabs");
    for (chip_name, model_file) in DEFAULT_PAIRS {
        let chip = load_chip(chip_name)?;
        let net = load_model(Path::new(model_file))?;
        let inputs = load_inputs(&a.input, gt.as_deref(), a.frames, net.input)?;
        let dynapcnn = matches!(chip.family, neurochip::chip::Family::Dynapcnn(_));
        let rule = if sinabs && dynapcnn {
            DynapRule::Sinabs
        } else {
            DynapRule::Chip
        };
        // Each row at the paper's own step count (DynapCNN on the chip: 8, sinabs's rule 1).
        let opts = SimOptions {
            steps: Some(paper_steps(&chip, rule)),
            rule,
            reset_per_frame: a.reset_per_frame,
            ..SimOptions::default()
        };
        let o = simulate(&chip, &net, &inputs, truth.as_ref(), &opts)?;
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
            model_file: model_file.to_string(),
            error_px: o.detection.as_ref().and_then(|d| d.mean_error_px),
            silent_frames: o.detection.as_ref().map_or(0, |d| d.silent_frames),
            ok: o.placement.ok,
            steps: r.map(|r| r.steps).unwrap_or(0),
            rule: if rule == DynapRule::Sinabs {
                "sinabs"
            } else {
                "chip"
            },
            state: if dynapcnn && !a.reset_per_frame {
                "carried"
            } else {
                "reset"
            },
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
            "{:<9} {:<6} {:<7} {:>5} {:>10} {:>12} {:>12} {:>10} {:>12} {:>10} {:>8} {:>8}",
            "chip",
            "rule",
            "state",
            "steps",
            "error [px]",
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
                "{:<9} {:<6} {:<7} {:>5} {:>10} {:>12} {:>12} {:>10} {:>12.2} {:>10.1} {:>8} {:>8}",
                r.chip,
                r.rule,
                r.state,
                r.steps,
                f(r.error_px, 2),
                f(r.inference_ms, 4),
                f(r.energy_uj, 4),
                f(r.power_mw, 3),
                r.paper_inference_ms,
                r.paper_power_mw,
                f(r.time_ratio, 3),
                f(r.power_ratio, 3)
            );
        }
        println!("paper: Ziegler et al., Tables II-III (inference time on chip; power measured or from specs). Each row runs the paper's step count (speck2f chip rule 8, sinabs rule 1, Akida 1, Loihi 2 20); on the asynchronous chip a step presents the frame's events once more. State: carried = one stream through the same neuron states (the chip), reset = every frame from rest.");
        println!("Each chip runs the detector neurochip trained for it ({}), not the paper's own weights: their activity, and so time and energy, may differ.", DEFAULT_PAIRS.iter().map(|p| p.1).collect::<Vec<_>>().join(", "));
    }
    Ok(if rows.iter().all(|r| r.ok) {
        Outcome::Ok
    } else {
        Outcome::Rejected
    })
}

/// The first inference's per-step traces, summed over each layer's neurons (the full
/// arrays are in the JSON or the `.npy` files).
fn step_table(r: &RunReport) -> String {
    let Some(inf) = r.inferences.first() else {
        return String::new();
    };
    let mut s = String::new();
    for l in &inf.layers {
        if let Some(t) = &l.trace {
            s += &format!(
                "  per step, layer {} (inference {} of {}; all neurons: --json or --trace-out):\n",
                l.name, inf.index, r.inferences_run
            );
            s += "    step     spikes     synops  events out       v min       v max\n";
            for k in 0..t.steps {
                let row = |f: &[i64], w: usize| f[k * w..(k + 1) * w].to_vec();
                let v = row(&t.v, t.neurons);
                // Akida layers have no spikes, only activations (events out).
                let spikes: u64 = t
                    .spikes
                    .get(k * t.neurons..(k + 1) * t.neurons)
                    .map_or(0, |r| r.iter().map(|&x| x as u64).sum());
                let out: i64 = row(&t.events_out, t.outputs).iter().sum();
                let (lo, hi) = (
                    v.iter().min().copied().unwrap_or(0),
                    v.iter().max().copied().unwrap_or(0),
                );
                s += &format!(
                    "    {k:>4} {spikes:>10} {:>10} {out:>11} {lo:>11} {hi:>11}\n",
                    t.synops[k]
                );
            }
        }
        if let Some(files) = &l.trace_files {
            let names: Vec<String> = files.values().map(|p| p.display().to_string()).collect();
            s += &format!("  trace of {} written to {}\n", l.name, names.join(", "));
        }
    }
    s
}
