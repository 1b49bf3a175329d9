//! Networks as data: the layer graph, shape inference, the native TOML format, NIR
//! import and weights.
//!
//! A [`Network`] is a list of [`Layer`]s in topological order; each layer names the
//! earlier layers it reads (`inputs`, empty = the network input). Several inputs are
//! summed (their shapes must agree); one layer may feed several. Shapes follow PyTorch
//! (C, H, W) and `out = floor((n + 2p - d(k-1) - 1) / s) + 1`. Weights are `f32` in
//! PyTorch layouts (conv `[out, in/groups, kh, kw]`, linear `[out, in]`); each chip
//! quantises them its own way in `neuron`.
//!
//! This module knows nothing of chips.

use std::fmt;
use std::path::{Path, PathBuf};

use serde::Serialize;

pub mod native;
pub mod nir;
pub mod weights;

pub use native::load_toml;
pub use nir::{load_nir, load_nir_dt, load_nir_resources};

/// Loads a model file, choosing the reader by extension: `.nir` (any case) is NIR
/// ([`load_nir`]), anything else the native TOML format ([`load_toml`]).
pub fn load(path: &Path) -> Result<Network, ModelError> {
    load_dt(path, None)
}

/// True when `path` names a NIR file (extension `.nir`, any case).
pub fn is_nir(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("nir"))
}

/// [`load`] with the NIR time step `dt` in seconds ([`load_nir_dt`]). A native model
/// states its Loihi decays per step (`du`, `dv`) and has no time constants to convert:
/// a `dt` for it is an error rather than an option that silently does nothing.
pub fn load_dt(path: &Path, dt: Option<f64>) -> Result<Network, ModelError> {
    if is_nir(path) {
        load_nir_dt(path, dt)
    } else if let Some(dt) = dt {
        Err(ModelError::Config(crate::config::ConfigError {
            file: path.to_path_buf(),
            line: None,
            key: String::new(),
            reason: format!(
                "--dt {dt} converts NIR time constants (seconds) into steps, but this is a \
                 native model: its LIF decays are already per step (du, dv); leave --dt out"
            ),
        }))
    } else {
        load_toml(path)
    }
}

/// [`load_dt`] for counting resources only (`neurochip map`): a NIR file's LIF nodes whose
/// time constants do not convert at `dt` (seconds without `--dt`) still load, with their
/// decays undetermined, and are named in the list ([`load_nir_resources`]); a native model
/// loads as [`load_dt`] loads it, with an empty list.
pub fn load_resources(path: &Path, dt: Option<f64>) -> Result<(Network, Vec<String>), ModelError> {
    if is_nir(path) {
        load_nir_resources(path, dt)
    } else {
        load_dt(path, dt).map(|n| (n, Vec::new()))
    }
}

/// A tensor shape in PyTorch order (channels, height, width). Flat vectors are `(n, 1, 1)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub struct Shape {
    /// Channels (or features of a flat vector).
    pub c: usize,
    /// Height.
    pub h: usize,
    /// Width.
    pub w: usize,
}

impl Shape {
    /// A (c, h, w) shape.
    pub const fn new(c: usize, h: usize, w: usize) -> Self {
        Shape { c, h, w }
    }
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.c * self.h * self.w
    }
    /// True when the shape holds no element.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// True for a flat vector `(n, 1, 1)`.
    pub fn is_flat(&self) -> bool {
        self.h == 1 && self.w == 1
    }
}

/// How a layer's output map is cut into spatial tiles for as many cores: blocks of
/// `channels` x `rows` x `cols` neurons (the last block along each axis may be smaller).
/// Tile `k` is block `(cb, rb, xb)` with `k = (cb * row_blocks + rb) * col_blocks + xb`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub struct Tiling {
    /// Channels per tile.
    pub channels: usize,
    /// Output rows per tile.
    pub rows: usize,
    /// Output columns per tile.
    pub cols: usize,
}

