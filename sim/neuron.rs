//! Each chip's arithmetic, and the network as the chip computes it.
//!
//! [`HwNet::build`] folds a [`Network`] into hardware layers (one weight layer plus the
//! pooling and flatten layers after it, as one core or NP group runs them) and quantises
//! each the way its chip family does: sinabs `discretize.py` for DynapCNN ([`dynapcnn`]),
//! Lava's Dense encoding and bit-accurate LIF for Loihi ([`loihi`]), integer layers and the
//! activation formula for Akida 1.0 ([`akida`]). The event engine and the dense reference
//! both start from the same [`HwNet`], so they can only differ in how they compute.
//!
//! This module knows nothing of timing.

use crate::chip::{ChipSpec, Family};
use crate::map::InputSource;
use crate::model::{Network, Neuron, Op, Padding, PoolKind, Shape};

pub mod akida;
pub mod dynapcnn;
pub mod loihi;

/// A network cannot be computed the way its chip would. Fatal for the run.
#[derive(Debug, thiserror::Error)]
pub enum NeuronError {
    /// The layer (or its neuron, weights or position in the graph) is outside what this
    /// chip family's arithmetic supports.
    #[error("layer `{layer}`: {reason}")]
    Unsupported {
        /// Model layer name.
        layer: String,
        /// What is not supported.
        reason: String,
    },
}

fn unsupported(layer: &str, reason: impl Into<String>) -> NeuronError {
    NeuronError::Unsupported {
        layer: layer.to_string(),
        reason: reason.into(),
    }
}

/// Which chip family's arithmetic a network is computed with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arith {
    /// DynapCNN / Speck: 8-bit weights, 16-bit IF state, sum pooling on spikes.
    Dynapcnn,
    /// Akida 1.0: integer potentials, max pooling on potentials, quantised activations.
    Akida,
    /// Loihi: Dense with one step of delay, 24-bit fixed-point LIF.
    Loihi,
}

/// How a hardware layer's synapses connect its input map to its neurons.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Synapses {
    /// Shared-kernel convolution.
    Conv {
        /// Kernel `[kh, kw]`.
        kernel: [usize; 2],
        /// Stride `[sh, sw]`.
        stride: [usize; 2],
        /// Zero padding before `[top, left]` (after is implied by the output size).
        pad: [usize; 2],
        /// True convolution (kernel flipped in both axes), as Akida's CNPs compute.
        flip: bool,
    },
    /// Fully connected over the flattened input map.
    Linear {
        /// Akida's Fortran-order flattening `x + X * (y + Y * c)` instead of PyTorch's C order.
        fortran: bool,
    },
}

/// Pooling on a hardware layer's output path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HwPool {
    /// Window `[kh, kw]`.
    pub kernel: [usize; 2],
    /// Stride `[sh, sw]`.
    pub stride: [usize; 2],
    /// Padding before `[top, left]`.
    pub pad: [usize; 2],
    /// Max of potentials (Akida) rather than sum of spike counts (DynapCNN); Akida's
    /// global average pooling is `max: false` over the whole map: the SUM of the
    /// potentials, which the akida 2.19.3 engine computes (probed: a 4x6 map's pooled
    /// potential equals the sum of its 24 potentials, the division folded into the
    /// activation's step by the vendor's converter).
    pub max: bool,
}

impl HwPool {
    /// Windows along one axis that contain input position `i`: `lo..hi`.
    #[inline]
    pub fn windows(&self, axis: usize, i: usize, out: usize) -> std::ops::Range<usize> {
        let (k, s, p) = (self.kernel[axis], self.stride[axis], self.pad[axis]);
        let ip = i + p;
        let lo = (ip + 1).saturating_sub(k).div_ceil(s);
        let hi = (ip / s + 1).min(out);
        lo.min(hi)..hi
    }
}

/// The neuron of a hardware layer, with integer parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HwNeuron {
    /// DynapCNN integrate-and-fire.
    If(dynapcnn::IfParams),
    /// Loihi bit-accurate LIF.
    Lif(loihi::LifParams),
    /// Akida activation.
    Akida(akida::Activation),
    /// No neuron: potentials pass on unchanged (Akida's last layer).
    None,
}

