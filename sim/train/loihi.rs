//! Training a Loihi 2 network the way lava-dl's SLAYER does, and its quantisation to the
//! fixed point the engine's bit-accurate LIF runs.
//!
//! The network is lava-dl's CUBA-LIF (`slayer.neuron.cuba`) in lava-dl's units: a float
//! weight of 1 is the integer 64 (`w_scale = 1 << 6`), a state of 1 the integer 4096
//! (`s_scale = 1 << 12`), so the seed paper's threshold 0.25 is the mantissa `vth = 16`
//! (compared as `vth << 6`). Every step `t`, for each layer in order:
//!
//! ```text
//! z[t] = W x[t]                      x: the input frame (binary), or the layer below's spikes at t
//! a[t] = z[t - 1]                    Lava's Dense delivers one step late (a[0] = 0)
//! u[t] = bu u[t - 1] + a[t]          bu = (4096 - du - 1) / 4096 (du 4095: bu = 0)
//! v[t] = bv r[t - 1] + u[t]          bv = (4096 - dv) / 4096
//! s[t] = v[t] > theta                theta = vth / 64 (Loihi's test is strict)
//! r[t] = v[t] (1 - s[t])             reset to 0
//! ```
//!
//! As in lava-dl (`leaky_integrator._li_dynamics_fwd`), the forward pass computes this in
//! fixed point: weights are fake-quantised to what Loihi stores, an 8-bit mantissa (even
//! values: Lava's mixed-sign encoding drops the last bit) and one weight exponent per layer,
//! chosen from the layer's largest magnitude so that the mantissas use the whole range
//! (lava-dl fixes the exponent at 0 and clips weights to +-4; a free exponent keeps small
//! weights precise); each step's summed input is shifted by the exponent (an arithmetic
//! shift, as the chip's), and the neurons run Lava's bit-accurate LIF
//! (`crate::neuron::loihi`: 24-bit states, decays rounding toward zero). So the network
//! trains as the chip runs it.
//!
//! The output is each readout neuron's spike count over the steps, trained with the MSE
//! against Gaussian bumps as the other trainers. The backward pass is backpropagation
//! through time as lava-dl computes it: the spike's derivative is SLAYER's surrogate
//! `rho(v) = SURROGATE_SCALE / (2 tau) exp(-|v - theta| / tau)`, `tau = SURROGATE_TAU *
//! theta` (`slayer.spike`), the leaky integrators pass gradients back through `bu` and `bv`
//! without differentiating the reset (`leaky_integrator._li_dynamics_bwd`), and the
//! quantisers pass them straight through. With [`LoihiTrainer::set_exact`] the forward pass
//! becomes the function that backward pass differentiates exactly (floats, the spike
//! replaced by the surrogate's integral, no reset, no quantisation), which the tests check
//! against central differences.
//!
//! [`LoihiTrainer::quantise`] gives the integer network ([`Quantised`]: mantissas in the
//! model's layout, exponents, LIF parameters), which computes in integers only, and whose
//! spikes the tests compare with the engine's at every step; [`LoihiTrainer::changed_answers`]
//! counts the samples on which it answers otherwise than the trainer's forward pass (none,
//! unless the two disagree).
//!
//! Deterministic: a batch's per-sample gradients are summed in fixed groups of
//! [`SUB_BATCH`] samples (in sample order inside a group, groups in order), so the weights
//! are bit-identical for any thread count.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::{
    bumps, check_chained, check_finite, conv_fwd, conv_window, decode, draw_shifts, mean_error_of,
    out_of, shifted, shuffle, unsupported, Adam, EpochStat, Sample, TrainConfig, TrainError,
    Window,
};
use crate::model::{Network, Neuron, Op, Quant, Shape, Tensor};
use crate::neuron::loihi::{self as lava, LifParams};

/// lava-dl's weight scale: the float weight 1 is the integer weight 64.
const W_SCALE: f32 = 64.0;

/// lava-dl's state scale: the float state 1 is the integer state 4096 (`w_scale << 6`).
const S_SCALE: f32 = 4096.0;

/// Width of SLAYER's surrogate in thresholds (lava-dl's `tau_rho = tau_grad * threshold *
/// TAU_RHO_MULT`, the multiplier 100). ASSUMPTION: 3, lava-dl's tutorials' `tau_grad` of
/// 0.03; its default `tau_grad` 1 gives a surrogate 100 thresholds wide, flat over every
/// voltage the network reaches. 1 let the network fall silent in short probes on the
/// validation rally (the readout stops firing and its gradient vanishes); 3 learnt.
pub const SURROGATE_TAU: f32 = 3.0;

/// Height factor of the surrogate (lava-dl's `scale_rho`). Adam makes the training nearly
/// independent of it; 1 gives the surrogate unit area.
pub const SURROGATE_SCALE: f32 = 1.0;

/// Samples whose gradients are summed together before the groups are summed in order.
pub const SUB_BATCH: usize = 4;

/// Exponent range the model file takes for `quant.weight_exp`.
const EXP_RANGE: (i32, i32) = (-16, 16);

/// A LIF layer's parameters, as integers and as the float network's factors.
#[derive(Debug, Clone, Copy)]
struct Lif {
    params: LifParams,
    bu: f32,
    bv: f32,
    theta: f32,
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Conv(Window),
    Linear,
}

/// A weight layer (flattens are free: C order on both sides).
#[derive(Debug, Clone)]
struct Stage {
    layer: usize,
    name: String,
    kind: Kind,
    input: Shape,
    output: Shape,
    /// Offset and length of the weights in the parameter vector; a linear layer's are held
    /// transposed, `[in][out]`, so that a spike adds one contiguous row.
    w: (usize, usize),
    /// Weight bits, and the mantissa's step `2^(9 - bits)` (mixed-sign encoding).
    bits: u32,
    quantum: f32,
    lif: Lif,
    /// The model's weight shape (PyTorch layout), for writing back.
    shape: Vec<usize>,
}

/// The Loihi network as a chain of LIF weight layers over one flat parameter vector.
#[derive(Debug, Clone)]
pub struct LoihiTrainer {
    stages: Vec<Stage>,
    params: Vec<f32>,
    steps: usize,
    exact: bool,
    /// Run the backward pass over every neuron, reached or not (the unit tests check that
    /// skipping the unreached changes no bit).
    full_reach: bool,
}

/// One sample's forward pass, kept for the backward pass: per layer, spikes and voltages
/// (before reset) of every step, `[t][neuron]`; with the fixed-point pass's and the backward
/// pass's working buffers, reused from sample to sample.
#[derive(Default)]
struct Run {
    x0: Vec<f32>,
    s: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    int: Vec<IntState>,
    /// Per layer, in increasing order, the neurons some input can reach: those whose
    /// window (a linear layer: any neuron) holds a reachable neuron below, or for the
    /// first layer an input pixel that is set. Every other neuron receives nothing, so it
    /// rests at every step and feeds no weight gradient: the backward pass skips it.
    reach: Vec<Vec<u32>>,
    mark: Vec<bool>,
    back: Back,
}