/// One tile of a [`Tiling`]: channels `c0..c1`, rows `y0..y1`, columns `x0..x1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileBox {
    /// First channel.
    pub c0: usize,
    /// One past the last channel.
    pub c1: usize,
    /// First row.
    pub y0: usize,
    /// One past the last row.
    pub y1: usize,
    /// First column.
    pub x0: usize,
    /// One past the last column.
    pub x1: usize,
}

impl TileBox {
    /// Neurons in the tile.
    pub fn len(&self) -> usize {
        (self.c1 - self.c0) * (self.y1 - self.y0) * (self.x1 - self.x0)
    }
    /// True when the tile holds no neuron.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Whether C-order neuron `(c, y, x)` lies in the tile.
    pub fn contains(&self, c: usize, y: usize, x: usize) -> bool {
        (self.c0..self.c1).contains(&c)
            && (self.y0..self.y1).contains(&y)
            && (self.x0..self.x1).contains(&x)
    }
}

impl Tiling {
    /// Blocks along (channels, rows, columns) of `shape`.
    pub fn blocks(&self, shape: Shape) -> [usize; 3] {
        [
            shape.c.div_ceil(self.channels.max(1)),
            shape.h.div_ceil(self.rows.max(1)),
            shape.w.div_ceil(self.cols.max(1)),
        ]
    }
    /// Number of tiles over `shape`.
    pub fn count(&self, shape: Shape) -> usize {
        self.blocks(shape).iter().product()
    }
    /// Tile `k` over `shape` (see [`Tiling`] for the order).
    pub fn tile(&self, shape: Shape, k: usize) -> TileBox {
        let [_, nr, nx] = self.blocks(shape);
        let (cb, rb, xb) = (k / (nr * nx), (k / nx) % nr, k % nx);
        let (c, r, x) = (self.channels.max(1), self.rows.max(1), self.cols.max(1));
        TileBox {
            c0: cb * c,
            c1: ((cb + 1) * c).min(shape.c),
            y0: rb * r,
            y1: ((rb + 1) * r).min(shape.h),
            x0: xb * x,
            x1: ((xb + 1) * x).min(shape.w),
        }
    }
    /// Index of the tile holding neuron `(c, y, x)` of `shape`.
    pub fn tile_of(&self, shape: Shape, c: usize, y: usize, x: usize) -> usize {
        let [_, nr, nx] = self.blocks(shape);
        let (cb, rb, xb) = (
            c / self.channels.max(1),
            y / self.rows.max(1),
            x / self.cols.max(1),
        );
        (cb * nr + rb) * nx + xb
    }
}

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}x{}", self.c, self.h, self.w)
    }
}

/// How a convolution pads its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Padding {
    /// Zero padding of `[rows, cols]` on each side (PyTorch).
    Explicit([usize; 2]),
    /// TensorFlow SAME: output = ceil(n / s), extra padding after (pad_before = total / 2).
    Same,
}

impl Padding {
    /// Padding before and after along one axis for input `n`, kernel `k` (dilated), stride `s`.
    pub fn before_after(&self, axis: usize, n: usize, k: usize, s: usize) -> (usize, usize) {
        match *self {
            Padding::Explicit(p) => (p[axis], p[axis]),
            Padding::Same => {
                let out = n.div_ceil(s);
                let total = ((out - 1) * s + k).saturating_sub(n);
                (total / 2, total - total / 2)
            }
        }
    }
}

/// A 2-D convolution.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Conv2d {
    /// Output channels.
    pub out_channels: usize,
    /// Kernel `[kh, kw]`.
    pub kernel: [usize; 2],
    /// Stride `[sh, sw]`.
    pub stride: [usize; 2],
    /// Padding.
    pub padding: Padding,
    /// Dilation `[dh, dw]`.
    pub dilation: [usize; 2],
    /// Groups (1 = dense over channels).
    pub groups: usize,
    /// Whether the layer adds a bias.
    pub bias: bool,
}