/// One hardware layer: what one core (or NP group) computes.
#[derive(Debug, Clone)]
pub struct HwLayer {
    /// Name of the weight layer.
    pub name: String,
    /// Model layer indices folded into it, the weight layer first.
    pub layers: Vec<usize>,
    /// Hardware layers it reads (summed); empty = the network input.
    pub inputs: Vec<usize>,
    /// Hardware layers that read it.
    pub outputs: Vec<usize>,
    /// The map it reads, before any flattening (events address it in C order).
    pub in_shape: Shape,
    /// Its neurons (before pooling).
    pub out_shape: Shape,
    /// What its consumers read (after pooling, before flattening).
    pub post_shape: Shape,
    /// Connectivity.
    pub synapses: Synapses,
    /// Output-path pooling.
    pub pool: Option<HwPool>,
    /// Integer weights in PyTorch layout (conv `[f, c, kh, kw]`, linear `[out, in]`).
    pub weight: Vec<i32>,
    /// Integer bias per output channel (zeros when the layer has none).
    pub bias: Vec<i32>,
    /// Convolution groups (1 = dense over channels; `in_shape.c` = depthwise). Weights stay
    /// in PyTorch's grouped layout `[f, c / groups, kh, kw]`.
    pub groups: usize,
    /// Akida: one activation per output channel, where `act_step` / `threshold` are given
    /// per channel (empty: [`Self::neuron`]'s applies to every channel).
    pub acts: Vec<akida::Activation>,
    /// Loihi: the effective bias `bias_mant << bias_exp` of each neuron (C order over
    /// [`Self::out_shape`]) where `bias_mant` is given per channel or neuron and varies
    /// (empty: [`Self::neuron`]'s bias applies to every neuron).
    pub lif_bias: Vec<i64>,
    /// Neuron.
    pub neuron: HwNeuron,
    /// DynapCNN quantisation scale (1 elsewhere).
    pub scale: f32,
}

impl HwLayer {
    /// Weight column (linear) that input position `idx` (C order over `in_shape`) feeds.
    #[inline]
    pub fn column_of(&self, idx: usize) -> usize {
        match self.synapses {
            Synapses::Linear { fortran: true } => {
                let s = self.in_shape;
                let hw = s.h * s.w;
                let (c, y, x) = (idx / hw, (idx % hw) / s.w, idx % s.w);
                akida::fortran_index(c, y, x, s.h, s.w)
            }
            _ => idx,
        }
    }

    /// Number of neurons.
    pub fn neurons(&self) -> usize {
        self.out_shape.len()
    }

    /// Weight of output channel `o` from input channel `c` at kernel tap `(ky, kx)` (as
    /// stored, before any flip), zero where the groups do not connect them.
    #[inline]
    pub fn conv_weight(&self, o: usize, c: usize, ky: usize, kx: usize) -> i32 {
        let (kh, kw) = match self.synapses {
            Synapses::Conv { kernel, .. } => (kernel[0], kernel[1]),
            Synapses::Linear { .. } => return 0,
        };
        let cpg = self.in_shape.c / self.groups;
        let fpg = self.out_shape.c / self.groups;
        if c / cpg != o / fpg {
            return 0;
        }
        self.weight[((o * cpg + c % cpg) * kh + ky) * kw + kx]
    }

    /// Output channels `lo..hi` that input channel `c` feeds (all of them unless grouped).
    #[inline]
    pub fn group_channels(&self, c: usize) -> (usize, usize) {
        let cpg = self.in_shape.c / self.groups;
        let fpg = self.out_shape.c / self.groups;
        let g = c / cpg;
        (g * fpg, (g + 1) * fpg)
    }

    /// Akida: the activation of output channel `o` (`None`: the potential passes as it is),
    /// what [`Self::activate`] applies, for a caller that applies it to a whole channel.
    #[inline]
    pub fn activation(&self, o: usize) -> Option<&akida::Activation> {
        match &self.neuron {
            HwNeuron::Akida(a) => Some(self.acts.get(o).unwrap_or(a)),
            _ => None,
        }
    }

    /// Akida: the activation of output channel `o`, `x` its (pooled) potential.
    #[inline]
    pub fn activate(&self, o: usize, x: i64) -> i64 {
        match self.neuron {
            HwNeuron::Akida(a) => match self.acts.get(o) {
                Some(c) => c.apply(x),
                None => a.apply(x),
            },
            _ => x,
        }
    }
}

/// A network as its chip computes it: hardware layers in data-flow order.
#[derive(Debug, Clone)]
pub struct HwNet {
    /// Model name.
    pub name: String,
    /// Arithmetic family.
    pub arith: Arith,
    /// Network input shape (what frames hold, before any DVS-layer pooling).
    pub input: Shape,
    /// DynapCNN with the DVS as input: the DVS layer's pooling of the input events.
    pub dvs_pool: Option<DvsPool>,
    /// Hardware layers in topological order.
    pub layers: Vec<HwLayer>,
    /// Hardware layers nobody reads: the outputs.
    pub outputs: Vec<usize>,
    /// Akida: the largest input value (`2^input bits - 1`); larger pixels are clipped.
    pub input_max: u32,
}

/// A lone sum / average pooling that reads the network input: on DynapCNN with the DVS as
/// input it runs on the DVS layer, in front of the first core (see [`DvsPool`]).
fn is_input_pool(net: &Network, g: &crate::map::Group) -> bool {
    g.inputs.is_empty()
        && g.layers.len() == 1
        && matches!(&net.layers[g.layers[0]].op, Op::Pool(p) if p.kind != PoolKind::Max)
}