/// One layer's fixed-point state: current and voltage, what the Dense delivers next step,
/// this step's summed input, and the neurons that fired this step.
#[derive(Default)]
struct IntState {
    u: Vec<i32>,
    v: Vec<i32>,
    delay: Vec<i32>,
    acc: Vec<i32>,
    /// A convolution's summed input position-major, `[oy][ox][f]`, before it is laid out
    /// as `acc`.
    acc_t: Vec<i32>,
    spikes: Vec<u32>,
}

/// The backward pass's buffers.
#[derive(Default)]
struct Back {
    gs: Vec<f32>,
    ga: Vec<f32>,
    below: Vec<f32>,
    dz: Vec<f32>,
}

/// The forward pass's weights (see [`LoihiTrainer::forward_weights`]).
struct Fwd {
    q: Vec<f32>,
    ints: Vec<StageInts>,
}

/// A layer's integer mantissas (in the parameters' layout) and LIF parameters with its
/// weight exponent.
struct StageInts {
    m: Vec<i32>,
    /// A convolution's mantissas filter-minor, `[c][ky][kx][f]` (empty for linear layers),
    /// so that a spike adds each tap's filters as one contiguous run.
    mt: Vec<i32>,
    params: LifParams,
    lif8: lava::Lif8,
}

impl LoihiTrainer {
    /// Compiles `net` (convolutions and linear layers, each with a `lif` neuron, and
    /// flattens) for `steps` time steps per inference; its weights are the starting point
    /// (seeded draws as lava-dl's float weights, or integer mantissas with the layer's
    /// `quant.weight_exp`, as this trainer writes them).
    pub fn new(net: &Network, steps: usize) -> Result<LoihiTrainer, TrainError> {
        if steps == 0 {
            return Err(TrainError::Data("at least one time step".into()));
        }
        let mut stages = Vec::new();
        let mut params = Vec::new();
        for (l, layer) in net.layers.iter().enumerate() {
            check_chained(net, l)?;
            let kind = match &layer.op {
                Op::Conv2d(c) => Kind::Conv(conv_window(net, l, c)?),
                Op::Linear(_) => Kind::Linear,
                Op::Flatten if matches!(layer.neuron, Neuron::None) => continue,
                _ => {
                    return Err(unsupported(
                        net,
                        l,
                        format!(
                        "no gradient for `{}` layers in the Loihi trainer (Loihi runs no pooling)",
                        layer.kind()
                    ),
                    ))
                }
            };
            let Neuron::Lif {
                du,
                dv,
                vth,
                bias_mant,
                bias_exp,
            } = layer.neuron
            else {
                return Err(unsupported(
                    net,
                    l,
                    format!(
                        "`{}` neurons do not train here (the Loihi trainer runs lif neurons)",
                        layer.neuron.kind()
                    ),
                ));
            };
            if bias_mant != 0
                || layer.channel.bias_mant.is_some()
                || layer
                    .bias
                    .as_ref()
                    .is_some_and(|b| b.iter().any(|&x| x != 0.0))
            {
                return Err(unsupported(
                    net,
                    l,
                    "biases are not trained (lava-dl's blocks have none; Lava's Dense has none)",
                ));
            }
            let lif =
                LifParams::new(du, dv, vth, 0, bias_exp, 0).map_err(|r| unsupported(net, l, r))?;
            let bits = layer.quant.map_or(8, |q| q.weight_bits);
            if !(2..=8).contains(&bits) || layer.quant.is_some_and(|q| !q.signed) {
                return Err(unsupported(
                    net,
                    l,
                    "the trainer quantises to signed weights of 2 to 8 bits",
                ));
            }
            let t = layer
                .weight
                .as_ref()
                .ok_or_else(|| unsupported(net, l, "has no weights"))?;
            // Trained files hold integer mantissas; seeded draws are float weights.
            let unit = if layer.drawn {
                1.0
            } else {
                2f32.powi(layer.quant.map_or(0, |q| q.weight_exp)) / W_SCALE
            };
            let w: Vec<f32> = t.data.iter().map(|&v| v * unit).collect();
            let (input, output) = (layer.in_shape, layer.out_shape);
            let w = match kind {
                Kind::Linear => transpose(&w, output.len(), input.len()),
                Kind::Conv(_) => w,
            };
            stages.push(Stage {
                layer: l,
                name: layer.name.clone(),
                kind,
                input,
                output,
                w: (params.len(), w.len()),
                bits,
                quantum: (1u32 << (9 - bits)) as f32,
                lif: Lif {
                    params: lif,
                    bu: (4096 - du as i64 - 1) as f32 / 4096.0,
                    bv: (4096 - dv as i64) as f32 / 4096.0,
                    theta: vth as f32 / W_SCALE,
                },
                shape: t.shape.clone(),
            });
            params.extend(w);
        }
        let last = stages
            .last()
            .ok_or_else(|| TrainError::Data("the network has no weight layers".into()))?;
        if last.layer + 1 != net.layers.len() {
            return Err(unsupported(
                net,
                net.layers.len() - 1,
                "the readout must be the last weight layer's spikes",
            ));
        }
        if last.output.len() % 2 != 0 {
            return Err(TrainError::Data(format!(
                "the output has {} values: an x and a y population need an even count",
                last.output.len()
            )));
        }
        Ok(LoihiTrainer {
            stages,
            params,
            steps,
            exact: false,
            full_reach: false,
        })
    }

    /// Every weight, layer by layer, in lava-dl's float units; linear layers transposed
    /// (`[in][out]`).
    pub fn params(&self) -> &[f32] {
        &self.params
    }

    /// See [`Self::params`].
    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    /// Time steps per inference.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// With `on`, the forward pass is the smooth function the backward pass differentiates
    /// exactly: spikes `F(v)` with `F' = rho`, no reset, weights unquantised (for gradient
    /// checks; training runs with it off).
    pub fn set_exact(&mut self, on: bool) {
        self.exact = on;
    }

    /// Each weight layer's exponent: the smallest that holds its largest magnitude in the
    /// mantissa range.
    fn exponents(&self) -> Vec<i32> {
        self.stages
            .iter()
            .map(|st| {
                let w = &self.params[st.w.0..st.w.0 + st.w.1];
                let m = w.iter().fold(0f32, |m, &v| m.max(v.abs()));
                if !(m > 0.0 && m.is_finite()) {
                    return 0;
                }
                let top = 256.0 - st.quantum;
                ((m * W_SCALE / top).log2().ceil() as i32).clamp(EXP_RANGE.0, EXP_RANGE.1)
            })
            .collect()
    }

