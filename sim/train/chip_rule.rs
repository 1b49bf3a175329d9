//! Fine-tuning the DynapCNN ball detector through the chip's own rule: a stage after the
//! sinabs-rule training ([`super::Trainer`]) whose forward pass is what the chip computes.
//!
//! The forward pass quantises the network as the engine does ([`HwNet::build`], sinabs's
//! `discretize`) and runs the chip rule on it in integers: every input event is served on
//! its own, each neuron it reaches integrates its weight and fires at most once however far
//! above threshold (the surplus kept), and the frame is presented `steps` times back to
//! back with the states carried (the paper's 8 steps). On a chain of layers with one core
//! each a layer sees its events in the order the layer before emitted them, so the layers
//! run one after the other per presentation, each event's targets visited in the chip's
//! order (output row, column, channel); the spikes equal the engine's (test
//! `train_chip_rule::the_chip_rule_forward_spikes_as_the_engine`).
//!
//! The backward pass is the sinabs trainer's with the chip's spike rates (spikes over the
//! presentations, divided by their number) in place of each IF layer's activation: the
//! pre-activations are recomputed in float from those rates, and the gradient goes through
//! them with the sinabs trainer's straight-through surrogate (`1 / threshold` above zero,
//! an exponential tail below). So the loss is the chip's output against the targets, and the
//! gradient says how the weights would move it were each layer's rate its input over the
//! threshold; where the one-spike rule or the event order makes a layer fire otherwise,
//! the next layer's gradient sees what it actually fired.
//!
//! With `TrainConfig::chip_rule_sinabs_weight` W above 0 the loss is joint: the chip rule's
//! loss plus W times the sinabs stage's ([`Trainer::gradient`]: the float multi-spike
//! forward pass and its loss on the same shifted sample), the gradients summed likewise,
//! and the kept epoch is the one whose larger validation error of the two rules (the chip
//! rule over the stage's presentations, and sinabs's rule on the network as the chip
//! quantises it, one step from rest) is the lowest: a network good under both rules, not
//! the best for one at the other's cost. W = 0 is the chip rule's loss and error alone.
//!
//! Deterministic as the sinabs trainer: shuffles and shifts from the seeded stream, per-sample
//! gradients in parallel summed in sample order, so the weights are the same bytes for any
//! thread count.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use super::{
    check_finite, check_samples, draw_shifts, px_error, shifted, shuffle, Act, Adam, Sample,
    TrainConfig, TrainError, Trainer,
};
use crate::chip::{ChipSpec, Family};
use crate::io::{Frame, MAX_INPUT_COUNT};
use crate::model::Network;
use crate::neuron::dynapcnn::{event, IfParams};
use crate::neuron::{HwLayer, HwNet, HwNeuron, Synapses};

/// Where one hardware layer's events go: per input position the reached neurons with their
/// weight indices, in the chip's order, and per neuron its post-pool positions.
#[derive(Debug, Clone)]
struct Reach {
    start: Vec<u32>,
    targets: Vec<(u32, u32)>,
    pstart: Vec<u32>,
    post: Vec<u32>,
    neurons: usize,
}