/// Groups model layers into hardware layers (the mapper's grouping, [`crate::map::groups`]:
/// each weight layer plus the flatten / pool layers folded onto its output path), and
/// refuses what the engine cannot compute. Returns model indices, weight layer first. A
/// pooling of the network input is no hardware layer (it is the DVS layer's, see
/// [`DvsPool`]); [`HwNet::build_for`] decides whether the network may have one.
pub fn hardware_groups(net: &Network) -> Result<Vec<Vec<usize>>, NeuronError> {
    let mut groups = crate::map::groups(net);
    groups.retain(|g| !is_input_pool(net, g));
    for g in &groups {
        let first = &net.layers[g.layers[0]];
        if !first.has_weights() {
            return Err(unsupported(
                &first.name,
                "does not follow a convolution or linear layer on its own path (one that feeds nothing else)",
            ));
        }
        for &m in &g.layers[1..] {
            let l = &net.layers[m];
            if !matches!(l.op, Op::Flatten | Op::Pool(_) | Op::GlobalAvgPool) {
                return Err(unsupported(
                    &l.name,
                    format!("`{}` layers are not supported by the engine", l.kind()),
                ));
            }
        }
    }
    Ok(groups.into_iter().map(|g| g.layers).collect())
}

/// The DVS layer's sum pooling (DynapCNN / Speck with the DVS as input): the model's one
/// sum / average pooling in front of the first weight layer. The DVS layer turns an event
/// at `(x, y, p)` into one at `(x / kx, y / ky, p)` and drops those past the pooled map
/// (samna `DVSLayerConfig.pooling`, then the `cut` sinabs 3.1.3 sets to the pooled size:
/// `DVSLayer.get_config_dict`), so every event passes and counts add, as sinabs's
/// `SumPool2d` in `DVSLayer.forward` computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DvsPool {
    /// Window `[ky, kx]` (= stride).
    pub kernel: [usize; 2],
    /// The pooled map the first cores read.
    pub out: Shape,
}

impl DvsPool {
    /// Pools frame counts `data` (C order over `input`) onto [`Self::out`].
    pub fn apply(&self, input: Shape, data: &[u32]) -> Vec<u32> {
        let out = self.out;
        let [ky, kx] = self.kernel;
        let mut pooled = vec![0u32; out.len()];
        for c in 0..input.c.min(out.c) {
            for y in 0..(out.h * ky).min(input.h) {
                let row = &data[(c * input.h + y) * input.w..][..input.w];
                let dst = &mut pooled[(c * out.h + y / ky) * out.w..][..out.w];
                for (x, &v) in row.iter().enumerate().take(out.w * kx) {
                    dst[x / kx] = dst[x / kx].saturating_add(v);
                }
            }
        }
        pooled
    }
}

impl HwNet {
    /// Folds and quantises `net` for `chip`'s family, fed from the host.
    pub fn build(chip: &ChipSpec, net: &Network) -> Result<HwNet, NeuronError> {
        Self::build_for(chip, net, InputSource::Host)
    }

