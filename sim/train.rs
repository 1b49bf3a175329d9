//! Training the ball detector: the float network that one step of sinabs computes, trained
//! by backpropagation with the seed paper's MSE loss.
//!
//! A multi-spike IF layer run for one step from rest emits `floor(max(z, 0) / threshold)`
//! spikes (at most one without multi-spike), average pooling is the mean of a window, and
//! the ball models read out an x population and a y population. So the network trains as a
//! quantised-ReLU network whose floor passes its gradient straight through (1 / threshold
//! where `z > 0`), against Gaussian bumps centred on the ball's position in the frame.
//! This module trains the IF (DynapCNN / Speck) variant; [`akida`] trains the Akida one
//! (quantisation-aware, MetaTF's approach), [`loihi`] the Loihi 2 one (CUBA-LIF over the
//! inference's steps, backpropagation through time, lava-dl's approach).
//!
//! Deterministic: samples are shuffled by a seeded ChaCha stream, per-sample gradients are
//! computed in parallel but summed in sample order, so a run gives bit-identical weights
//! whatever the thread count.

use std::path::Path;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use crate::model::{Network, Neuron, Op, PoolKind, Shape};

pub mod akida;
pub mod chip_rule;
pub mod emit;
pub mod loihi;

/// A training example: a frame (C x H x W, C order) and the ball centre in frame pixels
/// (`x` right, `y` down; pixel `i` covers `[i, i + 1)`).
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Input values (event counts).
    pub input: Vec<f32>,
    /// Ball centre `[x, y]`.
    pub target: [f32; 2],
}

/// Training settings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrainConfig {
    /// Passes over the training set.
    pub epochs: usize,
    /// Samples per gradient step.
    pub batch: usize,
    /// Adam learning rate.
    pub lr: f32,
    /// Seed of the shuffling.
    pub seed: u64,
    /// Width (standard deviation) of the target bumps, px.
    pub sigma_px: f32,
    /// Height of the target bumps, spikes.
    pub peak: f32,
    /// Largest random translation of a training frame (and its target), px per axis, drawn
    /// afresh for every sample in every epoch; 0 trains on the frames as cut. A tracker whose
    /// ROI follows its own answers sees the ball further from the centre than frames
    /// centred by the ground truth show.
    pub shift_px: usize,
    /// Spread of the random translation: 0 draws it uniformly in `-shift_px..=shift_px`
    /// per axis; above 0, a normal deviate of this standard deviation, rounded to pixels and
    /// clipped to `+-shift_px`. A tracker's ROI is centred on its previous answer, so the
    /// ball sits off the ROI's centre by the ball's motion (which frames cut on the truth
    /// already show) plus the detector's own last error: a normal spread the size of that
    /// error trains on the ROI offsets closed-loop tracking produces, where a wide uniform
    /// one also trains the detector to ignore where the motion puts the ball.
    pub shift_sigma_px: f32,
    /// Weight of the paper's extra loss term, the sum over weight layers of each layer's
    /// largest absolute weight (it keeps outliers from coarsening the 8-bit quantisation,
    /// and a neuron from being driven past several thresholds by one event); 0 leaves it out.
    pub weight_max_penalty: f32,
    /// Weight of the paper's synaptic-operation loss term (sinabs's synops counter): per
    /// frame, the synaptic operations the chip would perform, each spike (and input event)
    /// times the number of neurons it reaches in the next weight layer (through sum
    /// pooling, as the chip routes events), in loss units per synop; 0 leaves it out.
    /// ASSUMPTION: the paper names the term but not its weight, so the default is 0 (off).
    pub synops_weight: f32,
    /// DynapCNN chip-rule stage ([`chip_rule`]): weight W of the sinabs rule's loss in the
    /// stage's loss, which is then the chip rule's loss plus W times the sinabs stage's loss
    /// (its forward pass and loss, [`Trainer::gradient`], on the same shifted sample), so
    /// that tuning the network for the chip's rule does not drift it away from sinabs's;
    /// above 0 the stage also keeps the epoch whose larger validation error of the two
    /// rules is the lowest. 0 (the default) is the chip rule's loss alone, with the same
    /// bits as before the option existed. ASSUMPTION: no source gives a weight; it is
    /// chosen on the validation recording.
    pub chip_rule_sinabs_weight: f32,
    /// How the learning rate changes from epoch to epoch ([`LrSchedule::Constant`]: `lr`
    /// throughout, the trainers' behaviour before schedules existed).
    pub lr_schedule: LrSchedule,
}

/// The learning rate of each epoch, from the configured `lr` (Adam's moments carry on
/// across epochs: a schedule scales the step, it does not restart the optimiser).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LrSchedule {
    /// `lr` every epoch.
    Constant,
    /// `lr * factor^floor((epoch - 1) / every)`: `factor` times smaller every `every` epochs.
    Step {
        /// Epochs per stage (at least 1).
        every: usize,
        /// Scale from one stage to the next (in (0, 1] to decay).
        factor: f32,
    },
    /// `lr * (1 + cos(pi (epoch - 1) / epochs)) / 2`: half a cosine from `lr` at the first
    /// epoch towards 0 after the last (SGDR's annealing without restarts, Loshchilov and
    /// Hutter 2017).
    Cosine,
}

impl LrSchedule {
    /// The learning rate of `epoch` (from 1) of `epochs`, for a configured `lr`.
    pub fn lr_at(self, lr: f32, epoch: usize, epochs: usize) -> f32 {
        match self {
            LrSchedule::Constant => lr,
            LrSchedule::Step { every, factor } => {
                let k = (epoch.saturating_sub(1) / every.max(1)).min(i32::MAX as usize) as i32;
                (lr as f64 * (factor as f64).powi(k)) as f32
            }
            LrSchedule::Cosine => {
                let f = epoch.saturating_sub(1) as f64 / epochs.max(1) as f64;
                (lr as f64 * 0.5 * (1.0 + (std::f64::consts::PI * f).cos())) as f32
            }
        }
    }