impl Reach {
    fn of(l: &HwLayer) -> Reach {
        let (cin, h, w) = (l.in_shape.c, l.in_shape.h, l.in_shape.w);
        let (f, oh, ow) = (l.out_shape.c, l.out_shape.h, l.out_shape.w);
        let mut start = vec![0u32];
        let mut targets = Vec::new();
        for idx in 0..l.in_shape.len() {
            match l.synapses {
                Synapses::Conv {
                    kernel: [kh, kw],
                    stride: [sh, sw],
                    pad: [ph, pw],
                    flip,
                } => {
                    let (c, y, x) = (idx / (h * w), idx / w % h, idx % w);
                    for oy in 0..oh {
                        let ky = (y + ph) as i64 - (oy * sh) as i64;
                        if !(0..kh as i64).contains(&ky) {
                            continue;
                        }
                        for ox in 0..ow {
                            let kx = (x + pw) as i64 - (ox * sw) as i64;
                            if !(0..kw as i64).contains(&kx) {
                                continue;
                            }
                            let (ky, kx) = (ky as usize, kx as usize);
                            let (ty, tx) = if flip {
                                (kh - 1 - ky, kw - 1 - kx)
                            } else {
                                (ky, kx)
                            };
                            for o in 0..f {
                                let wi = ((o * cin + c) * kh + ty) * kw + tx;
                                targets.push((((o * oh + oy) * ow + ox) as u32, wi as u32));
                            }
                        }
                    }
                }
                Synapses::Linear { .. } => {
                    let nin = l.in_shape.len();
                    let j = l.column_of(idx);
                    for o in 0..f {
                        targets.push((o as u32, (o * nin + j) as u32));
                    }
                }
            }
            start.push(targets.len() as u32);
        }
        let n = l.neurons();
        let mut pstart = vec![0u32];
        let mut post = Vec::new();
        for q in 0..n {
            match &l.pool {
                None => post.push(q as u32),
                Some(p) => {
                    let (o, y, x) = (q / (oh * ow), q / ow % oh, q % ow);
                    let (ph, pw) = (l.post_shape.h, l.post_shape.w);
                    for py in p.windows(0, y, ph) {
                        for px in p.windows(1, x, pw) {
                            post.push(((o * ph + py) * pw + px) as u32);
                        }
                    }
                }
            }
            pstart.push(post.len() as u32);
        }
        Reach {
            start,
            targets,
            pstart,
            post,
            neurons: n,
        }
    }
}

/// What the chip rule computed for one frame: each hardware layer's spikes per neuron
/// (C order, summed over the presentations) and the network's output values.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChipForward {
    /// Per hardware layer, spikes per neuron.
    pub spikes: Vec<Vec<u32>>,
    /// The output layer's post-pool values (its spike counts), as the engine reports them.
    pub output: Vec<u32>,
}

/// One epoch of the chip-rule stage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ChipEpochStat {
    /// Epoch number, from 1 (0: the network the stage started from, not trained here).
    pub epoch: usize,
    /// Mean loss over the epoch's batches (null for epoch 0).
    pub loss: Option<f64>,
    /// Chip-rule validation error, px, silent readouts scored as answering pixel 0 (what
    /// the stage chooses on); null without validation samples.
    pub val_error_px: Option<f64>,
    /// The same over the answered frames only, as the engine's reports score them.
    pub val_answered_error_px: Option<f64>,
    /// Validation frames with a silent x or y population.
    pub val_silent_frames: usize,
    /// Sinabs-rule validation error, px, of the network as the chip quantises it (one
    /// step of the multi-spike rule from rest, the dense reference, as the engine's
    /// sinabs rule), silent readouts scored as answering pixel 0; null without validation
    /// samples.
    pub val_sinabs_error_px: Option<f64>,
    /// The same over the answered frames only, as the engine's reports score them.
    pub val_sinabs_answered_error_px: Option<f64>,
    /// Validation frames with a silent x or y population under the sinabs rule.
    pub val_sinabs_silent_frames: usize,
    /// What the stage chooses its kept epoch on (the lowest): `val_error_px` when
    /// `chip_rule_sinabs_weight` is 0, else the larger of `val_error_px` and
    /// `val_sinabs_error_px`.
    pub val_score_px: Option<f64>,
}

/// The loss of the chip-rule stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ChipLoss {
    /// The sinabs stage's: mean squared error of the rates against the target bumps.
    Mse,
    /// Cross-entropy of each population's softmax over its rates against the target bump
    /// normalised to a distribution: indifferent to the overall rate, which the chip rule
    /// drives well above the sinabs rule's, and to a constant added to a population, as
    /// the argmax readout is.
    Softmax,
}

