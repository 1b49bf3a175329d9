//! `neurochip train`: train the ball detector's weights on a recording with ground truth,
//! then check them on the simulated chip.

use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::Serialize;

use super::map::{load_chip, load_model, resolve_model};
use super::run::{simulated_error_px, training_samples};
use super::Outcome;
use neurochip::chip::Family;
use neurochip::engine::DynapRule;
use neurochip::experiment::{paper_steps, simulated_error_px_steps};
use neurochip::trace::cache;
use neurochip::trace::synth::SynthConfig;
use neurochip::trace::truth::gt_beside;
use neurochip::train::akida::AkidaTrainer;
use neurochip::train::chip_rule::{ChipEpochStat, ChipLoss, ChipRuleTrainer};
use neurochip::train::loihi::LoihiTrainer;
use neurochip::train::{self, EpochStat, LrSchedule, TrainConfig, Trainer};

/// Arguments of `neurochip train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// Model file; its weights, or its seeded random ones, are the starting point. Default
    /// per chip family: `models/ball-dynapcnn.toml` (DynapCNN / Speck, an IF network trained
    /// as one sinabs step), `models/ball-akida.toml` (Akida, quantisation-aware training),
    /// `models/ball-loihi2.toml` (Loihi, CUBA-LIF over the chip's time steps, BPTT).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Training recording. Default: a synthetic rally made for training (seed 1, 20 s,
    /// 24 flights), never the shipped test rally; synthesised once and kept in the cache
    /// directory ($NEUROCHIP_CACHE_DIR, else $XDG_CACHE_HOME/neurochip, else
    /// ~/.cache/neurochip).
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// Ground truth of the training recording; default: INPUT with `_gt.csv`.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Validation recording, with `--val-gt`. Default: a synthetic validation rally (seed 2,
    /// 8 s, 10 flights), neither the training rally nor the shipped test rally; cached as
    /// the training rally is.
    #[arg(long)]
    pub val: Option<PathBuf>,
    /// Ground truth of the validation recording; default: VAL with `_gt.csv`.
    #[arg(long)]
    pub val_gt: Option<PathBuf>,
    /// Most frames to take from each recording.
    #[arg(long, default_value_t = 20_000, value_parser = super::at_least_one)]
    pub frames: usize,
    /// Passes over the training set (default: 20 for DynapCNN, 4 for Akida, 9 for Loihi;
    /// Akida and Loihi keep the epoch with the lowest validation error). DynapCNN: 0 skips
    /// the sinabs-rule stage (the model's weights go straight to the chip-rule stage).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// DynapCNN: passes of the chip-rule stage after the sinabs-rule training, whose
    /// forward pass is the chip's own rule (one spike per event, surplus kept) over
    /// `--chip-rule-steps` presentations; the epoch with the lowest chip-rule validation
    /// error is kept, the sinabs-trained network (epoch 0) included. Default 0: the stage
    /// is off (the shipped weights' model file gives the command that made them).
    #[arg(long, default_value_t = DEFAULT_CHIP_RULE_EPOCHS)]
    pub chip_rule_epochs: usize,
    /// DynapCNN: Adam learning rate of the chip-rule stage.
    #[arg(long, default_value_t = DEFAULT_CHIP_RULE_LR)]
    pub chip_rule_lr: f32,
    /// DynapCNN: presentations of each frame in the chip-rule stage and its chip check
    /// (default: the paper's 8).
    #[arg(long, value_parser = super::at_least_one)]
    pub chip_rule_steps: Option<usize>,
    /// DynapCNN: loss of the chip-rule stage: `mse` (the sinabs stage's, against the target
    /// bumps) or `softmax` (cross-entropy of each population's softmax over its rates).
    #[arg(long, default_value = "softmax", value_parser = ["mse", "softmax"])]
    pub chip_rule_loss: String,
    /// DynapCNN: weight W of the sinabs rule's loss in the chip-rule stage: the stage's loss
    /// is the chip rule's plus W times the sinabs stage's on the same batch, and above 0 the
    /// kept epoch is the one whose larger validation error of the two rules is the lowest
    /// (`train::chip_rule`). 0 (the default): the chip rule's loss and error alone.
    #[arg(long, default_value_t = 0.0)]
    pub chip_rule_sinabs_weight: f32,
    /// Train on every K-th training frame (consecutive 1 ms frames are nearly alike).
    /// Default: 1, on Loihi 4 (its training runs every frame for 20 steps).
    #[arg(long, value_parser = super::at_least_one)]
    pub every: Option<usize>,
    /// Samples per gradient step.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 2e-3)]
    pub lr: f32,
    /// How the learning rate changes over the epochs: `constant`, `cosine` (half a cosine
    /// from `--lr` at the first epoch towards 0 after the last) or `step:EVERY:FACTOR`
    /// (`--lr` times FACTOR every EVERY epochs). Adam's moments carry on across epochs.
    /// DynapCNN: it applies to both stages. Default: `step:3:0.5` on Loihi (with its 9
    /// epochs: 2e-3, 1e-3, 5e-4, the recipe of the shipped Loihi 2 weights, chosen on the
    /// validation rally), `constant` elsewhere.
    #[arg(long, value_parser = LrSchedule::parse)]
    pub lr_schedule: Option<LrSchedule>,
    /// Shuffling (and shift) seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Largest random translation of each training frame, px per axis (0: frames as cut).
    /// The default lets the detector find a ball off the ROI's centre, which it meets when
    /// the ROI follows its own answers (`neurochip track`).
    #[arg(long, default_value_t = 8)]
    pub shift_px: usize,
    /// Standard deviation of the translation, px: 0 draws it uniformly up to
    /// `--shift-px`; above 0, normally (rounded, clipped to `--shift-px`): the spread of the
    /// ROI offsets a closed-loop tracker produces (its own error), see the README.
    #[arg(long, default_value_t = 0.0)]
    pub shift_sigma_px: f32,
    /// Width (standard deviation) of the Gaussian target bump in each output population,
    /// px (default 1.5). The paper's target (1 at the ball's neuron, 0.5 at its two
    /// neighbours, 0 elsewhere) is a bump of sd 0.85 px (exp(-1 / (2 sd^2)) = 0.5).
    #[arg(long, default_value_t = 1.5)]
    pub target_sigma_px: f32,
    /// Height of the target bump, spikes of the output neuron at the ball (default 4). The
    /// argmax readout takes the first of tied maxima, so a low peak (few output spikes in
    /// one step) leaves many ties and a bias towards index 0; a higher one resolves more.
    #[arg(long, default_value_t = 4.0)]
    pub target_peak: f32,
    /// Weight of the loss term on each layer's largest absolute weight (the paper's weight
    /// normalisation); 0 leaves it out.
    #[arg(long, default_value_t = 0.0)]
    pub weight_max_penalty: f32,
    /// Weight of the paper's synaptic-operation loss term (sinabs's synops counter), in
    /// loss units per synop of a frame; 0 (the default, an ASSUMPTION: the paper gives no
    /// weight) leaves it out. Applies to the sinabs-rule training and the chip-rule stage.
    #[arg(long, default_value_t = 0.0)]
    pub synops_weight: f32,
    /// Chip to train for: its family picks the trainer and the default model, and the
    /// trained network is checked on it (DynapCNN: both rules; Akida and Loihi: the
    /// integer engine).
    /// A chip that rejects the model exits 1 before training.
    #[arg(long, default_value = "speck2f")]
    pub chip: String,
    /// Output weights (`.npz`, arrays `<layer>.weight` / `<layer>.bias`).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Akida and Loihi: the model file written beside the weights (Akida's per-channel
    /// `act_step` and `threshold`, Loihi's weight exponents live there). Default: OUTPUT
    /// with `.toml`.
    #[arg(long)]
    pub model_out: Option<PathBuf>,
    /// Worker threads (the weights are identical for any count).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Print one JSON line per epoch to stderr as it ends (`epoch`, `loss`,
    /// `train_error_px`, `val_error_px`), for scripts that watch a long run.
    #[arg(long)]
    pub progress_json: bool,
}