    /// Parses `constant`, `cosine` or `step:EVERY:FACTOR` (EVERY >= 1, FACTOR in (0, 1]).
    pub fn parse(s: &str) -> Result<LrSchedule, String> {
        let bad = || {
            format!(
                "`{s}`: expected `constant`, `cosine` or `step:EVERY:FACTOR` \
                 (EVERY >= 1 epochs, FACTOR in (0, 1])"
            )
        };
        match s {
            "constant" => Ok(LrSchedule::Constant),
            "cosine" => Ok(LrSchedule::Cosine),
            _ => {
                let mut it = s.strip_prefix("step:").ok_or_else(bad)?.split(':');
                let every: usize = it.next().and_then(|v| v.parse().ok()).ok_or_else(bad)?;
                let factor: f32 = it.next().and_then(|v| v.parse().ok()).ok_or_else(bad)?;
                if it.next().is_some() || every == 0 || !(factor > 0.0 && factor <= 1.0) {
                    return Err(bad());
                }
                Ok(LrSchedule::Step { every, factor })
            }
        }
    }
}

impl std::fmt::Display for LrSchedule {
    /// The form [`LrSchedule::parse`] reads.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            LrSchedule::Constant => write!(f, "constant"),
            LrSchedule::Cosine => write!(f, "cosine"),
            LrSchedule::Step { every, factor } => write!(f, "step:{every}:{factor}"),
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            epochs: 20,
            batch: 32,
            lr: 2e-3,
            seed: 0,
            sigma_px: 1.5,
            peak: 4.0,
            shift_px: 8,
            shift_sigma_px: 0.0,
            weight_max_penalty: 0.0,
            synops_weight: 0.0,
            chip_rule_sinabs_weight: 0.0,
            lr_schedule: LrSchedule::Constant,
        }
    }
}

/// One epoch's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpochStat {
    /// Epoch number, from 1.
    pub epoch: usize,
    /// Mean loss over the epoch's batches (weights changing as it goes).
    pub loss: f64,
    /// Mean pixel error of the float network on the training set after the epoch.
    pub train_error_px: f64,
    /// The same on the validation set, if one was given.
    pub val_error_px: Option<f64>,
    /// Mean synaptic operations per training frame of the float network after the epoch
    /// ([`Trainer::synops`]), whether or not the synops term is on; `None` from the Akida
    /// and Loihi trainers, which have no such term.
    pub train_synops: Option<f64>,
}

/// Why a network cannot be trained here.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A layer this trainer has no gradient for.
    #[error("layer `{layer}`: {reason}")]
    Unsupported {
        /// Layer name.
        layer: String,
        /// What is missing.
        reason: String,
    },
    /// Unusable training data.
    #[error("{0}")]
    Data(String),
    /// The loss or a weight stopped being a number.
    #[error("epoch {epoch}: {what}; training diverged: lower the learning rate (--lr)")]
    Diverged {
        /// Epoch number, from 1.
        epoch: usize,
        /// What is not finite.
        what: String,
    },
    /// Writing the weights failed.
    #[error("{file}: {reason}")]
    Io {
        /// The file.
        file: std::path::PathBuf,
        /// The error.
        reason: String,
    },
}

/// The activation after a layer.
#[derive(Debug, Clone, Copy)]
enum Act {
    Linear,
    /// Spikes of one step: `floor(z / thr)` (multi-spike) or `z >= thr`, for `z > 0`.
    If {
        thr: f32,
        multi: bool,
    },
}

impl Act {
    fn apply(self, z: f32) -> f32 {
        match self {
            Act::Linear => z,
            Act::If { thr, multi: true } => (z.max(0.0) / thr).floor(),
            Act::If { thr, multi: false } => (z >= thr) as u8 as f32,
        }
    }

    /// The surrogate gradient: straight through the floor (`1 / thr`) above zero, and an
    /// exponential tail `exp(z / thr) / thr` below it, so that a silent neuron (or a layer
    /// whose input is all silent) still learns; a zero gradient there leaves a randomly
    /// initialised network dead from its first layer on.
    fn grad(self, z: f32) -> f32 {
        match self {
            Act::Linear => 1.0,
            Act::If { thr, .. } => {
                if z > 0.0 {
                    1.0 / thr
                } else {
                    (z / thr).exp() / thr
                }
            }
        }
    }
}

#[derive(Debug, Clone)]
enum Step {
    Conv(Window),
    Linear,
    /// The window, and the divisor of its sum (its size for an average, 1 for a sum).
    Pool(Window, f32),
    Flatten,
}

/// One layer of the chain, with where its parameters sit in the flat parameter vector.
#[derive(Debug, Clone)]
struct Stage {
    layer: usize,
    step: Step,
    act: Act,
    input: Shape,
    output: Shape,
    /// Offset and length of the weights, then of the bias (length 0 without one).
    w: (usize, usize),
    b: (usize, usize),
}

/// The network as a chain of differentiable stages over one flat parameter vector.
#[derive(Debug, Clone)]
pub struct Trainer {
    stages: Vec<Stage>,
    params: Vec<f32>,
    out: Shape,
    /// Per activation (input first, as the forward pass returns them), the synops each unit
    /// of it causes ([`synop_fanouts`]); empty where the activation is not counted.
    fan: Vec<Vec<f32>>,
}

pub(crate) fn unsupported(net: &Network, l: usize, reason: impl Into<String>) -> TrainError {
    TrainError::Unsupported {
        layer: net.layers[l].name.clone(),
        reason: reason.into(),
    }
}

/// Layer `l` reads exactly the layer before it (the first: the network input): both
/// trainers run chains only.
pub(crate) fn check_chained(net: &Network, l: usize) -> Result<(), TrainError> {
    let inputs = &net.layers[l].inputs;
    let chained = if l == 0 {
        inputs.is_empty()
    } else {
        *inputs == [l - 1]
    };
    if chained {
        Ok(())
    } else {
        Err(unsupported(
            net,
            l,
            "the trainer runs chains only (each layer reads the one before)",
        ))
    }
}

/// The window of layer `l`'s convolution, refused where it is grouped or dilated.
pub(crate) fn conv_window(
    net: &Network,
    l: usize,
    c: &crate::model::Conv2d,
) -> Result<Window, TrainError> {
    if c.groups != 1 || c.dilation != [1, 1] {
        return Err(unsupported(net, l, "grouped or dilated convolution"));
    }
    Ok(Window::of(&net.layers[l], c.kernel, c.stride, &c.padding))
}

