//! `neurochip track`: the seed paper's whole experiment, closed loop: the ROI follows each
//! simulated chip's own answers through a recording, and the pixel error is measured.

use std::path::PathBuf;

use anyhow::Context;
use serde::Serialize;

use super::map::{load_chip, load_model_dt, resolve_model, DEFAULT_PAIRS};
use super::run::{layout_of, DEFAULT_TRACE};
use super::Outcome;
use neurochip::engine::{DynapRule, Engine, RunOptions};
use neurochip::experiment::paper_steps;
use neurochip::map::{self, AkidaMode, MapOptions};
use neurochip::trace::truth::{gt_beside, GroundTruth};
use neurochip::trace::{OpenOptions, Reader};
use neurochip::track::{self, Track};

/// Arguments of `neurochip track`.
#[derive(Debug, clap::Args)]
pub struct TrackArgs {
    /// Chip name or file, alone (its family's shipped trained ball detector, as `run` takes)
    /// or with `--model`. Default: the three shipped trained ball detectors on their chips
    /// (`models/ball-*-trained.toml`).
    #[arg(long)]
    pub chip: Option<String>,
    /// Model file; with `--chip`.
    #[arg(long, requires = "chip")]
    pub model: Option<PathBuf>,
    /// Recording.
    #[arg(long, default_value = DEFAULT_TRACE)]
    pub input: PathBuf,
    /// Its ground truth (`t_us,x_px,y_px,radius_px,visible[,flight]`). Default: INPUT with
    /// `_gt.csv` (the shipped rally's truth for the shipped rally).
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Most frames in view to track.
    #[arg(long, default_value_t = 100_000, value_parser = super::at_least_one)]
    pub frames: usize,
    /// Time steps per inference. Default: the seed paper's protocol for the chip and rule
    /// (`experiment::paper_steps`, as `table` and `compare` use: DynapCNN / Speck 8 with the
    /// chip rule and 1 with the sinabs rule, Akida 1, Loihi 2 20).
    #[arg(long)]
    pub steps: Option<usize>,
    /// DynapCNN neuron rule: `chip` (default) or `sinabs`. With `--chip`, an error on chips
    /// of other families; without, it applies to the DynapCNN model.
    #[arg(long, value_parser = ["chip", "sinabs"])]
    pub dynapcnn_rule: Option<String>,
    /// DynapCNN / Speck: every tracked frame an independent inference from rest (a host
    /// rewriting the states), instead of the chip's one stream through the same neuron
    /// states (the default; windows between trajectories run as empty input).
    #[arg(long)]
    pub reset_per_frame: bool,
    /// NIR time step in seconds (the help text is [`super::DT_HELP`]). Without --model it
    /// applies to the shipped models, which are native: an error, as on `map`.
    #[arg(long, value_name = "SECONDS", value_parser = super::time_step, allow_negative_numbers = true, help = super::DT_HELP)]
    pub dt: Option<f64>,
    /// Print JSON (with every frame) instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Serialize)]
pub(super) struct TrackRow {
    pub chip: String,
    pub model: String,
    /// Whether the chip takes the network; when not, `violations` says why.
    pub ok: bool,
    violations: Vec<String>,
    /// Time steps per inference the chip ran (`--steps`, else the paper's protocol for
    /// the chip and rule); null when the chip rejects the network.
    pub steps: Option<usize>,
    #[serde(flatten)]
    pub track: Option<Track>,
}

#[derive(Debug, Serialize)]
struct TrackReport {
    input: String,
    gt: String,
    dynapcnn_rule: String,
    /// The NIR time step `--dt` the model was read with, seconds (null without it).
    dt_s: Option<f64>,
    tracks: Vec<TrackRow>,
}

pub fn run_track(a: TrackArgs) -> anyhow::Result<Outcome> {
    let (input, gt, rows) = tracks(&a)?;
    print_tracks(&a, &input, &gt, rows)
}

/// Tracks every (chip, model) pair of `a`: the recording, its truth, one row per pair.
pub(super) fn tracks(a: &TrackArgs) -> anyhow::Result<(PathBuf, PathBuf, Vec<TrackRow>)> {
    anyhow::ensure!(a.frames >= 1, "--frames must be at least 1");
    let input = resolve_model(&a.input);
    anyhow::ensure!(
        !input
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("npy")),
        "{}: tracking needs an event recording (a `.npy` holds frames already cut)",
        input.display()
    );
    let gt =
        a.gt.as_deref()
            .map(resolve_model)
            .unwrap_or_else(|| gt_beside(&input));
    let truth = GroundTruth::load(&gt)?;
    anyhow::ensure!(
        truth.first_visible().is_some(),
        "{}: the ground truth never shows the ball (no row with visible = 1)",
        gt.display()
    );
    let pairs: Vec<(String, PathBuf)> = match (&a.chip, &a.model) {
        (Some(c), Some(m)) => vec![(c.clone(), m.clone())],
        (Some(c), None) => vec![(
            c.clone(),
            PathBuf::from(neurochip::experiment::default_model(&load_chip(c)?)),
        )],
        _ => DEFAULT_PAIRS
            .iter()
            .map(|&(c, m)| (c.to_string(), PathBuf::from(m)))
            .collect(),
    };
    if let Some(c) = &a.chip {
        super::check_dynapcnn_rule(a.dynapcnn_rule.as_deref(), &load_chip(c)?)?;
    }
    let rule = if a.dynapcnn_rule.as_deref() == Some("sinabs") {
        DynapRule::Sinabs
    } else {
        DynapRule::Chip
    };
    let mut rows = Vec::new();
    // Frames per chip: at most --frames, and about as many as the truth shows the ball
    // (its visible rows; grown if the recording gives more).
    let visible = truth.rows.iter().filter(|r| r.visible).count().max(1);
    let per_chip = a.frames.min(visible) as u64;
    let pb = super::progress::bar(per_chip * pairs.len() as u64, "frames", a.json);
    pb.set_prefix(format!("tracking up to {} frames", a.frames));
    let mut done = 0u64;
    for (c, m) in &pairs {
        pb.set_message(c.clone());
        let chip = load_chip(c)?;
        let net = load_model_dt(m, a.dt)?;
        let placement = map::map(
            &chip,
            &net,
            &MapOptions {
                akida_mode: AkidaMode::AllNps,
                ..MapOptions::default()
            },
        );
        if !placement.ok {
            rows.push(TrackRow {
                chip: chip.name.clone(),
                model: net.name.clone(),
                ok: false,
                violations: placement
                    .violations
                    .iter()
                    .map(|v| v.message.clone())
                    .collect(),
                steps: None,
                track: None,
            });
            continue;
        }
        let layout = layout_of(&chip, &net, &placement)?;
        // The paper's protocol per chip and rule, so that the closed loop is measured the
        // way `table`'s teacher-forced rows are.
        let steps = a.steps.unwrap_or_else(|| paper_steps(&chip, rule));
        let opts = RunOptions {
            steps,
            dynapcnn_rule: rule,
            // The chip never resets its neurons between inputs: a stream by default.
            carry_state: !a.reset_per_frame,
            ..RunOptions::default()
        };
        let eng = Engine::new(&chip, &net, &layout, &opts)?;
        let mut reader = Reader::open(&input, &OpenOptions::default())
            .with_context(|| format!("cannot read {}", input.display()))?;
        let mut progress = |n: usize| {
            let pos = done + n as u64;
            if pb.length().is_some_and(|l| pos > l) {
                pb.set_length(pos);
            }
            pb.set_position(pos);
        };
        let t = track::track_with_progress(&mut reader, &eng, &truth, a.frames, &mut progress);
        let t = t.with_context(|| {
            format!(
                "tracking {} with {} on {}",
                input.display(),
                net.name,
                chip.name
            )
        })?;
        done += t.frames as u64;
        rows.push(TrackRow {
            chip: chip.name.clone(),
            model: net.name.clone(),
            ok: true,
            violations: Vec::new(),
            steps: Some(steps),
            track: Some(t),
        });
    }
    pb.finish_and_clear();
    Ok((input, gt, rows))
}