/// Default passes of the DynapCNN chip-rule stage.
const DEFAULT_CHIP_RULE_EPOCHS: usize = 0;
/// Default learning rate of the chip-rule stage.
const DEFAULT_CHIP_RULE_LR: f32 = 3e-5;

/// The DynapCNN chip-rule stage in `train --json`.
#[derive(Debug, Serialize)]
struct ChipRuleStage {
    /// Presentations of each frame (the chip rule's steps).
    steps: usize,
    /// Adam learning rate.
    lr: f32,
    /// Weight of the sinabs rule's loss in the stage's loss (`--chip-rule-sinabs-weight`).
    sinabs_weight: f32,
    /// What the kept epoch was chosen on: `chip_rule_error` (weight 0) or
    /// `max_of_chip_rule_and_sinabs_error`.
    criterion: &'static str,
    /// Epoch 0 (the sinabs-trained start) first, then each trained epoch.
    epochs: Vec<ChipEpochStat>,
    /// The epoch whose weights were kept (0: the stage did not improve on its start).
    best_epoch: usize,
}

/// What `train --json` prints.
#[derive(Debug, Serialize)]
struct TrainReport {
    model: String,
    train_input: String,
    /// The cached synthetic training rally read (null with `--input`).
    train_cache: Option<String>,
    /// The cached synthetic validation rally read (null with `--val`).
    val_cache: Option<String>,
    /// Time steps per inference in training and in the chip check (Loihi: the chip's 20;
    /// DynapCNN's sinabs step and Akida: 1).
    steps: usize,
    /// Every how many training frames one was trained on (`--every`).
    train_every: usize,
    train_samples: usize,
    val_samples: usize,
    config: TrainConfig,
    epochs: Vec<EpochStat>,
    /// Float network (what one sinabs step computes, before quantisation) on the validation set.
    val_error_px: Option<f64>,
    /// The baseline to beat: always answering the ROI's centre. The ROI follows the ball
    /// (its last known position, as in the paper), so the ball is never far from it.
    center_guess_error_px: Option<f64>,
    chip: String,
    /// Whether the chip takes the network (when not, the two errors below are null).
    chip_ok: bool,
    /// Detection error on the simulated chip, sinabs's time-stepped rule.
    chip_sinabs_error_px: Option<f64>,
    /// Validation frames without an answer (a silent population) with sinabs's rule.
    chip_sinabs_silent_frames: usize,
    /// The same with the chip's own event-driven rule.
    chip_rule_error_px: Option<f64>,
    /// The same with the chip's rule.
    chip_rule_silent_frames: usize,
    weights: String,
    /// Akida and Loihi: the epoch whose weights were kept (lowest validation error); null
    /// for DynapCNN (the last epoch's are).
    best_epoch: Option<usize>,
    /// Which trainer ran: `sinabs_if` (DynapCNN), `akida_qat` or `lava_dl_cuba` (Loihi).
    trainer: &'static str,
    /// Akida: the folded integer network (as the engine computes it) on the validation set;
    /// Loihi: the quantised fixed-point network (Lava's bit-accurate LIF, as the engine).
    folded_val_error_px: Option<f64>,
    /// Akida: validation frames whose decoded answer the fold changed (rounding of
    /// `act_step` and `threshold` to akida's 1/16), against the quantised float network;
    /// Loihi: those the exported integer network answers otherwise than the trainer's
    /// fixed-point forward pass (0 unless the two disagree).
    fold_changed_frames: usize,
    /// Akida and Loihi: the model file written, null for DynapCNN.
    model_file: Option<String>,
    /// DynapCNN: the chip-rule stage (null when skipped, and on other chips).
    chip_rule_stage: Option<ChipRuleStage>,
    /// DynapCNN: steps of the paper-protocol chip check below (the chip rule's 8).
    chip_rule_paper_steps: Option<usize>,
    /// DynapCNN: validation error on the simulated chip, chip rule, at
    /// `chip_rule_paper_steps` presentations per frame, every frame from rest.
    chip_rule_paper_steps_error_px: Option<f64>,
    /// The same, frames without an answer.
    chip_rule_paper_steps_silent_frames: usize,
    /// DynapCNN: mean synaptic operations per validation frame of the trained float network
    /// (one sinabs step, the synops loss term's count); null for the other chips or without
    /// validation frames.
    val_synops: Option<f64>,
}