    /// The integer mantissas of stage `k` at exponent `e`, in the parameters' layout:
    /// `round(w * 64 / 2^e)` to the mantissa step, clipped to `+-(256 - step)`.
    fn mantissas(&self, k: usize, e: i32) -> Vec<i32> {
        let st = &self.stages[k];
        let unit = 2f32.powi(e) / W_SCALE;
        let top = 256.0 - st.quantum;
        self.params[st.w.0..st.w.0 + st.w.1]
            .iter()
            .map(|&w| {
                // Symmetric: -256 would be clipped to -255 in an all-negative layer.
                ((w / unit / st.quantum).round_ties_even() * st.quantum).clamp(-top, top) as i32
            })
            .collect()
    }

    /// The weights the forward pass uses: fake-quantised floats (unquantised in exact mode)
    /// for the backward pass, and each layer's integer mantissas and exponent, with which
    /// the fixed-point forward pass sums its inputs in integers.
    fn forward_weights(&self) -> Fwd {
        if self.exact {
            return Fwd {
                q: self.params.clone(),
                ints: Vec::new(),
            };
        }
        let mut q = self.params.clone();
        let mut ints = Vec::with_capacity(self.stages.len());
        for (k, e) in self.exponents().into_iter().enumerate() {
            let st = &self.stages[k];
            let unit = 2f32.powi(e) / W_SCALE;
            let m = self.mantissas(k, e);
            for (d, &m) in q[st.w.0..st.w.0 + st.w.1].iter_mut().zip(&m) {
                *d = m as f32 * unit;
            }
            let params = LifParams {
                weight_exp: e,
                ..st.lif.params
            };
            let mt = match st.kind {
                Kind::Conv(_) => transpose(&m, st.output.c, st.w.1 / st.output.c),
                Kind::Linear => Vec::new(),
            };
            ints.push(StageInts {
                m,
                mt,
                params,
                lif8: lava::Lif8::new(&params),
            });
        }
        Fwd { q, ints }
    }

    /// The exact mode's spike: the surrogate's integral, `F' = rho`.
    fn smooth_spike(lif: &Lif, v: f32) -> f32 {
        let tau = SURROGATE_TAU * lif.theta;
        let d = v - lif.theta;
        SURROGATE_SCALE
            * if d < 0.0 {
                0.5 * (d / tau).exp()
            } else {
                1.0 - 0.5 * (-d / tau).exp()
            }
    }

    /// The forward pass of one sample into `run` (its buffers reused): the fixed-point
    /// network, or in exact mode the smooth one.
    fn forward(&self, w: &Fwd, input: &[f32], run: &mut Run) {
        let t_n = self.steps;
        run.x0.clear();
        run.x0
            .extend(input.iter().map(|&v| (v != 0.0) as u8 as f32));
        run.s.resize_with(self.stages.len(), Vec::new);
        run.v.resize_with(self.stages.len(), Vec::new);
        for (k, st) in self.stages.iter().enumerate() {
            for buf in [&mut run.s[k], &mut run.v[k]] {
                buf.clear();
                buf.resize(t_n * st.output.len(), 0.0);
            }
        }
        if self.exact {
            self.forward_exact(&w.q, run);
        } else {
            self.forward_fixed(w, run);
        }
        // The smooth spike of a neuron at rest is not 0: in exact mode every neuron counts.
        if self.exact || self.full_reach {
            run.reach.resize_with(self.stages.len(), Vec::new);
            for (r, st) in run.reach.iter_mut().zip(&self.stages) {
                r.clear();
                r.extend(0..st.output.len() as u32);
            }
        }
    }