/// A fully connected layer over the flattened input.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Linear {
    /// Output features.
    pub out_features: usize,
    /// Whether the layer adds a bias.
    pub bias: bool,
}

/// Kinds of pooling.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PoolKind {
    /// Sum of the window (DynapCNN's pooling).
    Sum,
    /// Mean of the window.
    Avg,
    /// Maximum of the window.
    Max,
}

/// A pooling window.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Pool {
    /// Sum, average or max.
    pub kind: PoolKind,
    /// Window `[kh, kw]`.
    pub kernel: [usize; 2],
    /// Stride `[sh, sw]`.
    pub stride: [usize; 2],
    /// Padding `[ph, pw]` (PyTorch; or SAME for Akida max pooling).
    pub padding: Padding,
}

/// What a layer computes from its input.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum Op {
    /// 2-D convolution.
    Conv2d(Conv2d),
    /// Fully connected.
    Linear(Linear),
    /// Reshape to a flat vector (PyTorch C-order).
    Flatten,
    /// Windowed pooling.
    Pool(Pool),
    /// Average over the whole map, per channel.
    GlobalAvgPool,
    /// Elementwise multiplication by a per-element (or per-channel) factor (NIR `Scale`).
    Scale {
        /// Factors, one per channel or one per element.
        factors: Vec<f32>,
    },
}

/// How a neuron resets after a spike.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Reset {
    /// v -= threshold per spike (keeps the surplus).
    Subtract,
    /// v = 0 after a spike.
    Zero,
}

/// The neuron model that follows a layer's synapses.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Neuron {
    /// No neuron: the layer passes its (pooled) values on unchanged.
    None,
    /// Non-leaky integrate-and-fire; `multi_spike` emits floor(v / threshold) spikes per step.
    If {
        /// Firing threshold (> 0).
        threshold: f64,
        /// Reset rule.
        reset: Reset,
        /// Lower bound of the membrane potential, if any.
        min_v: Option<f64>,
        /// Several spikes per step allowed (sinabs `IAFSqueeze` multi-spike).
        multi_spike: bool,
    },
    /// Loihi fixed-point current-based LIF (Lava `LIF` bit-accurate parameters).
    Lif {
        /// Current decay, 0..=4095 (u *= (4096 - du - 1) / 4096... see `neuron`).
        du: u32,
        /// Voltage decay, 0..=4096.
        dv: u32,
        /// Threshold mantissa (compared as vth << 6).
        vth: i64,
        /// Bias mantissa.
        bias_mant: i64,
        /// Bias exponent.
        bias_exp: u32,
    },
    /// Akida quantised ReLU activation.
    Akida {
        /// Output bits (1, 2 or 4).
        act_bits: u32,
        /// Activation step.
        act_step: f64,
        /// Threshold subtracted from the potential.
        threshold: f64,
    },
}

impl Neuron {
    /// Stable kind name used in files and reports.
    pub fn kind(&self) -> &'static str {
        match self {
            Neuron::None => "none",
            Neuron::If {
                multi_spike: false, ..
            } => "if",
            Neuron::If {
                multi_spike: true, ..
            } => "multi_spike_if",
            Neuron::Lif { .. } => "lif",
            Neuron::Akida { .. } => "akida",
        }
    }
}

/// Weight quantisation a layer was trained for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Quant {
    /// Bits per weight.
    pub weight_bits: u32,
    /// Signed weights (two's complement range) or unsigned.
    pub signed: bool,
    /// Loihi weight exponent (weights are scaled by 2^exp), 0 elsewhere.
    pub weight_exp: i32,
}

/// A dense `f32` tensor in row-major (C) order.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// Values, `shape.iter().product()` of them.
    pub data: Vec<f32>,
}