/// What `train` prints when the chip rejects the model (before any training).
#[derive(Debug, Serialize)]
struct Rejection {
    model: String,
    chip: String,
    chip_ok: bool,
    violations: Vec<String>,
}

/// `neurochip synth` arguments that make the default training rally (see [`TempRally`]).
const SYNTH_ARGS: &str =
    "--seed 1 --duration-s 20 --flights 24 --clutter 2 --shot-noise-hz 0.03 --leak-hz 0.03";

/// `neurochip synth` arguments of the default validation rally.
const VAL_SYNTH_ARGS: &str =
    "--seed 2 --duration-s 8 --flights 10 --clutter 2 --shot-noise-hz 0.03 --leak-hz 0.03";

/// The synthetic rally of `neurochip synth --seed SEED --duration-s SECONDS --flights
/// FLIGHTS --clutter 2 --shot-noise-hz 0.03 --leak-hz 0.03` (the shipped rally's settings
/// with another seed and length: the same kind of scene, none of its frames), from the
/// cache or synthesised into it.
fn synthetic_rally(
    seed: u64,
    seconds: u64,
    flights: u32,
    quiet: bool,
) -> anyhow::Result<cache::Cached> {
    let cfg = SynthConfig {
        seed,
        duration_us: seconds * 1_000_000,
        flights,
        clutter: 2,
        shot_noise_hz: 0.03,
        leak_hz: 0.03,
        ..SynthConfig::default()
    };
    let dir = cache::dir();
    let r = cache::recording(&cfg, &dir).with_context(|| {
        format!(
            "synthetic rally (seed {seed}) in the cache {}",
            dir.display()
        )
    })?;
    if !quiet {
        let how = if r.fresh {
            "synthesised into"
        } else {
            "read from"
        };
        eprintln!(
            "{seconds} s synthetic rally (seed {seed}) {how} {}",
            r.events.display()
        );
    }
    Ok(r)
}

/// Mean error of always answering the frame's centre.
fn center_guess(
    samples: &[neurochip::train::Sample],
    shape: neurochip::model::Shape,
) -> Option<f64> {
    let (cx, cy) = (shape.w as f64 / 2.0, shape.h as f64 / 2.0);
    let n = samples.len();
    (n > 0).then(|| {
        samples
            .iter()
            .map(|s| (s.target[0] as f64 - cx).hypot(s.target[1] as f64 - cy))
            .sum::<f64>()
            / n as f64
    })
}