    /// The exact mode's forward pass (floats, smooth spikes, no reset).
    fn forward_exact(&self, q: &[f32], run: &mut Run) {
        let t_n = self.steps;
        let mut z0 = vec![0f32; self.stages[0].output.len()];
        synapses(&self.stages[0], q, &run.x0, &mut z0);
        let mut state: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)> = self
            .stages
            .iter()
            .map(|st| {
                let n = st.output.len();
                (vec![0.0; n], vec![0.0; n], vec![0.0; n])
            })
            .collect();
        let mut z = Vec::new();
        for t in 0..t_n {
            for (k, st) in self.stages.iter().enumerate() {
                let n = st.output.len();
                if k > 0 {
                    z.clear();
                    z.resize(n, 0.0);
                    let (below, _) = run.s.split_at(k);
                    let x = &below[k - 1][t * st.input.len()..(t + 1) * st.input.len()];
                    synapses(st, q, x, &mut z);
                }
                let zt = if k == 0 { &z0 } else { &z };
                let (u, r, delay) = &mut state[k];
                let lif = &st.lif;
                let (vs, ss) = (&mut run.v[k][t * n..(t + 1) * n], &mut run.s[k][t * n..]);
                for i in 0..n {
                    let a = std::mem::replace(&mut delay[i], zt[i]);
                    u[i] = lif.bu * u[i] + a;
                    let v = lif.bv * r[i] + u[i];
                    vs[i] = v;
                    ss[i] = Self::smooth_spike(lif, v);
                    r[i] = v;
                }
            }
        }
    }

    /// The fixed-point forward pass, as lava-dl's and the chip's: each step's input is the
    /// sum of the integer mantissas of the weights the spikes below reach (the float weights
    /// are exact multiples of the mantissa unit, so this is the float sum times `64 / 2^e`
    /// exactly), and the neurons run Lava's bit-accurate LIF, eight at a time in 32-bit
    /// lanes ([`lava::lif_step8`], exactly [`lava::lif_step`] lane by lane; one lane at a
    /// time where the 32-bit bounds fail). Only the spikes of each step are visited, and
    /// blocks of eight neurons at rest with no input are skipped (their zeros are stored).
    fn forward_fixed(&self, w: &Fwd, run: &mut Run) {
        let t_n = self.steps;
        let stages = self.stages.len();
        let Run {
            x0,
            s: rs,
            v: rv,
            int,
            reach,
            mark,
            ..
        } = run;
        int.resize_with(stages, IntState::default);
        for (k, st) in self.stages.iter().enumerate() {
            let n = st.output.len();
            let l = &mut int[k];
            for buf in [&mut l.u, &mut l.v, &mut l.delay, &mut l.acc] {
                buf.clear();
                buf.resize(n, 0);
            }
            l.spikes.clear();
        }
        // The input is the same at every step: its sum once.
        let mut x_list: Vec<u32> = Vec::new();
        x_list.extend(
            x0.iter()
                .enumerate()
                .filter(|(_, &v)| v != 0.0)
                .map(|(i, _)| i as u32),
        );
        reach.resize_with(stages, Vec::new);
        for k in 0..stages {
            let (lower, upper) = reach.split_at_mut(k);
            let from = if k == 0 { &x_list } else { &lower[k - 1] };
            reachable(&self.stages[k], from, mark, &mut upper[0]);
        }
        let mut z0 = std::mem::take(&mut int[0].acc);
        {
            let l0 = &mut int[0];
            scatter(&self.stages[0], &w.ints[0], &x_list, &mut z0, &mut l0.acc_t);
        }
        for t in 0..t_n {
            for k in 0..stages {
                let st = &self.stages[k];
                let n = st.output.len();
                let (lower, upper) = int.split_at_mut(k);
                let l = &mut upper[0];
                if k > 0 {
                    scatter(
                        st,
                        &w.ints[k],
                        &lower[k - 1].spikes,
                        &mut l.acc,
                        &mut l.acc_t,
                    );
                }
                let z: &[i32] = if k == 0 { &z0 } else { &l.acc };
                let iw = &w.ints[k];
                let vs = &mut rv[k][t * n..(t + 1) * n];
                let ss = &mut rs[k][t * n..(t + 1) * n];
                l.spikes.clear();
                let blocks = n / lava::LANES8;
                for b in 0..blocks {
                    let r = b * lava::LANES8..(b + 1) * lava::LANES8;
                    let mut a: [i32; lava::LANES8] = l.delay[r.clone()].try_into().unwrap();
                    l.delay[r.clone()].copy_from_slice(&z[r.clone()]);
                    let u: &mut [i32; lava::LANES8] = (&mut l.u[r.clone()]).try_into().unwrap();
                    let v: &mut [i32; lava::LANES8] = (&mut l.v[r.clone()]).try_into().unwrap();
                    let mut any = 0;
                    for j in 0..lava::LANES8 {
                        any |= a[j] | u[j] | v[j];
                    }
                    if any == 0 {
                        continue; // at rest, and stays there
                    }
                    let v_old = *v;
                    let Some((fired, _)) =
                        lava::lif_step8(&mut a, u, v, &[0; lava::LANES8], &iw.lif8)
                    else {
                        for (j, &aj) in a.iter().enumerate() {
                            let i = r.start + j;
                            if let Some(f) = lif_one(&mut l.u[i], &mut l.v[i], aj, &iw.params) {
                                record(vs, ss, &mut l.spikes, i, f);
                            }
                        }
                        continue;
                    };
                    let vb: &mut [f32; lava::LANES8] = (&mut vs[r.clone()]).try_into().unwrap();
                    for j in 0..lava::LANES8 {
                        vb[j] = v[j] as f32 * (1.0 / S_SCALE);
                    }
                    let mut f = fired;
                    while f != 0 {
                        let j = f.trailing_zeros() as usize;
                        f &= f - 1;
                        let before = before_reset(u[j], v_old[j], &iw.params);
                        record(vs, ss, &mut l.spikes, r.start + j, (true, before));
                    }
                }
                for (i, &zi) in z.iter().enumerate().skip(blocks * lava::LANES8) {
                    let a = std::mem::replace(&mut l.delay[i], zi);
                    if let Some(f) = lif_one(&mut l.u[i], &mut l.v[i], a, &iw.params) {
                        record(vs, ss, &mut l.spikes, i, f);
                    }
                }
            }
        }
        int[0].acc = z0;
    }

    /// Readout spike counts (summed over the steps) of the forward pass.
    fn counts(&self, run: &Run) -> Vec<f32> {
        let n = self.stages[self.stages.len() - 1].output.len();
        let s = &run.s[run.s.len() - 1];
        let mut c = vec![0f32; n];
        for t in 0..self.steps {
            for (a, b) in c.iter_mut().zip(&s[t * n..(t + 1) * n]) {
                *a += b;
            }
        }
        c
    }

    /// The readout's spike counts of the float network (weights fake-quantised) for one
    /// input.
    pub fn predict(&self, input: &[f32]) -> Vec<f32> {
        let w = self.forward_weights();
        with_run(|run| {
            self.forward(&w, input, run);
            self.counts(run)
        })
    }

    /// Mean pixel error of the float network over `samples` (0 for none).
    pub fn mean_error_px(&self, samples: &[Sample]) -> f64 {
        let w = self.forward_weights();
        mean_error_of(samples, |s| {
            with_run(|run| {
                self.forward(&w, &s.input, run);
                self.counts(run)
            })
        })
    }

    /// One sample's loss (MSE of the spike counts against the target bumps) and its
    /// gradient with respect to [`Self::params`].
    pub fn gradient(&self, s: &Sample, cfg: &TrainConfig) -> (f64, Vec<f32>) {
        let w = self.forward_weights();
        let mut g = vec![0f32; self.params.len()];
        let loss = with_run(|run| self.accumulate(&w, s, cfg, &mut g, run));
        self.to_param_layout(&mut g);
        (loss, g)
    }

    /// A gradient summed by [`Self::accumulate`] (convolution weights filter-minor) laid
    /// out as the parameters.
    fn to_param_layout(&self, g: &mut [f32]) {
        for st in &self.stages {
            if let Kind::Conv(_) = st.kind {
                let seg = &mut g[st.w.0..st.w.0 + st.w.1];
                let oc = st.output.c;
                let t = transpose(seg, st.w.1 / oc, oc);
                seg.copy_from_slice(&t);
            }
        }
    }

    /// Adds one sample's gradient to `grad` (a convolution's weights filter-minor, `[c][ky]
    /// [kx][f]`, so that each tap's filters are one contiguous run: see
    /// [`Self::to_param_layout`]); returns its loss. `run` holds the buffers.
    fn accumulate(
        &self,
        w: &Fwd,
        s: &Sample,
        cfg: &TrainConfig,
        grad: &mut [f32],
        run: &mut Run,
    ) -> f64 {
        self.forward(w, &s.input, run);
        let q = &w.q;
        let t_n = self.steps;
        let counts = self.counts(run);
        let target = bumps(counts.len(), s.target, cfg);
        let n_out = counts.len() as f32;
        let mut loss = 0f64;
        let gc: Vec<f32> = counts
            .iter()
            .zip(&target)
            .map(|(&c, &y)| {
                loss += ((c - y) as f64).powi(2);
                2.0 * (c - y) / n_out
            })
            .collect();
        let Back { gs, ga, below, dz } = &mut run.back;
        // Neuron-major buffers, `[neuron][t]`: dL/ds of the layer being worked on (the
        // readout's is the same at every step), then dL/da.
        gs.clear();
        gs.extend(gc.iter().flat_map(|&g| std::iter::repeat_n(g, t_n)));
        for k in (0..self.stages.len()).rev() {
            let st = &self.stages[k];
            let n = st.output.len();
            let lif = st.lif;
            let tau = SURROGATE_TAU * lif.theta;
            let peak = SURROGATE_SCALE / (2.0 * tau);
            // The surrogate at v = 0, where every neuron at rest sits: computed once.
            let rho_rest = peak * (-(0f32 - lif.theta).abs() / tau).exp();
            // Backwards in time through the spike and both integrators, neuron by neuron
            // (only those some input reaches: the others feed no gradient).
            ga.clear();
            ga.resize(t_n * n, 0.0);
            let v = &run.v[k];
            for &i in &run.reach[k] {
                let i = i as usize;
                let (mut gv_next, mut gu_next) = (0f32, 0f32);
                for t in (0..t_n).rev() {
                    let v = v[t * n + i];
                    let rho = if v == 0.0 {
                        rho_rest
                    } else {
                        peak * (-(v - lif.theta).abs() / tau).exp()
                    };
                    let gv = gs[i * t_n + t] * rho + lif.bv * gv_next;
                    let gu = gv + lif.bu * gu_next;
                    ga[i * t_n + t] = gu;
                    gv_next = gv;
                    gu_next = gu;
                }
            }
            // z[t] reaches the neuron as a[t + 1]: dL/dz[t] = ga[t + 1], z of the last
            // step reaches nothing.
            let gw = &mut grad[st.w.0..st.w.0 + st.w.1];
            let wk = &q[st.w.0..st.w.0 + st.w.1];
            let ni = st.input.len();
            if k == 0 {
                // A constant input: one pass with the summed dL/dz.
                dz.clear();
                dz.resize(n, 0.0);
                for t in 0..t_n - 1 {
                    for i in 0..n {
                        dz[grad_order(st, i)] += ga[i * t_n + t + 1];
                    }
                }
                weight_grad(st, &run.x0, dz, gw);
                break;
            }
            // dL/dz of every step but the last, step-major (a convolution's position-major
            // within a step, as its weight gradient reads it).
            dz.clear();
            dz.resize((t_n - 1) * n, 0.0);
            for i in 0..n {
                let o = grad_order(st, i);
                for t in 0..t_n - 1 {
                    dz[t * n + o] = ga[i * t_n + t + 1];
                }
            }
            let mut live = vec![false; t_n];
            for t in 0..t_n - 1 {
                let dzt = &dz[t * n..(t + 1) * n];
                if dzt.iter().all(|&v| v == 0.0) {
                    continue;
                }
                live[t] = true;
                let x = &run.s[k - 1][t * ni..(t + 1) * ni];
                weight_grad(st, x, dzt, gw);
            }
            below.clear();
            below.resize(t_n * ni, 0.0);
            input_grad(st, wk, ga, dz, &live, &run.reach[k - 1], t_n, below);
            std::mem::swap(gs, below);
        }
        loss / n_out as f64
    }

    /// Trains on `train` for `cfg.epochs` epochs with Adam, reporting each epoch to
    /// `progress`. With a validation set, the weights end as they were after the epoch
    /// with the lowest validation error of the float network (never choose on a test
    /// recording). `cfg.weight_max_penalty` does not apply (each layer's exponent follows
    /// its largest weight).
    pub fn fit(
        &mut self,
        train: &[Sample],
        val: &[Sample],
        cfg: &TrainConfig,
        mut progress: impl FnMut(&EpochStat),
    ) -> Result<Vec<EpochStat>, TrainError> {
        let first = &self.stages[0];
        let last = &self.stages[self.stages.len() - 1];
        let input = first.input;
        super::check_samples(train, val, input, last.output)?;
        if cfg.batch == 0 || cfg.lr.is_nan() || cfg.lr <= 0.0 {
            return Err(TrainError::Data(
                "batch must be at least 1 and the learning rate positive".into(),
            ));
        }
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut order: Vec<usize> = (0..train.len()).collect();
        let mut adam = Adam::new(self.params.len());
        let mut stats = Vec::new();
        let mut best: Option<(f64, Vec<f32>)> = None;
        for epoch in 1..=cfg.epochs {
            let lr = cfg.lr_schedule.lr_at(cfg.lr, epoch, cfg.epochs);
            shuffle(&mut order, &mut rng);
            let (mut loss_sum, mut batches) = (0f64, 0usize);
            for chunk in order.chunks(cfg.batch) {
                let shifts = draw_shifts(chunk, train, input, cfg, &mut rng);
                let w = self.forward_weights();
                let parts: Vec<(f64, Vec<f32>)> = chunk
                    .par_chunks(SUB_BATCH)
                    .zip(shifts.par_chunks(SUB_BATCH))
                    .map(|(idx, sh)| {
                        let mut g = vec![0f32; self.params.len()];
                        let mut loss = 0f64;
                        with_run(|run| {
                            for (&i, &d) in idx.iter().zip(sh) {
                                loss += match shifted(&train[i], input, d) {
                                    Some(s) => self.accumulate(&w, &s, cfg, &mut g, run),
                                    None => self.accumulate(&w, &train[i], cfg, &mut g, run),
                                };
                            }
                        });
                        self.to_param_layout(&mut g);
                        (loss, g)
                    })
                    .collect();
                // Summed in group order: the same bits for any thread count.
                let mut grad = vec![0f32; self.params.len()];
                let mut loss = 0f64;
                for (l, g) in &parts {
                    loss += l;
                    for (a, &b) in grad.iter_mut().zip(g) {
                        *a += b;
                    }
                }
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
            if let Some(v) = stat.val_error_px {
                if best.as_ref().is_none_or(|b| v < b.0) {
                    best = Some((v, self.params.clone()));
                }
            }
            progress(&stat);
            stats.push(stat);
        }
        if let Some((_, p)) = best {
            self.params = p;
        }
        Ok(stats)
    }

    /// The integer network: mantissas, exponents and the layers' LIF parameters.
    pub fn quantise(&self) -> Result<Quantised, TrainError> {
        let exps = self.exponents();
        let mut layers = Vec::new();
        for (k, st) in self.stages.iter().enumerate() {
            let e = exps[k];
            let mut m = self.mantissas(k, e);
            if let Kind::Linear = st.kind {
                m = transpose(&m, st.input.len(), st.output.len());
            }
            // The engine's encoding (a no-op on these even mantissas, applied so that the
            // integer network is what the engine runs whatever it does): Dense's sign-mode
            // clip and truncation, a Conv kernel as given (Lava 0.10.0's fixed-point Conv).
            match st.kind {
                Kind::Linear => lava::encode_weights(&mut m, st.bits).map(|_| ()),
                Kind::Conv(_) => lava::check_conv_weights(&m, m.len() / st.output.c.max(1)),
            }
            .map_err(|r| TrainError::Unsupported {
                layer: st.name.clone(),
                reason: r,
            })?;
            let p = st.lif.params;
            let params = LifParams { weight_exp: e, ..p };
            let wt = match st.kind {
                Kind::Linear => transpose(&m, st.output.len(), st.input.len()),
                Kind::Conv(_) => Vec::new(),
            };
            layers.push(IntLayer {
                stage: st.clone(),
                weight: m,
                wt,
                params,
            });
        }
        Ok(Quantised {
            layers,
            steps: self.steps,
        })
    }

    /// Samples whose answer (first maximum of each population) differs between the float
    /// network (weights fake-quantised) and `int`: what the fixed point's roundings cost.
    pub fn changed_answers(&self, int: &Quantised, samples: &[Sample]) -> usize {
        let w = self.forward_weights();
        samples
            .par_iter()
            .map(|s| {
                let float = with_run(|run| {
                    self.forward(&w, &s.input, run);
                    self.counts(run)
                });
                let c: Vec<f32> = int.counts(&s.input).iter().map(|&v| v as f32).collect();
                usize::from(decode(&float) != decode(&c))
            })
            .sum()
    }
}