fn print_tracks(
    a: &TrackArgs,
    input: &std::path::Path,
    gt: &std::path::Path,
    rows: Vec<TrackRow>,
) -> anyhow::Result<Outcome> {
    let ok = rows.iter().all(|r| r.ok);
    let rule_name = a.dynapcnn_rule.clone().unwrap_or_else(|| "chip".into());
    if a.json {
        let report = TrackReport {
            input: input.display().to_string(),
            gt: gt.display().to_string(),
            dynapcnn_rule: rule_name,
            dt_s: a.dt,
            tracks: rows,
        };
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "closed-loop tracking on {} ({} rule on DynapCNN, {}): the ROI follows each chip's own answers",
            input.display(),
            rule_name,
            if a.reset_per_frame {
                "state reset per frame"
            } else {
                "state carried between frames"
            }
        );
        println!(
            "{:<10} {:<24} {:>5} {:>7} {:>7} {:>7} {:>11} {:>11} {:>7} {:>13}",
            "chip",
            "model",
            "steps",
            "frames",
            "starts",
            "silent",
            "error [px]",
            "answered",
            "lost",
            "latency [us]"
        );
        for r in &rows {
            match &r.track {
                Some(t) => println!(
                    "{:<10} {:<24} {:>5} {:>7} {:>7} {:>7} {:>11} {:>11} {:>7} {:>13}",
                    r.chip,
                    r.model,
                    r.steps.map(|s| s.to_string()).unwrap_or_default(),
                    t.frames,
                    t.starts,
                    t.silent_frames,
                    t.mean_error_px
                        .map(|e| format!("{e:.2}"))
                        .unwrap_or_else(|| "-".into()),
                    t.answered_error_px
                        .map(|e| format!("{e:.2}"))
                        .unwrap_or_else(|| "-".into()),
                    t.lost_frames,
                    t.mean_latency_us
                        .map(|e| format!("{e:.1}"))
                        .unwrap_or_else(|| "-".into()),
                ),
                None => println!(
                    "{:<10} {:<24} rejected: {}",
                    r.chip,
                    r.model,
                    r.violations.join("; ")
                ),
            }
        }
        for r in &rows {
            if let Some(w) = r.track.as_ref().and_then(|t| t.realtime.warning()) {
                println!("warning: {}: {w}", r.chip);
            }
        }
        println!("columns: error = tracker to ball over tracked frames (a silent output holds the position); answered = over frames with an answer only;");
        println!("steps: time steps per inference (--steps, else the paper's protocol for the chip and rule).");
        println!("lost: frames more than half the ROI from the ball; starts: trajectories begun on their ground-truth start region.");
    }
    Ok(if ok { Outcome::Ok } else { Outcome::Rejected })
}