    /// Folds and quantises `net` for `chip`'s family, fed from `source`: with the DVS, a
    /// DynapCNN network may start with a sum / average pooling, which the DVS layer runs.
    pub fn build_for(
        chip: &ChipSpec,
        net: &Network,
        source: InputSource,
    ) -> Result<HwNet, NeuronError> {
        let arith = match chip.family {
            Family::Dynapcnn(_) => Arith::Dynapcnn,
            Family::Akida(_) => Arith::Akida,
            Family::Loihi(_) => Arith::Loihi,
        };
        let dvs_pool = dvs_pool(net, arith, source)?;
        let pool_layer = dvs_pool.map(|(l, _, _)| l);
        let groups = hardware_groups(net)?;
        let mut hw_of = vec![usize::MAX; net.layers.len()];
        for (g, members) in groups.iter().enumerate() {
            for &m in members {
                hw_of[m] = g;
            }
        }
        let mut layers: Vec<HwLayer> = Vec::with_capacity(groups.len());
        for members in &groups {
            let wl = &net.layers[members[0]];
            let name = wl.name.clone();
            // The DVS layer's pooling is no hardware layer: its reader reads the input.
            let reads_dvs_pool = pool_layer.is_some_and(|p| wl.inputs.contains(&p));
            let sources: Vec<usize> = wl
                .inputs
                .iter()
                .copied()
                .filter(|&j| Some(j) != pool_layer)
                .collect();
            if reads_dvs_pool && !sources.is_empty() {
                return Err(unsupported(
                    &name,
                    "sums the DVS layer's pooled events with other layers' spikes",
                ));
            }
            let mut inputs: Vec<usize> = sources.iter().map(|&j| hw_of[j]).collect();
            inputs.dedup();
            for (&j, &g) in sources.iter().zip(&inputs) {
                if groups[g].last() != Some(&j) {
                    return Err(unsupported(
                        &name,
                        format!(
                            "reads `{}` from inside another hardware layer",
                            net.layers[j].name
                        ),
                    ));
                }
            }
            let in_shape = match (inputs.first(), dvs_pool) {
                (None, Some((_, p, _))) if reads_dvs_pool => p.out,
                (None, Some(_)) => {
                    return Err(unsupported(
                        &name,
                        "reads the DVS directly while another layer reads it pooled: the DVS layer has one pooling for all its destinations (sinabs 3.1.3: \"DVS layer has destinations with and without pooling\")",
                    ))
                }
                (None, None) => net.input,
                (Some(&g), _) => {
                    let s: Shape = layers[g].post_shape;
                    if inputs.iter().any(|&o| layers[o].post_shape != s) {
                        return Err(unsupported(&name, "summed inputs have different maps"));
                    }
                    s
                }
            };
            if in_shape.len() != wl.in_shape.len() {
                return Err(unsupported(&name, "input size does not match its sources"));
            }
            let out_shape = wl.out_shape;
            let mut groups_n = 1;
            let synapses = match &wl.op {
                Op::Conv2d(c) => {
                    if c.dilation != [1, 1] {
                        return Err(unsupported(&name, "dilated convolutions are not supported"));
                    }
                    if c.groups != 1 && arith == Arith::Dynapcnn {
                        return Err(unsupported(
                            &name,
                            "DynapCNN cores have no grouped convolution (constraint `groups`)",
                        ));
                    }
                    groups_n = c.groups;
                    if in_shape != wl.in_shape {
                        return Err(unsupported(
                            &name,
                            "a convolution cannot read a flat vector",
                        ));
                    }
                    let dims = [in_shape.h, in_shape.w];
                    let pad = [0, 1].map(|a| {
                        c.padding
                            .before_after(a, dims[a], c.kernel[a], c.stride[a])
                            .0
                    });
                    Synapses::Conv {
                        kernel: c.kernel,
                        stride: c.stride,
                        pad,
                        // Akida's HRC cross-correlates; CNPs (also a first layer fed by
                        // InputData) compute a true convolution.
                        flip: arith == Arith::Akida && !(inputs.is_empty() && net.hrc_input()),
                    }
                }
                _ => Synapses::Linear {
                    fortran: arith == Arith::Akida,
                },
            };
            let mut pool = None;
            let mut post_shape = out_shape;
            let mut neuron = &wl.neuron;
            // The per-neuron parameters go with the neuron (a NIR LIF node that is not fused
            // into its conv or linear layer is a member layer of its own).
            let mut neuron_channel = &wl.channel;
            for &m in &members[1..] {
                let l = &net.layers[m];
                if !matches!(l.neuron, Neuron::None) {
                    if !matches!(neuron, Neuron::None) {
                        return Err(unsupported(&l.name, "two neurons in one hardware layer"));
                    }
                    neuron = &l.neuron;
                    neuron_channel = &l.channel;
                }
                if matches!(l.op, Op::GlobalAvgPool) {
                    if pool.is_some() {
                        return Err(unsupported(&l.name, "two poolings in one hardware layer"));
                    }
                    if arith != Arith::Akida {
                        return Err(unsupported(
                            &l.name,
                            "global average pooling runs on Akida's CNPs only",
                        ));
                    }
                    let k = [l.in_shape.h, l.in_shape.w];
                    pool = Some(HwPool {
                        kernel: k,
                        stride: k,
                        pad: [0, 0],
                        max: false,
                    });
                    post_shape = l.out_shape;
                }
                if let Op::Pool(p) = &l.op {
                    // Consecutive sum / average poolings on a DynapCNN layer's output are one
                    // pooling of the product size (sinabs 3.1.3 `consolidate_dest_pooling`;
                    // floor(floor(n / a) / b) = floor(n / ab), and the windows tile).
                    if let (Some(prev), Arith::Dynapcnn, PoolKind::Sum | PoolKind::Avg) =
                        (pool.as_mut(), arith, p.kind)
                    {
                        let unpadded = matches!(p.padding, Padding::Explicit([0, 0]));
                        let prev: &mut HwPool = prev;
                        if p.stride == p.kernel
                            && prev.stride == prev.kernel
                            && unpadded
                            && prev.pad == [0, 0]
                        {
                            prev.kernel =
                                [prev.kernel[0] * p.kernel[0], prev.kernel[1] * p.kernel[1]];
                            prev.stride = prev.kernel;
                            post_shape = l.out_shape;
                            continue;
                        }
                    }
                    if pool.is_some() {
                        return Err(unsupported(&l.name, "two poolings in one hardware layer"));
                    }
                    let max = p.kind == PoolKind::Max;
                    let ok = match arith {
                        Arith::Dynapcnn => !max,
                        Arith::Akida => max,
                        Arith::Loihi => false,
                    };
                    if !ok {
                        return Err(unsupported(
                            &l.name,
                            format!("`{}` pooling is not this chip's", l.kind()),
                        ));
                    }
                    let dims = [l.in_shape.h, l.in_shape.w];
                    let pad = [0, 1].map(|a| {
                        p.padding
                            .before_after(a, dims[a], p.kernel[a], p.stride[a])
                            .0
                    });
                    pool = Some(HwPool {
                        kernel: p.kernel,
                        stride: p.stride,
                        pad,
                        max,
                    });
                    post_shape = l.out_shape;
                }
            }
            let f = out_shape.c;
            let wt = wl
                .weight
                .as_ref()
                .ok_or_else(|| unsupported(&name, "has no weights"))?;
            let fbias = wl.bias.as_deref();
            let mut scale = 1.0f32;
            let round_all = |v: &[f32]| -> Result<Vec<i32>, NeuronError> {
                // Chips hold at most 9-bit weights; 2^15 keeps int32 sums safe. Checked in
                // a pass of its own, then converted: a collect into a `Result` per weight
                // was most of an engine's set-up for a large dense layer (`run`, issue 15).
                // `round_even(x).abs() < 2^15` exactly when `|x| < 32767.5` (32767.5 rounds
                // to the even 32768; NaN fails both), and below 2^22 `round_even` is the
                // magic-number sum: both passes are branch-free and vectorise.
                let fits = |x: f32| x.abs() < 32767.5;
                if !v.iter().fold(true, |ok, &x| ok & fits(x)) {
                    if let Some(&x) = v.iter().find(|&&x| !fits(x)) {
                        return Err(unsupported(
                            &name,
                            format!("value {x} is not a chip integer"),
                        ));
                    }
                }
                Ok(v.iter()
                    .map(|&x| ((x + ROUND_MAGIC) - ROUND_MAGIC) as i32)
                    .collect())
            };
            let mut acts = Vec::new();
            let mut lif_bias: Vec<i64> = Vec::new();
            if (!wl.channel.is_empty() || !neuron_channel.is_empty()) && arith == Arith::Dynapcnn {
                return Err(unsupported(
                    &name,
                    "per-channel neuron parameters are Akida's and Loihi's",
                ));
            }
            let (weight, bias, hw_neuron) = match arith {
                Arith::Dynapcnn => {
                    let Neuron::If {
                        threshold,
                        reset,
                        min_v,
                        multi_spike,
                    } = *neuron
                    else {
                        return Err(unsupported(
                            &name,
                            format!("DynapCNN cores run IF neurons, not `{}`", neuron.kind()),
                        ));
                    };
                    // sinabs turns AvgPool into SumPool and scales the next layer's weights.
                    let mut factor = None;
                    for &g in &inputs {
                        // The product over every average pooling on the input's path
                        // (sinabs 3.1.3 multiplies the factors of consecutive poolings).
                        let k = groups[g][1..]
                            .iter()
                            .filter_map(|&m| match &net.layers[m].op {
                                Op::Pool(p) if p.kind == PoolKind::Avg => {
                                    Some(1.0 / (p.kernel[0] * p.kernel[1]) as f64)
                                }
                                _ => None,
                            })
                            .fold(1.0f64, |a, b| a * b) as f32;
                        if factor.is_some_and(|fa| fa != k) {
                            return Err(unsupported(&name, "summed inputs are pooled differently"));
                        }
                        factor = Some(k);
                    }
                    // sinabs `consolidate_dvs_pooling` adds the DVS pooling's factor (1 /
                    // (ky * kx) for AvgPool2d, 1 for SumPool2d) to the first layer's
                    // `rescale_factors`, as for a pooling between layers.
                    let factor = match dvs_pool {
                        Some((_, _, k)) if reads_dvs_pool => k,
                        _ => factor.unwrap_or(1.0),
                    };
                    let scaled: Vec<f32> = wt.data.iter().map(|&w| w * factor).collect();
                    let q =
                        dynapcnn::quantize(&scaled, fbias, threshold, min_v, reset, multi_spike)
                            .map_err(|r| unsupported(&name, r))?;
                    scale = q.scale;
                    let bias = if q.bias.is_empty() {
                        vec![0; f]
                    } else {
                        q.bias
                    };
                    (q.weight, bias, HwNeuron::If(q.params))
                }
                Arith::Loihi => {
                    let Neuron::Lif {
                        du,
                        dv,
                        vth,
                        bias_mant,
                        bias_exp,
                    } = *neuron
                    else {
                        return Err(unsupported(
                            &name,
                            format!(
                                "the engine runs Loihi layers as LIF, not `{}`",
                                neuron.kind()
                            ),
                        ));
                    };
                    if fbias.is_some_and(|b| b.iter().any(|&x| x != 0.0)) {
                        return Err(unsupported(
                            &name,
                            "Lava's Dense has no bias; use the LIF bias_mant",
                        ));
                    }
                    let bits = wl
                        .quant
                        .map(|q| q.weight_bits)
                        .unwrap_or(chip.quantization.weight_bits);
                    let exp = wl.quant.map(|q| q.weight_exp).unwrap_or(0);
                    // `bias_mant` per channel or per neuron: each neuron's `bias_mant <<
                    // bias_exp`, checked as Lava checks the layer's one bias.
                    if let Some(bs) = &neuron_channel.bias_mant {
                        let (c, np) = (out_shape.c, out_shape.h * out_shape.w);
                        let per_channel = bs.len() == c;
                        if !per_channel && bs.len() != out_shape.len() {
                            return Err(unsupported(
                                &name,
                                format!(
                                    "`bias_mant` has {} values; the layer has {c} output \
                                     channels and {} neurons",
                                    bs.len(),
                                    out_shape.len()
                                ),
                            ));
                        }
                        lif_bias = (0..out_shape.len())
                            .map(|i| {
                                let b = bs[if per_channel { i / np } else { i }];
                                loihi::LifParams::new(du, dv, vth, b, bias_exp, 0)
                                    .map(|p| p.bias)
                                    .map_err(|r| unsupported(&name, r))
                            })
                            .collect::<Result<_, _>>()?;
                        if lif_bias.iter().all(|&b| b == lif_bias[0]) {
                            // One value after all (the first, which the model's
                            // `bias_mant` holds): the layer's own bias below.
                            lif_bias.clear();
                        }
                    }
                    let mut w = if wl.drawn {
                        drawn_integers(&wt.data, wl.synapse_count() / f, bits, true)
                    } else {
                        round_all(&wt.data)?
                    };
                    // Dense clips and truncates by sign mode; Lava's fixed-point Conv uses
                    // its kernel as given (probed on Lava 0.10.0: an odd 8-bit weight that
                    // Dense would make even reaches the LIF unchanged).
                    if matches!(synapses, Synapses::Conv { .. }) {
                        loihi::check_conv_weights(&w, wl.synapse_count() / f)
                    } else {
                        loihi::encode_weights(&mut w, bits).map(|_| ())
                    }
                    .map_err(|r| unsupported(&name, r))?;
                    let p = loihi::LifParams::new(du, dv, vth, bias_mant, bias_exp, exp)
                        .map_err(|r| unsupported(&name, r))?;
                    (w, vec![0; f], HwNeuron::Lif(p))
                }
                Arith::Akida => {
                    if neuron_channel.bias_mant.is_some() {
                        return Err(unsupported(&name, "`bias_mant` is a Loihi parameter"));
                    }
                    let n = match *neuron {
                        Neuron::Akida {
                            act_bits,
                            act_step,
                            threshold,
                        } => HwNeuron::Akida(
                            akida::Activation::new(act_bits, act_step, threshold)
                                .map_err(|r| unsupported(&name, r))?,
                        ),
                        Neuron::None => HwNeuron::None,
                        _ => {
                            return Err(unsupported(
                                &name,
                                format!(
                                    "Akida layers use akida activations, not `{}`",
                                    neuron.kind()
                                ),
                            ))
                        }
                    };
                    if let HwNeuron::Akida(a) = n {
                        if wl.channel.act_step.is_some() || wl.channel.threshold.is_some() {
                            let step = |o: usize| {
                                wl.channel
                                    .act_step
                                    .as_ref()
                                    .map_or(act_param(neuron, 0), |v| v[o])
                            };
                            let thr = |o: usize| {
                                wl.channel
                                    .threshold
                                    .as_ref()
                                    .map_or(act_param(neuron, 1), |v| v[o])
                            };
                            acts = (0..f)
                                .map(|o| akida::Activation::new(a.act_bits, step(o), thr(o)))
                                .collect::<Result<_, _>>()
                                .map_err(|r| unsupported(&name, r))?;
                        }
                    }
                    let bias = match fbias {
                        Some(b) => round_all(b)?,
                        None => vec![0; f],
                    };
                    let weight = if wl.drawn {
                        let bits = wl.quant.map(|q| q.weight_bits).unwrap_or(
                            if inputs.is_empty() && net.hrc_input() {
                                8
                            } else {
                                4
                            },
                        );
                        drawn_integers(&wt.data, wl.synapse_count() / f, bits, true)
                    } else {
                        round_all(&wt.data)?
                    };
                    (weight, bias, n)
                }
            };
            if bias.len() != f {
                return Err(unsupported(
                    &name,
                    "bias length differs from the output channels",
                ));
            }
            layers.push(HwLayer {
                name,
                layers: members.clone(),
                inputs,
                outputs: Vec::new(),
                in_shape,
                out_shape,
                post_shape,
                synapses,
                pool,
                weight,
                bias,
                groups: groups_n,
                acts,
                lif_bias,
                neuron: hw_neuron,
                scale,
            });
        }
        for g in 0..layers.len() {
            for j in layers[g].inputs.clone() {
                layers[j].outputs.push(g);
            }
        }
        let outputs = (0..layers.len())
            .filter(|&g| layers[g].outputs.is_empty())
            .collect();
        Ok(HwNet {
            name: net.name.clone(),
            arith,
            input: net.input,
            dvs_pool: dvs_pool.map(|(_, p, _)| p),
            layers,
            outputs,
            input_max: (1u32 << net.input_spec.bits) - 1,
        })
    }
}

