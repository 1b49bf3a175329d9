//! `neurochip plot placement|run|track`: the figures of [`neurochip::plot`] as SVG files.

use std::path::{Path, PathBuf};

use anyhow::Context;

use super::map::table;
use super::run::{default_gt, load_chip, load_inputs, load_model_dt, load_truth, simulate};
use super::track::TrackArgs;
use super::Outcome;
use neurochip::engine::DynapRule;
use neurochip::experiment::SimOptions;
use neurochip::plot;

/// Arguments of `neurochip plot`.
#[derive(Debug, clap::Args)]
pub struct PlotArgs {
    #[command(subcommand)]
    cmd: PlotCmd,
}

#[derive(Debug, clap::Subcommand)]
enum PlotCmd {
    /// The chip's mesh: each core coloured by its layer and utilisation, links by load.
    Placement(SimArgs),
    /// Per-layer finish time and synaptic operations, the energy split, per-core busy time,
    /// and a timeline of each core's busy periods in the first inference.
    Run(SimArgs),
    /// Each chip's closed-loop track (as `neurochip track`): truth vs answers, error.
    Track {
        #[command(flatten)]
        track: TrackArgs,
        /// Output SVG file.
        #[arg(short, long)]
        output: PathBuf,
    },
}

/// What to simulate for a figure (as `neurochip run`).
#[derive(Debug, clap::Args)]
struct SimArgs {
    /// Chip name or chip file.
    #[arg(long, default_value = "speck2f")]
    chip: String,
    /// Model file [default: the chip family's trained ball detector:
    /// models/ball-dynapcnn-trained.toml (DynapCNN, Speck), models/ball-akida-trained.toml
    /// (Akida), models/ball-loihi2-trained.toml (Loihi)].
    #[arg(long)]
    model: Option<PathBuf>,
    /// Input, as `run --input`.
    #[arg(long, default_value = super::run::DEFAULT_TRACE)]
    input: PathBuf,
    /// Ground truth, as `run --gt`.
    #[arg(long)]
    gt: Option<PathBuf>,
    /// Frames to take.
    #[arg(long, default_value_t = 20, value_parser = super::at_least_one)]
    frames: usize,
    /// Time steps per inference (default: 20 on Loihi, 1 elsewhere).
    #[arg(long)]
    steps: Option<usize>,
    /// DynapCNN neuron rule (`chip` by default, or `sinabs`).
    #[arg(long, value_parser = ["chip", "sinabs"])]
    dynapcnn_rule: Option<String>,
    /// NIR time step in seconds (the help text is [`super::DT_HELP`]).
    #[arg(long, value_name = "SECONDS", value_parser = super::time_step, allow_negative_numbers = true, help = super::DT_HELP)]
    dt: Option<f64>,
    /// Output SVG file.
    #[arg(short, long)]
    output: PathBuf,
}

fn write(path: &Path, svg: &str) -> anyhow::Result<()> {
    std::fs::write(path, svg).with_context(|| format!("cannot write {}", path.display()))?;
    eprintln!("wrote {}", path.display());
    Ok(())
}

/// Simulates `a` (recording the first inference's busy periods with `timeline`) and
/// draws the figure `draw` makes of it; a rejected network prints its violations and exits
/// 1 without a figure.
fn simulated(
    a: &SimArgs,
    timeline: bool,
    draw: impl Fn(
        &neurochip::chip::ChipSpec,
        &neurochip::map::Placement,
        &neurochip::report::RunReport,
    ) -> anyhow::Result<String>,
) -> anyhow::Result<Outcome> {
    let chip = load_chip(&a.chip)?;
    super::check_dynapcnn_rule(a.dynapcnn_rule.as_deref(), &chip)?;
    let model = a
        .model
        .clone()
        .unwrap_or_else(|| PathBuf::from(neurochip::experiment::default_model(&chip)));
    let net = load_model_dt(&model, a.dt)?;
    let gt = default_gt(&a.input, &a.gt);
    let inputs = load_inputs(&a.input, gt.as_deref(), a.frames, net.input)?;
    let truth = gt.as_deref().map(load_truth).transpose()?;
    let opts = SimOptions {
        steps: a.steps,
        rule: if a.dynapcnn_rule.as_deref() == Some("sinabs") {
            DynapRule::Sinabs
        } else {
            DynapRule::Chip
        },
        busy_timeline: timeline,
        ..SimOptions::default()
    };
    let o = simulate(&chip, &net, &inputs, truth.as_ref(), &opts)?;
    let Some(report) = &o.report else {
        print!("{}", table(&o.placement));
        return Ok(Outcome::Rejected);
    };
    write(&a.output, &draw(&chip, &o.placement, report)?)?;
    Ok(Outcome::Ok)
}

/// Runs `neurochip plot ...`.
pub fn run_plot(a: PlotArgs) -> anyhow::Result<Outcome> {
    match a.cmd {
        PlotCmd::Placement(s) => simulated(&s, false, plot::placement),
        PlotCmd::Run(s) => simulated(&s, true, |_, _, r| plot::run(r)),
        PlotCmd::Track { track, output } => {
            let (_, _, rows) = super::track::tracks(&track)?;
            let panels: Vec<plot::TrackPanel> = rows
                .iter()
                .filter_map(|r| {
                    r.track.as_ref().map(|t| plot::TrackPanel {
                        chip: &r.chip,
                        model: &r.model,
                        frames: &t.track,
                    })
                })
                .collect();
            anyhow::ensure!(
                !panels.is_empty(),
                "no chip takes its network: nothing to plot (see `neurochip track`)"
            );
            write(&output, &plot::track(&panels)?)?;
            Ok(if rows.iter().all(|r| r.ok) {
                Outcome::Ok
            } else {
                Outcome::Rejected
            })
        }
    }
}
