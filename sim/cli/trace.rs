//! `neurochip trace` and `neurochip synth`.

use super::Outcome;

/// Arguments of `neurochip trace`.
#[derive(Debug, clap::Args)]
pub struct TraceArgs {}

/// Arguments of `neurochip synth`.
#[derive(Debug, clap::Args)]
pub struct SynthArgs {}

pub fn run_trace(_a: TraceArgs) -> anyhow::Result<Outcome> {
    anyhow::bail!("trace: not implemented yet")
}

pub fn run_synth(_a: SynthArgs) -> anyhow::Result<Outcome> {
    anyhow::bail!("synth: not implemented yet")
}