/// Softmax cross-entropy of the x and the y population of `out` against Gaussian targets
/// of width `sigma` centred on `target` (index `i` is pixel centre `i + 0.5`): the loss
/// (summed over both populations) and its gradient with respect to `out`.
pub fn softmax_loss(out: &[f32], target: [f32; 2], sigma: f32) -> (f64, Vec<f32>) {
    let half = out.len() / 2;
    let s2 = 2.0 * sigma.max(1e-3).powi(2);
    let mut g = vec![0f32; out.len()];
    let mut loss = 0f64;
    for (p, c) in target.iter().enumerate() {
        let o = &out[p * half..(p + 1) * half];
        let t: Vec<f32> = (0..half)
            .map(|j| (-(j as f32 + 0.5 - c).powi(2) / s2).exp())
            .collect();
        let tsum: f32 = t.iter().sum::<f32>().max(f32::MIN_POSITIVE);
        let m = o.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = o.iter().map(|&v| (v - m).exp()).collect();
        let esum: f32 = e.iter().sum();
        for j in 0..half {
            let (pj, tj) = (e[j] / esum, t[j] / tsum);
            loss -= tj as f64 * ((e[j] / esum).max(1e-30) as f64).ln();
            g[p * half + j] = pj - tj;
        }
    }
    (loss, g)
}

/// The DynapCNN detector with a chip-rule forward pass (see the module documentation).
#[derive(Debug, Clone)]
pub struct ChipRuleTrainer {
    base: Trainer,
    net: Network,
    chip: ChipSpec,
    steps: usize,
    reach: Vec<Reach>,
    /// Per hardware layer, the float stage whose activation its spikes are.
    stage_of: Vec<usize>,
    loss: ChipLoss,
}

fn hw_error(e: crate::neuron::NeuronError) -> TrainError {
    TrainError::Data(format!("the chip cannot quantise the network: {e}"))
}

impl ChipRuleTrainer {
    /// Compiles `net` (a chain of IF layers, each neuron on its weight layer) for `chip`'s
    /// rule over `steps` presentations per frame; `net`'s weights are the starting point.
    pub fn new(
        net: &Network,
        chip: &ChipSpec,
        steps: usize,
    ) -> Result<ChipRuleTrainer, TrainError> {
        if !matches!(chip.family, Family::Dynapcnn(_)) {
            return Err(TrainError::Data(format!(
                "{}: the chip rule is DynapCNN's; this chip is not a DynapCNN",
                chip.name
            )));
        }
        let base = Trainer::new(net)?;
        let hw = HwNet::build(chip, net).map_err(hw_error)?;
        let mut stage_of = Vec::new();
        for (k, l) in hw.layers.iter().enumerate() {
            let chained = if k == 0 {
                l.inputs.is_empty()
            } else {
                l.inputs == [k - 1]
            };
            let weight_layer = l.layers[0];
            let unsupported = |reason: &str| TrainError::Unsupported {
                layer: l.name.clone(),
                reason: reason.into(),
            };
            if !chained {
                return Err(unsupported(
                    "the chip-rule stage runs chains only (each layer reads the one before)",
                ));
            }
            if !matches!(l.neuron, HwNeuron::If(_)) {
                return Err(unsupported("not an IF layer"));
            }
            let si = base
                .stages
                .iter()
                .position(|s| s.layer == weight_layer)
                .filter(|&si| matches!(base.stages[si].act, Act::If { .. }))
                .ok_or_else(|| {
                    unsupported("the chip-rule stage needs the neuron on the weight layer")
                })?;
            stage_of.push(si);
        }
        let reach = hw.layers.iter().map(Reach::of).collect();
        Ok(ChipRuleTrainer {
            base,
            net: net.clone(),
            chip: chip.clone(),
            steps: steps.max(1),
            reach,
            stage_of,
            loss: ChipLoss::Mse,
        })
    }

    /// Chooses the stage's loss (default [`ChipLoss::Mse`]).
    pub fn set_loss(&mut self, loss: ChipLoss) {
        self.loss = loss;
    }

    /// Presentations per frame.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The float parameters (the sinabs trainer's layout).
    pub fn params(&self) -> &[f32] {
        &self.base.params
    }

