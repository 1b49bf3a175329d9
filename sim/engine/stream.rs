//! Runs that take their inferences a batch at a time and aggregate the report as they go
//! (issue 15): a long recording's frames are produced as the engine consumes them, and only
//! the totals (plus whatever per-inference detail the caller keeps) stay in memory.

use super::{Arith, Carry, Engine, EngineError, InitState, Ps, Stimulus};
use crate::io::StepTrace;
use crate::report::{self, InferenceReport, ReportBuilder, ReportMeta, RunReport};

/// A run in progress: [`RunStream::push`] runs the next inferences, [`RunStream::finish`]
/// gives the report. Pushing the inputs in one batch or in many gives the same report to
/// the bit (inferences are numbered, seeded and summed in input order either way), and any
/// thread count gives the same as one.
pub struct RunStream<'e> {
    eng: &'e Engine,
    step_trace: Vec<bool>,
    builder: ReportBuilder<'e>,
    /// The state the last inference left, for runs that carry it from frame to frame.
    carry: Option<Carry>,
    /// The stream's clock: the real time the next inference starts at, ps (the end of the
    /// real time the ones before stand for: a per-step inference of N steps covers N
    /// frame periods).
    clock: Ps,
}

impl Engine {
    /// Starts a run whose inferences come batch by batch; `step_trace` as in
    /// [`Engine::run_traced`].
    pub fn stream(&self, step_trace: &[bool]) -> RunStream<'_> {
        let meta = ReportMeta {
            chip: &self.chip,
            model: &self.hw.name,
            seed: self.opts.seed,
            model_seed: self.model_seed,
            mode: self.mode_name,
            input_window_s: self.opts.frame_us * 1e-6,
            check_stall: self.chip.timing.mode == crate::chip::TimingMode::Asynchronous,
            readout: self.readout,
        };
        RunStream {
            eng: self,
            step_trace: step_trace.to_vec(),
            builder: ReportBuilder::new(&meta),
            carry: None,
            clock: 0,
        }
    }
}

impl RunStream<'_> {
    /// Inferences run so far.
    pub fn count(&self) -> usize {
        self.builder.count()
    }

    /// Runs `inputs` as the next inferences (in parallel over them, reduced in input order,
    /// or one after another through the same states when the engine
    /// [`Engine::carries_state`]) and returns their reports, each traced layer's per-step
    /// trace in `layers[j].trace`.
    pub fn push(&mut self, inputs: &[Stimulus<'_>]) -> Result<Vec<InferenceReport>, EngineError> {
        use rayon::prelude::*;
        let eng = self.eng;
        let first = self.builder.count() as u64;
        let step_trace = &self.step_trace[..];
        // The busy timeline is the run's first inference's, recorded only when asked.
        let timeline = |i: usize| eng.opts.busy_timeline && first + i as u64 == 0;
        // Each inference starts where the real time of the one before ends.
        let origins: Vec<Ps> = inputs
            .iter()
            .scan(self.clock, |clock, &st| {
                let at = *clock;
                *clock += eng.span(st);
                Some(at)
            })
            .collect();
        let origin = |i: usize| origins[i];
        let results: Vec<super::FrameResult> = if eng.carries_state() {
            let mut out = Vec::with_capacity(inputs.len());
            for (i, &st) in inputs.iter().enumerate() {
                let (r, c) = eng.simulate_recorded(
                    st,
                    false,
                    step_trace,
                    first + i as u64,
                    origin(i),
                    self.carry.as_ref(),
                    timeline(i),
                )?;
                out.push(r);
                self.carry = Some(c);
            }
            out
        } else if eng.chip_rule.tick > 0 || eng.opts.init_state == InitState::Random {
            inputs
                .par_iter()
                .enumerate()
                .map(|(i, &st)| {
                    let index = first + i as u64;
                    eng.simulate_recorded(
                        st,
                        false,
                        step_trace,
                        index,
                        origin(i),
                        None,
                        timeline(i),
                    )
                    .map(|r| r.0)
                })
                .collect::<Result<_, _>>()?
        } else {
            inputs
                .par_iter()
                .enumerate()
                .map(|(i, &s)| {
                    if timeline(i) {
                        // From rest at the stream's start: what `simulate_traced` runs.
                        eng.simulate_recorded(s, false, step_trace, 0, 0, None, true)
                            .map(|r| r.0)
                    } else {
                        eng.simulate_traced(s, false, step_trace)
                    }
                })
                .collect::<Result<_, _>>()?
        };
        if let Some(&last) = origins.last() {
            self.clock = last + eng.span(inputs[inputs.len() - 1]);
        }
        Ok(results
            .into_iter()
            .map(|r| {
                let mut inf = self.builder.push(&r.stats);
                attach(&mut inf, r.step_traces);
                if !r.busy.is_empty() {
                    inf.core_busy = Some(report::core_busy(&r.stats, &r.busy));
                }
                inf
            })
            .collect())
    }

    /// The report over every inference pushed, holding `inferences` (those the caller kept:
    /// all, or none when they were streamed elsewhere).
    pub fn finish(self, inferences: Vec<InferenceReport>) -> RunReport {
        let eng = self.eng;
        let mut rep = self.builder.finish(inferences);
        for w in eng.warnings.iter().rev() {
            rep.warnings.insert(0, w.clone());
        }
        if eng.hw.arith == Arith::Dynapcnn {
            rep.state = Some(report::StateReport {
                reset_per_frame: !eng.carries_state(),
                init_state: eng.opts.init_state,
                leak_layers: eng
                    .hw
                    .layers
                    .iter()
                    .zip(&eng.chip_rule.leak_w)
                    .filter(|(_, w)| !w.is_empty())
                    .map(|(l, _)| l.name.clone())
                    .collect(),
                slow_clock_hz: (eng.chip_rule.tick > 0).then(|| 1e12 / eng.chip_rule.tick as f64),
                congestion_balancer: eng.chip_rule.balancer,
                output_decimator_interval: eng.chip_rule.decimate,
                leak_updates: rep.layers.iter().map(|l| l.counts.leak_updates).sum(),
                dropped_events: rep.layers.iter().map(|l| l.counts.dropped_events).sum(),
                decimated_spikes: rep.layers.iter().map(|l| l.counts.decimated_spikes).sum(),
            });
        }
        rep
    }
}

/// Puts each hardware layer's per-step trace into its layer of `inf`.
fn attach(inf: &mut InferenceReport, traces: Vec<Option<StepTrace>>) {
    for (l, t) in inf.layers.iter_mut().zip(traces) {
        l.trace = t;
    }
}