impl Trainer {
    /// Compiles `net`; its current weights are the starting point.
    pub fn new(net: &Network) -> Result<Trainer, TrainError> {
        let mut stages = Vec::new();
        let mut params = Vec::new();
        for (l, layer) in net.layers.iter().enumerate() {
            check_chained(net, l)?;
            let step = match &layer.op {
                Op::Conv2d(c) => Step::Conv(conv_window(net, l, c)?),
                Op::Linear(_) => Step::Linear,
                Op::Flatten => Step::Flatten,
                Op::Pool(p) if p.kind != PoolKind::Max => Step::Pool(
                    Window::of(layer, p.kernel, p.stride, &p.padding),
                    // PyTorch's default counts the padding: an average always divides by
                    // the window.
                    if p.kind == PoolKind::Avg {
                        (p.kernel[0] * p.kernel[1]) as f32
                    } else {
                        1.0
                    },
                ),
                _ => {
                    return Err(unsupported(
                        net,
                        l,
                        format!("no gradient for `{}` layers", layer.kind()),
                    ))
                }
            };
            let act = match &layer.neuron {
                Neuron::None => Act::Linear,
                Neuron::If {
                    threshold,
                    multi_spike,
                    ..
                } => Act::If {
                    thr: *threshold as f32,
                    multi: *multi_spike,
                },
                other => {
                    return Err(unsupported(
                        net,
                        l,
                        format!(
                            "`{}` neurons train with their vendor's tools; this trainer runs IF networks",
                            other.kind()
                        ),
                    ))
                }
            };
            let (mut w, mut b) = ((params.len(), 0), (params.len(), 0));
            if let Some(t) = &layer.weight {
                w = (params.len(), t.data.len());
                params.extend_from_slice(&t.data);
                b = (params.len(), 0);
                if let Some(bias) = &layer.bias {
                    b = (params.len(), bias.len());
                    params.extend_from_slice(bias);
                }
            }
            stages.push(Stage {
                layer: l,
                step,
                act,
                input: layer.in_shape,
                output: layer.out_shape,
                w,
                b,
            });
        }
        let out = stages
            .last()
            .map(|s| s.output)
            .ok_or_else(|| TrainError::Data("the network has no layers".into()))?;
        if out.len() % 2 != 0 {
            return Err(TrainError::Data(format!(
                "the output has {} values: an x and a y population need an even count",
                out.len()
            )));
        }
        let fan = synop_fanouts(&stages);
        Ok(Trainer {
            stages,
            params,
            out,
            fan,
        })
    }

    /// Synaptic operations of one frame given a forward pass's activations: every input
    /// event and every spike of an IF layer times the neurons it reaches in the next
    /// weight layer (the chip's sum pooling between them routes each event to one pooled
    /// position; avg pooling, which sinabs maps to sum pooling on the chip, likewise); the
    /// output layer's spikes leave the chip and cost none.
    pub(crate) fn synops_of(&self, acts: &[Vec<f32>]) -> f64 {
        acts.iter()
            .zip(&self.fan)
            .map(|(a, f)| a.iter().zip(f).map(|(&v, &n)| (v * n) as f64).sum::<f64>())
            .sum()
    }

    /// Synaptic operations of the float network (one sinabs step) on `input`.
    pub fn synops(&self, input: &[f32]) -> f64 {
        self.synops_of(&self.forward(input).0)
    }

    /// Writes the trained parameters back into `net`'s layers.
    pub fn store(&self, net: &mut Network) {
        for st in &self.stages {
            let layer = &mut net.layers[st.layer];
            if let Some(t) = &mut layer.weight {
                t.data
                    .copy_from_slice(&self.params[st.w.0..st.w.0 + st.w.1]);
            }
            if let Some(b) = &mut layer.bias {
                b.copy_from_slice(&self.params[st.b.0..st.b.0 + st.b.1]);
            }
        }
    }

    /// The output values (spike counts) for one input.
    pub fn predict(&self, input: &[f32]) -> Vec<f32> {
        let (acts, _) = self.forward(input);
        acts.last().cloned().unwrap_or_default()
    }

    /// Pixel error of the decoded output (argmax of each population, pixel centres) against
    /// the sample's target.
    pub fn error_px(&self, s: &Sample) -> f64 {
        let out = self.predict(&s.input);
        let (x, y) = decode(&out);
        ((x + 0.5 - s.target[0]) as f64).hypot((y + 0.5 - s.target[1]) as f64)
    }

    /// Mean pixel error over `samples` (0 for none).
    pub fn mean_error_px(&self, samples: &[Sample]) -> f64 {
        if samples.is_empty() {
            return 0.0;
        }
        let errs: Vec<f64> = samples.par_iter().map(|s| self.error_px(s)).collect();
        errs.iter().sum::<f64>() / samples.len() as f64
    }

    /// [`Self::mean_error_px`] and the mean synaptic operations per frame ([`Self::synops`])
    /// over `samples` from one forward pass each (0 and 0 for none), summed in sample order.
    pub fn mean_error_and_synops(&self, samples: &[Sample]) -> (f64, f64) {
        if samples.is_empty() {
            return (0.0, 0.0);
        }
        let per: Vec<(f64, f64)> = samples
            .par_iter()
            .map(|s| {
                let (acts, _) = self.forward(&s.input);
                let (x, y) = decode(&acts[acts.len() - 1]);
                let err = ((x + 0.5 - s.target[0]) as f64).hypot((y + 0.5 - s.target[1]) as f64);
                (err, self.synops_of(&acts))
            })
            .collect();
        let n = samples.len() as f64;
        (
            per.iter().map(|p| p.0).sum::<f64>() / n,
            per.iter().map(|p| p.1).sum::<f64>() / n,
        )
    }