/// One node of the network graph.
#[derive(Debug, Clone)]
pub struct Layer {
    /// Unique name.
    pub name: String,
    /// What it computes.
    pub op: Op,
    /// The neuron that follows (only weight layers and pools carry one).
    pub neuron: Neuron,
    /// Trained quantisation, if declared.
    pub quant: Option<Quant>,
    /// Indices of the layers this one reads (summed); empty = the network input.
    pub inputs: Vec<usize>,
    /// Input shape (after summing the inputs).
    pub in_shape: Shape,
    /// Output shape.
    pub out_shape: Shape,
    /// Weights (conv `[out, in/groups, kh, kw]`, linear `[out, in]`).
    pub weight: Option<Tensor>,
    /// Bias, one per output channel.
    pub bias: Option<Vec<f32>>,
    /// Neuron parameters given per output channel (or per neuron), overriding the
    /// neuron's uniform ones.
    pub channel: ChannelParams,
    /// True when the weights (and bias) were drawn from the seeded RNG, not read from a
    /// file: each chip then draws them over its own integer range (see `neuron`).
    pub drawn: bool,
}

/// Neuron parameters that vary over a layer's output channels (Akida stores `act_step` and
/// `threshold` per output channel) or neurons (Loihi's `bias_mant`). Empty = uniform.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ChannelParams {
    /// Akida activation step per output channel.
    pub act_step: Option<Vec<f64>>,
    /// Akida threshold per output channel.
    pub threshold: Option<Vec<f64>>,
    /// Loihi bias mantissa per neuron (C order over the output map), or per channel.
    pub bias_mant: Option<Vec<i64>>,
}

impl ChannelParams {
    /// True when no parameter is given per channel.
    pub fn is_empty(&self) -> bool {
        self.act_step.is_none() && self.threshold.is_none() && self.bias_mant.is_none()
    }
}

impl Layer {
    /// Stable kind name (`conv2d`, `linear`, `flatten`, `sum_pool`, `avg_pool`, `max_pool`,
    /// `global_avg_pool`, `scale`).
    pub fn kind(&self) -> &'static str {
        match &self.op {
            Op::Conv2d(_) => "conv2d",
            Op::Linear(_) => "linear",
            Op::Flatten => "flatten",
            Op::Pool(p) => match p.kind {
                PoolKind::Sum => "sum_pool",
                PoolKind::Avg => "avg_pool",
                PoolKind::Max => "max_pool",
            },
            Op::GlobalAvgPool => "global_avg_pool",
            Op::Scale { .. } => "scale",
        }
    }

    /// True for layers that own synapses (conv and linear).
    pub fn has_weights(&self) -> bool {
        matches!(self.op, Op::Conv2d(_) | Op::Linear(_))
    }

    /// Number of synapses (weights), bias excluded.
    pub fn synapse_count(&self) -> usize {
        match &self.op {
            Op::Conv2d(c) => {
                c.out_channels * (self.in_shape.c / c.groups) * c.kernel[0] * c.kernel[1]
            }
            Op::Linear(l) => l.out_features * self.in_shape.len(),
            _ => 0,
        }
    }
}

/// How the network input enters an Akida chip (akida's two input layer types).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InputKind {
    /// Chosen by the first layer (today's rule): a first convolution is the HRC
    /// (InputConvolutional), anything else reads the data directly.
    #[default]
    Auto,
    /// akida `InputConvolutional`: the first convolution runs on the HRC over uint8 input.
    Convolutional,
    /// akida `InputData`: low-bit input of any channel count straight into CNPs / FNPs.
    Data,
}

/// The network input as data: its width in bits and how it enters the chip.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct InputSpec {
    /// Bits per input value (1..=8); values above `2^bits - 1` are clipped.
    pub bits: u32,
    /// Input layer type.
    pub kind: InputKind,
}

impl Default for InputSpec {
    fn default() -> Self {
        InputSpec {
            bits: 8,
            kind: InputKind::Auto,
        }
    }
}

