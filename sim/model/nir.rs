//! NIR import: reads a graph written by the `nir` Python package (`nir.write`, NIR 1.0)
//! into a checked [`Network`].
//!
//! # The file
//!
//! A NIR file is HDF5. The root holds a `version` string (a dataset, or an attribute in
//! some writers) and a group `node` of type `NIRGraph` with
//!
//! * `node/nodes/<name>/`: one group per node, with a `type` string and one dataset per
//!   parameter (numbers, or a string for `padding = "same"`); an optional `metadata`
//!   subgroup is ignored;
//! * `node/edges`: an `(n, 2)` array of `(source, destination)` node names (also read:
//!   an `edges` group with `src` and `dst` string arrays).
//!
//! It is read with the pure-Rust `hdf5-pure` crate (gzip-compressed and contiguous
//! datasets alike).
//!
//! # Nodes
//!
//! | NIR node | becomes |
//! |---|---|
//! | `Input` (`shape`) | the network input: `[n]` is `(n, 1, 1)`, `[c, h, w]` is itself; a leading 1 (batch or time axis) of a rank-2 or rank-4+ shape is dropped |
//! | `Output` (`shape`) | nothing; its shape is checked against what feeds it ([`Network::outputs`] lists the layers nobody reads, so an `Output` tapping a layer that also feeds others is not among them) |
//! | `Conv2d` (`weight [out, in/groups, kh, kw]`, `bias`, `stride`, `padding` (numbers, `"same"` or `"valid"`), `dilation`, `groups`, `input_shape`) | [`Op::Conv2d`]; an all-zero bias means no bias |
//! | `Linear` (`weight [out, in]`) | [`Op::Linear`] without bias |
//! | `Affine` (`weight`, `bias`) | [`Op::Linear`]; an all-zero bias means no bias |
//! | `SumPool2d` / `AvgPool2d` (`kernel_size`, `stride`, `padding`) | [`Op::Pool`] |
//! | `Flatten` (`start_dim`, `end_dim`, `input_type`) | [`Op::Flatten`] (always to a flat vector, see below) |
//! | `Scale` (`scale`) | [`Op::Scale`] |
//! | `IF`, `LIF`, `CubaLIF` | the [`Neuron`] of the layer before, see below |
//!
//! Every other type (`Delay`, `Threshold`, `I`, `LI`, `CubaLI`, `Conv1d`, nested
//! `NIRGraph`, ...) is an error naming the node.
//!
//! # Order and branches
//!
//! Layers are listed in topological order of the edges. Ties are broken by the order in
//! which a breadth-first walk from the `Input` (following edges in file order) first
//! reaches a node, then by name, so the result does not depend on HDF5's name-ordered
//! listing of the nodes. A node with several inputs sums them; a node may feed several.
//! Edges naming a missing node, cycles (recurrent graphs), nodes not reachable from the
//! input and a node summing the network input with another branch are errors.
//!
//! # Neurons
//!
//! A neuron node is folded into the layer before it (conv, linear, affine or pool) when
//! that layer feeds only the neuron and has no neuron yet; the layer keeps its own name.
//! Otherwise it becomes a layer of its own: an identity [`Op::Scale`] (one factor of 1)
//! carrying the neuron, named after the neuron node. A parameter array holds one value or
//! one per neuron, and `v_reset` must be 0. What the target can hold per neuron is kept
//! per neuron; what it holds once per layer must come out the same for every neuron, else
//! an error names the node, the NIR fields that differ and why:
//!
//! * `IF`: one threshold per layer (DynapCNN / Speck), so `v_threshold / r` must be
//!   uniform (`v_threshold` and `r` may each vary if their ratio does not).
//! * `LIF` / `CubaLIF`: each neuron is converted on its own; `du`, `dv` and `vth` must come
//!   out equal (one per layer, as the native `lif` neuron has them), the bias from
//!   `v_leak` (and the gains) may differ and is kept as a per-neuron `bias_mant` with one
//!   `bias_exp`, the smallest that fits every neuron (see [`bias_exponent`]).
//!
//! * `IF` becomes [`Neuron::If`] with `threshold = v_threshold / r` (in units of the
//!   layer's weighted input, since `dv/dt = r I`), [`Reset::Subtract`], no lower bound,
//!   single spikes. NIR's IF formally resets to `v_reset`; sinabs, the main source of IF
//!   nodes for DynapCNN / Speck, writes its subtract-reset IAF as an IF with
//!   `v_reset = 0`, so neurochip reads it as reset by subtraction.
//! * `LIF` and `CubaLIF` become Loihi fixed-point [`Neuron::Lif`], see [`lava_lif`]; their
//!   time constants are seconds, turned into time steps with the time step given to
//!   [`load_nir_dt`] (or read in steps without one), see [`lif`] for each exporter's
//!   convention.
//!
//! # Shapes
//!
//! Shapes are inferred with [`infer_shapes`] (PyTorch rules, non-square kernels
//! included), then checked against NIR's own entries where the file has them: a
//! `Conv2d`'s `input_shape` and in-channels, `Linear` / `Affine` in-features, a
//! `Flatten`'s `input_type`, the size of neuron and `Scale` parameter arrays, and each
//! `Output`'s `shape`. NIR 1.0.8 computes a `Conv2d`'s output type with the kernel height
//! on both axes; neurochip does not use it.
//!
//! `Flatten` always flattens everything: the layer graph knows only `(c, h, w)` maps and
//! flat vectors, and a partial flatten followed by a `Linear` would not match the
//! weight's in-features anyway.
//!
//! # Errors
//!
//! Every problem is a [`ModelError::Nir`] naming the file and, where there is one, the
//! node. Truncated or corrupt files give an error, never a panic: array sizes are
//! bounded before reading, and the reader runs under `catch_unwind` as a last resort.

use std::collections::{BTreeMap, BinaryHeap, VecDeque};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use hdf5_pure::{DType, Dataset, Group, VlenStringReadOptions};

mod lif;

pub use lif::{bias_exponent, check_dt, in_steps, lava_fields, lava_lif, LavaFields, LifParams};

use super::{
    infer_shapes, weights::weight_shape, ChannelParams, Conv2d, Layer, Linear, ModelError, Network,
    Neuron, Op, Padding, Pool, PoolKind, Reset, Shape, Tensor, MAX_DIM,
};

/// Loihi weight-mantissa steps per unit of float weight: a float weight `w` is the
/// mantissa `round(w * 256)`. This is the fixed-point convention of NIR's
/// reference Lava importer (`paper/nir_to_lava.py`: weights `w * 256`, threshold
/// `int(v_thr * 131071) >> 9`, i.e. `v_thr * 256`). The `vth` and `bias_mant` that
/// [`lava_lif`] derives assume that the chip quantises the layer's weights with this scale.
pub const LAVA_WEIGHT_SCALE: f64 = 256.0;

/// Largest array (elements) read from a file; larger claims are corrupt headers.
const MAX_ELEMENTS: u64 = 1 << 26;

/// Largest number of nodes or edges accepted.
const MAX_NODES: usize = 1 << 16;

/// Major NIR versions this importer reads.
const MAX_MAJOR_VERSION: u64 = 1;

fn nerr(file: &Path, reason: impl Into<String>) -> ModelError {
    ModelError::Nir {
        file: file.to_path_buf(),
        reason: reason.into(),
    }
}

/// Loads a NIR file (HDF5, as written by `nir.write`) into a checked network: layers in
/// topological order, shapes inferred and checked, weights attached from the file.
///
/// Every failure, a truncated or corrupt file included, is a [`ModelError::Nir`] that
/// names the file (and the node, where one is at fault).
pub fn load_nir(path: &Path) -> Result<Network, ModelError> {
    load_nir_dt(path, None)
}