    /// Activations after each stage (input first) and the pre-activations of each stage.
    fn forward(&self, input: &[f32]) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        self.forward_fixed(input, &[])
    }

    /// [`Self::forward`] where stage `i`'s activation is `fixed[i]` when given (the chip
    /// rule's spike rates, [`chip_rule`]) instead of its activation function's; the
    /// pre-activations are still computed from the (fixed) activations before them, so the
    /// backward pass runs its surrogate through what the chip computed.
    pub(crate) fn forward_fixed(
        &self,
        input: &[f32],
        fixed: &[Option<Vec<f32>>],
    ) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let mut acts = vec![input.to_vec()];
        let mut pre = Vec::with_capacity(self.stages.len());
        for (si, st) in self.stages.iter().enumerate() {
            let x = &acts[acts.len() - 1];
            let mut z = vec![0f32; st.output.len()];
            let w = &self.params[st.w.0..st.w.0 + st.w.1];
            match st.step {
                Step::Conv(g) => conv_fwd(&g, w, x, &mut z),
                Step::Linear => {
                    let n = x.len();
                    for (o, zo) in z.iter_mut().enumerate() {
                        *zo = w[o * n..(o + 1) * n]
                            .iter()
                            .zip(x)
                            .map(|(a, b)| a * b)
                            .sum();
                    }
                }
                Step::Pool(g, div) => {
                    g.each(|out, taps| z[out] = taps.map(|t| x[t]).sum::<f32>() / div)
                }
                Step::Flatten => z.copy_from_slice(x),
            }
            if st.b.1 > 0 {
                let b = &self.params[st.b.0..st.b.0 + st.b.1];
                let per = st.output.h * st.output.w;
                for (i, zi) in z.iter_mut().enumerate() {
                    *zi += b[i / per];
                }
            }
            let a = match fixed.get(si) {
                Some(Some(f)) => f.clone(),
                _ => z.iter().map(|&v| st.act.apply(v)).collect(),
            };
            pre.push(z);
            acts.push(a);
        }
        (acts, pre)
    }

    /// Every weight and bias, layer by layer (PyTorch layouts, weights before bias).
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// See [`Self::params`].
    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    /// One sample's loss (mean squared error against the target bumps) and its gradient
    /// with respect to [`Self::params`] (surrogate gradients through the spikes).
    pub fn gradient(&self, s: &Sample, cfg: &TrainConfig) -> (f64, Vec<f32>) {
        let (acts, pre) = self.forward(&s.input);
        self.backward(&acts, &pre, s, cfg)
    }

    /// The loss and gradient of [`Self::gradient`] from a forward pass's activations and
    /// pre-activations.
    pub(crate) fn backward(
        &self,
        acts: &[Vec<f32>],
        pre: &[Vec<f32>],
        s: &Sample,
        cfg: &TrainConfig,
    ) -> (f64, Vec<f32>) {
        let out = &acts[acts.len() - 1];
        let target = bumps(self.out.len(), s.target, cfg);
        let n = out.len() as f32;
        let mut loss = 0f64;
        let g: Vec<f32> = out
            .iter()
            .zip(&target)
            .map(|(&a, &t)| {
                loss += ((a - t) as f64).powi(2);
                2.0 * (a - t) / n
            })
            .collect();
        let (syn, extra) = self.synops_term(acts, cfg);
        (
            loss / n as f64 + syn,
            self.backprop_with(acts, pre, g, &extra),
        )
    }

    /// The synops term's loss and its gradient with respect to each activation (empty when
    /// the term is off, so that training without it is bit-identical to before it existed).
    pub(crate) fn synops_term(&self, acts: &[Vec<f32>], cfg: &TrainConfig) -> (f64, Vec<Vec<f32>>) {
        if cfg.synops_weight == 0.0 {
            return (0.0, Vec::new());
        }
        let lam = cfg.synops_weight;
        let loss = lam as f64 * self.synops_of(acts);
        (
            loss,
            self.fan
                .iter()
                .map(|f| f.iter().map(|&n| lam * n).collect())
                .collect(),
        )
    }

    /// The gradient with respect to [`Self::params`] of a loss whose gradient with respect
    /// to the output is `g`, from a forward pass's activations and pre-activations, where
    /// the loss may also depend on the activations between stages:
    /// `extra[k]` (when present and not empty) is its gradient with respect to activation
    /// `k` (input first), added where the backward pass reaches that activation.
    pub(crate) fn backprop_with(
        &self,
        acts: &[Vec<f32>],
        pre: &[Vec<f32>],
        g: Vec<f32>,
        extra: &[Vec<f32>],
    ) -> Vec<f32> {
        let mut g = g;
        let mut grad = vec![0f32; self.params.len()];
        for (i, st) in self.stages.iter().enumerate().rev() {
            if let Some(e) = extra.get(i + 1).filter(|e| !e.is_empty()) {
                for (gv, &ev) in g.iter_mut().zip(e) {
                    *gv += ev;
                }
            }
            let gz: Vec<f32> = g
                .iter()
                .zip(&pre[i])
                .map(|(&gv, &z)| gv * st.act.grad(z))
                .collect();
            let x = &acts[i];
            let w = &self.params[st.w.0..st.w.0 + st.w.1];
            let need_dx = i > 0;
            let mut dx = vec![0f32; if need_dx { x.len() } else { 0 }];
            {
                let gw = &mut grad[st.w.0..st.w.0 + st.w.1];
                match st.step {
                    Step::Conv(g) => conv_bwd(&g, w, x, &gz, gw, &mut dx),
                    Step::Linear => {
                        let nin = x.len();
                        for (o, &go) in gz.iter().enumerate() {
                            if go == 0.0 {
                                continue;
                            }
                            let row = o * nin..(o + 1) * nin;
                            for (gwj, &xj) in gw[row.clone()].iter_mut().zip(x) {
                                *gwj += go * xj;
                            }
                            if need_dx {
                                for (d, &wj) in dx.iter_mut().zip(&w[row]) {
                                    *d += go * wj;
                                }
                            }
                        }
                    }
                    Step::Pool(g, div) => {
                        if need_dx {
                            g.each(|out, taps| {
                                let v = gz[out] / div;
                                if v != 0.0 {
                                    taps.for_each(|t| dx[t] += v);
                                }
                            });
                        }
                    }
                    Step::Flatten => {
                        if need_dx {
                            dx.copy_from_slice(&gz)
                        }
                    }
                }
            }
            if st.b.1 > 0 {
                let per = st.output.h * st.output.w;
                let gb = &mut grad[st.b.0..st.b.0 + st.b.1];
                for (j, &v) in gz.iter().enumerate() {
                    gb[j / per] += v;
                }
            }
            g = dx;
        }
        grad
    }

    /// Trains on `train` for `cfg.epochs` epochs with Adam, reporting each epoch (and the
    /// error on `val`, when given) to `progress`.
    pub fn fit(
        &mut self,
        train: &[Sample],
        val: &[Sample],
        cfg: &TrainConfig,
        mut progress: impl FnMut(&EpochStat),
    ) -> Result<Vec<EpochStat>, TrainError> {
        check_samples(train, val, self.stages[0].input, self.out)?;
        if cfg.batch == 0 || cfg.lr.is_nan() || cfg.lr <= 0.0 {
            return Err(TrainError::Data(
                "batch must be at least 1 and the learning rate positive".into(),
            ));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut order: Vec<usize> = (0..train.len()).collect();
        let mut adam = Adam::new(self.params.len());
        let mut stats = Vec::new();
        for epoch in 1..=cfg.epochs {
            let lr = cfg.lr_schedule.lr_at(cfg.lr, epoch, cfg.epochs);
            shuffle(&mut order, &mut rng);
            let mut loss_sum = 0f64;
            let mut batches = 0usize;
            for chunk in order.chunks(cfg.batch) {
                // Shifts are drawn in sample order, before the parallel part.
                let input = self.stages[0].input;
                let shifts = draw_shifts(chunk, train, input, cfg, &mut rng);
                let per: Vec<(f64, Vec<f32>)> = chunk
                    .par_iter()
                    .zip(&shifts)
                    .map(|(&i, &d)| match shifted(&train[i], input, d) {
                        Some(s) => self.gradient(&s, cfg),
                        None => self.gradient(&train[i], cfg),
                    })
                    .collect();
                // Summed in sample order: the same bits for any thread count.
                let mut grad = vec![0f32; self.params.len()];
                let mut loss = 0f64;
                for (l, g) in &per {
                    loss += l;
                    for (a, &b) in grad.iter_mut().zip(g) {
                        *a += b;
                    }
                }
                let scale = 1.0 / chunk.len() as f32;
                if cfg.weight_max_penalty > 0.0 {
                    // d/dw of max |w| is sign(w) at the largest (first, on ties).
                    for st in &self.stages {
                        let w = &self.params[st.w.0..st.w.0 + st.w.1];
                        if let Some((i, &v)) =
                            w.iter()
                                .enumerate()
                                .reduce(|a, b| if b.1.abs() > a.1.abs() { b } else { a })
                        {
                            loss += (cfg.weight_max_penalty * v.abs()) as f64 * chunk.len() as f64;
                            grad[st.w.0 + i] += cfg.weight_max_penalty * v.signum() / scale;
                        }
                    }
                }
                adam.step(&mut self.params, &grad, scale, lr);
                loss_sum += loss / chunk.len() as f64;
                batches += 1;
            }
            let loss = loss_sum / batches.max(1) as f64;
            check_finite(epoch, loss, &self.params)?;
            let (train_error_px, train_synops) = self.mean_error_and_synops(train);
            let stat = EpochStat {
                epoch,
                loss,
                train_error_px,
                train_synops: Some(train_synops),
                val_error_px: (!val.is_empty()).then(|| self.mean_error_px(val)),
            };
            progress(&stat);
            stats.push(stat);
        }
        Ok(stats)
    }
}