/// Which trainer a chip family uses, and its default model and epochs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Flavour {
    Sinabs,
    Akida,
    Loihi,
}

/// A chip family's trainer, default model, epochs, frame stride (`--every`) and learning
/// rate schedule.
fn flavour(chip: &neurochip::chip::ChipSpec) -> (Flavour, &'static str, usize, usize, LrSchedule) {
    match chip.family {
        Family::Dynapcnn(_) => (
            Flavour::Sinabs,
            "models/ball-dynapcnn.toml",
            20,
            1,
            LrSchedule::Constant,
        ),
        Family::Akida(_) => (
            Flavour::Akida,
            "models/ball-akida.toml",
            4,
            1,
            LrSchedule::Constant,
        ),
        // 20 steps of BPTT per frame: a quarter of the frames. Nine passes, the rate halved
        // every three (2e-3, 1e-3, 5e-4): on the validation rally 1.74 px (engine 1.68)
        // against 1.81 (1.73) for the three chained runs of 3 epochs that made the weights
        // shipped before, and 1.87 for a cosine over 9 epochs; about 6 min of CPU.
        Family::Loihi(_) => (
            Flavour::Loihi,
            "models/ball-loihi2.toml",
            9,
            4,
            LrSchedule::Step {
                every: 3,
                factor: 0.5,
            },
        ),
    }
}

/// What a trainer leaves for the report.
struct Trained {
    epochs: Vec<EpochStat>,
    folded_val_error_px: Option<f64>,
    fold_changed_frames: usize,
    model_file: Option<PathBuf>,
    val_synops: Option<f64>,
}