/// [`load_nir`] with the time step `dt` (seconds) that turns the file's LIF / CubaLIF time
/// constants into steps (`tau / dt`, see [`in_steps`]); `None` reads them in steps.
///
/// A `dt` that is not a positive number of seconds is an error naming the file.
pub fn load_nir_dt(path: &Path, dt: Option<f64>) -> Result<Network, ModelError> {
    if let Some(dt) = dt {
        check_dt(dt).map_err(|r| nerr(path, format!("--dt: {r}")))?;
    }
    let bytes = std::fs::read(path).map_err(|e| nerr(path, format!("cannot read file: {e}")))?;
    match catch_unwind(AssertUnwindSafe(|| import(path, bytes, dt))) {
        Ok(result) => result,
        Err(_) => Err(nerr(
            path,
            "the HDF5 reader failed on malformed data (is the file truncated or corrupt?)",
        )),
    }
}

/// [`load_nir_dt`] for counting resources only (`neurochip map`): where a LIF / CubaLIF
/// node's time constants cannot be converted into Loihi decays (seconds read without a
/// time step, or a decay that does not fit Loihi's 12 bits at the given one) the node is
/// still loaded, as a LIF whose decays, threshold and bias are undetermined, and named in
/// the returned list. The mapper's resources depend on the neuron model only (LIF or IF
/// state words), not on those values; the returned network must not be simulated when
/// the list is non-empty. Everything else (shapes, `v_reset`, time constants that are not
/// positive) is checked as [`load_nir_dt`] checks it.
pub fn load_nir_resources(
    path: &Path,
    dt: Option<f64>,
) -> Result<(Network, Vec<String>), ModelError> {
    if let Some(dt) = dt {
        check_dt(dt).map_err(|r| nerr(path, format!("--dt: {r}")))?;
    }
    let bytes = std::fs::read(path).map_err(|e| nerr(path, format!("cannot read file: {e}")))?;
    let mut undetermined = Vec::new();
    match catch_unwind(AssertUnwindSafe(|| {
        import_with(path, bytes, dt, Some(&mut undetermined))
    })) {
        Ok(result) => result.map(|net| (net, undetermined)),
        Err(_) => Err(nerr(
            path,
            "the HDF5 reader failed on malformed data (is the file truncated or corrupt?)",
        )),
    }
}

/// One dataset's contents.
#[derive(Debug, Clone, PartialEq)]
enum Data {
    Num(Vec<f64>),
    Str(Vec<String>),
}

/// A dataset: shape and values.
#[derive(Debug, Clone, PartialEq)]
struct Value {
    shape: Vec<usize>,
    data: Data,
}

/// A node as stored: its name, type and parameter datasets.
#[derive(Debug, Clone)]
struct RawNode {
    name: String,
    kind: String,
    fields: BTreeMap<String, Value>,
}

fn h5(e: hdf5_pure::Error) -> String {
    let text = e.to_string();
    if text.contains("EOF") {
        format!("{text} (the file looks truncated)")
    } else {
        text
    }
}

/// Reads one dataset, refusing absurd sizes before allocating: at most
/// [`MAX_ELEMENTS`], and no more bytes than deflate (at most about 1032:1) could have
/// packed into a file of `file_len` bytes.
fn read_value(ds: &Dataset, file_len: u64) -> Result<Value, String> {
    let shape = ds.shape().map_err(h5)?;
    // Bounding the product of the non-zero extents bounds every partial product too.
    let nonzero = shape
        .iter()
        .filter(|&&d| d > 0)
        .fold(1u64, |a, &d| a.saturating_mul(d));
    let n = if shape.contains(&0) { 0 } else { nonzero };
    if nonzero > MAX_ELEMENTS {
        return Err(format!(
            "dataset claims shape {shape:?}, more than {MAX_ELEMENTS} elements"
        ));
    }
    let dtype = ds.dtype().map_err(h5)?;
    let size: u64 = match dtype {
        DType::F64 | DType::I64 | DType::U64 => 8,
        DType::F32 | DType::I32 | DType::U32 => 4,
        DType::I16 | DType::U16 => 2,
        _ => 1,
    };
    let room = file_len.saturating_mul(1032).saturating_add(1 << 16);
    if n > MAX_ELEMENTS || n.saturating_mul(size) > room {
        return Err(format!(
            "dataset claims shape {shape:?} ({n} elements), more than the file can hold"
        ));
    }
    let shape: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
    let data = match dtype {
        DType::VariableLengthString => Data::Str(
            ds.read_vlen_strings(
                VlenStringReadOptions::new()
                    .with_max_elements(MAX_NODES * 4)
                    .with_max_payload_bytes(1 << 24),
            )
            .map_err(h5)?,
        ),
        DType::String => Data::Str(ds.read_string().map_err(h5)?),
        DType::F32
        | DType::F64
        | DType::I8
        | DType::I16
        | DType::I32
        | DType::I64
        | DType::U8
        | DType::U16
        | DType::U32
        | DType::U64 => Data::Num(ds.read_f64().map_err(h5)?),
        other => return Err(format!("unsupported datatype {other}")),
    };
    let len = match &data {
        Data::Num(v) => v.len(),
        Data::Str(v) => v.len(),
    };
    if len as u64 != n {
        return Err(format!(
            "dataset of shape {shape:?} holds {len} values instead of {n}"
        ));
    }
    Ok(Value { shape, data })
}

fn one_string(v: &Value) -> Option<&str> {
    match &v.data {
        Data::Str(s) if s.len() == 1 => Some(s[0].as_str()),
        _ => None,
    }
}

/// Reads one node group.
fn read_node(group: &Group, name: &str, len: u64) -> Result<RawNode, String> {
    let subgroups = group.groups().map_err(h5)?;
    let mut fields = BTreeMap::new();
    for d in group.datasets().map_err(h5)? {
        let ds = group.dataset(&d).map_err(h5)?;
        let v = read_value(&ds, len).map_err(|r| format!("field `{d}`: {r}"))?;
        if let Data::Num(x) = &v.data {
            if let Some(i) = x.iter().position(|v| !v.is_finite()) {
                return Err(format!(
                    "field `{d}` holds a non-finite value ({}) at flat index {i}",
                    x[i]
                ));
            }
        }
        fields.insert(d, v);
    }
    let kind = match fields.remove("type") {
        Some(v) => one_string(&v)
            .ok_or("field `type` is not a single string")?
            .to_string(),
        None if subgroups.iter().any(|g| g == "nodes") => "NIRGraph".to_string(),
        None => return Err("has no `type`".to_string()),
    };
    Ok(RawNode {
        name: name.to_string(),
        kind,
        fields,
    })
}

/// Reads the `(source, destination)` pairs of a graph group.
fn read_edges(graph: &Group, len: u64) -> Result<Vec<(String, String)>, String> {
    let datasets = graph.datasets().map_err(h5)?;
    if datasets.iter().any(|d| d == "edges") {
        let v = read_value(&graph.dataset("edges").map_err(h5)?, len)
            .map_err(|r| format!("`edges`: {r}"))?;
        let Data::Str(names) = v.data else {
            return Err("`edges` is not an array of node names".into());
        };
        let ok = match v.shape.as_slice() {
            [_, 2] => true,
            [n] => *n == 0,
            _ => false,
        };
        if !ok {
            return Err(format!(
                "`edges` has shape {:?}, expected (n, 2) source / destination names",
                v.shape
            ));
        }
        return Ok(names
            .chunks_exact(2)
            .map(|p| (p[0].clone(), p[1].clone()))
            .collect());
    }
    if graph.groups().map_err(h5)?.iter().any(|g| g == "edges") {
        let g = graph.group("edges").map_err(h5)?;
        let read = |k: &str| -> Result<Vec<String>, String> {
            let v = read_value(
                &g.dataset(k)
                    .map_err(|e| format!("`edges/{k}`: {}", h5(e)))?,
                len,
            )
            .map_err(|r| format!("`edges/{k}`: {r}"))?;
            match v.data {
                Data::Str(s) => Ok(s),
                Data::Num(_) => Err(format!("`edges/{k}` is not an array of node names")),
            }
        };
        let (src, dst) = (read("src")?, read("dst")?);
        if src.len() != dst.len() {
            return Err(format!(
                "`edges/src` has {} names but `edges/dst` has {}",
                src.len(),
                dst.len()
            ));
        }
        return Ok(src.into_iter().zip(dst).collect());
    }
    Err("the graph has no `edges`".into())
}