/// Per activation of the chain (input first), the synaptic operations one unit of it causes:
/// the input and each IF layer's spikes are counted, every unit times the neurons it reaches
/// in the next weight layer, found by walking back from that layer through the pooling and
/// flattening between (which route events, not weigh them: the chip sums pooled events).
/// The last stage's output, and activations that are not spikes, get an empty entry.
fn synop_fanouts(stages: &[Stage]) -> Vec<Vec<f32>> {
    let n = stages.len();
    // reach[k]: synops per unit of activation k were it an event (None: no weight layer
    // follows before the output).
    let mut reach: Vec<Option<Vec<f32>>> = vec![None; n + 1];
    for k in (0..n).rev() {
        let st = &stages[k];
        let len = st.input.len();
        reach[k] = match st.step {
            Step::Conv(g) => {
                // Fan-out of each input = the conv's gradient to its input for all-ones
                // weights and output gradient: exact at the borders too.
                let (ones_w, ones_z) = (vec![1f32; st.w.1], vec![1f32; st.output.len()]);
                let (mut gw, mut dx) = (vec![0f32; st.w.1], vec![0f32; len]);
                conv_bwd(&g, &ones_w, &vec![0f32; len], &ones_z, &mut gw, &mut dx);
                Some(dx)
            }
            Step::Linear => Some(vec![st.output.len() as f32; len]),
            Step::Pool(g, _) => reach[k + 1].as_ref().map(|next| {
                let mut r = vec![0f32; len];
                g.each(|out, taps| taps.for_each(|t| r[t] += next[out]));
                r
            }),
            Step::Flatten => reach[k + 1].clone(),
        };
    }
    (0..=n)
        .map(|k| {
            let spikes = k == 0 || matches!(stages[k - 1].act, Act::If { .. });
            match (&reach[k], spikes) {
                (Some(r), true) => r.clone(),
                _ => Vec::new(),
            }
        })
        .collect()
}

/// Refuses training data that does not fit a network reading `input` and writing `out`
/// (an x and a y population of one neuron per pixel column and row).
pub(crate) fn check_samples(
    train: &[Sample],
    val: &[Sample],
    input: Shape,
    out: Shape,
) -> Result<(), TrainError> {
    let want = input.len();
    if train.is_empty() {
        return Err(TrainError::Data("no training samples".into()));
    }
    if let Some(s) = train.iter().chain(val).find(|s| s.input.len() != want) {
        return Err(TrainError::Data(format!(
            "a sample has {} input values, the network reads {want}",
            s.input.len()
        )));
    }
    let half = out.len() / 2;
    let frame = input;
    if half != frame.w || half != frame.h {
        return Err(TrainError::Data(format!(
            "the readout has {half} x and {half} y neurons, the frame is {} x {}: each population needs one neuron per pixel column or row",
            frame.w, frame.h
        )));
    }
    if let Some(s) = train
        .iter()
        .chain(val)
        .find(|s| !s.target.iter().all(|v| v.is_finite()) || !s.input.iter().all(|v| v.is_finite()))
    {
        return Err(TrainError::Data(format!(
            "a sample holds a value that is not finite (target {:?})",
            s.target
        )));
    }
    Ok(())
}