/// A checked network: layers topologically ordered, shapes inferred, weights present.
#[derive(Debug, Clone)]
pub struct Network {
    /// Model name.
    pub name: String,
    /// File it came from.
    pub source: PathBuf,
    /// Input shape.
    pub input: Shape,
    /// Input bits and input layer type.
    pub input_spec: InputSpec,
    /// Layers in topological order.
    pub layers: Vec<Layer>,
    /// Seed used for random weights (recorded for reports).
    pub seed: Option<u64>,
    /// How the output layer is read (`[output] kind` in the native format).
    pub readout: Readout,
}

/// How a network's output layer is read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Readout {
    /// An x population then a y population (the ball detectors): `x`, `y` are the argmax
    /// of each half.
    #[default]
    Xy,
    /// A classifier: `class` is the argmax over every output neuron.
    Class,
}

impl Network {
    /// Indices of the layers that read layer `i`.
    pub fn consumers(&self, i: usize) -> Vec<usize> {
        (0..self.layers.len())
            .filter(|&j| self.layers[j].inputs.contains(&i))
            .collect()
    }

    /// Index of the layer called `name`.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.layers.iter().position(|l| l.name == name)
    }

    /// True when the first convolution runs on Akida's HRC (InputConvolutional) rather than
    /// the input feeding CNPs / FNPs directly (InputData).
    pub fn hrc_input(&self) -> bool {
        match self.input_spec.kind {
            InputKind::Convolutional => true,
            InputKind::Data => false,
            InputKind::Auto => self
                .layers
                .first()
                .is_some_and(|l| matches!(l.op, Op::Conv2d(_))),
        }
    }

    /// Layers nobody reads: the network's outputs.
    pub fn outputs(&self) -> Vec<usize> {
        (0..self.layers.len())
            .filter(|&i| self.consumers(i).is_empty())
            .collect()
    }
}