/// The network's pooling of its input, when the DVS layer runs it: `(model layer, the
/// pooling, the first layer's weight factor)`. Refuses such a pooling where no DVS layer
/// runs it (from the host, or on Akida / Loihi), as the mappers do, and one the DVS layer
/// cannot run.
fn dvs_pool(
    net: &Network,
    arith: Arith,
    source: InputSource,
) -> Result<Option<(usize, DvsPool, f32)>, NeuronError> {
    let groups = crate::map::groups(net);
    let mut found = None;
    for g in groups.iter().filter(|g| is_input_pool(net, g)) {
        let l = &net.layers[g.layers[0]];
        let Op::Pool(p) = &l.op else { continue };
        if arith != Arith::Dynapcnn || source != InputSource::Dvs {
            return Err(unsupported(
                &l.name,
                "pools the network input: only DynapCNN's DVS layer runs such a pooling (`--input-source dvs`, as sinabs does); from the host no core precedes it",
            ));
        }
        if found.is_some() {
            return Err(unsupported(
                &l.name,
                "a second pooling of the network input: the DVS layer has one pooling for all its destinations",
            ));
        }
        // The DVS layer tiles its pooling windows and pads nothing (samna's
        // `DVSLayerConfig` has a pooling per axis, an origin and a cut, no stride or
        // padding; sinabs `extract_pooling_from_module` refuses stride != size).
        let unpadded = matches!(p.padding, Padding::Explicit([0, 0]));
        if p.stride != p.kernel || !unpadded {
            return Err(unsupported(
                &l.name,
                format!(
                    "the DVS layer pools with stride = size and no padding, not size {:?}, stride {:?}, padding {:?}",
                    p.kernel, p.stride, p.padding
                ),
            ));
        }
        let factor = match p.kind {
            PoolKind::Avg => (1.0 / (p.kernel[0] * p.kernel[1]) as f64) as f32,
            _ => 1.0,
        };
        let pool = DvsPool {
            kernel: p.kernel,
            out: l.out_shape,
        };
        found = Some((g.layers[0], pool, factor));
    }
    Ok(found)
}