    /// Writes the parameters back into `net`'s layers.
    pub fn store(&self, net: &mut Network) {
        self.base.store(net);
    }

    /// The network quantised as the chip holds it, from the current parameters.
    pub fn hw(&self) -> Result<HwNet, TrainError> {
        let mut net = self.net.clone();
        self.base.store(&mut net);
        HwNet::build(&self.chip, &net).map_err(hw_error)
    }

    /// The chip rule on one frame of event counts (`input`, rounded down, at most the
    /// engine's per-pixel cap), from rest, `steps` presentations.
    pub fn chip_forward(&self, hw: &HwNet, input: &[f32]) -> ChipForward {
        let mut first: Vec<u32> = Vec::new();
        for (i, &v) in input.iter().enumerate() {
            let n = (v.max(0.0) as u32).min(MAX_INPUT_COUNT);
            first.extend(std::iter::repeat_n(i as u32, n as usize));
        }
        let params: Vec<IfParams> = hw
            .layers
            .iter()
            .map(|l| match l.neuron {
                HwNeuron::If(p) => p,
                _ => unreachable!("checked by new"),
            })
            .collect();
        let mut v: Vec<Vec<i32>> = self.reach.iter().map(|r| vec![0; r.neurons]).collect();
        let mut spikes: Vec<Vec<u32>> = self.reach.iter().map(|r| vec![0; r.neurons]).collect();
        let mut output = vec![0u32; hw.layers.last().map_or(0, |l| l.post_shape.len())];
        let last = self.reach.len().saturating_sub(1);
        let (mut events, mut next) = (Vec::new(), Vec::new());
        for _ in 0..self.steps {
            events.clear();
            events.extend_from_slice(&first);
            for (k, r) in self.reach.iter().enumerate() {
                let (w, p) = (&hw.layers[k].weight, &params[k]);
                let (vk, sk) = (&mut v[k], &mut spikes[k]);
                next.clear();
                for &idx in &events {
                    let (a, b) = (r.start[idx as usize], r.start[idx as usize + 1]);
                    for &(q, wi) in &r.targets[a as usize..b as usize] {
                        let q = q as usize;
                        if event(&mut vk[q], w[wi as usize], p) {
                            sk[q] += 1;
                            let (pa, pb) = (r.pstart[q], r.pstart[q + 1]);
                            next.extend_from_slice(&r.post[pa as usize..pb as usize]);
                        }
                    }
                }
                if k == last {
                    for &t in &next {
                        output[t as usize] += 1;
                    }
                }
                std::mem::swap(&mut events, &mut next);
            }
        }
        ChipForward { spikes, output }
    }

    /// One sample's loss and gradient with respect to [`Self::params`]: the chip rule's
    /// (its forward pass on `hw`, the surrogate backward) plus, with
    /// `cfg.chip_rule_sinabs_weight` W above 0, W times the sinabs stage's loss and
    /// gradient on the same sample.
    pub fn loss_and_gradient(&self, hw: &HwNet, s: &Sample, cfg: &TrainConfig) -> (f64, Vec<f32>) {
        let (mut loss, mut grad) = self.chip_gradient(hw, s, cfg);
        let w = cfg.chip_rule_sinabs_weight;
        if w > 0.0 {
            let (ls, gs) = self.base.gradient(s, cfg);
            loss += w as f64 * ls;
            for (a, &b) in grad.iter_mut().zip(&gs) {
                *a += w * b;
            }
        }
        (loss, grad)
    }

