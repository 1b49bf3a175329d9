//! Quantisation-aware training of an Akida 1.0 network, MetaTF's approach, and its
//! conversion to the integer network the engine runs.
//!
//! The float network is the Keras one MetaTF trains: each weight layer but the last is a
//! convolution or dense layer, BatchNorm and a quantised ReLU (`act_bits` levels of a fixed
//! step [`FLOAT_STEP`]); a max pooling after it pools the activations. Weights are
//! fake-quantised per layer (symmetric, `round(w / s)` clipped to `+-(2^(bits-1) - 1)` with
//! `s = max|w| / (2^(bits-1) - 1)`), the activations by `ceil(y / step)` clipped to
//! `0..=2^act_bits - 1`; both pass their gradients straight through (the activation's inside
//! `(0, max]` only).
//!
//! BatchNorm normalises with running statistics (a moving average of each batch's mean and
//! variance, updated after the batch), not with the batch's own: samples stay independent,
//! so their gradients are computed in parallel and summed in sample order (the same bits
//! for any thread count), and the network trains as it is evaluated. The statistics are not
//! differentiated (PyTorch's train mode differentiates through the batch's).
//!
//! [`AkidaTrainer::fold`] then folds BatchNorm and the scales into what akida stores: integer
//! weights, a per-channel `act_step` and `threshold`, so that a layer's activation is the
//! engine's `clip(ceil((16 p - 16 threshold) / floor(16 act_step)), 0, 2^act_bits - 1)` of
//! its integer potential `p`. A channel whose BatchNorm scale is negative has its weights
//! negated (the formula only rises with `p`; symmetric weights stay in range). The fold is
//! exact but for two roundings, both stated in [`Folded`]: `act_step` to a multiple of 1/16
//! (akida's integer step) and `threshold` to a multiple of 1/16 (which keeps the engine in
//! exact integer arithmetic). [`Folded::forward`] computes the folded network the way the
//! engine does (tests compare it with the engine bit for bit); how far it departs from the
//! float network's quantised forward is measured, not assumed away.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::{
    bumps, check_chained, check_finite, conv_bwd, conv_fwd, conv_window, decode, draw_shifts,
    mean_error_of, shifted, shuffle, unsupported, Adam, EpochStat, Sample, TrainConfig, TrainError,
    Window,
};
use crate::model::{Network, Neuron, Op, PoolKind, Shape, Tensor};

/// The quantised ReLU's step in the float network. Any positive value trains the same
/// network up to scale (BatchNorm's gamma sets the spread the levels cover); 1/4 puts the
/// 15 levels of 4 bits over about four standard deviations of a normalised potential.
pub const FLOAT_STEP: f32 = 0.25;

/// BatchNorm's epsilon (Keras's default).
const BN_EPS: f32 = 1e-3;

/// Weight of each batch in the running statistics (Keras's momentum 0.99 is for far more
/// batches than a small training set gives).
const BN_MOMENTUM: f64 = 0.1;

/// Samples that set the initial BatchNorm statistics, layer by layer, before training.
const CALIBRATION_SAMPLES: usize = 512;

/// BatchNorm plus quantised ReLU after a weight layer.
#[derive(Debug, Clone, Copy)]
struct Bn {
    /// Offsets of gamma and beta in the parameter vector (one per channel each).
    gamma: usize,
    beta: usize,
    /// Offset of the running means in the statistics vector (variances follow them).
    stats: usize,
    /// Activation levels: `2^act_bits - 1`.
    levels: f32,
    act_bits: u32,
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Conv(Window),
    Linear,
    MaxPool(Window),
    Flatten,
}

#[derive(Debug, Clone, Copy)]
struct Stage {
    layer: usize,
    kind: Kind,
    input: Shape,
    output: Shape,
    /// Offset and length of the weights, then of the bias (length 0 without one).
    w: (usize, usize),
    b: (usize, usize),
    /// Largest weight magnitude in integers: `2^(bits-1) - 1`.
    qmax: f32,
    bn: Option<Bn>,
    /// The engine computes this convolution as a true convolution (an Akida CNP): the
    /// stored kernel is flipped in both axes.
    flip: bool,
}