thread_local! {
    /// Each worker thread's forward and backward buffers (their contents never outlive a
    /// sample, so the results do not depend on which thread ran which sample).
    static RUN: std::cell::RefCell<Run> = std::cell::RefCell::new(Run::default());
}

/// Runs `f` with this thread's buffers.
fn with_run<R>(f: impl FnOnce(&mut Run) -> R) -> R {
    RUN.with(|r| f(&mut r.borrow_mut()))
}

/// One neuron's bit-accurate step from the raw summed input `a` (before the weight
/// exponent): `None` at rest with no input (it stays at rest, as the engine skips it),
/// else whether it fired and its voltage before the reset.
#[inline]
fn lif_one(u: &mut i32, v: &mut i32, a: i32, p: &LifParams) -> Option<(bool, i32)> {
    if a == 0 && *u == 0 && *v == 0 {
        return None;
    }
    let v_old = *v;
    let fired = lava::lif_step(u, v, lava::weight_exp_shift(a as i64, p.weight_exp), p);
    Some((
        fired,
        if fired {
            before_reset(*u, v_old, p)
        } else {
            *v
        },
    ))
}

/// Stores neuron `i`'s step: its voltage, and its spike (in the layer's list too).
#[inline]
fn record(
    vs: &mut [f32],
    ss: &mut [f32],
    spikes: &mut Vec<u32>,
    i: usize,
    (fired, v): (bool, i32),
) {
    vs[i] = v as f32 / S_SCALE;
    if fired {
        ss[i] = 1.0;
        spikes.push(i as u32);
    }
}