pub fn run_train(a: TrainArgs) -> anyhow::Result<Outcome> {
    if let Some(n) = a.threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global()
            .ok();
    }
    let chip = load_chip(&a.chip)?;
    let sinabs_chip = matches!(chip.family, Family::Dynapcnn(_));
    anyhow::ensure!(
        a.epochs != Some(0) || (sinabs_chip && a.chip_rule_epochs > 0),
        "--epochs must be at least 1 (0 only on DynapCNN with --chip-rule-epochs)"
    );
    anyhow::ensure!(
        a.chip_rule_epochs == 0 || sinabs_chip,
        "--chip-rule-epochs: the chip-rule stage is DynapCNN's; {} is not a DynapCNN",
        chip.name
    );
    anyhow::ensure!(
        a.chip_rule_lr.is_finite() && a.chip_rule_lr > 0.0,
        "--chip-rule-lr must be a positive number"
    );
    anyhow::ensure!(a.batch >= 1, "--batch must be at least 1");
    anyhow::ensure!(
        a.lr.is_finite() && a.lr > 0.0,
        "--lr must be a positive number"
    );
    anyhow::ensure!(
        a.weight_max_penalty.is_finite() && a.weight_max_penalty >= 0.0,
        "--weight-max-penalty must be a number >= 0"
    );
    anyhow::ensure!(
        a.synops_weight.is_finite() && a.synops_weight >= 0.0,
        "--synops-weight must be a number >= 0"
    );
    anyhow::ensure!(
        a.chip_rule_sinabs_weight.is_finite() && a.chip_rule_sinabs_weight >= 0.0,
        "--chip-rule-sinabs-weight must be a number >= 0"
    );
    anyhow::ensure!(
        a.target_sigma_px.is_finite() && a.target_sigma_px > 0.0,
        "--target-sigma-px must be a positive number"
    );
    anyhow::ensure!(
        a.target_peak.is_finite() && a.target_peak > 0.0,
        "--target-peak must be a positive number"
    );
    anyhow::ensure!(
        a.shift_sigma_px.is_finite() && a.shift_sigma_px >= 0.0,
        "--shift-sigma-px must be a number >= 0"
    );
    anyhow::ensure!(a.frames >= 1, "--frames must be at least 1");
    for (what, p) in [("--input", a.input.as_deref()), ("--val", a.val.as_deref())] {
        if let Some(p) = p.filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy")))
        {
            anyhow::bail!(
                "{what} {}: training needs a recording with ground truth (a `.npy` holds frames without where or when they were cut)",
                p.display()
            );
        }
    }
    let (flav, default_model, default_epochs, default_every, default_schedule) = flavour(&chip);
    let every = a.every.unwrap_or(default_every);
    let model_out = (flav != Flavour::Sinabs).then(|| {
        a.model_out
            .clone()
            .unwrap_or_else(|| a.output.with_extension("toml"))
    });
    // Before the training, not after it: an unwritable output must not cost the run.
    for out in std::iter::once(&a.output).chain(model_out.as_ref()) {
        std::fs::File::create(out).with_context(|| format!("cannot write {}", out.display()))?;
        std::fs::remove_file(out).ok();
    }
    let model_path = a.model.clone().unwrap_or_else(|| default_model.into());
    let mut net = load_model(&model_path)?;
    // Before the training too: a network the chip cannot run is not worth training for it.
    let placement = neurochip::map::map(&chip, &net, &neurochip::map::MapOptions::default());
    if !placement.ok {
        let r = Rejection {
            model: net.name.clone(),
            chip: chip.name.clone(),
            chip_ok: false,
            violations: placement
                .violations
                .iter()
                .map(|v| v.message.clone())
                .collect(),
        };
        if a.json {
            println!("{}", serde_json::to_string_pretty(&r)?);
        } else {
            println!(
                "{} rejects `{}` ({}); nothing trained (see `neurochip map`):",
                r.chip,
                r.model,
                resolve_model(&model_path).display()
            );
            for v in &placement.violations {
                print!("{}", super::map::violation_text(v));
            }
        }
        return Ok(Outcome::Rejected);
    }
    let cannot = || {
        format!(
            "cannot train `{}` ({})",
            net.name,
            resolve_model(&model_path).display()
        )
    };
    // Compiled before any rally is synthesised: a model the trainer cannot run fails fast.
    let steps = neurochip::experiment::default_steps(&chip);
    let (mut sinabs, mut akida, mut loihi) = (None, None, None);
    match flav {
        Flavour::Sinabs => sinabs = Some(Trainer::new(&net).with_context(cannot)?),
        Flavour::Akida => akida = Some(AkidaTrainer::new(&net).with_context(cannot)?),
        Flavour::Loihi => loihi = Some(LoihiTrainer::new(&net, steps).with_context(cannot)?),
    }
    let (mut train_cache, mut val_cache) = (None, None);
    let (input, gt) = match &a.input {
        Some(i) => (
            i.clone(),
            a.gt.clone().unwrap_or_else(|| gt_beside(&resolve_model(i))),
        ),
        None => {
            let r = synthetic_rally(1, 20, 24, a.json)?;
            train_cache = Some(r.events.display().to_string());
            (r.events, r.gt)
        }
    };
    let (val_input, val_gt) = match &a.val {
        Some(v) => (
            v.clone(),
            a.val_gt
                .clone()
                .unwrap_or_else(|| gt_beside(&resolve_model(v))),
        ),
        None => {
            let r = synthetic_rally(2, 8, 10, a.json)?;
            val_cache = Some(r.events.display().to_string());
            (r.events, r.gt)
        }
    };
    let frames = a.frames;
    let samples: Vec<_> = training_samples(&input, &gt, frames, net.input)?
        .into_iter()
        .step_by(every)
        .collect();
    anyhow::ensure!(
        !samples.is_empty(),
        "{}: no frame shows the ball inside its ROI",
        input.display()
    );
    let val = training_samples(&val_input, &val_gt, frames, net.input)?;
    let cfg = TrainConfig {
        epochs: a.epochs.unwrap_or(default_epochs),
        batch: a.batch,
        lr: a.lr,
        lr_schedule: a.lr_schedule.unwrap_or(default_schedule),
        seed: a.seed,
        shift_px: a.shift_px,
        shift_sigma_px: a.shift_sigma_px,
        sigma_px: a.target_sigma_px,
        peak: a.target_peak,
        weight_max_penalty: a.weight_max_penalty,
        synops_weight: a.synops_weight,
        chip_rule_sinabs_weight: a.chip_rule_sinabs_weight,
    };
    if !a.json {
        println!(
            "training {} for {} on {} frames of {} ({} validation frames of {})",
            net.name,
            chip.name,
            samples.len(),
            input.display(),
            val.len(),
            val_input.display()
        );
    }
    let json = a.json;
    let pb = super::progress::bar(cfg.epochs as u64, "epochs", json || a.progress_json);
    pb.set_prefix("training");
    let progress_json = a.progress_json;
    let progress = |e: &EpochStat| {
        pb.inc(1);
        let v = e
            .val_error_px
            .map(|v| format!("{v:.2} px"))
            .unwrap_or_else(|| "-".into());
        pb.set_message(format!("loss {:.5}, validation {v}", e.loss));
        if progress_json {
            if let Ok(line) = serde_json::to_string(e) {
                eprintln!("{line}");
            }
        }
        if !json {
            let v = e
                .val_error_px
                .map(|v| format!("{v:8.2}"))
                .unwrap_or_else(|| "       -".into());
            pb.suspend(|| {
                println!(
                    "  epoch {:3}  loss {:9.5}  train error {:7.2} px  validation error {v} px",
                    e.epoch, e.loss, e.train_error_px
                )
            });
        }
    };
    let chip_steps = a
        .chip_rule_steps
        .unwrap_or_else(|| paper_steps(&chip, DynapRule::Chip));
    let mut chip_stage = None;
    let trained = if let Some(mut t) = sinabs {
        let epochs = if cfg.epochs > 0 {
            t.fit(&samples, &val, &cfg, progress)?
        } else {
            Vec::new()
        };
        t.store(&mut net);
        if a.chip_rule_epochs > 0 {
            let mut c = ChipRuleTrainer::new(&net, &chip, chip_steps).with_context(|| {
                format!(
                    "cannot tune `{}` ({}) through the chip rule",
                    net.name,
                    resolve_model(&model_path).display()
                )
            })?;
            c.set_loss(if a.chip_rule_loss == "softmax" {
                ChipLoss::Softmax
            } else {
                ChipLoss::Mse
            });
            let ccfg = TrainConfig {
                epochs: a.chip_rule_epochs,
                lr: a.chip_rule_lr,
                ..cfg.clone()
            };
            pb.set_length(cfg.epochs as u64 + ccfg.epochs as u64 + 1);
            let chip_progress = |e: &ChipEpochStat| {
                pb.inc(1);
                let v = e
                    .val_error_px
                    .map(|v| format!("{v:.2} px"))
                    .unwrap_or_else(|| "-".into());
                pb.set_message(format!("chip rule, validation {v}"));
                if progress_json {
                    if let Ok(line) = serde_json::to_string(e) {
                        eprintln!("{line}");
                    }
                }
                if !json {
                    let loss = e
                        .loss
                        .map(|l| format!("{l:9.5}"))
                        .unwrap_or_else(|| "        -".into());
                    let sv = e
                        .val_sinabs_error_px
                        .map(|v| format!("{v:.2} px"))
                        .unwrap_or_else(|| "-".into());
                    pb.suspend(|| {
                        println!(
                            "  chip-rule epoch {:3}  loss {loss}  validation error {v} (chip rule, {chip_steps} steps, {} silent), {sv} (sinabs rule, {} silent)",
                            e.epoch, e.val_silent_frames, e.val_sinabs_silent_frames
                        )
                    });
                }
            };
            let (stats, best) = c.fit(&samples, &val, &ccfg, chip_progress)?;
            c.store(&mut net);
            chip_stage = Some(ChipRuleStage {
                steps: chip_steps,
                lr: ccfg.lr,
                sinabs_weight: ccfg.chip_rule_sinabs_weight,
                criterion: if ccfg.chip_rule_sinabs_weight > 0.0 {
                    "max_of_chip_rule_and_sinabs_error"
                } else {
                    "chip_rule_error"
                },
                epochs: stats,
                best_epoch: best,
            });
        }
        train::save_npz(&net, &a.output)?;
        let val_synops = (!val.is_empty())
            .then(|| Trainer::new(&net).map(|t| t.mean_error_and_synops(&val).1))
            .transpose()?;
        Trained {
            epochs,
            folded_val_error_px: None,
            fold_changed_frames: 0,
            model_file: None,
            val_synops,
        }
    } else if let Some(mut t) = loihi {
        let epochs = t.fit(&samples, &val, &cfg, progress)?;
        let int = t.quantise()?;
        let changed = t.changed_answers(&int, &val);
        let int_err = (!val.is_empty()).then(|| int.mean_error_px(&val));
        int.store(&mut net);
        train::save_npz(&net, &a.output)?;
        let model_file = model_out.clone().expect("Loihi writes a model file");
        write_model(&net, &model_file, &a.output, &cfg, &a, flav, every)?;
        net = load_model(&model_file)?;
        Trained {
            epochs,
            folded_val_error_px: int_err,
            fold_changed_frames: changed,
            model_file: Some(model_file),
            val_synops: None,
        }
    } else if let Some(mut t) = akida {
        let epochs = t.fit(&samples, &val, &cfg, progress)?;
        let folded = t.fold()?;
        let changed = t.changed_answers(&folded, &val);
        let folded_err = (!val.is_empty()).then(|| folded.mean_error_px(&val));
        folded.store(&mut net);
        train::save_npz(&net, &a.output)?;
        let model_file = model_out.clone().expect("Akida writes a model file");
        write_model(&net, &model_file, &a.output, &cfg, &a, flav, every)?;
        // The chip check reads the files back: what was written is what is measured.
        net = load_model(&model_file)?;
        Trained {
            epochs,
            folded_val_error_px: folded_err,
            fold_changed_frames: changed,
            model_file: Some(model_file),
            val_synops: None,
        }
    } else {
        unreachable!("one trainer is built")
    };
    pb.finish_and_clear();
    let (sinabs_check, rule_check) = match flav {
        Flavour::Sinabs => (
            Some(simulated_error_px(
                &chip,
                &net,
                &val_input,
                &val_gt,
                frames,
                DynapRule::Sinabs,
            )?),
            simulated_error_px(&chip, &net, &val_input, &val_gt, frames, DynapRule::Chip)?,
        ),
        // Akida and Loihi have one arithmetic: the engine's integer network.
        Flavour::Akida | Flavour::Loihi => (
            None,
            simulated_error_px(&chip, &net, &val_input, &val_gt, frames, DynapRule::Chip)?,
        ),
    };
    let paper_check = match flav {
        Flavour::Sinabs => Some(simulated_error_px_steps(
            &chip,
            &net,
            &val_input,
            &val_gt,
            frames,
            DynapRule::Chip,
            Some(chip_steps),
        )?),
        _ => None,
    };
    let best_epoch = (flav != Flavour::Sinabs)
        .then(|| {
            trained
                .epochs
                .iter()
                .filter_map(|e| e.val_error_px.map(|v| (e.epoch, v)))
                .reduce(|a, b| if b.1 < a.1 { b } else { a })
                .map(|b| b.0)
        })
        .flatten();
    let report = TrainReport {
        model: net.name.clone(),
        train_input: match &a.input {
            Some(_) => input.display().to_string(),
            None => format!("synthetic: neurochip synth {SYNTH_ARGS}"),
        },
        train_cache,
        val_cache,
        train_every: every,
        steps: match flav {
            Flavour::Loihi => steps,
            _ => 1,
        },
        train_samples: samples.len(),
        val_samples: val.len(),
        config: cfg,
        val_error_px: match best_epoch {
            Some(b) => trained.epochs.get(b - 1).and_then(|e| e.val_error_px),
            None => trained.epochs.last().and_then(|e| e.val_error_px),
        },
        best_epoch,
        center_guess_error_px: center_guess(&val, net.input),
        epochs: trained.epochs,
        chip: chip.name.clone(),
        chip_ok: rule_check.ok,
        chip_sinabs_error_px: sinabs_check.and_then(|c| c.error_px),
        chip_sinabs_silent_frames: sinabs_check.map_or(0, |c| c.silent_frames),
        chip_rule_error_px: rule_check.error_px,
        chip_rule_silent_frames: rule_check.silent_frames,
        weights: a.output.display().to_string(),
        trainer: match flav {
            Flavour::Sinabs => "sinabs_if",
            Flavour::Akida => "akida_qat",
            Flavour::Loihi => "lava_dl_cuba",
        },
        folded_val_error_px: trained.folded_val_error_px,
        fold_changed_frames: trained.fold_changed_frames,
        model_file: trained.model_file.map(|p| p.display().to_string()),
        chip_rule_stage: chip_stage,
        chip_rule_paper_steps: paper_check.map(|_| chip_steps),
        chip_rule_paper_steps_error_px: paper_check.and_then(|c| c.error_px),
        chip_rule_paper_steps_silent_frames: paper_check.map_or(0, |c| c.silent_frames),
        val_synops: trained.val_synops,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_summary(
            &report,
            sinabs_check.as_ref(),
            &rule_check,
            a.val.is_none(),
            flav,
        );
    }
    Ok(if rule_check.ok {
        Outcome::Ok
    } else {
        Outcome::Rejected
    })
}

