//! `neurochip map` and `neurochip chips`.

use std::path::PathBuf;

use super::Outcome;
use neurochip::chip::{self, Family};
pub use neurochip::experiment::{
    chip_summary, load_chip, load_model, load_model_dt, load_model_resources,
    resolve_path as resolve_model, DEFAULT_PAIRS,
};
use neurochip::map::{self, AkidaMode, InputSource, MapOptions, Placement};

/// Arguments of `neurochip map`.
#[derive(Debug, clap::Args)]
pub struct MapArgs {
    /// Chip name (`chips/NAME.toml`) or path to a chip file. Without --chip and --model,
    /// maps the shipped ball models onto their chips.
    #[arg(long)]
    pub chip: Option<String>,
    /// Model file (`.toml` native format or `.nir`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Akida mapping mode.
    #[arg(long, value_parser = ["minimal", "all-nps"], default_value = "all-nps")]
    pub akida_mode: String,
    /// DynapCNN / Speck input: `host` (events written into the first core, any channel
    /// count the core takes; sinabs's default) or `dvs` (the chip's sensor, 2 polarity
    /// channels at most).
    #[arg(long, value_parser = ["host", "dvs"], default_value = "host")]
    pub input_source: String,
    /// NIR time step in seconds (the help text is [`super::DT_HELP`]).
    #[arg(long, value_name = "SECONDS", value_parser = super::time_step, allow_negative_numbers = true, help = super::DT_HELP)]
    pub dt: Option<f64>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// `host` or `dvs` as parsed by clap.
pub fn input_source(s: &str) -> InputSource {
    if s == "dvs" {
        InputSource::Dvs
    } else {
        InputSource::Host
    }
}

/// Arguments of `neurochip chips`.
#[derive(Debug, clap::Args)]
pub struct ChipsArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn run_map(a: MapArgs) -> anyhow::Result<Outcome> {
    let opts = MapOptions {
        akida_mode: if a.akida_mode == "minimal" {
            AkidaMode::Minimal
        } else {
            AkidaMode::AllNps
        },
        input_source: input_source(&a.input_source),
    };
    let pairs: Vec<(String, PathBuf)> = match (&a.chip, &a.model) {
        (Some(c), Some(m)) => vec![(c.clone(), m.clone())],
        (None, None) => DEFAULT_PAIRS
            .iter()
            .map(|(c, m)| (c.to_string(), PathBuf::from(m)))
            .collect(),
        _ => anyhow::bail!(
            "give both --chip and --model, or neither (to map the shipped ball models)"
        ),
    };
    let mut placements = Vec::new();
    let mut chips = Vec::new();
    // Per model, its NIR LIF nodes whose decays are undetermined: `map` only counts
    // resources, which do not depend on them, so a file with time constants in seconds
    // maps without --dt (issue 10).
    let mut undetermined = Vec::new();
    for (c, m) in &pairs {
        let chip = load_chip(c)?;
        let (net, und) = load_model_resources(m, a.dt)?;
        placements.push(map::map(&chip, &net, &opts));
        chips.push(chip);
        undetermined.push(und);
    }
    if a.json {
        let mut values = Vec::with_capacity(placements.len());
        for ((chip, p), und) in chips.iter().zip(&placements).zip(&undetermined) {
            values.push(neurochip::experiment::map_report(chip, p, a.dt, und)?);
        }
        let text = if values.len() == 1 {
            serde_json::to_string_pretty(&values[0])?
        } else {
            serde_json::to_string_pretty(&values)?
        };
        println!("{text}");
    } else {
        for ((chip, p), und) in chips.iter().zip(&placements).zip(&undetermined) {
            print!("{}", table(p));
            if !und.is_empty() {
                println!(
                    "  note: the LIF decays of {} are undetermined (NIR time constants are \
                     seconds; `run` needs --dt SECONDS to convert them); the resources above \
                     do not depend on them",
                    und.join(", ")
                );
            }
            print!("{}", budget_text(&map::advice::budget(chip, p)));
        }
    }
    Ok(if placements.iter().all(|p| p.ok) {
        Outcome::Ok
    } else {
        Outcome::Rejected
    })
}

fn opt<T: std::fmt::Display>(v: &Option<T>) -> String {
    v.as_ref()
        .map(|x| x.to_string())
        .unwrap_or_else(|| "-".into())
}

fn cores_text(c: &[usize]) -> String {
    if c.len() > 6 {
        format!("{} cores from {}", c.len(), c[0])
    } else {
        c.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join(",")
    }
}

/// The placement as a table for people.
pub fn table(p: &Placement) -> String {
    let mut s = String::new();
    let verdict = if p.ok { "maps" } else { "REJECTED" };
    let mode = p
        .mode
        .as_ref()
        .map(|m| format!(" (mode {m})"))
        .unwrap_or_default();
    s += &format!("{} on {}{}: {}\n", p.model, p.chip, mode, verdict);
    // Columns as wide as the longest name (zoo layers such as `separable_12`).
    let nw = p
        .layers
        .iter()
        .map(|l| l.name.len())
        .max()
        .unwrap_or(0)
        .max(10);
    let kw = p
        .layers
        .iter()
        .map(|l| l.kind.len())
        .max()
        .unwrap_or(0)
        .max(8);
    s += &format!(
        "  {:<nw$} {:<kw$} {:<16} {:>8} {:>8} {:>8} {:>6} {:>10} {:>7}  {}\n",
        "layer",
        "kind",
        "cores",
        "neurons",
        "kernel",
        "neuron",
        "bias",
        "syn_words",
        "axons",
        "units"
    );
    for l in &p.layers {
        if l.kind == "flatten" && l.cores.is_empty() {
            continue;
        }
        let units = if let Some(bound) = &l.split_bound {
            // Loihi: how the layer is split and which per-core limit kept it from fewer cores.
            let split = match l.tile {
                Some(t) => format!("tiles {}x{}x{}", t.channels, t.rows, t.cols),
                None => format!("{} per core", l.neurons_per_core),
            };
            format!("{split}, bound: {bound}")
        } else if l.np_types.is_empty() {
            String::new()
        } else {
            let mut u = l.np_types.clone();
            u.dedup();
            format!("{} x{}", u.join("+"), l.np_types.len())
        };
        s += &format!(
            "  {:<nw$} {:<kw$} {:<16} {:>8} {:>8} {:>8} {:>6} {:>10} {:>7}  {}\n",
            l.name,
            l.kind,
            cores_text(&l.cores),
            l.neurons,
            opt(&l.kernel_memory),
            opt(&l.neuron_memory),
            opt(&l.bias_memory),
            opt(&l.synapse_memory_words),
            opt(&l.input_axons),
            units
        );
    }
    let r = &p.resources;
    s += &format!("  cores used: {}", r.cores);
    if let Some(n) = r.nps {
        s += &format!(", NPs: {n}");
        if r.hrc.unwrap_or(0) > 0 {
            s += " (+ HRC)";
        }
    }
    if let Some(by) = &r.nps_by_type {
        let parts: Vec<String> = by.iter().map(|(k, v)| format!("{k} {v}")).collect();
        s += &format!(" [{}]", parts.join(", "));
    }
    if let Some(q) = r.sequences {
        s += &format!(", sequences: {q}");
    }
    // Passes only where they are not one per sequence (a multi-pass chip).
    if let (Some(ps), Some(q)) = (&r.passes, r.sequences) {
        if ps.len() > q {
            s += &format!(", hardware passes: {}", ps.len());
        }
    }
    s += "\n";
    for ps in r.passes.iter().flatten().filter(|p| p.reload_clocks > 0) {
        s += &format!(
            "  pass {} of sequence {}: {} layers ({} .. {}), {} NPs, {} B programmed, +{} clocks per inference\n",
            ps.pass,
            ps.sequence,
            ps.layers.len(),
            ps.layers.first().map_or("", String::as_str),
            ps.layers.last().map_or("", String::as_str),
            ps.nps,
            ps.program_bytes,
            ps.reload_clocks
        );
    }
    for h in &r.hops {
        s += &format!(
            "  hops {} -> {}: mean {:.2}, max {}\n",
            h.from, h.to, h.mean, h.max
        );
    }
    for f in r.fan_out.iter().flatten() {
        s += &format!(
            "  fan-out {} -> {}: mean {:.2} cores per spike, max {}\n",
            f.from, f.to, f.mean_cores, f.max_cores
        );
    }
    for n in &p.notes {
        s += &format!("  note: {n}\n");
    }
    for v in &p.violations {
        s += &violation_text(v);
    }
    s
}

/// One violation for people: the constraint, the layer (or `network` for a whole-network
/// rule), the message, and on the next line how to fix it where the rule says.
pub fn violation_text(v: &neurochip::map::Violation) -> String {
    let layer = v.layer.as_deref().unwrap_or("network");
    let core = v.core.map(|c| format!(" (core {c})")).unwrap_or_default();
    let mut s = format!(
        "  violation [{}] layer {layer}{core}: {}\n",
        v.constraint, v.message
    );
    if let Some(h) = &v.hint {
        s += &format!("    hint: {h}\n");
    }
    s
}

/// The per-layer memory budget (used / limit per memory kind) as a table; empty when the
/// family sizes no memories.
pub fn budget_text(rows: &[neurochip::map::advice::Budget]) -> String {
    if rows.is_empty() {
        return String::new();
    }
    let nw = rows
        .iter()
        .map(|b| b.layer.len())
        .max()
        .unwrap_or(0)
        .max(10);
    let mut s = format!(
        "  memory budget:\n  {:<nw$} {:<12} {:>10} {:>10} {:>7}\n",
        "layer", "memory", "used", "limit", "use"
    );
    for b in rows {
        let pct = if b.limit > 0 {
            format!("{:.0} %", 100.0 * b.used as f64 / b.limit as f64)
        } else {
            "-".to_string()
        };
        let flag = if b.used > b.limit { "  OVER" } else { "" };
        s += &format!(
            "  {:<nw$} {:<12} {:>10} {:>10} {:>7}{flag}\n",
            b.layer, b.memory, b.used, b.limit, pct
        );
    }
    s
}

pub fn run_chips(a: ChipsArgs) -> anyhow::Result<Outcome> {
    let mut chips = Vec::new();
    for name in chip::list_shipped() {
        chips.push(load_chip(&name)?);
    }
    if a.json {
        let rows: Vec<serde_json::Value> = chips.iter().map(chip_summary).collect();
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(Outcome::Ok);
    }
    println!(
        "{:<10} {:<9} {:<6} {:<17} {:<6}  key limits",
        "chip", "family", "cores", "timing", "wbits"
    );
    for c in &chips {
        let limits = match &c.family {
            Family::Dynapcnn(d) => format!(
                "kernel mem {}-{} words, neuron mem {}-{} words, input <= {}x{}, kernel <= {}, fan-out <= {}",
                d.cores.iter().map(|x| x.kernel_memory_words).min().unwrap_or(0),
                d.cores.iter().map(|x| x.kernel_memory_words).max().unwrap_or(0),
                d.cores.iter().map(|x| x.neuron_memory_words).min().unwrap_or(0),
                d.cores.iter().map(|x| x.neuron_memory_words).max().unwrap_or(0),
                d.max_input_hw[0],
                d.max_input_hw[1],
                d.max_kernel,
                d.max_destinations
            ),
            Family::Akida(a) => format!(
                "{} NPs + HRC ({} FNP3-capable, {} FNP2-capable), FC input <= {}",
                a.nps.len(),
                a.nps.iter().filter(|n| n.types.contains(&chip::NpType::Fnp3)).count(),
                a.nps.iter().filter(|n| n.types.contains(&chip::NpType::Fnp2)).count(),
                a.fnp_max_inputs
            ),
            Family::Loihi(l) => format!(
                "{} neurons/core, {} synapse words/core, {} input axons/core, {} output axons/core",
                l.neurons_per_core, l.synapse_memory_words, l.input_axons, l.output_axons
            ),
        };
        println!(
            "{:<10} {:<9} {:<6} {:<17} {:<6}  {}",
            c.name,
            c.family.name(),
            c.core_count(),
            serde_json::to_value(c.timing.mode)?
                .as_str()
                .unwrap_or("?")
                .to_string(),
            c.quantization.weight_bits,
            limits
        );
    }
    Ok(Outcome::Ok)
}