/// `acc = W x` in integer mantissas for binary `x` given as the list of its ones; a
/// convolution sums into `acc_t` position-major (each tap's filters one contiguous run),
/// then lays it out as `acc` (the sums are integers: the order does not matter).
fn scatter(st: &Stage, w: &StageInts, ones: &[u32], acc: &mut [i32], acc_t: &mut Vec<i32>) {
    match st.kind {
        Kind::Linear => {
            acc.fill(0);
            let n = acc.len();
            for &j in ones {
                let j = j as usize;
                for (a, &b) in acc.iter_mut().zip(&w.m[j * n..(j + 1) * n]) {
                    *a += b;
                }
            }
        }
        Kind::Conv(g) => {
            let (i, o, k, s, p) = (g.i, g.o, g.k, g.s, g.p);
            let plane = o.h * o.w;
            let oc = o.c;
            acc_t.clear();
            acc_t.resize(acc.len(), 0);
            for &j in ones {
                let j = j as usize;
                let (c, iy, ix) = (j / (i.h * i.w), j / i.w % i.h, j % i.w);
                for ky in 0..k[0] {
                    let Some(oy) = out_of(iy, ky, s[0], p[0], o.h) else {
                        continue;
                    };
                    for kx in 0..k[1] {
                        let Some(ox) = out_of(ix, kx, s[1], p[1], o.w) else {
                            continue;
                        };
                        let at = oy * o.w + ox;
                        let wi = (c * k[0] + ky) * k[1] + kx;
                        let dst = &mut acc_t[at * oc..(at + 1) * oc];
                        for (a, &b) in dst.iter_mut().zip(&w.mt[wi * oc..(wi + 1) * oc]) {
                            *a += b;
                        }
                    }
                }
            }
            for (at, row) in acc_t.chunks_exact(oc).enumerate() {
                for (f, &v) in row.iter().enumerate() {
                    acc[f * plane + at] = v;
                }
            }
        }
    }
}

/// `a . b` in eight fixed lanes (vectorised; the same sum for any thread count).
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The voltage of a neuron that just fired, before its reset: what Lava's LIF compares
/// with the threshold (`lif_step` keeps only the reset value).
fn before_reset(u_new: i32, v_old: i32, p: &LifParams) -> i32 {
    let max = (1i64 << 23) - 1;
    (lava::trunc0(v_old as i64 * (4096 - p.dv as i64)) + u_new as i64 + p.bias).clamp(-max, max)
        as i32
}

/// `z += W x` for one stage (x sparse: zeros are skipped).
fn synapses(st: &Stage, q: &[f32], x: &[f32], z: &mut [f32]) {
    let w = &q[st.w.0..st.w.0 + st.w.1];
    match st.kind {
        Kind::Conv(g) => conv_fwd(&g, w, x, z),
        Kind::Linear => {
            let n = z.len();
            for (j, &xj) in x.iter().enumerate() {
                if xj != 0.0 {
                    for (a, &b) in z.iter_mut().zip(&w[j * n..(j + 1) * n]) {
                        *a += xj * b;
                    }
                }
            }
        }
    }
}

/// Where neuron `i` of `st` sits in a step of the weight gradient's `dz`: a
/// convolution's position-major (`[oy][ox][f]`), a linear layer's as it is.
#[inline]
fn grad_order(st: &Stage, i: usize) -> usize {
    match st.kind {
        Kind::Linear => i,
        Kind::Conv(g) => {
            let plane = g.o.h * g.o.w;
            (i % plane) * g.o.c + i / plane
        }
    }
}