/// `act_step` (`which` = 0) or `threshold` (1) of an Akida neuron.
fn act_param(n: &Neuron, which: usize) -> f64 {
    match *n {
        Neuron::Akida {
            act_step,
            threshold,
            ..
        } => [act_step, threshold][which],
        _ => 0.0,
    }
}

/// `1.5 * 2^23`: `(x + ROUND_MAGIC) - ROUND_MAGIC` rounds `x` to the nearest integer, ties
/// to even, for `|x| < 2^22` (see [`round_even`]).
const ROUND_MAGIC: f32 = 12_582_912.0;

/// `x.round_ties_even()`, without a libm call for the magnitudes weights have: adding and
/// taking away 1.5 x 2^23 leaves `x` rounded to an integer, ties to even (IEEE
/// round-to-nearest-even, the only mode Rust runs in), exactly for `|x| < 2^22`. A
/// network's weights are rounded every time an engine is built (`run` builds one per
/// call), and `rintf` per weight was a tenth of a Loihi ball `run` of 10 frames.
/// `round_all` inlines the same sum for the values it accepts (all below 2^15); this
/// whole-range form is what its test checks the trick against.
#[cfg(test)]
fn round_even(x: f32) -> f32 {
    if x.abs() < 4_194_304.0 {
        (x + ROUND_MAGIC) - ROUND_MAGIC
    } else {
        x.round_ties_even()
    }
}