/// Stops a diverged run at the epoch it diverged in: a NaN loss would otherwise train on
/// silently and end in weights that are not numbers.
pub(crate) fn check_finite(epoch: usize, loss: f64, params: &[f32]) -> Result<(), TrainError> {
    let what = if !loss.is_finite() {
        format!("the loss is {loss}")
    } else if let Some(i) = params.iter().position(|p| !p.is_finite()) {
        format!("parameter {i} is {}", params[i])
    } else {
        return Ok(());
    };
    Err(TrainError::Diverged { epoch, what })
}

/// Adam's moment estimates over a flat parameter vector.
pub(crate) struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
}

impl Adam {
    /// Zero moments for `n` parameters.
    pub(crate) fn new(n: usize) -> Adam {
        Adam {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    /// One step on `params` from the summed gradient `grad` times `scale` (one over the
    /// batch size), learning rate `lr`.
    pub(crate) fn step(&mut self, params: &mut [f32], grad: &[f32], scale: f32, lr: f32) {
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        self.t += 1;
        let (c1, c2) = (1.0 - b1.powi(self.t), 1.0 - b2.powi(self.t));
        for (((p, g), m), v) in params
            .iter_mut()
            .zip(grad)
            .zip(self.m.iter_mut())
            .zip(self.v.iter_mut())
        {
            let g = g * scale;
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= lr * (*m / c1) / ((*v / c2).sqrt() + eps);
        }
    }
}

/// The random translation of each sample of a batch (see [`TrainConfig::shift_px`] and
/// [`TrainConfig::shift_sigma_px`]), drawn in sample order from `rng` before any parallel
/// work, within what keeps the target inside the frame.
pub(crate) fn draw_shifts(
    chunk: &[usize],
    train: &[Sample],
    input: Shape,
    cfg: &TrainConfig,
    rng: &mut ChaCha8Rng,
) -> Vec<(isize, isize)> {
    let s = cfg.shift_px.min(1 << 16) as i64;
    let sigma = cfg.shift_sigma_px as f64;
    chunk
        .iter()
        .map(|&i| {
            if s == 0 {
                return (0, 0);
            }
            let mut d = |t: f32, n: usize| {
                let p = (t.floor() as i64).clamp(0, n as i64 - 1);
                let (lo, hi) = (-s.min(p), s.min(n as i64 - 1 - p));
                if sigma > 0.0 {
                    // Box-Muller from two uniforms in (0, 1]: one normal deviate per axis.
                    let u1 = 1.0 - rng.random::<f64>();
                    let u2 = rng.random::<f64>();
                    let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                    ((sigma * z).round() as i64).clamp(lo, hi) as isize
                } else {
                    rng.random_range(lo..=hi) as isize
                }
            };
            let [tx, ty] = train[i].target;
            (d(tx, input.w), d(ty, input.h))
        })
        .collect()
}

/// Pixel error of a decoded answer `(x, y)` against a target (both read at pixel centres).
pub(crate) fn px_error((x, y): (f32, f32), t: [f32; 2]) -> f64 {
    ((x + 0.5 - t[0]) as f64).hypot((y + 0.5 - t[1]) as f64)
}

/// Mean pixel error over `samples` (0 for none) of each sample's readout, decoded as the
/// engine's reports decode (first maximum of each population). The errors are summed in
/// sample order, so the mean is the same for any thread count.
pub(crate) fn mean_error_of(
    samples: &[Sample],
    readout: impl Fn(&Sample) -> Vec<f32> + Sync,
) -> f64 {
    if samples.is_empty() {
        return 0.0;
    }
    let errs: Vec<f64> = samples
        .par_iter()
        .map(|s| px_error(decode(&readout(s)), s.target))
        .collect();
    errs.iter().sum::<f64>() / samples.len() as f64
}

/// Argmax (first maximum) of the x half and the y half of an output.
pub(crate) fn decode(out: &[f32]) -> (f32, f32) {
    let argmax = |v: &[f32]| {
        v.iter()
            .enumerate()
            .fold((0usize, f32::NEG_INFINITY), |best, (i, &x)| {
                if x > best.1 {
                    (i, x)
                } else {
                    best
                }
            })
            .0 as f32
    };
    let (a, b) = out.split_at(out.len() / 2);
    (argmax(a), argmax(b))
}

/// The training target: a Gaussian bump of height `peak` centred on the ball in each
/// population (index `i` stands for pixel centre `i + 0.5`).
pub(crate) fn bumps(n: usize, target: [f32; 2], cfg: &TrainConfig) -> Vec<f32> {
    let half = n / 2;
    let s2 = 2.0 * cfg.sigma_px.max(1e-3).powi(2);
    (0..n)
        .map(|i| {
            let (c, j) = if i < half {
                (target[0], i)
            } else {
                (target[1], i - half)
            };
            cfg.peak * (-(j as f32 + 0.5 - c).powi(2) / s2).exp()
        })
        .collect()
}

/// `s` translated by `(dx, dy)` pixels (zero fill), its target moved with it; `None` for no
/// shift, or one that would move the target out of the frame.
pub(crate) fn shifted(s: &Sample, shape: Shape, (dx, dy): (isize, isize)) -> Option<Sample> {
    if (dx, dy) == (0, 0) {
        return None;
    }
    let (h, w) = (shape.h as isize, shape.w as isize);
    let target = [s.target[0] + dx as f32, s.target[1] + dy as f32];
    if !(0.0..w as f32).contains(&target[0]) || !(0.0..h as f32).contains(&target[1]) {
        return None;
    }
    let mut input = vec![0f32; s.input.len()];
    for c in 0..shape.c as isize {
        for y in 0..h {
            let sy = y - dy;
            if !(0..h).contains(&sy) {
                continue;
            }
            for x in 0..w {
                let sx = x - dx;
                if (0..w).contains(&sx) {
                    input[((c * h + y) * w + x) as usize] =
                        s.input[((c * h + sy) * w + sx) as usize];
                }
            }
        }
    }
    Some(Sample { input, target })
}

/// Fisher-Yates with a seeded stream.
pub(crate) fn shuffle(v: &mut [usize], rng: &mut ChaCha8Rng) {
    for i in (1..v.len()).rev() {
        let j = rng.random_range(0..=i);
        v.swap(i, j);
    }
}

/// For output coordinate `o` along an axis with stride `s` and padding `p`, the input
/// coordinate of tap `k`, if inside `0..n`.
#[inline]
pub(crate) fn tap(o: usize, s: usize, p: usize, k: usize, n: usize) -> Option<usize> {
    (o * s + k).checked_sub(p).filter(|&i| i < n)
}

pub(crate) fn conv_fwd(g: &Window, w: &[f32], x: &[f32], z: &mut [f32]) {
    let (i, o, k, s, p) = (g.i, g.o, g.k, g.s, g.p);
    // Scattered from the non-zero inputs: event frames and spike maps are sparse.
    for c in 0..i.c {
        for iy in 0..i.h {
            for ix in 0..i.w {
                let v = x[(c * i.h + iy) * i.w + ix];
                if v == 0.0 {
                    continue;
                }
                for ky in 0..k[0] {
                    let Some(oy) = out_of(iy, ky, s[0], p[0], o.h) else {
                        continue;
                    };
                    for kx in 0..k[1] {
                        let Some(ox) = out_of(ix, kx, s[1], p[1], o.w) else {
                            continue;
                        };
                        for f in 0..o.c {
                            z[(f * o.h + oy) * o.w + ox] +=
                                v * w[((f * i.c + c) * k[0] + ky) * k[1] + kx];
                        }
                    }
                }
            }
        }
    }
}

/// The output coordinate whose tap `k` reads input coordinate `i`, if any.
#[inline]
pub(crate) fn out_of(i: usize, k: usize, s: usize, p: usize, n: usize) -> Option<usize> {
    let t = (i + p).checked_sub(k)?;
    (t % s == 0 && t / s < n).then_some(t / s)
}

pub(crate) fn conv_bwd(
    g: &Window,
    w: &[f32],
    x: &[f32],
    gz: &[f32],
    gw: &mut [f32],
    dx: &mut [f32],
) {
    let (i, o, k, s, p) = (g.i, g.o, g.k, g.s, g.p);
    let need_dx = !dx.is_empty();
    for f in 0..o.c {
        for oy in 0..o.h {
            for ox in 0..o.w {
                let g = gz[(f * o.h + oy) * o.w + ox];
                if g == 0.0 {
                    continue;
                }
                for c in 0..i.c {
                    for ky in 0..k[0] {
                        let Some(iy) = tap(oy, s[0], p[0], ky, i.h) else {
                            continue;
                        };
                        for kx in 0..k[1] {
                            let Some(ix) = tap(ox, s[1], p[1], kx, i.w) else {
                                continue;
                            };
                            let xi = (c * i.h + iy) * i.w + ix;
                            let wi = ((f * i.c + c) * k[0] + ky) * k[1] + kx;
                            gw[wi] += g * x[xi];
                            if need_dx {
                                dx[xi] += g * w[wi];
                            }
                        }
                    }
                }
            }
        }
    }
}

/// A convolution's or pooling's geometry: input and output shapes, window, stride and
/// padding before each axis.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Window {
    pub(crate) i: Shape,
    pub(crate) o: Shape,
    pub(crate) k: [usize; 2],
    pub(crate) s: [usize; 2],
    pub(crate) p: [usize; 2],
}

impl Window {
    /// The window of `layer` (a convolution or pooling) with kernel `k`, stride `s` and
    /// `padding`: the padding before each axis, as the model resolves it.
    pub(crate) fn of(
        layer: &crate::model::Layer,
        k: [usize; 2],
        s: [usize; 2],
        padding: &crate::model::Padding,
    ) -> Window {
        let i = layer.in_shape;
        Window {
            i,
            o: layer.out_shape,
            k,
            s,
            p: [
                padding.before_after(0, i.h, k[0], s[0]).0,
                padding.before_after(1, i.w, k[1], s[1]).0,
            ],
        }
    }