    /// One sample's loss and gradient with the chip rule's forward pass on `hw`.
    fn chip_gradient(&self, hw: &HwNet, s: &Sample, cfg: &TrainConfig) -> (f64, Vec<f32>) {
        let fw = self.chip_forward(hw, &s.input);
        let mut fixed: Vec<Option<Vec<f32>>> = vec![None; self.base.stages.len()];
        let inv = 1.0 / self.steps as f32;
        for (k, sp) in fw.spikes.iter().enumerate() {
            fixed[self.stage_of[k]] = Some(sp.iter().map(|&c| c as f32 * inv).collect());
        }
        let (acts, pre) = self.base.forward_fixed(&s.input, &fixed);
        match self.loss {
            ChipLoss::Mse => self.base.backward(&acts, &pre, s, cfg),
            ChipLoss::Softmax => {
                let out = &acts[acts.len() - 1];
                let (loss, g) = softmax_loss(out, s.target, cfg.sigma_px);
                // The synops term on the chip's rates: synops per presentation.
                let (syn, extra) = self.base.synops_term(&acts, cfg);
                (loss + syn, self.base.backprop_with(&acts, &pre, g, &extra))
            }
        }
    }

    /// Chip-rule error over `samples` on `hw`: `(mean with silent readouts scored as
    /// answering pixel 0, mean over the answered, silent frames)`; errors summed in sample
    /// order.
    pub fn chip_error(&self, hw: &HwNet, samples: &[Sample]) -> (f64, Option<f64>, usize) {
        if samples.is_empty() {
            return (0.0, None, 0);
        }
        let per: Vec<(f64, bool)> = samples
            .par_iter()
            .map(|s| {
                let out: Vec<f32> = self
                    .chip_forward(hw, &s.input)
                    .output
                    .iter()
                    .map(|&c| c as f32)
                    .collect();
                let (x, y) = out.split_at(out.len() / 2);
                let answered = x.iter().any(|&c| c > 0.0) && y.iter().any(|&c| c > 0.0);
                (px_error(super::decode(&out), s.target), answered)
            })
            .collect();
        let all = per.iter().map(|p| p.0).sum::<f64>() / per.len() as f64;
        let answered: Vec<f64> = per.iter().filter(|p| p.1).map(|p| p.0).collect();
        let silent = per.len() - answered.len();
        let ans =
            (!answered.is_empty()).then(|| answered.iter().sum::<f64>() / answered.len() as f64);
        (all, ans, silent)
    }

    /// Sinabs-rule error over `samples` on `hw` (one step of the multi-spike rule from
    /// rest, the dense reference: the engine's sinabs rule): `(mean with silent readouts
    /// scored as answering pixel 0, mean over the answered, silent frames)`; errors summed
    /// in sample order.
    pub fn sinabs_error(
        &self,
        hw: &HwNet,
        samples: &[Sample],
    ) -> Result<(f64, Option<f64>, usize), TrainError> {
        if samples.is_empty() {
            return Ok((0.0, None, 0));
        }
        let per: Vec<Result<(f64, bool), TrainError>> = samples
            .par_iter()
            .map(|s| {
                let data: Vec<u32> = s
                    .input
                    .iter()
                    .map(|&v| (v.max(0.0) as u32).min(MAX_INPUT_COUNT))
                    .collect();
                let frame = Frame::new(hw.input, data)
                    .map_err(|e| TrainError::Data(format!("validation frame: {e}")))?;
                let traces = crate::dense::run(hw, &frame, 1)
                    .map_err(|e| TrainError::Data(format!("validation frame: {e}")))?;
                let out: Vec<f32> = traces
                    .last()
                    .map(|t| t.output.iter().map(|&c| c as f32).collect())
                    .unwrap_or_default();
                let (x, y) = out.split_at(out.len() / 2);
                let answered = x.iter().any(|&c| c > 0.0) && y.iter().any(|&c| c > 0.0);
                Ok((px_error(super::decode(&out), s.target), answered))
            })
            .collect();
        let per = per.into_iter().collect::<Result<Vec<_>, _>>()?;
        let all = per.iter().map(|p| p.0).sum::<f64>() / per.len() as f64;
        let answered: Vec<f64> = per.iter().filter(|p| p.1).map(|p| p.0).collect();
        let silent = per.len() - answered.len();
        let ans =
            (!answered.is_empty()).then(|| answered.iter().sum::<f64>() / answered.len() as f64);
        Ok((all, ans, silent))
    }