/// Seeded random weights on a chip with integer weights: the model draws them uniform in
/// +-1/sqrt(fan_in) (PyTorch's init), which rounds to 0 on Akida and Loihi, so a random
/// network there was silent. The rule: the same draws, stretched onto the whole integer
/// range of the layer's weight bits, `round(w * sqrt(fan_in) * (2^(bits-1) - 1))`
/// (symmetric, as Akida stores weights of 2 or more bits), or `{0, 1}` for 1 bit. Uniform
/// weights over the range give potentials of either sign with a spread of about
/// `wmax * sqrt(fan_in * E[x^2] / 3)`, so roughly half the neurons of every layer cross a
/// zero threshold and activity reaches the output.
fn drawn_integers(w: &[f32], fan_in: usize, bits: u32, signed: bool) -> Vec<i32> {
    let unit = (fan_in.max(1) as f64).sqrt();
    let wmax = if bits <= 1 || !signed {
        ((1i64 << bits.clamp(1, 16)) - 1) as f64
    } else {
        ((1i64 << (bits.min(16) - 1)) - 1) as f64
    };
    let unsigned = bits <= 1 || !signed;
    let mut out = vec![0i32; w.len()];
    // One plain loop per rule (the rule tested once, not per weight).
    if unsigned {
        for (o, &x) in out.iter_mut().zip(w) {
            let u = (x as f64 * unit).clamp(-1.0, 1.0);
            *o = round_away((u + 1.0) / 2.0 * wmax);
        }
    } else {
        for (o, &x) in out.iter_mut().zip(w) {
            let u = (x as f64 * unit).clamp(-1.0, 1.0);
            *o = round_away(u * wmax);
        }
    }
    out
}