/// Writes the trained Akida or Loihi model file beside its weights.
fn write_model(
    net: &neurochip::model::Network,
    path: &Path,
    weights: &Path,
    cfg: &TrainConfig,
    a: &TrainArgs,
    flav: Flavour,
    every: usize,
) -> anyhow::Result<()> {
    let same_dir = path.parent().map(|p| p.to_path_buf()).unwrap_or_default()
        == weights
            .parent()
            .map(|p| p.to_path_buf())
            .unwrap_or_default();
    let file = if same_dir {
        weights
            .file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_default()
    } else {
        std::path::absolute(weights)
            .unwrap_or_else(|_| weights.to_path_buf())
            .display()
            .to_string()
    };
    let input = match &a.input {
        Some(i) => i.display().to_string(),
        None => format!("a synthetic rally (neurochip synth {SYNTH_ARGS})"),
    };
    let how = match flav {
        Flavour::Loihi => {
            "lava-dl's approach: CUBA-LIF over the chip's 20 steps,\n\
         backpropagation through time with SLAYER's surrogate, weights fake-quantised to an\n\
         8-bit mantissa and one exponent per layer (quant.weight_exp); sim/train/loihi.rs"
        }
        _ => {
            "quantisation-aware, MetaTF's approach:\n\
         BatchNorm + quantised ReLU, straight-through estimators; BatchNorm folded into the\n\
         per-channel act_step / threshold below; sim/train/akida.rs"
        }
    };
    // The command with every setting that shapes the weights spelled out, defaults too, so
    // that the header says how to make the file again.
    let mut command = format!("neurochip train --chip {}", a.chip);
    if let Some(m) = &a.model {
        command += &format!(" --model {}", m.display());
    }
    if let Some(i) = &a.input {
        command += &format!(" --input {}", i.display());
    }
    command += &format!(
        " --every {every} --epochs {} --batch {} --lr {} --seed {} --shift-px {} -o {}",
        cfg.epochs,
        cfg.batch,
        cfg.lr,
        cfg.seed,
        cfg.shift_px,
        weights.display()
    );
    // Spelled out only when on, so that a run without the terms writes the same header as
    // before they existed.
    if cfg.weight_max_penalty > 0.0 {
        command += &format!(" --weight-max-penalty {}", cfg.weight_max_penalty);
    }
    if cfg.synops_weight > 0.0 {
        command += &format!(" --synops-weight {}", cfg.synops_weight);
    }
    if cfg.shift_sigma_px > 0.0 {
        command += &format!(" --shift-sigma-px {}", cfg.shift_sigma_px);
    }
    let defaults = TrainConfig::default();
    if cfg.sigma_px != defaults.sigma_px {
        command += &format!(" --target-sigma-px {}", cfg.sigma_px);
    }
    if cfg.peak != defaults.peak {
        command += &format!(" --target-peak {}", cfg.peak);
    }
    let shifts = if cfg.shift_sigma_px > 0.0 {
        format!(
            "shifts normal with sd {} px, up to {} px",
            cfg.shift_sigma_px, cfg.shift_px
        )
    } else {
        format!("shifts up to {} px", cfg.shift_px)
    };
    // Loihi's default schedule is not the constant one: its header always names the
    // schedule, so that the command reproduces the file whatever the default.
    if cfg.lr_schedule != LrSchedule::Constant || flav == Flavour::Loihi {
        command += &format!(" --lr-schedule {}", cfg.lr_schedule);
    }
    let schedule = if cfg.lr_schedule == LrSchedule::Constant {
        String::new()
    } else {
        format!(" ({} schedule)", cfg.lr_schedule)
    };
    let header = format!(
        "{} trained by `{command}`\n\
         ({how}), on {input};\n\
         one training frame in {every}, {} epochs, batch {}, Adam {}{schedule}, seed {}, {shifts};\n\
         the epoch with the lowest validation error kept.\n\
         Written by the trainer: edit the trainer, not this file.",
        net.name, cfg.epochs, cfg.batch, cfg.lr, cfg.seed
    );
    // Named as the shipped DynapCNN detector is (`<source>-trained`), so that reports tell
    // the trained model from the random-weight one it came from.
    let mut named = net.clone();
    if !named.name.ends_with("-trained") {
        named.name = format!("{}-trained", named.name);
    }
    let text = neurochip::train::emit::model_toml(&named, &file, &header)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

fn print_summary(
    r: &TrainReport,
    sinabs: Option<&super::run::ChipCheck>,
    rule: &super::run::ChipCheck,
    synthetic_val: bool,
    flav: Flavour,
) {
    let px = |v: Option<f64>| {
        v.map(|v| format!("{v:.2} px"))
            .unwrap_or_else(|| "n/a".into())
    };
    let on_chip = |c: &super::run::ChipCheck| match c.silent_frames {
        0 => px(c.error_px),
        n => format!("{} ({n} silent frames)", px(c.error_px)),
    };
    println!("weights written to {}", r.weights);
    if let Some(m) = &r.model_file {
        println!("model written to {m}");
    }
    let val = if synthetic_val {
        format!("validation (neurochip synth {VAL_SYNTH_ARGS})")
    } else {
        "validation".to_string()
    };
    if !rule.ok {
        println!(
            "{val} detection error: float network {} (answering the ROI centre: {}); {} rejects the network (see `neurochip map`)",
            px(r.val_error_px),
            px(r.center_guess_error_px),
            r.chip
        );
    } else if let Some(s) = sinabs {
        println!(
            "{val} detection error: float network {}, {} sinabs rule {}, chip rule {} (1 step), {} ({} steps) (answering the ROI centre: {})",
            px(r.val_error_px),
            r.chip,
            on_chip(s),
            on_chip(rule),
            match r.chip_rule_paper_steps_silent_frames {
                0 => px(r.chip_rule_paper_steps_error_px),
                n => format!("{} ({n} silent frames)", px(r.chip_rule_paper_steps_error_px)),
            },
            r.chip_rule_paper_steps.unwrap_or(0),
            px(r.center_guess_error_px)
        );
        if let Some(c) = &r.chip_rule_stage {
            println!(
                "chip-rule stage: epoch {} of {} kept ({} steps, Adam {}, {})",
                c.best_epoch,
                c.epochs.len().saturating_sub(1),
                c.steps,
                c.lr,
                if c.sinabs_weight > 0.0 {
                    format!(
                        "loss + {} x the sinabs rule's, kept on the larger of the two rules' errors",
                        c.sinabs_weight
                    )
                } else {
                    "kept on the chip rule's error".to_string()
                }
            );
        }
    } else if flav == Flavour::Loihi {
        println!(
            "{val} detection error: trainer {}, fixed-point network {} ({} frames answered otherwise), {} engine {} (answering the ROI centre: {})",
            px(r.val_error_px),
            px(r.folded_val_error_px),
            r.fold_changed_frames,
            r.chip,
            on_chip(rule),
            px(r.center_guess_error_px)
        );
    } else {
        println!(
            "{val} detection error: quantised float network {}, folded integer network {} ({} frames changed by the fold), {} engine {} (answering the ROI centre: {})",
            px(r.val_error_px),
            px(r.folded_val_error_px),
            r.fold_changed_frames,
            r.chip,
            on_chip(rule),
            px(r.center_guess_error_px)
        );
    }
}