/// What one sample's forward pass leaves for the backward pass.
struct Cache {
    /// Input of each stage, then the output.
    acts: Vec<Vec<f32>>,
    /// Weight stages: the potentials before BatchNorm.
    z: Vec<Vec<f32>>,
    /// BatchNorm stages: the normalised potentials.
    n: Vec<Vec<f32>>,
    /// BatchNorm stages: after BatchNorm (what the activation quantises).
    y: Vec<Vec<f32>>,
    /// Max pools: which input each output took.
    arg: Vec<Vec<u32>>,
}

/// The Akida network as a chain of differentiable stages over one flat parameter vector
/// (weights, biases, BatchNorm gamma and beta), plus BatchNorm's running statistics.
#[derive(Debug, Clone)]
pub struct AkidaTrainer {
    stages: Vec<Stage>,
    params: Vec<f32>,
    stats: Vec<f64>,
    out: Shape,
    /// Largest input value (`2^input bits - 1`): larger pixels are clipped, as on the chip.
    input_max: f32,
}

impl AkidaTrainer {
    /// Compiles `net`: a chain of convolutions and linear layers, each but the last with an
    /// Akida activation (trained as BatchNorm + quantised ReLU), max poolings after
    /// activations, and flattens. Its current weights are the starting point.
    pub fn new(net: &Network) -> Result<AkidaTrainer, TrainError> {
        let mut stages: Vec<Stage> = Vec::new();
        let mut params = Vec::new();
        let mut stats = Vec::new();
        let n = net.layers.len();
        for (l, layer) in net.layers.iter().enumerate() {
            check_chained(net, l)?;
            let kind = match &layer.op {
                Op::Conv2d(c) => Kind::Conv(conv_window(net, l, c)?),
                Op::Linear(_) => Kind::Linear,
                Op::Flatten => Kind::Flatten,
                Op::Pool(p) if p.kind == PoolKind::Max => {
                    let after_act = stages.last().is_some_and(|s| s.bn.is_some());
                    if !after_act {
                        return Err(unsupported(
                            net,
                            l,
                            "a max pooling trains right after a layer with an akida activation",
                        ));
                    }
                    Kind::MaxPool(Window::of(layer, p.kernel, p.stride, &p.padding))
                }
                _ => {
                    return Err(unsupported(
                        net,
                        l,
                        format!(
                            "no gradient for `{}` layers in the Akida trainer",
                            layer.kind()
                        ),
                    ))
                }
            };
            let has_weights = matches!(kind, Kind::Conv(_) | Kind::Linear);
            let last = l + 1 == n;
            let bn = match (&layer.neuron, has_weights) {
                (Neuron::None, _) if has_weights && !last => {
                    return Err(unsupported(
                        net,
                        l,
                        "every weight layer but the last needs an akida activation",
                    ))
                }
                (Neuron::None, _) => None,
                (Neuron::Akida { act_bits, .. }, true) if !last => Some(*act_bits),
                (Neuron::Akida { .. }, true) => {
                    return Err(unsupported(
                        net,
                        l,
                        "the output layer trains without an activation (raw potentials)",
                    ))
                }
                (other, _) => {
                    return Err(unsupported(
                        net,
                        l,
                        format!(
                        "`{}` neurons do not train here (the Akida trainer runs akida activations)",
                        other.kind()
                    ),
                    ))
                }
            };
            let (mut w, mut b) = ((params.len(), 0), (params.len(), 0));
            let mut qmax = 0.0;
            let mut flip = false;
            if has_weights {
                let t = layer
                    .weight
                    .as_ref()
                    .ok_or_else(|| unsupported(net, l, "has no weights"))?;
                w = (params.len(), t.data.len());
                params.extend_from_slice(&t.data);
                b = (params.len(), 0);
                if let Some(bias) = &layer.bias {
                    b = (params.len(), bias.len());
                    params.extend_from_slice(bias);
                }
                let hrc = l == 0 && net.hrc_input();
                // The HRC takes 8-bit weights, CNPs and FNPs 1 to 4 (the mapper's default).
                let bits = layer
                    .quant
                    .map(|q| q.weight_bits)
                    .unwrap_or(if hrc { 8 } else { 4 });
                if bits < 2 || layer.quant.is_some_and(|q| !q.signed) {
                    return Err(unsupported(
                        net,
                        l,
                        "the trainer quantises to signed weights of 2 bits or more",
                    ));
                }
                qmax = ((1u32 << (bits.min(16) - 1)) - 1) as f32;
                flip = matches!(kind, Kind::Conv(_)) && !hrc;
            }
            let bn = bn.map(|act_bits| {
                let c = layer.out_shape.c;
                let gamma = params.len();
                params.extend(std::iter::repeat_n(1.0, c));
                let beta = params.len();
                params.extend(std::iter::repeat_n(0.0, c));
                let at = stats.len();
                stats.extend(std::iter::repeat_n(0.0, c));
                stats.extend(std::iter::repeat_n(1.0, c));
                Bn {
                    gamma,
                    beta,
                    stats: at,
                    levels: ((1u32 << act_bits.min(16)) - 1) as f32,
                    act_bits,
                }
            });
            stages.push(Stage {
                layer: l,
                kind,
                input: layer.in_shape,
                output: layer.out_shape,
                w,
                b,
                qmax,
                bn,
                flip,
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
        Ok(AkidaTrainer {
            stages,
            params,
            stats,
            out,
            input_max: ((1u64 << net.input_spec.bits.min(16)) - 1) as f32,
        })
    }

    /// Every trained parameter: per weight layer its weights, bias, then BatchNorm's gamma
    /// and beta.
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// See [`Self::params`].
    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    /// The parameters with each layer's weights fake-quantised (`s * round(w / s)`).
    fn quantised(&self) -> Vec<f32> {
        let mut q = self.params.clone();
        for st in &self.stages {
            let w = &mut q[st.w.0..st.w.0 + st.w.1];
            let s = weight_scale(w, st.qmax);
            for v in w.iter_mut() {
                *v = s * (*v / s).round_ties_even().clamp(-st.qmax, st.qmax);
            }
        }
        q
    }

    /// Mean and variance of channel `c` of a BatchNorm stage.
    fn stat(&self, bn: &Bn, c: usize, out: Shape) -> (f32, f32) {
        (
            self.stats[bn.stats + c] as f32,
            self.stats[bn.stats + out.c + c] as f32,
        )
    }

    fn forward(&self, q: &[f32], input: &[f32]) -> Cache {
        let x0: Vec<f32> = input
            .iter()
            .map(|&v| v.clamp(0.0, self.input_max))
            .collect();
        let mut c = Cache {
            acts: vec![x0],
            z: Vec::new(),
            n: Vec::new(),
            y: Vec::new(),
            arg: Vec::new(),
        };
        for st in &self.stages {
            let x = &c.acts[c.acts.len() - 1];
            let w = &q[st.w.0..st.w.0 + st.w.1];
            let mut z = vec![0f32; st.output.len()];
            let (mut nv, mut yv, mut arg) = (Vec::new(), Vec::new(), Vec::new());
            let a = match st.kind {
                Kind::Conv(g) => {
                    conv_fwd(&g, w, x, &mut z);
                    None
                }
                Kind::Linear => {
                    let n = x.len();
                    for (o, zo) in z.iter_mut().enumerate() {
                        *zo = w[o * n..(o + 1) * n]
                            .iter()
                            .zip(x)
                            .map(|(a, b)| a * b)
                            .sum();
                    }
                    None
                }
                Kind::MaxPool(g) => {
                    let mut out = vec![0f32; st.output.len()];
                    arg = vec![0u32; st.output.len()];
                    g.each(|o, taps| {
                        let (mut best, mut at) = (f32::NEG_INFINITY, 0usize);
                        for t in taps {
                            if x[t] > best {
                                (best, at) = (x[t], t);
                            }
                        }
                        out[o] = best.max(0.0);
                        arg[o] = at as u32;
                    });
                    Some(out)
                }
                Kind::Flatten => Some(x.clone()),
            };
            let a = match a {
                Some(a) => a,
                None => {
                    let per = st.output.h * st.output.w;
                    if st.b.1 > 0 {
                        let b = &q[st.b.0..st.b.0 + st.b.1];
                        for (i, zi) in z.iter_mut().enumerate() {
                            *zi += b[i / per];
                        }
                    }
                    match st.bn {
                        None => z.clone(),
                        Some(bn) => {
                            nv = vec![0f32; z.len()];
                            yv = vec![0f32; z.len()];
                            let mut a = vec![0f32; z.len()];
                            for i in 0..z.len() {
                                let ch = i / per;
                                let (m, v) = self.stat(&bn, ch, st.output);
                                nv[i] = (z[i] - m) / (v + BN_EPS).sqrt();
                                yv[i] = q[bn.gamma + ch] * nv[i] + q[bn.beta + ch];
                                a[i] = FLOAT_STEP * quant_relu(yv[i], bn.levels);
                            }
                            a
                        }
                    }
                }
            };
            c.z.push(z);
            c.n.push(nv);
            c.y.push(yv);
            c.arg.push(arg);
            c.acts.push(a);
        }
        c
    }

    /// The output (float potentials of the last layer) of the quantised float network.
    pub fn predict(&self, input: &[f32]) -> Vec<f32> {
        let q = self.quantised();
        self.forward(&q, input).acts.pop().unwrap_or_default()
    }

    /// Mean pixel error of the quantised float network over `samples` (0 for none).
    pub fn mean_error_px(&self, samples: &[Sample]) -> f64 {
        let q = self.quantised();
        mean_error_of(samples, |s| {
            self.forward(&q, &s.input).acts.pop().unwrap_or_default()
        })
    }

    /// One sample's loss (MSE against the target bumps), its gradient with respect to
    /// [`Self::params`] and each BatchNorm channel's sum and sum of squares of its
    /// potentials (for the running statistics).
    fn gradient(&self, q: &[f32], s: &Sample, cfg: &TrainConfig) -> (f64, Vec<f32>, Vec<f64>) {
        let c = self.forward(q, &s.input);
        let out = &c.acts[c.acts.len() - 1];
        let target = bumps(self.out.len(), s.target, cfg);
        let n = out.len() as f32;
        let mut loss = 0f64;
        let mut g: Vec<f32> = out
            .iter()
            .zip(&target)
            .map(|(&a, &t)| {
                loss += ((a - t) as f64).powi(2);
                2.0 * (a - t) / n
            })
            .collect();
        let mut grad = vec![0f32; self.params.len()];
        let mut moments = vec![0f64; self.stats.len()];
        for (i, st) in self.stages.iter().enumerate().rev() {
            let x = &c.acts[i];
            let need_dx = i > 0;
            let mut dx = vec![0f32; if need_dx { x.len() } else { 0 }];
            match st.kind {
                Kind::Flatten => dx = g,
                Kind::MaxPool(_) => {
                    if need_dx {
                        for (o, &gv) in g.iter().enumerate() {
                            dx[c.arg[i][o] as usize] += gv;
                        }
                    }
                }
                Kind::Conv(_) | Kind::Linear => {
                    let per = st.output.h * st.output.w;
                    let z = &c.z[i];
                    let gz: Vec<f32> = match st.bn {
                        None => g,
                        Some(bn) => {
                            let (nv, yv) = (&c.n[i], &c.y[i]);
                            let mut gz = vec![0f32; z.len()];
                            for j in 0..z.len() {
                                let ch = j / per;
                                // Straight through the quantiser inside (0, max].
                                let inside = yv[j] > 0.0 && yv[j] <= FLOAT_STEP * bn.levels;
                                let dy = if inside { g[j] } else { 0.0 };
                                grad[bn.gamma + ch] += dy * nv[j];
                                grad[bn.beta + ch] += dy;
                                let (_, v) = self.stat(&bn, ch, st.output);
                                gz[j] = dy * q[bn.gamma + ch] / (v + BN_EPS).sqrt();
                                moments[bn.stats + ch] += z[j] as f64;
                                moments[bn.stats + st.output.c + ch] += (z[j] as f64).powi(2);
                            }
                            gz
                        }
                    };
                    let w = &q[st.w.0..st.w.0 + st.w.1];
                    {
                        let gw = &mut grad[st.w.0..st.w.0 + st.w.1];
                        match st.kind {
                            Kind::Conv(win) => conv_bwd(&win, w, x, &gz, gw, &mut dx),
                            _ => {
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
                        }
                    }
                    if st.b.1 > 0 {
                        let gb = &mut grad[st.b.0..st.b.0 + st.b.1];
                        for (j, &v) in gz.iter().enumerate() {
                            gb[j / per] += v;
                        }
                    }
                }
            }
            g = dx;
        }
        (loss / n as f64, grad, moments)
    }

    /// Sets each BatchNorm's statistics from the potentials of `samples`, layer by layer
    /// (each layer normalised before the next is measured): a random start would otherwise
    /// quantise every activation to 0 or saturate it.
    pub fn calibrate(&mut self, samples: &[Sample]) {
        let q = self.quantised();
        for i in 0..self.stages.len() {
            let st = self.stages[i];
            let Some(bn) = st.bn else { continue };
            let per = st.output.h * st.output.w;
            let zs: Vec<Vec<f32>> = samples
                .par_iter()
                .map(|s| self.forward(&q, &s.input).z.swap_remove(i))
                .collect();
            let c = st.output.c;
            let mut m = vec![0f64; 2 * c];
            for z in &zs {
                for (j, &v) in z.iter().enumerate() {
                    m[j / per] += v as f64;
                    m[c + j / per] += (v as f64).powi(2);
                }
            }
            let count = (zs.len() * per).max(1) as f64;
            for ch in 0..c {
                let mean = m[ch] / count;
                self.stats[bn.stats + ch] = mean;
                self.stats[bn.stats + c + ch] = (m[c + ch] / count - mean * mean).max(0.0);
            }
        }
    }

    /// Trains on `train` for `cfg.epochs` epochs with Adam (after calibrating BatchNorm on
    /// the first training samples), reporting each epoch (and the error on `val`, when
    /// given) to `progress`. With a validation set, the parameters end as they were after
    /// the epoch with the lowest validation error (never choose on a test recording). `cfg.weight_max_penalty` does not apply (the weights are
    /// quantised by their largest magnitude already).
    pub fn fit(
        &mut self,
        train: &[Sample],
        val: &[Sample],
        cfg: &TrainConfig,
        mut progress: impl FnMut(&EpochStat),
    ) -> Result<Vec<EpochStat>, TrainError> {
        let input = self.stages[0].input;
        super::check_samples(train, val, input, self.out)?;
        if cfg.batch == 0 || cfg.lr.is_nan() || cfg.lr <= 0.0 {
            return Err(TrainError::Data(
                "batch must be at least 1 and the learning rate positive".into(),
            ));
        }
        self.calibrate(&train[..train.len().min(CALIBRATION_SAMPLES)]);
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut order: Vec<usize> = (0..train.len()).collect();
        let mut adam = Adam::new(self.params.len());
        let mut stats = Vec::new();
        let mut best: Option<(f64, Vec<f32>, Vec<f64>)> = None;
        for epoch in 1..=cfg.epochs {
            let lr = cfg.lr_schedule.lr_at(cfg.lr, epoch, cfg.epochs);
            shuffle(&mut order, &mut rng);
            let (mut loss_sum, mut batches) = (0f64, 0usize);
            for chunk in order.chunks(cfg.batch) {
                let shifts = draw_shifts(chunk, train, input, cfg, &mut rng);
                let q = self.quantised();
                let per: Vec<(f64, Vec<f32>, Vec<f64>)> = chunk
                    .par_iter()
                    .zip(&shifts)
                    .map(|(&i, &d)| match shifted(&train[i], input, d) {
                        Some(s) => self.gradient(&q, &s, cfg),
                        None => self.gradient(&q, &train[i], cfg),
                    })
                    .collect();
                // Summed in sample order: the same bits for any thread count.
                let mut grad = vec![0f32; self.params.len()];
                let mut moments = vec![0f64; self.stats.len()];
                let mut loss = 0f64;
                for (l, g, m) in &per {
                    loss += l;
                    for (a, &b) in grad.iter_mut().zip(g) {
                        *a += b;
                    }
                    for (a, &b) in moments.iter_mut().zip(m) {
                        *a += b;
                    }
                }
                self.update_stats(&moments, chunk.len());
                adam.step(&mut self.params, &grad, 1.0 / chunk.len() as f32, lr);
                loss_sum += loss / chunk.len() as f64;
                batches += 1;
            }
            let loss = loss_sum / batches.max(1) as f64;
            check_finite(epoch, loss, &self.params)?;
            let stat = EpochStat {
                epoch,
                loss,
                train_error_px: self.mean_error_px(train),
                val_error_px: (!val.is_empty()).then(|| self.mean_error_px(val)),
                train_synops: None,
            };
            // The argmax error swings from epoch to epoch while the loss falls (a level
            // more or less moves a peak): keep the epoch that did best on validation.
            if let Some(v) = stat.val_error_px {
                if best.as_ref().is_none_or(|b| v < b.0) {
                    best = Some((v, self.params.clone(), self.stats.clone()));
                }
            }
            progress(&stat);
            stats.push(stat);
        }
        if let Some((_, p, s)) = best {
            (self.params, self.stats) = (p, s);
        }
        Ok(stats)
    }

    /// Samples whose answer (the first maximum of each population) differs between the
    /// quantised float network and `folded`: what the fold's roundings cost.
    pub fn changed_answers(&self, folded: &Folded, samples: &[Sample]) -> usize {
        let q = self.quantised();
        samples
            .par_iter()
            .map(|s| {
                let float = self.forward(&q, &s.input).acts.pop().unwrap_or_default();
                let int: Vec<f32> = folded.forward(&s.input).iter().map(|&v| v as f32).collect();
                usize::from(decode(&float) != decode(&int))
            })
            .sum()
    }

    /// Moves the running statistics towards a batch's (`moments`: per BatchNorm channel the
    /// sum, then the sum of squares, over `samples` samples).
    fn update_stats(&mut self, moments: &[f64], samples: usize) {
        for st in &self.stages {
            let Some(bn) = st.bn else { continue };
            let c = st.output.c;
            let count = (samples * st.output.h * st.output.w).max(1) as f64;
            for ch in 0..c {
                let mean = moments[bn.stats + ch] / count;
                let var = (moments[bn.stats + c + ch] / count - mean * mean).max(0.0);
                let (m, v) = (bn.stats + ch, bn.stats + c + ch);
                self.stats[m] += BN_MOMENTUM * (mean - self.stats[m]);
                self.stats[v] += BN_MOMENTUM * (var - self.stats[v]);
            }
        }
    }

    /// Folds BatchNorm and the scales into akida's integer network (see the module text).
    pub fn fold(&self) -> Result<Folded, TrainError> {
        let mut layers = Vec::new();
        // Scale of the current layer's input: 1 for the pixels, the activation step after.
        let mut s_in = 1f64;
        for st in &self.stages {
            let (Kind::Conv(_) | Kind::Linear) = st.kind else {
                continue;
            };
            let w = &self.params[st.w.0..st.w.0 + st.w.1];
            let s_w = weight_scale(w, st.qmax) as f64;
            let mut wi: Vec<i32> = w
                .iter()
                .map(|&v| (v / s_w as f32).round_ties_even().clamp(-st.qmax, st.qmax) as i32)
                .collect();
            let f = st.output.c;
            let per_f = wi.len() / f;
            let bias = |ch: usize| {
                if st.b.1 > 0 {
                    self.params[st.b.0 + ch] as f64
                } else {
                    0.0
                }
            };
            let unit = s_w * s_in;
            let mut l = FoldedLayer {
                stage: st.layer,
                weight: Vec::new(),
                bias: vec![0; f],
                act: None,
            };
            match st.bn {
                None => {
                    for ch in 0..f {
                        l.bias[ch] = (bias(ch) / unit).round() as i64;
                    }
                }
                Some(bn) => {
                    let (mut steps, mut thresholds) = (vec![0i64; f], vec![0i64; f]);
                    for ch in 0..f {
                        let (m, v) = self.stat(&bn, ch, st.output);
                        let g = self.params[bn.gamma + ch] as f64 / ((v + BN_EPS) as f64).sqrt();
                        let beta = self.params[bn.beta + ch] as f64;
                        let row = &mut wi[ch * per_f..(ch + 1) * per_f];
                        // y / step = r (p + k), p the integer potential.
                        let r = g * unit / FLOAT_STEP as f64;
                        let levels = bn.levels as f64;
                        if !r.is_finite() || r.abs() < 1e-12 {
                            // A constant channel: no weights, the threshold gives the level.
                            row.iter_mut().for_each(|x| *x = 0);
                            let lvl = (beta / FLOAT_STEP as f64).ceil().clamp(0.0, levels);
                            steps[ch] = 16;
                            thresholds[ch] = -16 * lvl as i64;
                            continue;
                        }
                        let mut k = (bias(ch) - m as f64) / unit + beta / (g * unit);
                        if r < 0.0 {
                            row.iter_mut().for_each(|x| *x = -*x);
                            k = -k;
                        }
                        // The engine divides by floor(16 act_step) * 2^(4 - act_bits).
                        let narrow = (1u32 << (4 - bn.act_bits.min(4))) as f64;
                        let step16 = (16.0 / r.abs() / narrow).round().clamp(1.0, 16e9);
                        steps[ch] = step16 as i64;
                        thresholds[ch] = (-16.0 * k).round() as i64;
                    }
                    l.act = Some(FoldedAct {
                        act_bits: bn.act_bits,
                        step16: steps,
                        thr16: thresholds,
                    });
                    s_in = FLOAT_STEP as f64;
                }
            }
            l.weight = wi;
            layers.push(l);
        }
        Ok(Folded {
            stages: self.stages.clone(),
            layers,
            input_max: self.input_max as i64,
        })
    }
}

/// `max|w| / qmax` (1 for all-zero weights).
fn weight_scale(w: &[f32], qmax: f32) -> f32 {
    let m = w.iter().fold(0f32, |m, &v| m.max(v.abs()));
    if m > 0.0 && m.is_finite() {
        m / qmax
    } else {
        1.0
    }
}

/// `clip(ceil(y / FLOAT_STEP), 0, levels)`: the quantised ReLU's level.
#[inline]
fn quant_relu(y: f32, levels: f32) -> f32 {
    (y / FLOAT_STEP).ceil().clamp(0.0, levels)
}

/// One folded activation: per channel `16 * act_step` and `16 * threshold`, both integers.
#[derive(Debug, Clone, PartialEq)]
pub struct FoldedAct {
    /// Output bits.
    pub act_bits: u32,
    /// `floor(16 * act_step)`, the engine's integer step (for 4 bits).
    pub step16: Vec<i64>,
    /// `16 * threshold`.
    pub thr16: Vec<i64>,
}

impl FoldedAct {
    /// The engine's activation of channel `ch` for integer potential `p`:
    /// `clip(ceil((16 p - thr16) / (step16 * 2^(4 - bits))), 0, 2^bits - 1)`.
    #[inline]
    pub fn apply(&self, ch: usize, p: i64) -> i64 {
        let s = self.step16[ch] << (4 - self.act_bits.min(4));
        let num = 16 * p - self.thr16[ch];
        let q = num.div_euclid(s) + i64::from(num.rem_euclid(s) != 0);
        q.clamp(0, (1 << self.act_bits) - 1)
    }
}

/// One folded weight layer: integer weights in the trainer's orientation (cross-correlation,
/// PyTorch layout), integer bias, and its activation (none on the output layer).
#[derive(Debug, Clone, PartialEq)]
pub struct FoldedLayer {
    stage: usize,
    /// Integer weights.
    pub weight: Vec<i32>,
    /// Integer bias per output channel.
    pub bias: Vec<i64>,
    /// The activation, if any.
    pub act: Option<FoldedAct>,
}

/// The integer network the fold gives, computed the way the engine does.
///
/// Departures from the float network's quantised forward, both from akida's storage:
/// `act_step` is rounded to a multiple of 1/16 (relative error at most `1 / (32 act_step)`)
/// and `threshold` to a multiple of 1/16 of an integer potential; the output layer's bias to
/// an integer potential.
#[derive(Debug, Clone)]
pub struct Folded {
    stages: Vec<Stage>,
    /// Weight layers in order.
    pub layers: Vec<FoldedLayer>,
    input_max: i64,
}

impl Folded {
    /// The output layer's integer potentials for one input (values clipped to the input
    /// range, as the chip does).
    pub fn forward(&self, input: &[f32]) -> Vec<i64> {
        let mut x: Vec<i64> = input
            .iter()
            .map(|&v| (v.max(0.0) as i64).min(self.input_max))
            .collect();
        let mut li = 0;
        for st in &self.stages {
            x = match st.kind {
                Kind::Flatten => x,
                Kind::MaxPool(g) => {
                    let mut out = vec![0i64; st.output.len()];
                    g.each(|o, taps| out[o] = taps.map(|t| x[t]).max().unwrap_or(0));
                    out
                }
                Kind::Conv(_) | Kind::Linear => {
                    let l = &self.layers[li];
                    li += 1;
                    let mut p = vec![0i64; st.output.len()];
                    let per = st.output.h * st.output.w;
                    match st.kind {
                        Kind::Conv(g) => int_conv(&g, &l.weight, &x, &mut p),
                        _ => {
                            let n = x.len();
                            for (o, po) in p.iter_mut().enumerate() {
                                *po = l.weight[o * n..(o + 1) * n]
                                    .iter()
                                    .zip(&x)
                                    .map(|(&w, &v)| w as i64 * v)
                                    .sum();
                            }
                        }
                    }
                    for (j, pj) in p.iter_mut().enumerate() {
                        *pj += l.bias[j / per];
                    }
                    match &l.act {
                        None => p,
                        Some(a) => p
                            .iter()
                            .enumerate()
                            .map(|(j, &v)| a.apply(j / per, v))
                            .collect(),
                    }
                }
            };
        }
        x
    }

    /// Mean pixel error of the folded network over `samples` (0 for none), decoded as the
    /// engine's reports decode (first maximum of each population).
    pub fn mean_error_px(&self, samples: &[Sample]) -> f64 {
        mean_error_of(samples, |s| {
            self.forward(&s.input).iter().map(|&v| v as f32).collect()
        })
    }

    /// Writes the folded network into `net` (the network the trainer was built from): integer
    /// weights (flipped for the engine's true convolutions), biases, and the per-channel
    /// `act_step` / `threshold` of each activation.
    pub fn store(&self, net: &mut Network) {
        for l in &self.layers {
            let st = self.stages.iter().find(|s| s.layer == l.stage);
            let Some(st) = st else { continue };
            let layer = &mut net.layers[st.layer];
            let mut w: Vec<f32> = l.weight.iter().map(|&v| v as f32).collect();
            if let (true, Kind::Conv(g)) = (st.flip, st.kind) {
                w = flipped(&w, g.k);
            }
            let shape = layer
                .weight
                .as_ref()
                .map(|t| t.shape.clone())
                .unwrap_or_default();
            layer.weight = Some(Tensor { shape, data: w });
            if layer.bias.is_some() || l.bias.iter().any(|&b| b != 0) {
                layer.bias = Some(l.bias.iter().map(|&b| b as f32).collect());
            }
            layer.drawn = false;
            if let Some(a) = &l.act {
                let steps: Vec<f64> = a.step16.iter().map(|&s| s as f64 / 16.0).collect();
                let thrs: Vec<f64> = a.thr16.iter().map(|&t| t as f64 / 16.0).collect();
                layer.neuron = Neuron::Akida {
                    act_bits: a.act_bits,
                    act_step: steps[0],
                    threshold: thrs[0],
                };
                layer.channel.act_step = Some(steps);
                layer.channel.threshold = Some(thrs);
            }
        }
    }
}

/// Kernels `[f, c, kh, kw]` flipped in both spatial axes.
fn flipped(w: &[f32], [kh, kw]: [usize; 2]) -> Vec<f32> {
    let mut out = vec![0f32; w.len()];
    let k = kh * kw;
    for (base, chunk) in w.chunks(k).enumerate() {
        for ky in 0..kh {
            for kx in 0..kw {
                out[base * k + (kh - 1 - ky) * kw + (kw - 1 - kx)] = chunk[ky * kw + kx];
            }
        }
    }
    out
}

/// Integer cross-correlation (the trainer's orientation), gathered per output.
fn int_conv(g: &Window, w: &[i32], x: &[i64], z: &mut [i64]) {
    let (i, o, k, s, p) = (g.i, g.o, g.k, g.s, g.p);
    for f in 0..o.c {
        for oy in 0..o.h {
            for ox in 0..o.w {
                let mut acc = 0i64;
                for c in 0..i.c {
                    for ky in 0..k[0] {
                        let Some(iy) = super::tap(oy, s[0], p[0], ky, i.h) else {
                            continue;
                        };
                        for kx in 0..k[1] {
                            let Some(ix) = super::tap(ox, s[1], p[1], kx, i.w) else {
                                continue;
                            };
                            acc += w[((f * i.c + c) * k[0] + ky) * k[1] + kx] as i64
                                * x[(c * i.h + iy) * i.w + ix];
                        }
                    }
                }
                z[(f * o.h + oy) * o.w + ox] = acc;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folded_activation_is_the_engines() {
        let a = FoldedAct {
            act_bits: 4,
            step16: vec![40, 16],
            thr16: vec![48, -8],
        };
        for (s, t, ch) in [(2.5, 3.0, 0), (1.0, -0.5, 1)] {
            let e = crate::neuron::akida::Activation::new(4, s, t).unwrap();
            for p in -50..300 {
                assert_eq!(a.apply(ch, p), e.apply(p), "p {p}");
            }
        }
    }

    #[test]
    fn flipping_twice_is_the_identity() {
        let w: Vec<f32> = (0..2 * 3 * 2).map(|v| v as f32).collect();
        let f = flipped(&w, [3, 2]);
        assert_eq!(f[0], 5.0);
        assert_eq!(flipped(&f, [3, 2]), w);
    }
}