/// What a node becomes.
#[derive(Debug, Clone)]
enum Kind {
    Input(Shape),
    Output(Vec<usize>),
    Op {
        op: Op,
        weight: Option<Tensor>,
        bias: Option<Vec<f32>>,
        /// NIR's own input shape: `[h, w]` for a conv, full dims for a flatten.
        declared_in: Option<Vec<usize>>,
        /// Size of a `Scale` parameter array (`Some` for scales only).
        param_shape: Option<Vec<usize>>,
    },
    Neuron {
        neuron: Neuron,
        /// Parameters kept per neuron (Loihi `bias_mant`), in the order of the arrays.
        channel: ChannelParams,
        /// Shape of the parameter arrays.
        param_shape: Vec<usize>,
    },
}

impl RawNode {
    fn field(&self, f: &str) -> Result<&Value, String> {
        self.fields
            .get(f)
            .ok_or_else(|| format!("missing field `{f}`"))
    }

    fn num(&self, f: &str) -> Result<(&[usize], &[f64]), String> {
        let v = self.field(f)?;
        match &v.data {
            Data::Num(x) => Ok((&v.shape, x)),
            Data::Str(_) => Err(format!("field `{f}` is a string, expected numbers")),
        }
    }

    fn ints(&self, f: &str, lo: usize) -> Result<Vec<usize>, String> {
        let (_, x) = self.num(f)?;
        x.iter()
            .map(|&v| {
                if v.fract() != 0.0 || v < lo as f64 || v > MAX_DIM as f64 {
                    Err(format!(
                        "field `{f}` holds {v}, expected whole numbers in {lo}..={MAX_DIM}"
                    ))
                } else {
                    Ok(v as usize)
                }
            })
            .collect()
    }

    fn signed(&self, f: &str) -> Result<i64, String> {
        let (_, x) = self.num(f)?;
        match x {
            [v] if v.fract() == 0.0 && v.abs() <= 64.0 => Ok(*v as i64),
            _ => Err(format!("field `{f}` must be one small whole number")),
        }
    }

    /// One or two whole numbers, as `[rows, cols]`.
    fn pair(&self, f: &str, lo: usize) -> Result<[usize; 2], String> {
        match self.ints(f, lo)?.as_slice() {
            [a] => Ok([*a, *a]),
            [a, b] => Ok([*a, *b]),
            v => Err(format!(
                "field `{f}` has {} values, expected 1 or 2",
                v.len()
            )),
        }
    }

    fn tensor(&self, f: &str) -> Result<Tensor, String> {
        let (shape, x) = self.num(f)?;
        Ok(Tensor {
            shape: shape.to_vec(),
            data: x.iter().map(|&v| v as f32).collect(),
        })
    }