/// `y.round() as i32` (ties away from zero) for `|y| < 2^31` or NaN (what
/// [`drawn_integers`] rounds: at most 65535 in magnitude), without the libm call that
/// `f64::round` is on the baseline x86-64 (a third of an AkidaNet engine's set-up went
/// there, callgrind): the truncation and the remainder `y - trunc(y)` are exact there.
#[inline]
fn round_away(y: f64) -> i32 {
    let t = y as i32;
    let d = y - f64::from(t);
    t + i32::from(d >= 0.5) - i32::from(d <= -0.5)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_away_is_f64_round() {
        let mut ys = vec![
            0.5,
            -0.5,
            1.5,
            -1.5,
            2.5,
            0.49999999999999994,
            -0.49999999999999994,
            0.0,
            -0.0,
            65535.5,
            -65535.5,
            -32767.5,
            2_147_483_646.5,
            -2_147_483_647.5,
            f64::NAN,
        ];
        ys.extend((0..40_000).map(|i| (i as f64 - 20_000.0) * 0.25 + 1e-7 * (i % 5) as f64));
        ys.extend((0..20_000).map(|i| (i as f64 - 10_000.0) * 6.5537 + 0.5));
        for y in ys {
            for z in [y, y.next_up(), y.next_down()] {
                assert_eq!(round_away(z), z.round() as i32, "{z}");
            }
        }
    }

    #[test]
    fn round_even_is_round_ties_even() {
        let mut xs = vec![
            0.5f32,
            1.5,
            2.5,
            -0.5,
            -1.5,
            -2.5,
            0.49999997,
            4_194_303.5,
            -4_194_303.5,
        ];
        xs.extend([
            4_194_304.5f32,
            1e9,
            f32::INFINITY,
            f32::NAN,
            -0.0,
            8_388_607.0,
        ]);
        xs.extend((0..20_000).map(|i| (i as f32 - 10_000.0) * 0.25 + 0.125 * (i % 3) as f32));
        for x in xs {
            let (a, b) = (round_even(x), x.round_ties_even());
            assert!(a == b || (a.is_nan() && b.is_nan()), "{x}: {a} vs {b}");
        }
    }

    /// `round_all`'s fast rule (`|x| < 32767.5`, then the magic-number sum) accepts exactly
    /// the values whose `round_ties_even` is below 2^15 in magnitude, and gives that value.
    #[test]
    fn chip_integer_rule_is_round_ties_even_below_2_15() {
        let mut xs: Vec<f32> = vec![f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.0, -0.0];
        for c in [32766.5f32, 32767.0, 32767.5, 32768.0, 32768.5] {
            let mut y = c;
            for _ in 0..4 {
                y = y.next_down();
            }
            for _ in 0..9 {
                xs.extend([y, -y]);
                y = y.next_up();
            }
        }
        xs.extend((0..70_000).map(|i| (i as f32 - 35_000.0) * 0.937 + 0.5));
        for x in xs {
            let old = x.round_ties_even().abs() < (1 << 15) as f32;
            assert_eq!(x.abs() < 32767.5, old, "{x}");
            if old {
                let fast = ((x + ROUND_MAGIC) - ROUND_MAGIC) as i32;
                assert_eq!(fast, x.round_ties_even() as i32, "{x}");
            }
        }
    }

    #[test]
    fn pool_windows() {
        let p = HwPool {
            kernel: [2, 2],
            stride: [2, 2],
            pad: [0, 0],
            max: false,
        };
        assert_eq!(p.windows(0, 5, 6), 2..3);
        // floor mode: a 13-long axis pools to 6; position 12 falls in no window.
        assert_eq!(p.windows(0, 12, 6), 6..6);
        let q = HwPool {
            kernel: [3, 3],
            stride: [1, 1],
            pad: [1, 1],
            max: true,
        };
        assert_eq!(q.windows(0, 0, 4), 0..2);
        assert_eq!(q.windows(0, 3, 4), 2..4);
    }
}