/// `gw += dz (x) x` (x sparse; `dz` in [`grad_order`], a convolution's `gw` filter-minor).
/// Each weight sums its terms in the order of the dense product (input neuron, then kernel
/// row, then column).
fn weight_grad(st: &Stage, x: &[f32], dz: &[f32], gw: &mut [f32]) {
    match st.kind {
        Kind::Linear => {
            let n = dz.len();
            for (j, &xj) in x.iter().enumerate() {
                if xj != 0.0 {
                    for (a, &b) in gw[j * n..(j + 1) * n].iter_mut().zip(dz) {
                        *a += xj * b;
                    }
                }
            }
        }
        Kind::Conv(g) => {
            let (i, o, k, s, p) = (g.i, g.o, g.k, g.s, g.p);
            let oc = o.c;
            for c in 0..i.c {
                for iy in 0..i.h {
                    for ix in 0..i.w {
                        let xv = x[(c * i.h + iy) * i.w + ix];
                        if xv == 0.0 {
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
                                let at = oy * o.w + ox;
                                let wi = (c * k[0] + ky) * k[1] + kx;
                                for (a, &b) in gw[wi * oc..(wi + 1) * oc]
                                    .iter_mut()
                                    .zip(&dz[at * oc..(at + 1) * oc])
                                {
                                    *a += xv * b;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// `dx = W^T dz` at every step `t` where `live[t]` (the others stay 0), at the neurons
/// below listed in `at` (the others reach nothing that needs their gradient); `ga` is
/// dL/da neuron-major (`dz[t]` is `ga[t + 1]`), `dz` the same step-major, `dx` is
/// neuron-major. Each value sums its terms in the order of the dense product (filter,
/// then kernel row, then column; a linear layer's [`dot`]).
#[allow(clippy::too_many_arguments)]
fn input_grad(
    st: &Stage,
    w: &[f32],
    ga: &[f32],
    dz: &[f32],
    live: &[bool],
    at: &[u32],
    t_n: usize,
    dx: &mut [f32],
) {
    let n = st.output.len();
    match st.kind {
        Kind::Linear => {
            for &j in at {
                let j = j as usize;
                let row = &w[j * n..(j + 1) * n];
                for t in 0..t_n - 1 {
                    if live[t] {
                        dx[j * t_n + t] = 0.0 + dot(row, &dz[t * n..(t + 1) * n]);
                    }
                }
            }
        }
        Kind::Conv(g) => {
            let (i, o, k, s, p) = (g.i, g.o, g.k, g.s, g.p);
            let plane = o.h * o.w;
            let per_f = i.c * k[0] * k[1];
            let mut taps: Vec<(usize, usize)> = Vec::with_capacity(k[0] * k[1]);
            let mut sums = vec![0f32; t_n - 1];
            for &j in at {
                let j = j as usize;
                let (c, iy, ix) = (j / (i.h * i.w), j / i.w % i.h, j % i.w);
                // (weight offset within a filter, output position) of each tap.
                taps.clear();
                for ky in 0..k[0] {
                    let Some(oy) = out_of(iy, ky, s[0], p[0], o.h) else {
                        continue;
                    };
                    for kx in 0..k[1] {
                        if let Some(ox) = out_of(ix, kx, s[1], p[1], o.w) {
                            taps.push(((c * k[0] + ky) * k[1] + kx, oy * o.w + ox));
                        }
                    }
                }
                sums.fill(0.0);
                for f in 0..o.c {
                    for &(wi, out) in &taps {
                        let wv = w[f * per_f + wi];
                        if wv == 0.0 {
                            continue;
                        }
                        let row = &ga[(f * plane + out) * t_n + 1..][..t_n - 1];
                        for (a, &b) in sums.iter_mut().zip(row) {
                            *a += wv * b;
                        }
                    }
                }
                for t in 0..t_n - 1 {
                    if live[t] {
                        dx[j * t_n + t] = sums[t];
                    }
                }
            }
        }
    }
}

/// The neurons of `st` that the neurons (or input pixels) `from` below reach, in
/// increasing order, into `out`; `mark` is scratch, left all false.
fn reachable(st: &Stage, from: &[u32], mark: &mut Vec<bool>, out: &mut Vec<u32>) {
    let n = st.output.len();
    out.clear();
    match st.kind {
        Kind::Linear => {
            if !from.is_empty() {
                out.extend(0..n as u32);
            }
        }
        Kind::Conv(g) => {
            let (i, o, k, s, p) = (g.i, g.o, g.k, g.s, g.p);
            mark.clear();
            mark.resize(o.h * o.w, false);
            for &j in from {
                let j = j as usize;
                let (iy, ix) = (j / i.w % i.h, j % i.w);
                for ky in 0..k[0] {
                    let Some(oy) = out_of(iy, ky, s[0], p[0], o.h) else {
                        continue;
                    };
                    for kx in 0..k[1] {
                        if let Some(ox) = out_of(ix, kx, s[1], p[1], o.w) {
                            mark[oy * o.w + ox] = true;
                        }
                    }
                }
            }
            // A position reached is reached in every filter.
            let plane = o.h * o.w;
            for f in 0..o.c {
                out.extend(
                    mark.iter()
                        .enumerate()
                        .filter(|(_, &m)| m)
                        .map(|(at, _)| (f * plane + at) as u32),
                );
            }
            mark.fill(false);
        }
    }
}

/// `rows x cols` row-major to `cols x rows`.
fn transpose<T: Copy + Default>(m: &[T], rows: usize, cols: usize) -> Vec<T> {
    let mut t = vec![T::default(); m.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = m[r * cols + c];
        }
    }
    t
}

/// One integer weight layer.
#[derive(Debug, Clone)]
pub struct IntLayer {
    stage: Stage,
    /// Mantissas in the model's layout (conv `[f, c, kh, kw]`, linear `[out, in]`).
    pub weight: Vec<i32>,
    /// Linear layers: the mantissas transposed, `[in][out]` (empty for convolutions).
    wt: Vec<i32>,
    /// Bit-accurate LIF parameters, the weight exponent among them.
    pub params: LifParams,
}

/// The integer network [`LoihiTrainer::quantise`] gives, computed as Lava's bit-accurate
/// processes (and the engine) compute it.
#[derive(Debug, Clone)]
pub struct Quantised {
    /// Weight layers in order.
    pub layers: Vec<IntLayer>,
    steps: usize,
}

impl Quantised {
    /// Every layer's spikes at every step, `[layer][t * neurons + i]` (0 or 1), for one
    /// input (non-zero pixels are spikes, as the engine binarises Loihi input).
    pub fn spikes(&self, input: &[f32]) -> Vec<Vec<u8>> {
        let t_n = self.steps;
        let x0: Vec<i64> = input.iter().map(|&v| i64::from(v != 0.0)).collect();
        let mut out: Vec<Vec<u8>> = self
            .layers
            .iter()
            .map(|l| vec![0u8; t_n * l.stage.output.len()])
            .collect();
        let mut state: Vec<(Vec<i32>, Vec<i32>, Vec<i64>)> = self
            .layers
            .iter()
            .map(|l| {
                let n = l.stage.output.len();
                (vec![0; n], vec![0; n], vec![0; n])
            })
            .collect();
        let mut cur = Vec::new();
        let mut x: Vec<i64> = Vec::new();
        for t in 0..t_n {
            for (k, l) in self.layers.iter().enumerate() {
                let n = l.stage.output.len();
                let ni = l.stage.input.len();
                if k == 0 {
                    x.clone_from(&x0);
                } else {
                    x.clear();
                    x.extend(out[k - 1][t * ni..(t + 1) * ni].iter().map(|&s| s as i64));
                }
                cur.clear();
                cur.resize(n, 0i64);
                l.synapses(&x, &mut cur);
                let (u, v, delay) = &mut state[k];
                let s = &mut out[k][t * n..(t + 1) * n];
                for i in 0..n {
                    let a = std::mem::replace(&mut delay[i], cur[i]);
                    if a == 0 && u[i] == 0 && v[i] == 0 {
                        continue; // at rest, and stays there
                    }
                    let a = lava::weight_exp_shift(a, l.params.weight_exp);
                    s[i] = lava::lif_step(&mut u[i], &mut v[i], a, &l.params) as u8;
                }
            }
        }
        out
    }

    /// Readout spike counts over the steps.
    pub fn counts(&self, input: &[f32]) -> Vec<i64> {
        let s = self.spikes(input);
        let last = &s[s.len() - 1];
        let n = self.layers[self.layers.len() - 1].stage.output.len();
        let mut c = vec![0i64; n];
        for t in 0..self.steps {
            for (a, &b) in c.iter_mut().zip(&last[t * n..(t + 1) * n]) {
                *a += b as i64;
            }
        }
        c
    }

    /// Mean pixel error of the integer network over `samples` (0 for none), decoded as the
    /// engine's reports decode (first maximum of each population).
    pub fn mean_error_px(&self, samples: &[Sample]) -> f64 {
        mean_error_of(samples, |s| {
            self.counts(&s.input).iter().map(|&v| v as f32).collect()
        })
    }

    /// Writes the mantissas (as the `.npz` holds them) and each layer's
    /// `quant = { weight_bits, signed, weight_exp }` into `net`, the network the trainer
    /// was built from.
    pub fn store(&self, net: &mut Network) {
        for l in &self.layers {
            let layer = &mut net.layers[l.stage.layer];
            layer.weight = Some(Tensor {
                shape: l.stage.shape.clone(),
                data: l.weight.iter().map(|&v| v as f32).collect(),
            });
            layer.drawn = false;
            layer.quant = Some(Quant {
                weight_bits: l.stage.bits,
                signed: true,
                weight_exp: l.params.weight_exp,
            });
        }
    }
}

impl IntLayer {
    /// `cur += W x` in integers (x: 0 / 1 spikes).
    fn synapses(&self, x: &[i64], cur: &mut [i64]) {
        match self.stage.kind {
            Kind::Linear => {
                let n = cur.len();
                for (j, &xj) in x.iter().enumerate() {
                    if xj != 0 {
                        for (a, &b) in cur.iter_mut().zip(&self.wt[j * n..(j + 1) * n]) {
                            *a += xj * b as i64;
                        }
                    }
                }
            }
            Kind::Conv(g) => {
                let (i, o, k, s, p) = (g.i, g.o, g.k, g.s, g.p);
                for c in 0..i.c {
                    for iy in 0..i.h {
                        for ix in 0..i.w {
                            let xv = x[(c * i.h + iy) * i.w + ix];
                            if xv == 0 {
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
                                        cur[(f * o.h + oy) * o.w + ox] += xv
                                            * self.weight[((f * i.c + c) * k[0] + ky) * k[1] + kx]
                                                as i64;
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ball() -> (LoihiTrainer, Vec<Sample>) {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let net = crate::model::load(&root.join("models/ball-loihi2-trained.toml")).unwrap();
        // Ball-like blobs with scattered noise pixels, some near the border.
        let mut x = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move |n: usize| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x % n as u64) as usize
        };
        let samples = (0..6)
            .map(|i| {
                let (cx, cy) = (4 + next(56), 4 + next(56));
                let mut input = vec![0f32; 64 * 64];
                for _ in 0..60 + 20 * i {
                    let (x, y) = (cx + next(9) - 4, cy + next(9) - 4);
                    input[y.min(63) * 64 + x.min(63)] = 1.0;
                }
                for _ in 0..10 {
                    input[next(4096)] = 1.0;
                }
                Sample {
                    input,
                    target: [cx as f32, cy as f32],
                }
            })
            .collect();
        (LoihiTrainer::new(&net, 20).unwrap(), samples)
    }

    #[test]
    fn the_trainers_fixed_point_pass_spikes_as_the_integer_network() {
        let (t, samples) = ball();
        let w = t.forward_weights();
        let int = t.quantise().unwrap();
        let mut run = Run::default();
        let mut spikes = 0;
        for s in &samples {
            t.forward(&w, &s.input, &mut run);
            let want = int.spikes(&s.input);
            for (k, want) in want.iter().enumerate() {
                let got: Vec<u8> = run.s[k].iter().map(|&v| v as u8).collect();
                assert_eq!(&got, want, "layer {k}");
                spikes += got.iter().map(|&v| v as usize).sum::<usize>();
                // Every neuron that fires or holds a voltage is one the input reaches.
                let n = t.stages[k].output.len();
                let mut reached = vec![false; n];
                for &i in &run.reach[k] {
                    reached[i as usize] = true;
                }
                for (i, (&v, &sp)) in run.v[k].iter().zip(&run.s[k]).enumerate() {
                    assert!(reached[i % n] || (v == 0.0 && sp == 0.0), "layer {k}");
                }
            }
        }
        assert!(spikes > 500, "{spikes} spikes");
    }

    #[test]
    fn skipping_unreached_neurons_changes_no_bit_of_the_gradient() {
        let (mut t, samples) = ball();
        let cfg = TrainConfig::default();
        for s in &samples {
            let (loss, g) = t.gradient(s, &cfg);
            t.full_reach = true;
            let (loss_full, g_full) = t.gradient(s, &cfg);
            t.full_reach = false;
            assert_eq!(loss.to_bits(), loss_full.to_bits());
            for st in &t.stages {
                let seg = &g[st.w.0..st.w.0 + st.w.1];
                assert!(seg.iter().any(|v| *v != 0.0), "no gradient in {}", st.name);
            }
            for (i, (a, b)) in g.iter().zip(&g_full).enumerate() {
                assert_eq!(a.to_bits(), b.to_bits(), "parameter {i}: {a} vs {b}");
            }
        }
        let mut run = Run::default();
        t.forward(&t.forward_weights(), &samples[0].input, &mut run);
        let reached: usize = run.reach.iter().map(Vec::len).sum();
        let all: usize = t.stages.iter().map(|st| st.output.len()).sum();
        assert!(
            reached < all,
            "every neuron reached: the test checks nothing"
        );
    }

    #[test]
    fn transpose_twice_is_the_identity() {
        let m: Vec<i32> = (0..6).collect();
        let t = transpose(&m, 2, 3);
        assert_eq!(t, vec![0, 3, 1, 4, 2, 5]);
        assert_eq!(transpose(&t, 3, 2), m);
    }
}