    /// A neuron node's parameter arrays, in the order of `spec` (`(field, default)`; a
    /// field without a default must be present). Each array holds one value or one per
    /// neuron; returns the number of neurons (1 when every array holds one value), the
    /// shape of the per-neuron arrays and the arrays.
    fn neuron_arrays(
        &self,
        spec: &[(&'static str, Option<f64>)],
    ) -> Result<(usize, Vec<usize>, Vec<Array>), String> {
        let mut arrays = Vec::with_capacity(spec.len());
        let (mut len, mut shape) = (1usize, Vec::new());
        for &(f, default) in spec {
            let values = match (self.fields.contains_key(f), default) {
                (false, Some(d)) => vec![d],
                _ => {
                    let (s, x) = self.num(f)?;
                    if x.is_empty() {
                        return Err(format!("field `{f}` is empty"));
                    }
                    if x.len() > 1 {
                        if len > 1 && x.len() != len {
                            return Err(format!(
                                "field `{f}` has {} values but `{}` has {len}: a neuron \
                                 parameter holds one value or one per neuron",
                                x.len(),
                                arrays
                                    .iter()
                                    .find(|a: &&Array| a.values.len() == len)
                                    .map_or("another field", |a| a.field)
                            ));
                        }
                        len = x.len();
                        shape = s.to_vec();
                    } else if shape.is_empty() {
                        shape = s.to_vec();
                    }
                    x.to_vec()
                }
            };
            arrays.push(Array { field: f, values });
        }
        Ok((len, shape, arrays))
    }

    /// Bias of length `n`, `None` when absent or all zero.
    fn bias(&self, n: usize) -> Result<Option<Vec<f32>>, String> {
        if !self.fields.contains_key("bias") {
            return Ok(None);
        }
        let (_, x) = self.num("bias")?;
        if x.iter().all(|&v| v == 0.0) {
            return Ok(None);
        }
        if x.len() != n {
            return Err(format!(
                "`bias` has {} values but the weight has {n} outputs",
                x.len()
            ));
        }
        Ok(Some(x.iter().map(|&v| v as f32).collect()))
    }
}

/// One neuron parameter of a node: one value, or one per neuron.
#[derive(Debug, Clone)]
struct Array {
    field: &'static str,
    values: Vec<f64>,
}

impl Array {
    /// The value for neuron `i`.
    fn at(&self, i: usize) -> f64 {
        if self.values.len() == 1 {
            self.values[0]
        } else {
            self.values[i]
        }
    }

    /// `(min, max)` where the values differ (beyond float noise), `None` where uniform.
    fn spread(&self) -> Option<(f64, f64)> {
        spread(&self.values)
    }
}

/// `(min, max)` of `x` where its values differ by more than a relative 1e-6 (float noise
/// of an exporter's arithmetic), `None` where they are one value.
fn spread(x: &[f64]) -> Option<(f64, f64)> {
    let first = *x.first()?;
    let (lo, hi) = x
        .iter()
        .fold((first, first), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    (hi - lo > 1e-6 * hi.abs().max(lo.abs()).max(1e-30)).then_some((lo, hi))
}

/// "field `a`" / "fields `a` and `b`" for the arrays among `feeds` whose values differ.
fn varying(arrays: &[Array], feeds: &[&str]) -> String {
    let names: Vec<String> = arrays
        .iter()
        .filter(|a| feeds.contains(&a.field) && a.spread().is_some())
        .map(|a| format!("`{}`", a.field))
        .collect();
    match names.as_slice() {
        [] => "the parameters".to_string(),
        [one] => format!("field {one}"),
        [rest @ .., last] => format!("fields {} and {last}", rest.join(", ")),
    }
}

/// Why a neuron field cannot vary over a layer, per target.
const IF_PER_LAYER: &str = "neurochip's IF layer has one threshold (the native `threshold` \
    is one number; DynapCNN / Speck hold one threshold per layer)";
const LIF_PER_LAYER: &str = "neurochip's Loihi LIF layer has one `du`, `dv` and `vth` (the \
    native fields are single numbers; Loihi shares decays and thresholds among the neurons \
    of a core through a few compartment and threshold profiles, 32 and 8 per core on Loihi \
    1, not one per neuron); only the bias (`v_leak`) is kept per neuron";

fn shape_from_dims(dims: &[usize]) -> Result<Shape, String> {
    let mut d = dims;
    // Leading 1s (a batch or time axis) of a rank-2 or rank-4+ shape carry nothing.
    while (d.len() == 2 || d.len() > 3) && d[0] == 1 {
        d = &d[1..];
    }
    match *d {
        [n] => Ok(Shape::new(n, 1, 1)),
        [c, h, w] => Ok(Shape::new(c, h, w)),
        _ => Err(format!("shape {dims:?} is neither [n] nor [c, h, w]")),
    }
}

/// Converts a parsed node into what it becomes.
fn parse_node(n: &RawNode, dt: Option<f64>) -> Result<Kind, String> {
    Ok(match n.kind.as_str() {
        "Input" => {
            let dims = n.ints("shape", 1)?;
            Kind::Input(shape_from_dims(&dims).map_err(|r| format!("`shape`: {r}"))?)
        }
        "Output" => Kind::Output(if n.fields.contains_key("shape") {
            n.ints("shape", 1)?
        } else {
            vec![]
        }),
        "Conv2d" => {
            let weight = n.tensor("weight")?;
            let &[out, _, kh, kw] = weight.shape.as_slice() else {
                return Err(format!(
                    "`weight` has shape {:?}, expected [out, in/groups, kh, kw]",
                    weight.shape
                ));
            };
            let padding = match n.field("padding")? {
                Value {
                    data: Data::Str(_), ..
                } => match one_string(n.field("padding")?) {
                    Some("same") => Padding::Same,
                    Some("valid") => Padding::Explicit([0, 0]),
                    other => {
                        return Err(format!(
                            "`padding` {other:?} is not a number, `same` or `valid`"
                        ))
                    }
                },
                _ => Padding::Explicit(n.pair("padding", 0)?),
            };
            let stride = n.pair("stride", 1)?;
            if padding == Padding::Same && stride != [1, 1] {
                return Err(format!(
                    "`padding` \"same\" with stride {stride:?} is undefined (PyTorch allows it \
                     only with stride 1)"
                ));
            }
            let bias = n.bias(out)?;
            let declared_in = if n.fields.contains_key("input_shape") {
                Some(n.ints("input_shape", 1)?)
            } else {
                None
            };
            Kind::Op {
                op: Op::Conv2d(Conv2d {
                    out_channels: out,
                    kernel: [kh, kw],
                    stride,
                    padding,
                    dilation: n.pair("dilation", 1)?,
                    groups: match n.ints("groups", 1)?.as_slice() {
                        [g] => *g,
                        _ => return Err("`groups` must be one number".into()),
                    },
                    bias: bias.is_some(),
                }),
                weight: Some(weight),
                bias,
                declared_in,
                param_shape: None,
            }
        }
        "Linear" | "Affine" => {
            let weight = n.tensor("weight")?;
            let &[out, _] = weight.shape.as_slice() else {
                return Err(format!(
                    "`weight` has shape {:?}, expected [out, in]",
                    weight.shape
                ));
            };
            let bias = if n.kind == "Affine" {
                n.field("bias")?;
                n.bias(out)?
            } else {
                None
            };
            Kind::Op {
                op: Op::Linear(Linear {
                    out_features: out,
                    bias: bias.is_some(),
                }),
                weight: Some(weight),
                bias,
                declared_in: None,
                param_shape: None,
            }
        }
        "SumPool2d" | "AvgPool2d" => {
            let kernel = n.pair("kernel_size", 1)?;
            let stride = if n.fields.contains_key("stride") {
                n.pair("stride", 1)?
            } else {
                kernel
            };
            let padding = if n.fields.contains_key("padding") {
                n.pair("padding", 0)?
            } else {
                [0, 0]
            };
            Kind::Op {
                op: Op::Pool(Pool {
                    kind: if n.kind == "SumPool2d" {
                        PoolKind::Sum
                    } else {
                        PoolKind::Avg
                    },
                    kernel,
                    stride,
                    padding: Padding::Explicit(padding),
                }),
                weight: None,
                bias: None,
                declared_in: None,
                param_shape: None,
            }
        }
        "Flatten" => {
            let declared_in = if n.fields.contains_key("input_type") {
                Some(n.ints("input_type", 1)?)
            } else {
                None
            };
            let start = if n.fields.contains_key("start_dim") {
                n.signed("start_dim")?
            } else {
                1
            };
            let end = if n.fields.contains_key("end_dim") {
                n.signed("end_dim")?
            } else {
                -1
            };
            if let Some(d) = &declared_in {
                let rank = d.len() as i64;
                let norm = |x: i64| if x < 0 { x + rank } else { x };
                let (s, e) = (norm(start), norm(end));
                if s < 0 || e >= rank || s > e {
                    return Err(format!(
                        "`start_dim` {start} / `end_dim` {end} do not fit the input {d:?}"
                    ));
                }
            }
            Kind::Op {
                op: Op::Flatten,
                weight: None,
                bias: None,
                declared_in,
                param_shape: None,
            }
        }
        "Scale" => {
            let (shape, x) = n.num("scale")?;
            Kind::Op {
                op: Op::Scale {
                    factors: x.iter().map(|&v| v as f32).collect(),
                },
                weight: None,
                bias: None,
                declared_in: None,
                param_shape: Some(shape.to_vec()),
            }
        }
        "IF" => {
            let (len, param_shape, a) =
                n.neuron_arrays(&[("v_threshold", None), ("r", None), ("v_reset", Some(0.0))])?;
            check_reset(&a[2])?;
            let at = |i: usize| {
                if len > 1 {
                    format!(" (neuron {i})")
                } else {
                    String::new()
                }
            };
            let mut thresholds = Vec::with_capacity(len);
            for i in 0..len {
                let r = a[1].at(i);
                if r <= 0.0 {
                    return Err(format!("`r` = {r} must be positive{}", at(i)));
                }
                let threshold = a[0].at(i) / r;
                if !(threshold > 0.0 && threshold < 1e12) {
                    return Err(format!(
                        "threshold v_threshold / r = {threshold} must be positive{}",
                        at(i)
                    ));
                }
                thresholds.push(threshold);
            }
            if let Some((lo, hi)) = spread(&thresholds) {
                return Err(format!(
                    "{} differs between neurons, so the threshold v_threshold / r ranges \
                     from {lo} to {hi}: {IF_PER_LAYER}",
                    varying(&a, &["v_threshold", "r"])
                ));
            }
            Kind::Neuron {
                neuron: Neuron::If {
                    threshold: thresholds[0],
                    reset: Reset::Subtract,
                    min_v: None,
                    multi_spike: false,
                },
                channel: ChannelParams::default(),
                param_shape,
            }
        }
        "LIF" | "CubaLIF" => {
            let (neuron, channel, param_shape) = lif_node(n, dt)?;
            Kind::Neuron {
                neuron,
                channel,
                param_shape,
            }
        }
        other => {
            return Err(format!(
                "type `{other}` is not supported (neurochip imports Input, Output, Conv2d, \
                 Linear, Affine, SumPool2d, AvgPool2d, Flatten, Scale, IF, LIF, CubaLIF)"
            ))
        }
    })
}

/// `v_reset` must be 0 for every neuron.
fn check_reset(v_reset: &Array) -> Result<(), String> {
    if let Some((i, &v)) = v_reset.values.iter().enumerate().find(|(_, &v)| v != 0.0) {
        let at = if v_reset.values.len() > 1 {
            format!(" (neuron {i})")
        } else {
            String::new()
        };
        return Err(format!(
            "`v_reset` = {v}{at} is not supported (neurochip neurons reset by subtraction \
             (IF) or to 0 (Loihi LIF))"
        ));
    }
    Ok(())
}

/// Reads one chip field of a converted neuron (for the uniformity checks of [`lif_node`]).
type ChipField = fn(&lif::LavaFields) -> i64;

/// A `LIF` / `CubaLIF` node's parameter arrays, in the order [`lif_node`] and
/// [`lif_resources`] read them (threshold, tau, r, v_leak, v_reset, then CubaLIF's tau_syn
/// and w_in), with their defaults; and whether the node is a CubaLIF.
fn lif_spec(n: &RawNode) -> (bool, Vec<(&'static str, Option<f64>)>) {
    let cuba = n.kind == "CubaLIF";
    let tau_field = if cuba { "tau_mem" } else { "tau" };
    let mut spec = vec![
        ("v_threshold", None),
        (tau_field, None),
        ("r", None),
        ("v_leak", Some(0.0)),
        ("v_reset", Some(0.0)),
    ];
    if cuba {
        spec.extend([("tau_syn", None), ("w_in", Some(1.0))]);
    }
    (cuba, spec)
}

/// A `LIF` / `CubaLIF` node as one Loihi LIF layer: each neuron converted by
/// [`lif::lava_fields`]; `du`, `dv` and `vth` must come out the same for every neuron
/// (an error naming the NIR fields that differ otherwise), the bias may differ: then
/// `bias_mant` is kept per neuron (one `bias_exp` for all, [`lif::bias_exponent`]).
fn lif_node(n: &RawNode, dt: Option<f64>) -> Result<(Neuron, ChannelParams, Vec<usize>), String> {
    let (cuba, spec) = lif_spec(n);
    let tau_field = spec[1].0;
    let (len, param_shape, a) = n.neuron_arrays(&spec)?;
    check_reset(&a[4])?;
    let at = |i: usize| {
        if len > 1 {
            format!(" (neuron {i})")
        } else {
            String::new()
        }
    };
    let mut fields = Vec::with_capacity(len);
    for i in 0..len {
        let p = LifParams {
            tau_mem: in_steps(tau_field, a[1].at(i), dt).map_err(|e| e + &at(i))?,
            tau_syn: if cuba {
                Some(in_steps("tau_syn", a[5].at(i), dt).map_err(|e| e + &at(i))?)
            } else {
                None
            },
            r: a[2].at(i),
            v_leak: a[3].at(i),
            v_threshold: a[0].at(i),
            w_in: if cuba { a[6].at(i) } else { 1.0 },
        };
        // Name the time step: the steps in lava_fields's errors are tau / dt.
        fields.push(lif::lava_fields(&p).map_err(|e| {
            let e = e + &at(i);
            match dt {
                Some(dt) => format!("{e} (time constants read at --dt {dt} s)"),
                None => e,
            }
        })?);
    }
    let gains: &[&str] = &["v_threshold", "r", tau_field, "tau_syn", "w_in"];
    let chip: [(&str, &[&str], ChipField); 3] = [
        ("dv", &[tau_field], |f| f.dv.into()),
        ("du", &["tau_syn"], |f| f.du.into()),
        ("vth", gains, |f| f.vth),
    ];
    for (name, feeds, get) in chip {
        let lo = fields.iter().map(get).min().unwrap_or(0);
        let hi = fields.iter().map(get).max().unwrap_or(0);
        if lo != hi {
            return Err(format!(
                "{} differs between neurons, which gives `{name}` from {lo} to {hi}: \
                 {LIF_PER_LAYER}",
                varying(&a, feeds)
            ));
        }
    }
    let biases: Vec<f64> = fields.iter().map(|f| f.bias).collect();
    let (bias_exp, mants) = lif::bias_exponent(&biases, &a[3].values)?;
    let mut channel = ChannelParams::default();
    if mants.iter().any(|&m| m != mants[0]) {
        channel.bias_mant = Some(mants.clone());
    }
    let f = fields[0];
    Ok((
        Neuron::Lif {
            du: f.du,
            dv: f.dv,
            vth: f.vth,
            bias_mant: mants[0],
            bias_exp,
        },
        channel,
        param_shape,
    ))
}

/// A `LIF` / `CubaLIF` node whose time constants did not convert, for resource counting
/// ([`load_nir_resources`]): its arrays, `v_reset` and time constants (finite and
/// positive, in whatever unit) checked as [`lif_node`] checks them, its Loihi values left
/// undetermined (zeros: never simulated).
fn lif_resources(n: &RawNode) -> Result<Kind, String> {
    let (cuba, spec) = lif_spec(n);
    let (_, param_shape, a) = n.neuron_arrays(&spec)?;
    check_reset(&a[4])?;
    let taus = [Some(&a[1]), cuba.then(|| &a[5])];
    for t in taus.into_iter().flatten() {
        if let Some(&x) = t.values.iter().find(|&&x| !(x.is_finite() && x > 0.0)) {
            return Err(format!(
                "`{}` = {x}: a time constant must be a positive number",
                t.field
            ));
        }
    }
    Ok(Kind::Neuron {
        neuron: Neuron::Lif {
            du: 0,
            dv: 0,
            vth: 0,
            bias_mant: 0,
            bias_exp: 0,
        },
        channel: ChannelParams::default(),
        param_shape,
    })
}

/// Why no topological order exists.
#[derive(Debug, Clone, PartialEq, Eq)]
enum OrderError {
    /// Node indices around a cycle, in edge direction.
    Cycle(Vec<usize>),
    /// Nodes that the input does not reach.
    Unreachable(Vec<usize>),
}

/// Topological order of `n` nodes over `edges` (file order). Ties go to the node that a
/// breadth-first walk from `start` reaches first, then to the smaller `key`.
fn topo_order(
    n: usize,
    edges: &[(usize, usize)],
    start: usize,
    key: &[&str],
) -> Result<Vec<usize>, OrderError> {
    let mut succ = vec![Vec::new(); n];
    let mut indeg = vec![0usize; n];
    for &(a, b) in edges {
        succ[a].push(b);
        indeg[b] += 1;
    }
    let mut rank = vec![usize::MAX; n];
    let mut queue = VecDeque::from([start]);
    rank[start] = 0;
    let mut next = 1;
    while let Some(v) = queue.pop_front() {
        for &s in &succ[v] {
            if rank[s] == usize::MAX {
                rank[s] = next;
                next += 1;
                queue.push_back(s);
            }
        }
    }
    // Min-heap on (rank, key, index) through Reverse.
    let mut ready = BinaryHeap::new();
    for v in 0..n {
        if indeg[v] == 0 {
            ready.push(std::cmp::Reverse((rank[v], key[v], v)));
        }
    }
    let mut order = Vec::with_capacity(n);
    let mut deg = indeg.clone();
    while let Some(std::cmp::Reverse((_, _, v))) = ready.pop() {
        order.push(v);
        for &s in &succ[v] {
            deg[s] -= 1;
            if deg[s] == 0 {
                ready.push(std::cmp::Reverse((rank[s], key[s], s)));
            }
        }
    }
    if order.len() < n {
        // Every node left has a predecessor left: walk back until a node repeats.
        let left: Vec<bool> = (0..n).map(|v| deg[v] > 0).collect();
        let mut pred = vec![Vec::new(); n];
        for &(a, b) in edges {
            if left[a] && left[b] {
                pred[b].push(a);
            }
        }
        let by_key = |vs: &mut Vec<usize>| vs.sort_by_key(|&v| (rank[v], key[v]));
        for p in pred.iter_mut() {
            by_key(p);
        }
        let mut v = (0..n)
            .filter(|&v| left[v])
            .min_by_key(|&v| (rank[v], key[v]))
            .unwrap_or(0);
        let mut path = Vec::new();
        let mut seen = vec![usize::MAX; n];
        while seen[v] == usize::MAX {
            seen[v] = path.len();
            path.push(v);
            v = pred[v].first().copied().unwrap_or(v);
        }
        let mut cycle = path[seen[v]..].to_vec();
        cycle.reverse();
        // Start the report at the cycle's first node in walk order.
        if let Some(first) = (0..cycle.len()).min_by_key(|&i| (rank[cycle[i]], key[cycle[i]])) {
            cycle.rotate_left(first);
        }
        return Err(OrderError::Cycle(cycle));
    }
    let unreachable: Vec<usize> = order
        .iter()
        .copied()
        .filter(|&v| rank[v] == usize::MAX)
        .collect();
    if !unreachable.is_empty() {
        return Err(OrderError::Unreachable(unreachable));
    }
    Ok(order)
}

/// Where a node's value comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Src {
    NetInput,
    Layer(usize),
    /// An `Output` node: not a value anybody may read.
    Sink,
}

/// A check of NIR's declared shapes, run once shapes are inferred.
enum Check {
    /// The neuron (or scale) parameter arrays of `node` fit the output of `layer`.
    Params {
        node: usize,
        layer: usize,
        shape: Vec<usize>,
    },
    /// An `Output` node's shape matches its source.
    Output { node: usize, src: Src },
}

fn import(path: &Path, bytes: Vec<u8>, dt: Option<f64>) -> Result<Network, ModelError> {
    import_with(path, bytes, dt, None)
}

/// [`import`]; with `undetermined`, LIF nodes whose time constants do not convert are
/// loaded for resource counting and named there (see [`load_nir_resources`]).
fn import_with(
    path: &Path,
    bytes: Vec<u8>,
    dt: Option<f64>,
    mut undetermined: Option<&mut Vec<String>>,
) -> Result<Network, ModelError> {
    let err = |r: String| nerr(path, r);
    let len = bytes.len() as u64;
    let file = hdf5_pure::File::from_bytes(bytes)
        .map_err(|e| err(format!("not a readable HDF5 file: {}", h5(e))))?;
    let root = file.root();
    check_version(&root, len).map_err(err)?;
    let graph = file
        .group("node")
        .map_err(|e| err(format!("no group `node` ({}): not a NIR file", h5(e))))?;
    if let Ok(t) = graph.dataset("type") {
        let v = read_value(&t, len).map_err(|r| err(format!("`node/type`: {r}")))?;
        if one_string(&v) != Some("NIRGraph") {
            return Err(err(format!(
                "`node/type` is {:?}, expected \"NIRGraph\"",
                v.data
            )));
        }
    }
    let nodes_group = graph
        .group("nodes")
        .map_err(|e| err(format!("no group `node/nodes` ({})", h5(e))))?;
    let mut names = nodes_group
        .groups()
        .map_err(|e| err(format!("cannot list `node/nodes`: {}", h5(e))))?;
    names.sort();
    if names.len() > MAX_NODES {
        return Err(err(format!("{} nodes is absurd", names.len())));
    }
    let mut raw = Vec::with_capacity(names.len());
    for name in &names {
        let node_err = |r: String| err(format!("node `{name}`: {r}"));
        let g = nodes_group.group(name).map_err(|e| node_err(h5(e)))?;
        raw.push(read_node(&g, name, len).map_err(node_err)?);
    }
    let mut kinds: Vec<Kind> = Vec::with_capacity(raw.len());
    for n in &raw {
        let kind = match (parse_node(n, dt), undetermined.as_deref_mut()) {
            (Err(_), Some(list)) if n.kind == "LIF" || n.kind == "CubaLIF" => {
                let k = lif_resources(n);
                if k.is_ok() {
                    list.push(n.name.clone());
                }
                k
            }
            (k, _) => k,
        };
        kinds.push(kind.map_err(|r| err(format!("node `{}` ({}): {r}", n.name, n.kind)))?);
    }

    // Edges.
    let index: BTreeMap<&str, usize> = names
        .iter()
        .enumerate()
        .map(|(i, n)| (n.as_str(), i))
        .collect();
    let pairs = read_edges(&graph, len).map_err(err)?;
    if pairs.len() > MAX_NODES * 4 {
        return Err(err(format!("{} edges is absurd", pairs.len())));
    }
    let mut edges: Vec<(usize, usize)> = Vec::with_capacity(pairs.len());
    for (a, b) in &pairs {
        let find = |x: &str| {
            index.get(x).copied().ok_or_else(|| {
                err(format!(
                    "edge `{a}` -> `{b}` names node `{x}`, which the file does not define (dangling edge)"
                ))
            })
        };
        let e = (find(a)?, find(b)?);
        if edges.contains(&e) {
            return Err(err(format!("edge `{a}` -> `{b}` is listed twice")));
        }
        edges.push(e);
    }

    // The input.
    let inputs: Vec<usize> = (0..kinds.len())
        .filter(|&i| matches!(kinds[i], Kind::Input(_)))
        .collect();
    let (start, input) = match inputs.as_slice() {
        [i] => match kinds[*i] {
            Kind::Input(s) => (*i, s),
            _ => unreachable!("filtered on Input"),
        },
        [] => return Err(err("the graph has no Input node".into())),
        many => {
            return Err(err(format!(
                "the graph has {} Input nodes ({}); neurochip supports one",
                many.len(),
                many.iter()
                    .map(|&i| format!("`{}`", names[i]))
                    .collect::<Vec<_>>()
                    .join(", ")
            )))
        }
    };
    let mut outdeg = vec![0usize; kinds.len()];
    let mut preds = vec![Vec::new(); kinds.len()];
    for &(a, b) in &edges {
        outdeg[a] += 1;
        preds[b].push(a);
    }
    if !preds[start].is_empty() {
        return Err(err(format!(
            "Input node `{}` has incoming edges",
            names[start]
        )));
    }
    for (i, k) in kinds.iter().enumerate() {
        if matches!(k, Kind::Output(_)) && outdeg[i] > 0 {
            return Err(err(format!(
                "Output node `{}` has outgoing edges",
                names[i]
            )));
        }
    }
    let keys: Vec<&str> = names.iter().map(String::as_str).collect();
    let order = topo_order(kinds.len(), &edges, start, &keys).map_err(|e| match e {
        OrderError::Cycle(c) => {
            let mut path: Vec<String> = c.iter().map(|&v| format!("`{}`", names[v])).collect();
            path.push(format!("`{}`", names[c[0]]));
            err(format!(
                "node `{}` is on a cycle ({}); recurrent graphs are not supported",
                names[c[0]],
                path.join(" -> ")
            ))
        }
        OrderError::Unreachable(u) => err(format!(
            "node `{}` is not reachable from the input `{}`{}",
            names[u[0]],
            names[start],
            if u.len() > 1 {
                format!(" ({} such nodes)", u.len())
            } else {
                String::new()
            }
        )),
    })?;
    let mut pos = vec![0; kinds.len()];
    for (p, &v) in order.iter().enumerate() {
        pos[v] = p;
    }
    for p in preds.iter_mut() {
        p.sort_by_key(|&v| pos[v]);
    }

    // Layers.
    let mut layers: Vec<Layer> = Vec::new();
    let mut src = vec![Src::Sink; kinds.len()];
    let mut checks = Vec::new();
    let mut declared: Vec<(usize, usize, Vec<usize>)> = Vec::new(); // (node, layer, dims)
    let mut from_node: Vec<usize> = Vec::new(); // layer -> node that created it
    let blank = |name: &str, op: Op, neuron: Neuron, inputs: Vec<usize>| Layer {
        name: name.to_string(),
        op,
        neuron,
        quant: None,
        inputs,
        in_shape: input,
        out_shape: input,
        weight: None,
        bias: None,
        channel: Default::default(),
        drawn: false,
    };
    for &v in &order {
        let name = &names[v];
        let layer_inputs = |src: &[Src]| -> Result<Vec<usize>, ModelError> {
            let s: Vec<Src> = preds[v].iter().map(|&p| src[p]).collect();
            if s.is_empty() {
                return Err(err(format!("node `{name}` has no input")));
            }
            if s.contains(&Src::NetInput) {
                if s.len() > 1 {
                    return Err(err(format!(
                        "node `{name}` sums the network input with other nodes, which neurochip cannot represent"
                    )));
                }
                return Ok(vec![]);
            }
            Ok(s.iter()
                .filter_map(|x| match x {
                    Src::Layer(l) => Some(*l),
                    _ => None,
                })
                .collect())
        };
        match &kinds[v] {
            Kind::Input(_) => src[v] = Src::NetInput,
            Kind::Output(_) => {
                for &p in &preds[v] {
                    checks.push(Check::Output {
                        node: v,
                        src: src[p],
                    });
                }
                src[v] = Src::Sink;
            }
            Kind::Neuron {
                neuron,
                channel,
                param_shape,
            } => {
                let fuse = match preds[v].as_slice() {
                    [p] => match src[*p] {
                        Src::Layer(l)
                            if from_node[l] == *p
                                && outdeg[*p] == 1
                                && layers[l].neuron == Neuron::None
                                && matches!(
                                    layers[l].op,
                                    Op::Conv2d(_) | Op::Linear(_) | Op::Pool(_)
                                ) =>
                        {
                            Some(l)
                        }
                        _ => None,
                    },
                    _ => None,
                };
                let l = match fuse {
                    Some(l) => {
                        layers[l].neuron = neuron.clone();
                        layers[l].channel = channel.clone();
                        l
                    }
                    None => {
                        let inputs = layer_inputs(&src)?;
                        let mut layer = blank(
                            name,
                            Op::Scale { factors: vec![1.0] },
                            neuron.clone(),
                            inputs,
                        );
                        layer.channel = channel.clone();
                        layers.push(layer);
                        from_node.push(v);
                        layers.len() - 1
                    }
                };
                checks.push(Check::Params {
                    node: v,
                    layer: l,
                    shape: param_shape.clone(),
                });
                src[v] = Src::Layer(l);
            }
            Kind::Op {
                op,
                weight,
                bias,
                declared_in,
                param_shape,
            } => {
                let inputs = layer_inputs(&src)?;
                let mut layer = blank(name, op.clone(), Neuron::None, inputs);
                layer.weight = weight.clone();
                layer.bias = bias.clone();
                layers.push(layer);
                from_node.push(v);
                let l = layers.len() - 1;
                if let Some(d) = declared_in {
                    declared.push((v, l, d.clone()));
                }
                if let Some(s) = param_shape {
                    if s.iter().product::<usize>() > 1 {
                        checks.push(Check::Params {
                            node: v,
                            layer: l,
                            shape: s.clone(),
                        });
                    }
                }
                src[v] = Src::Layer(l);
            }
        }
    }
    if layers.is_empty() {
        return Err(err("the graph has no computing node".into()));
    }

    infer_shapes(path, input, &mut layers).map_err(|e| match e {
        ModelError::Layer { layer, reason, .. } => err(format!("node `{layer}`: {reason}")),
        other => other,
    })?;

    // NIR's own shapes must agree with the inferred ones.
    for (l, layer) in layers.iter().enumerate() {
        let node = &names[from_node[l]];
        if let (Some(w), Some(want)) = (&layer.weight, weight_shape(layer)) {
            if w.shape != want {
                return Err(err(format!(
                    "node `{node}`: `weight` has shape {:?}, but the input {} needs {want:?}",
                    w.shape, layer.in_shape
                )));
            }
        }
    }
    for (v, l, dims) in &declared {
        let layer = &layers[*l];
        let ok = match &layer.op {
            Op::Conv2d(_) => {
                let s = layer.in_shape;
                dims.as_slice() == [s.h, s.w] || dims.as_slice() == [s.c, s.h, s.w]
            }
            _ => {
                dims.iter().product::<usize>() == layer.in_shape.len()
                    && (dims.len() != 3 || shape_from_dims(dims) == Ok(layer.in_shape))
            }
        };
        if !ok {
            return Err(err(format!(
                "node `{}`: NIR declares input {:?}, but the graph gives {}",
                names[*v], dims, layer.in_shape
            )));
        }
    }
    for c in &checks {
        match c {
            Check::Params { node, layer, shape } => {
                let out = layers[*layer].out_shape;
                let n: usize = shape.iter().product();
                let per_channel = matches!(kinds[*node], Kind::Op { .. }) && n == out.c;
                let ok = n == 1
                    || per_channel
                    || (n == out.len() && (shape.len() != 3 || shape_from_dims(shape) == Ok(out)));
                if !ok {
                    return Err(err(format!(
                        "node `{}`: parameter arrays have shape {shape:?}, but its input is {out}",
                        names[*node]
                    )));
                }
            }
            Check::Output { node, src } => {
                let Kind::Output(dims) = &kinds[*node] else {
                    continue;
                };
                let got = match src {
                    Src::Layer(l) => layers[*l].out_shape,
                    _ => input,
                };
                let ok = dims.is_empty()
                    || (dims.iter().product::<usize>() == got.len()
                        && (dims.len() != 3 || shape_from_dims(dims) == Ok(got)));
                if !ok {
                    return Err(err(format!(
                        "Output node `{}` declares shape {dims:?}, but receives {got}",
                        names[*node]
                    )));
                }
            }
        }
    }

    Ok(Network {
        name: path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        source: path.to_path_buf(),
        input,
        input_spec: Default::default(),
        layers,
        seed: None,
        readout: Default::default(),
    })
}

fn check_version(root: &Group, len: u64) -> Result<(), String> {
    let version = if root.datasets().map_err(h5)?.iter().any(|d| d == "version") {
        let v = read_value(&root.dataset("version").map_err(h5)?, len)
            .map_err(|r| format!("`version`: {r}"))?;
        Some(
            one_string(&v)
                .ok_or("`version` is not a single string")?
                .to_string(),
        )
    } else {
        root.attrs()
            .map_err(h5)?
            .get("version")
            .and_then(|a| a.as_str().map(str::to_string))
    };
    if let Some(v) = version {
        let major = v
            .trim()
            .split('.')
            .next()
            .and_then(|m| m.parse::<u64>().ok());
        match major {
            Some(m) if m <= MAX_MAJOR_VERSION => {}
            _ => {
                return Err(format!(
                    "NIR version `{v}` is not supported (this build reads 0.x and 1.x)"
                ))
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse_node_t(n: &RawNode) -> Result<Kind, String> {
        parse_node(n, None)
    }

    fn order(n: usize, edges: &[(usize, usize)], key: &[&str]) -> Result<Vec<usize>, OrderError> {
        topo_order(n, edges, 0, key)
    }

    #[test]
    fn topo_order_follows_edges_not_names() {
        // 0 -> 3 -> 1 -> 2, names sorted the other way.
        let key = ["in", "b", "a", "c"];
        assert_eq!(
            order(4, &[(0, 3), (3, 1), (1, 2)], &key),
            Ok(vec![0, 3, 1, 2])
        );
    }

    #[test]
    fn topo_order_breaks_ties_by_walk_then_name() {
        // 0 feeds 2 then 1 (file order); both feed 3.
        let key = ["in", "a", "b", "z"];
        assert_eq!(
            order(4, &[(0, 2), (0, 1), (2, 3), (1, 3)], &key),
            Ok(vec![0, 2, 1, 3])
        );
        // Same graph, edges listed the other way round.
        assert_eq!(
            order(4, &[(0, 1), (0, 2), (1, 3), (2, 3)], &key),
            Ok(vec![0, 1, 2, 3])
        );
    }

    #[test]
    fn topo_order_reports_the_cycle() {
        // 0 -> 1 -> 2 -> 3 -> 1, 3 -> 4.
        let key = ["in", "a", "b", "c", "out"];
        assert_eq!(
            order(5, &[(0, 1), (1, 2), (2, 3), (3, 1), (3, 4)], &key),
            Err(OrderError::Cycle(vec![1, 2, 3]))
        );
        assert_eq!(
            order(2, &[(0, 1), (1, 1)], &["in", "a"]),
            Err(OrderError::Cycle(vec![1]))
        );
    }

    proptest::proptest! {
        /// Any DAG reachable from node 0 gets an order in which every edge points forward.
        #[test]
        fn topo_order_respects_every_edge(
            n in 2usize..12,
            picks in proptest::collection::vec(proptest::bool::ANY, 66),
            names in proptest::collection::vec("[a-z]{1,3}", 12),
        ) {
            let mut edges = Vec::new();
            let mut k = 0;
            for j in 1..n {
                let mut has_pred = false;
                for i in 0..j {
                    if picks[k % picks.len()] {
                        edges.push((i, j));
                        has_pred = true;
                    }
                    k += 1;
                }
                if !has_pred {
                    edges.push((0, j));
                }
            }
            let key: Vec<&str> = names.iter().map(String::as_str).collect();
            let order = topo_order(n, &edges, 0, &key[..n]).unwrap();
            let mut pos = vec![usize::MAX; n];
            for (p, &v) in order.iter().enumerate() {
                pos[v] = p;
            }
            proptest::prop_assert!(pos.iter().all(|&p| p < n));
            for &(a, b) in &edges {
                proptest::prop_assert!(pos[a] < pos[b]);
            }
            // Deterministic.
            proptest::prop_assert_eq!(topo_order(n, &edges, 0, &key[..n]).unwrap(), order);
        }
    }

    #[test]
    fn topo_order_reports_unreachable_nodes() {
        let key = ["in", "a", "island"];
        assert_eq!(
            order(3, &[(0, 1)], &key),
            Err(OrderError::Unreachable(vec![2]))
        );
    }

    #[test]
    fn spread_ignores_float_noise_only() {
        assert_eq!(spread(&[2.0, 2.0, 2.0]), None);
        assert_eq!(spread(&[1.0, 1.0 + 1e-9]), None);
        assert_eq!(spread(&[1.0, 1.5, 1.2]), Some((1.0, 1.5)));
        assert_eq!(spread(&[]), None);
    }

    #[test]
    fn shapes_from_nir_dims() {
        assert_eq!(shape_from_dims(&[10]), Ok(Shape::new(10, 1, 1)));
        assert_eq!(shape_from_dims(&[2, 3, 4]), Ok(Shape::new(2, 3, 4)));
        assert_eq!(shape_from_dims(&[1, 2, 3, 4]), Ok(Shape::new(2, 3, 4)));
        assert!(shape_from_dims(&[3, 4]).is_err());
        assert!(shape_from_dims(&[2, 2, 3, 4]).is_err());
    }

    fn node(kind: &str, fields: &[(&str, Vec<usize>, Vec<f64>)]) -> RawNode {
        RawNode {
            name: "n".into(),
            kind: kind.into(),
            fields: fields
                .iter()
                .map(|(k, s, d)| {
                    (
                        k.to_string(),
                        Value {
                            shape: s.clone(),
                            data: Data::Num(d.clone()),
                        },
                    )
                })
                .collect(),
        }
    }

    #[test]
    fn conv_with_zero_bias_has_no_bias() {
        let fields = |bias: Vec<f64>| {
            vec![
                ("weight", vec![2, 1, 3, 1], vec![0.5; 6]),
                ("bias", vec![2], bias),
                ("stride", vec![2], vec![1.0, 2.0]),
                ("padding", vec![], vec![1.0]),
                ("dilation", vec![2], vec![1.0, 1.0]),
                ("groups", vec![], vec![1.0]),
            ]
        };
        let Kind::Op { op, bias, .. } =
            parse_node_t(&node("Conv2d", &fields(vec![0.0, 0.0]))).unwrap()
        else {
            panic!("not an op");
        };
        assert_eq!(bias, None);
        let Op::Conv2d(c) = op else { panic!() };
        assert_eq!(
            (c.kernel, c.stride, c.padding, c.bias),
            ([3, 1], [1, 2], Padding::Explicit([1, 1]), false)
        );
        let Kind::Op { bias, .. } = parse_node_t(&node("Conv2d", &fields(vec![0.0, 0.5]))).unwrap()
        else {
            panic!("not an op");
        };
        assert_eq!(bias, Some(vec![0.0, 0.5]));
    }

    #[test]
    fn bad_node_parameters_are_errors() {
        let e = parse_node_t(&node("Delay", &[("delay", vec![1], vec![1.0])])).unwrap_err();
        assert!(e.contains("`Delay` is not supported"), "{e}");
        let e = parse_node_t(&node("Linear", &[("weight", vec![4], vec![1.0; 4])])).unwrap_err();
        assert!(e.contains("[out, in]"), "{e}");
        let e = parse_node_t(&node(
            "IF",
            &[
                ("r", vec![2], vec![1.0, 1.0]),
                ("v_threshold", vec![2], vec![1.0, 2.0]),
            ],
        ))
        .unwrap_err();
        assert!(e.contains("differs"), "{e}");
        let e = parse_node_t(&node(
            "IF",
            &[
                ("r", vec![1], vec![1.0]),
                ("v_threshold", vec![1], vec![1.0]),
                ("v_reset", vec![1], vec![-1.0]),
            ],
        ))
        .unwrap_err();
        assert!(e.contains("v_reset"), "{e}");
        let mut same = node(
            "Conv2d",
            &[
                ("weight", vec![1, 1, 3, 3], vec![1.0; 9]),
                ("stride", vec![2], vec![2.0, 2.0]),
                ("dilation", vec![], vec![1.0]),
                ("groups", vec![], vec![1.0]),
            ],
        );
        same.fields.insert(
            "padding".into(),
            Value {
                shape: vec![],
                data: Data::Str(vec!["same".into()]),
            },
        );
        let e = parse_node_t(&same).unwrap_err();
        assert!(e.contains("same") && e.contains("stride"), "{e}");
        let e = parse_node_t(&node(
            "SumPool2d",
            &[("kernel_size", vec![2], vec![2.5, 2.0])],
        ))
        .unwrap_err();
        assert!(e.contains("kernel_size"), "{e}");
    }

    #[test]
    fn if_threshold_is_divided_by_r() {
        let k = parse_node_t(&node(
            "IF",
            &[
                ("r", vec![3], vec![2.0; 3]),
                ("v_threshold", vec![3], vec![3.0; 3]),
            ],
        ))
        .unwrap();
        let Kind::Neuron {
            neuron,
            param_shape,
            ..
        } = k
        else {
            panic!()
        };
        assert_eq!(param_shape, vec![3]);
        assert_eq!(
            neuron,
            Neuron::If {
                threshold: 1.5,
                reset: Reset::Subtract,
                min_v: None,
                multi_spike: false
            }
        );
    }
}