    fn val_stat(
        &self,
        epoch: usize,
        loss: Option<f64>,
        val: &[Sample],
        cfg: &TrainConfig,
    ) -> Result<ChipEpochStat, TrainError> {
        let hw = self.hw()?;
        let (v, a, silent) = self.chip_error(&hw, val);
        let (sv, sa, ssilent) = self.sinabs_error(&hw, val)?;
        let some = !val.is_empty();
        let score = if cfg.chip_rule_sinabs_weight > 0.0 {
            v.max(sv)
        } else {
            v
        };
        Ok(ChipEpochStat {
            epoch,
            loss,
            val_error_px: some.then_some(v),
            val_answered_error_px: a,
            val_silent_frames: silent,
            val_sinabs_error_px: some.then_some(sv),
            val_sinabs_answered_error_px: sa,
            val_sinabs_silent_frames: ssilent,
            val_score_px: some.then_some(score),
        })
    }

    /// Fine-tunes for `cfg.epochs` epochs with Adam, the network quantised afresh for every
    /// batch; keeps the parameters of the epoch with the lowest validation score
    /// ([`ChipEpochStat::val_score_px`]: the chip-rule error, or with
    /// `cfg.chip_rule_sinabs_weight` above 0 the larger of the two rules' errors), the
    /// starting network (epoch 0) included, and returns every epoch's figures (epoch 0
    /// first) with the epoch kept. Without validation samples the last epoch is kept.
    pub fn fit(
        &mut self,
        train: &[Sample],
        val: &[Sample],
        cfg: &TrainConfig,
        mut progress: impl FnMut(&ChipEpochStat),
    ) -> Result<(Vec<ChipEpochStat>, usize), TrainError> {
        let input = self.base.stages[0].input;
        check_samples(train, val, input, self.base.out)?;
        if cfg.batch == 0 || cfg.lr.is_nan() || cfg.lr <= 0.0 {
            return Err(TrainError::Data(
                "batch must be at least 1 and the learning rate positive".into(),
            ));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut order: Vec<usize> = (0..train.len()).collect();
        let mut adam = Adam::new(self.base.params.len());
        let start = self.val_stat(0, None, val, cfg)?;
        progress(&start);
        let mut best = (0usize, start.val_score_px, self.base.params.clone());
        let mut stats = vec![start];
        for epoch in 1..=cfg.epochs {
            let lr = cfg.lr_schedule.lr_at(cfg.lr, epoch, cfg.epochs);
            shuffle(&mut order, &mut rng);
            let (mut loss_sum, mut batches) = (0f64, 0usize);
            for chunk in order.chunks(cfg.batch) {
                let shifts = draw_shifts(chunk, train, input, cfg, &mut rng);
                let hw = self.hw()?;
                let per: Vec<(f64, Vec<f32>)> = chunk
                    .par_iter()
                    .zip(&shifts)
                    .map(|(&i, &d)| match shifted(&train[i], input, d) {
                        Some(s) => self.loss_and_gradient(&hw, &s, cfg),
                        None => self.loss_and_gradient(&hw, &train[i], cfg),
                    })
                    .collect();
                let mut grad = vec![0f32; self.base.params.len()];
                let mut loss = 0f64;
                for (l, g) in &per {
                    loss += l;
                    for (a, &b) in grad.iter_mut().zip(g) {
                        *a += b;
                    }
                }
                let scale = 1.0 / chunk.len() as f32;
                adam.step(&mut self.base.params, &grad, scale, lr);
                loss_sum += loss / chunk.len() as f64;
                batches += 1;
            }
            let loss = loss_sum / batches.max(1) as f64;
            check_finite(epoch, loss, &self.base.params)?;
            let stat = self.val_stat(epoch, Some(loss), val, cfg)?;
            progress(&stat);
            let better = match (stat.val_score_px, best.1) {
                (Some(v), Some(b)) => v < b,
                _ => true,
            };
            if better {
                best = (epoch, stat.val_score_px, self.base.params.clone());
            }
            stats.push(stat);
        }
        self.base.params = best.2;
        Ok((stats, best.0))
    }
}