/// A network description could not be used. Fatal for the command.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The TOML file is malformed or has bad values.
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
    /// Shapes do not chain, or a layer's parameters are impossible.
    #[error("{file}: layer `{layer}`: {reason}")]
    Layer {
        /// Model file.
        file: PathBuf,
        /// Layer name.
        layer: String,
        /// What is wrong.
        reason: String,
    },
    /// A weight file is missing, malformed, mis-shaped or holds NaN / infinity.
    #[error("{file}: {reason}")]
    Weights {
        /// Weight file.
        file: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A NIR file could not be imported.
    #[error("{file}: {reason}")]
    Nir {
        /// NIR file.
        file: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// `groups` and `out_channels` of a depthwise convolution whose input channels are not yet
/// known (a `separable_conv2d` being read): [`infer_shapes`] sets both to the input channels.
pub const DEPTHWISE: usize = 0;

/// Largest extent accepted for any dimension; larger values are certainly typos and
/// would overflow the memory formulas.
pub const MAX_DIM: usize = 1 << 20;

fn out_len(n: usize, k: usize, s: usize, p: (usize, usize), d: usize) -> Option<usize> {
    let span = d.checked_mul(k.checked_sub(1)?)?.checked_add(1)?;
    let padded = n.checked_add(p.0)?.checked_add(p.1)?;
    if padded < span || s == 0 {
        return None;
    }
    Some((padded - span) / s + 1)
}

/// Output shape of `op` applied to `input`, or the reason it cannot apply.
pub fn infer_shape(op: &Op, input: Shape) -> Result<Shape, String> {
    let check = |what: &str, v: usize| -> Result<usize, String> {
        if v == 0 || v > MAX_DIM {
            Err(format!("{what} = {v} is outside 1..={MAX_DIM}"))
        } else {
            Ok(v)
        }
    };
    match op {
        Op::Conv2d(c) => {
            check("out_channels", c.out_channels)?;
            check("groups", c.groups)?;
            for a in 0..2 {
                check("kernel", c.kernel[a])?;
                check("stride", c.stride[a])?;
                check("dilation", c.dilation[a])?;
                if let Padding::Explicit(p) = c.padding {
                    if p[a] > MAX_DIM {
                        return Err(format!("padding {} is absurd", p[a]));
                    }
                }
            }
            if !input.c.is_multiple_of(c.groups) || !c.out_channels.is_multiple_of(c.groups) {
                return Err(format!(
                    "groups = {} must divide the input channels ({}) and the output channels ({})",
                    c.groups, input.c, c.out_channels
                ));
            }
            let mut out = [0; 2];
            let dims = [input.h, input.w];
            for a in 0..2 {
                let k = (c.kernel[a] - 1) * c.dilation[a] + 1;
                let p = c.padding.before_after(a, dims[a], k, c.stride[a]);
                out[a] = out_len(dims[a], c.kernel[a], c.stride[a], p, c.dilation[a]).ok_or_else(
                    || {
                        format!(
                            "kernel {}x{} (dilation {}) does not fit the {} input {input}",
                            c.kernel[0],
                            c.kernel[1],
                            c.dilation[a],
                            if a == 0 { "height of" } else { "width of" }
                        )
                    },
                )?;
            }
            Ok(Shape::new(c.out_channels, out[0], out[1]))
        }
        Op::Linear(l) => {
            check("out_features", l.out_features)?;
            Ok(Shape::new(l.out_features, 1, 1))
        }
        Op::Flatten => Ok(Shape::new(input.len(), 1, 1)),
        Op::Pool(p) => {
            let mut out = [0; 2];
            let dims = [input.h, input.w];
            for a in 0..2 {
                check("pool size", p.kernel[a])?;
                check("pool stride", p.stride[a])?;
                let pad = p.padding.before_after(a, dims[a], p.kernel[a], p.stride[a]);
                out[a] = out_len(dims[a], p.kernel[a], p.stride[a], pad, 1).ok_or_else(|| {
                    format!(
                        "pool {}x{} does not fit the input {input}",
                        p.kernel[0], p.kernel[1]
                    )
                })?;
            }
            Ok(Shape::new(input.c, out[0], out[1]))
        }
        Op::GlobalAvgPool => Ok(Shape::new(input.c, 1, 1)),
        Op::Scale { factors } => {
            if factors.len() != input.c && factors.len() != input.len() && factors.len() != 1 {
                return Err(format!(
                    "{} scale factors fit neither the {} channels nor the {} elements of {input}",
                    factors.len(),
                    input.c,
                    input.len()
                ));
            }
            Ok(input)
        }
    }
}

/// Fills `in_shape` / `out_shape` of every layer, checking that shapes chain. Layers must
/// already be in topological order (inputs refer to earlier layers only).
pub fn infer_shapes(
    file: &std::path::Path,
    input: Shape,
    layers: &mut [Layer],
) -> Result<(), ModelError> {
    let err = |layer: &str, reason: String| ModelError::Layer {
        file: file.to_path_buf(),
        layer: layer.to_string(),
        reason,
    };
    for i in 0..layers.len() {
        let in_shape = if layers[i].inputs.is_empty() {
            input
        } else {
            let first = layers[i].inputs[0];
            let s = layers[first].out_shape;
            for &j in &layers[i].inputs[1..] {
                if layers[j].out_shape != s {
                    return Err(err(
                        &layers[i].name,
                        format!(
                            "inputs `{}` ({}) and `{}` ({}) have different shapes and cannot be summed",
                            layers[first].name, s, layers[j].name, layers[j].out_shape
                        ),
                    ));
                }
            }
            s
        };
        if let Op::Conv2d(c) = &mut layers[i].op {
            if c.groups == DEPTHWISE {
                c.groups = in_shape.c;
                c.out_channels = in_shape.c;
            }
        }
        let out = infer_shape(&layers[i].op, in_shape)
            .map_err(|r| err(&layers[i].name, format!("input shape {in_shape}: {r}")))?;
        if out.len() > MAX_DIM * 64 {
            return Err(err(
                &layers[i].name,
                format!("output {out} is absurdly large"),
            ));
        }
        layers[i].in_shape = in_shape;
        layers[i].out_shape = out;
    }
    Ok(())
}