    /// Calls `visit(output index, input indices of its window)` for every output; the
    /// forward pass sums the window, the backward pass spreads the gradient over it.
    pub(crate) fn each(&self, mut visit: impl FnMut(usize, &mut dyn Iterator<Item = usize>)) {
        let (i, o, k, s, p) = (self.i, self.o, self.k, self.s, self.p);
        for c in 0..o.c {
            for oy in 0..o.h {
                for ox in 0..o.w {
                    let mut taps = (0..k[0])
                        .filter_map(|ky| tap(oy, s[0], p[0], ky, i.h))
                        .flat_map(|iy| {
                            (0..k[1])
                                .filter_map(move |kx| tap(ox, s[1], p[1], kx, i.w))
                                .map(move |ix| (c * i.h + iy) * i.w + ix)
                        });
                    visit((c * o.h + oy) * o.w + ox, &mut taps);
                }
            }
        }
    }
}

/// Writes `net`'s weights as an `.npz` archive in PyTorch `state_dict` naming
/// (`<layer>.weight`, `<layer>.bias`), which a model's `[weights] file` reads back.
pub fn save_npz(net: &Network, path: &Path) -> Result<(), TrainError> {
    use npyz::WriterBuilder;
    let io = |e: std::io::Error| TrainError::Io {
        file: path.to_path_buf(),
        reason: e.to_string(),
    };
    let file = std::fs::File::create(path).map_err(io)?;
    let mut npz = zip::ZipWriter::new(std::io::BufWriter::new(file));
    // The zip format's epoch rather than the clock: the same weights, the same bytes.
    let fixed_time =
        zip::write::FileOptions::default().last_modified_time(zip::DateTime::default());
    for layer in &net.layers {
        let arrays = layer
            .weight
            .as_ref()
            .map(|t| (format!("{}.weight", layer.name), t.shape.clone(), &t.data))
            .into_iter()
            .chain(
                layer
                    .bias
                    .as_ref()
                    .map(|b| (format!("{}.bias", layer.name), vec![b.len()], b)),
            );
        for (name, shape, data) in arrays {
            let shape: Vec<u64> = shape.iter().map(|&d| d as u64).collect();
            npz.start_file(npyz::npz::file_name_from_array_name(&name), fixed_time)
                .map_err(|e| io(std::io::Error::other(e)))?;
            let mut w = npyz::WriteOptions::<f32>::new()
                .writer(&mut npz)
                .default_dtype()
                .shape(&shape)
                .begin_nd()
                .map_err(io)?;
            w.extend(data.iter().copied()).map_err(io)?;
            w.finish().map_err(io)?;
        }
    }
    // Closed explicitly: dropping the archive would swallow the error of writing its
    // central directory (a full disk), leaving a corrupt file behind a success.
    let mut file = npz.finish().map_err(|e| io(std::io::Error::other(e)))?;
    std::io::Write::flush(&mut file).map_err(io)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learning_rate_schedules_scale_each_epoch_and_read_back() {
        let c = LrSchedule::Constant;
        assert!((1..=5).all(|e| c.lr_at(2e-3, e, 5) == 2e-3));
        let s = LrSchedule::parse("step:3:0.5").unwrap();
        assert_eq!(
            s,
            LrSchedule::Step {
                every: 3,
                factor: 0.5
            }
        );
        let lrs: Vec<f32> = (1..=7).map(|e| s.lr_at(1.0, e, 7)).collect();
        assert_eq!(lrs, [1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.25]);
        let cos = LrSchedule::parse("cosine").unwrap();
        assert_eq!(cos.lr_at(1.0, 1, 4), 1.0);
        assert!((cos.lr_at(1.0, 3, 4) - 0.5).abs() < 1e-6);
        // Never 0: the last epoch still learns.
        assert!(cos.lr_at(1.0, 4, 4) > 0.1 && cos.lr_at(1.0, 4, 4) < 0.2);
        for sch in [c, s, cos] {
            assert_eq!(LrSchedule::parse(&sch.to_string()), Ok(sch));
        }
        for bad in [
            "",
            "step",
            "step:1",
            "step:0:0.5",
            "step:2:0",
            "step:2:2",
            "step:1:0.5:1",
        ] {
            assert!(LrSchedule::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn normal_shifts_have_the_asked_spread_and_stay_in_bounds() {
        let shape = Shape::new(1, 64, 64);
        // One sample in the middle, one near the left edge (x 2.5: at most 2 px left).
        let train = vec![
            Sample {
                input: vec![],
                target: [32.2, 31.7],
            },
            Sample {
                input: vec![],
                target: [2.5, 31.7],
            },
        ];
        let cfg = TrainConfig {
            shift_px: 8,
            shift_sigma_px: 2.0,
            ..TrainConfig::default()
        };
        let chunk: Vec<usize> = (0..20_000).map(|i| i % 2).collect();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let d = draw_shifts(&chunk, &train, shape, &cfg, &mut rng);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        assert_eq!(d, draw_shifts(&chunk, &train, shape, &cfg, &mut rng));
        let mid: Vec<f64> = d
            .iter()
            .step_by(2)
            .flat_map(|&(x, y)| [x as f64, y as f64])
            .collect();
        let mean = mid.iter().sum::<f64>() / mid.len() as f64;
        let var = mid.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / mid.len() as f64;
        // Rounding a normal of sd 2 adds about 1/12 to its variance.
        assert!(mean.abs() < 0.05, "{mean}");
        assert!((var - (4.0 + 1.0 / 12.0)).abs() < 0.15, "{var}");
        assert!(d.iter().all(|&(x, y)| x.abs() <= 8 && y.abs() <= 8));
        assert!(d.iter().skip(1).step_by(2).all(|&(x, _)| x >= -2));
        assert!(d.iter().skip(1).step_by(2).any(|&(x, _)| x == -2));
        // The uniform draw (sigma 0) spreads over the whole range.
        let uni = TrainConfig {
            shift_sigma_px: 0.0,
            ..cfg
        };
        let d = draw_shifts(&chunk[..2000], &train, shape, &uni, &mut rng);
        assert!(d.iter().step_by(2).any(|&(x, _)| x == 8) && d.iter().any(|&(x, _)| x == -8));
    }

    #[test]
    fn conv_scatter_equals_gather() {
        let (i, o) = (Shape::new(2, 7, 6), Shape::new(3, 3, 3));
        let (k, s, p) = ([3, 2], [2, 2], [1, 0]);
        let w: Vec<f32> = (0..3 * 2 * 3 * 2)
            .map(|j| (j as f32 * 0.37).sin())
            .collect();
        let x: Vec<f32> = (0..i.len()).map(|j| (j % 3) as f32).collect();
        let mut z = vec![0.0; o.len()];
        conv_fwd(&Window { i, o, k, s, p }, &w, &x, &mut z);
        for f in 0..o.c {
            for oy in 0..o.h {
                for ox in 0..o.w {
                    let mut want = 0.0;
                    for c in 0..i.c {
                        for ky in 0..k[0] {
                            for kx in 0..k[1] {
                                if let (Some(iy), Some(ix)) =
                                    (tap(oy, s[0], p[0], ky, i.h), tap(ox, s[1], p[1], kx, i.w))
                                {
                                    want += w[((f * 2 + c) * 3 + ky) * 2 + kx]
                                        * x[(c * i.h + iy) * i.w + ix];
                                }
                            }
                        }
                    }
                    let got = z[(f * o.h + oy) * o.w + ox];
                    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
                }
            }
        }
    }

    #[test]
    fn shifting_moves_pixels_and_target_together() {
        let shape = Shape::new(1, 4, 4);
        let mut input = vec![0f32; 16];
        input[4 + 1] = 1.0; // (x 1, y 1)
        let s = Sample {
            input,
            target: [1.5, 1.5],
        };
        let t = shifted(&s, shape, (2, -1)).unwrap();
        assert_eq!(t.target, [3.5, 0.5]);
        assert_eq!(t.input.iter().position(|&v| v == 1.0), Some(3));
        assert_eq!(t.input.iter().sum::<f32>(), 1.0);
        assert!(shifted(&s, shape, (-2, 0)).is_none());
        assert!(shifted(&s, shape, (0, 0)).is_none());
    }

    #[test]
    fn bumps_peak_at_the_ball() {
        let cfg = TrainConfig::default();
        let t = bumps(128, [10.5, 40.5], &cfg);
        assert_eq!(decode(&t), (10.0, 40.0));
        assert!((t[10] - cfg.peak).abs() < 1e-6);
        assert!((t[64 + 40] - cfg.peak).abs() < 1e-6);
    }
}
