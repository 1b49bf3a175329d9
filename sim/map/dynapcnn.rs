//! DynapCNN / Speck: one hardware layer per core.
//!
//! Memory formulas and the layer-to-core assignment follow sinabs
//! (`backend/dynapcnn/dynapcnn_layer.py`, `mapping.py`): a layer fits core i when its
//! kernel, neuron and bias memory all fit; layers are then matched to cores by
//! Edmonds-Karp max-flow over source -> layer -> fitting core -> sink with unit
//! capacities, adjacency lists built in exactly sinabs's order, so that the same cores are
//! chosen (a first-fit greedy picks differently, and sometimes fails where flow succeeds).

use super::{
    ceil_log2, check_support, check_weight_bits, skeleton, Group, InputSource, Placement, Violation,
};
use crate::chip::{ChipSpec, Dynapcnn};
use crate::model::{Network, Op, Padding, PoolKind};

/// A weight layer seen as the convolution a DynapCNN core runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvView {
    /// Input channels.
    pub c_in: usize,
    /// Input height and width.
    pub in_hw: [usize; 2],
    /// Output channels (features).
    pub f: usize,
    /// Kernel `[kh, kw]`.
    pub kernel: [usize; 2],
    /// Stride.
    pub stride: [usize; 2],
    /// Padding before / after, per axis.
    pub padding: [(usize, usize); 2],
    /// Output height and width (before pooling).
    pub out_hw: [usize; 2],
    /// Has a bias.
    pub bias: bool,
}

/// Shape a layer's input had before any flatten layers in front of it.
fn pre_flatten_shape(net: &Network, layer: usize) -> crate::model::Shape {
    let mut l = layer;
    loop {
        let inputs = &net.layers[l].inputs;
        if inputs.len() == 1 && matches!(net.layers[inputs[0]].op, Op::Flatten) {
            l = inputs[0];
        } else {
            return net.layers[l].in_shape;
        }
    }
}

/// The convolution a weight layer becomes on a core (a Linear is a conv whose kernel is
/// its whole input map).
pub fn conv_view(net: &Network, layer: usize) -> Option<ConvView> {
    let l = &net.layers[layer];
    match &l.op {
        Op::Conv2d(c) => {
            let mut padding = [(0, 0); 2];
            let dims = [l.in_shape.h, l.in_shape.w];
            for a in 0..2 {
                let k = (c.kernel[a] - 1) * c.dilation[a] + 1;
                padding[a] = c.padding.before_after(a, dims[a], k, c.stride[a]);
            }
            Some(ConvView {
                c_in: l.in_shape.c,
                in_hw: dims,
                f: c.out_channels,
                kernel: c.kernel,
                stride: c.stride,
                padding,
                out_hw: [l.out_shape.h, l.out_shape.w],
                bias: c.bias,
            })
        }
        Op::Linear(lin) => {
            let s = pre_flatten_shape(net, layer);
            Some(ConvView {
                c_in: s.c,
                in_hw: [s.h, s.w],
                f: lin.out_features,
                kernel: [s.h, s.w],
                stride: [1, 1],
                padding: [(0, 0); 2],
                out_hw: [1, 1],
                bias: lin.bias,
            })
        }
        _ => None,
    }
}

/// Memory a layer needs: `(kernel, neuron, bias)` words, per sinabs `memory_summary`.
pub fn memory(v: &ConvView) -> (u64, u64, u64) {
    let kernel =
        (v.c_in as u64) << (ceil_log2((v.kernel[0] * v.kernel[1]) as u64) + ceil_log2(v.f as u64));
    let neuron = (v.f as u64) << (ceil_log2(v.out_hw[0] as u64) + ceil_log2(v.out_hw[1] as u64));
    let bias = if v.bias { v.f as u64 } else { 0 };
    (kernel, neuron, bias)
}

/// Maps onto a DynapCNN-family chip, the input coming from `source`.
pub fn map(
    chip: &ChipSpec,
    d: &Dynapcnn,
    net: &Network,
    groups: &[Group],
    source: InputSource,
) -> Placement {
    let mut p = skeleton(chip, net, groups);
    p.input_source = Some(source);
    let mut v = Vec::new();
    check_support(chip, net, groups, &mut v);
    if source == InputSource::Dvs {
        dvs_pooling(d, net, groups, &mut v, &mut p.notes);
    }
    // (group index, fitting cores) for every weight group, in network order.
    let mut candidates: Vec<(usize, Vec<usize>)> = Vec::new();
    for (gi, g) in groups.iter().enumerate() {
        let Some(w) = g.weight_layer(net) else {
            continue;
        };
        let Some(cv) = conv_view(net, w) else {
            continue;
        };
        let name = g.name(net).to_string();
        check_rules(d, net, g, &name, &cv, source, &mut v);
        check_weight_bits(net, g, chip.quantization.weight_bits, &mut v);
        let (k, n, b) = memory(&cv);
        p.layers[gi].kernel_memory = Some(k);
        p.layers[gi].neuron_memory = Some(n);
        p.layers[gi].bias_memory = Some(b);
        let fits: Vec<usize> = d
            .cores
            .iter()
            .filter(|c| {
                k <= c.kernel_memory_words && n <= c.neuron_memory_words && b <= c.bias_memory_words
            })
            .map(|c| c.id)
            .collect();
        if fits.is_empty() {
            let max_k = d
                .cores
                .iter()
                .map(|c| c.kernel_memory_words)
                .max()
                .unwrap_or(0);
            let max_n = d
                .cores
                .iter()
                .map(|c| c.neuron_memory_words)
                .max()
                .unwrap_or(0);
            let max_b = d
                .cores
                .iter()
                .map(|c| c.bias_memory_words)
                .max()
                .unwrap_or(0);
            let mut any = false;
            for (what, need, lim) in [
                ("kernel_memory", k, max_k),
                ("neuron_memory", n, max_n),
                ("bias_memory", b, max_b),
            ] {
                if need > lim {
                    any = true;
                    v.push(Violation::new(
                        what,
                        Some(&name),
                        Some(need as f64),
                        Some(lim as f64),
                        format!(
                            "layer `{name}` needs {need} words of {} memory; the largest core has {lim}",
                            what.trim_end_matches("_memory")
                        ),
                    ));
                }
            }
            if !any {
                v.push(Violation::new(
                    "core_memory",
                    Some(&name),
                    None,
                    None,
                    format!(
                        "layer `{name}` needs kernel {k}, neuron {n}, bias {b} words: each fits some core, but no core has all three"
                    ),
                ));
            }
        }
        candidates.push((gi, fits));
    }
    // With a pooling layer in front of every weight layer (sinabs runs it on the DVS layer),
    // no group reads the network input itself and `check_rules` never sees it: the input's
    // limits are checked here, against the first layer (probed on sinabs 3.1.3: a 3-channel
    // DVS input behind a SumPool2d is still refused, "max feature dimension of 2").
    if !groups
        .iter()
        .any(|g| g.inputs.is_empty() && g.weight_layer(net).is_some())
    {
        if let Some(first) = groups.first() {
            let name = first.name(net);
            let s = net.input;
            if s.h > d.max_input_hw[0] || s.w > d.max_input_hw[1] {
                v.push(Violation::new(
                    "input_size",
                    Some(name),
                    Some(s.h.max(s.w) as f64),
                    Some(d.max_input_hw[0].min(d.max_input_hw[1]) as f64),
                    format!(
                        "input {}x{} exceeds the chip's {}x{} input",
                        s.h, s.w, d.max_input_hw[0], d.max_input_hw[1]
                    ),
                ));
            }
            if source == InputSource::Dvs && s.c > d.max_input_channels {
                v.push(Violation::new(
                    "input_channels",
                    Some(name),
                    Some(s.c as f64),
                    Some(d.max_input_channels as f64),
                    format!(
                        "input has {} channels; the chip's DVS gives at most {} (polarities)",
                        s.c, d.max_input_channels
                    ),
                ));
            }
        }
    }
    if candidates.len() > d.cores.len() {
        v.push(Violation::new(
            "cores",
            None,
            Some(candidates.len() as f64),
            Some(d.cores.len() as f64),
            format!(
                "the network has {} weight layers; {} has {} cores and runs one layer per core",
                candidates.len(),
                chip.name,
                d.cores.len()
            ),
        ));
    }
    let lists: Vec<Vec<usize>> = candidates.iter().map(|(_, c)| c.clone()).collect();
    let assignment = assign_cores(&lists, d.cores.len());
    for ((gi, fits), core) in candidates.iter().zip(assignment) {
        match core {
            Some(c) => p.layers[*gi].cores = vec![c],
            None if !fits.is_empty() && candidates.len() <= d.cores.len() => {
                let name = groups[*gi].name(net);
                v.push(Violation::new(
                    "core_assignment",
                    Some(name),
                    None,
                    None,
                    format!(
                        "layer `{name}` fits cores {fits:?}, but they are all taken by other layers (max-flow found no complete assignment)"
                    ),
                ));
            }
            None => {}
        }
    }
    p.resources.cores = p.layers.iter().filter(|l| !l.cores.is_empty()).count();
    p.violations = v;
    p
}

/// With the DVS as input, one sum / average pooling in front of the first weight layer runs
/// on the DVS layer, not on a core (probed on sinabs 3.1.3: `DVS -> SumPool2d(2) -> Conv2d ->
/// IAFSqueeze` with `dvs_input=True` is accepted, the pooling merged into `DVSLayer.pool`,
/// also a non-square (2, 1); from the host the same network is refused, "Pooling layers have
/// to be preceded by a spiking layer", and so are two poolings in front of the first layer
/// even from the DVS, "Pooling layers {0} could not be assigned to a DynapCNN layer"). Drops
/// the `unsupported_layer` that [`check_support`] gave such a group and checks the DVS
/// layer's pooling instead.
fn dvs_pooling(
    d: &Dynapcnn,
    net: &Network,
    groups: &[Group],
    v: &mut Vec<Violation>,
    notes: &mut Vec<String>,
) {
    for g in groups {
        let on_dvs = g.inputs.is_empty()
            && g.layers.len() == 1
            && g.weight_layer(net).is_none()
            && g.layers
                .iter()
                .all(|&i| matches!(&net.layers[i].op, Op::Pool(p) if p.kind != PoolKind::Max));
        if !on_dvs {
            continue;
        }
        let name = g.name(net);
        v.retain(|x| !(x.constraint == "unsupported_layer" && x.layer.as_deref() == Some(name)));
        let mut product = [1usize, 1];
        for &i in &g.layers {
            let Op::Pool(pool) = &net.layers[i].op else {
                continue;
            };
            let pname = &net.layers[i].name;
            product[0] *= pool.kernel[0];
            product[1] *= pool.kernel[1];
            // sinabs `extract_pooling_from_module`: "Stride length ... should be the same
            // as pooling kernel size".
            if pool.stride != pool.kernel {
                v.push(Violation::new(
                    "pool_stride",
                    Some(name),
                    None,
                    None,
                    format!(
                        "pooling `{pname}` has stride {:?} != size {:?}",
                        pool.stride, pool.kernel
                    ),
                ));
            }
            // The DVS layer pads nothing: samna's `DVSLayerConfig` has a pooling per axis,
            // an origin and a cut (sinabs 3.1.3 ignores a pooling's padding; the engine
            // refuses what it cannot run as the chip would).
            if !matches!(pool.padding, Padding::Explicit([0, 0])) {
                v.push(Violation::new(
                    "pool_padding",
                    Some(name),
                    None,
                    None,
                    format!(
                        "DVS-layer pooling `{pname}` has padding {:?}; the DVS layer pads nothing",
                        pool.padding
                    ),
                ));
            }
        }
        // The DVS layer pools x and y separately (samna `DVSLayerConfig.pooling.{x, y}`), so
        // it need not be square. ASSUMPTION: each axis takes the cores' documented sizes
        // (`pool_sizes`); no limit for the DVS layer itself is published, and sinabs checks
        // none.
        for s in product {
            if !d.pool_sizes.contains(&s) {
                v.push(Violation::new(
                    "pool_size",
                    Some(name),
                    Some(s as f64),
                    None,
                    format!(
                        "DVS-layer pooling `{name}` {}x{} has a side not in {:?}",
                        product[0], product[1], d.pool_sizes
                    ),
                ));
                break;
            }
        }
        notes.push(format!(
            "pooling `{name}` ({}x{}) runs on the DVS layer, in front of the first core",
            product[0], product[1]
        ));
    }
}

fn check_rules(
    d: &Dynapcnn,
    net: &Network,
    g: &Group,
    name: &str,
    cv: &ConvView,
    source: InputSource,
    v: &mut Vec<Violation>,
) {
    let w = g.layers[0];
    if let Op::Conv2d(c) = &net.layers[w].op {
        super::check_plain_conv(c, name, v);
    }
    let mut push = |c: &str, need: Option<f64>, lim: Option<f64>, msg: String| {
        v.push(Violation::new(c, Some(name), need, lim, msg));
    };
    if g.inputs.is_empty() {
        let [h, wd] = cv.in_hw;
        if h > d.max_input_hw[0] || wd > d.max_input_hw[1] {
            push(
                "input_size",
                Some(h.max(wd) as f64),
                Some(d.max_input_hw[0].min(d.max_input_hw[1]) as f64),
                format!(
                    "input {h}x{wd} exceeds the chip's {}x{} input",
                    d.max_input_hw[0], d.max_input_hw[1]
                ),
            );
        }
        // Only the DVS is limited to its polarity channels; host-written events may carry
        // as many channels as the core's layer takes (checked as `channels` below).
        if source == InputSource::Dvs && cv.c_in > d.max_input_channels {
            push(
                "input_channels",
                Some(cv.c_in as f64),
                Some(d.max_input_channels as f64),
                format!(
                    "input has {} channels; the chip's DVS gives at most {} (polarities); host input (--input-source host) takes as many as the core's layer",
                    cv.c_in, d.max_input_channels
                ),
            );
        }
    }
    for (what, n) in [("input", cv.c_in), ("output", cv.f)] {
        if n > d.max_channels {
            push(
                "channels",
                Some(n as f64),
                Some(d.max_channels as f64),
                format!("{n} {what} channels exceed the limit of {}", d.max_channels),
            );
        }
    }
    if cv.kernel[0] != cv.kernel[1] {
        push(
            "square_kernel",
            None,
            None,
            format!(
                "kernel {}x{} is not square{}",
                cv.kernel[0],
                cv.kernel[1],
                if matches!(net.layers[w].op, Op::Linear(_)) {
                    " (a linear layer's kernel is its whole input map)"
                } else {
                    ""
                }
            ),
        );
    }
    let k = cv.kernel[0].max(cv.kernel[1]);
    if k > d.max_kernel {
        push(
            "kernel_size",
            Some(k as f64),
            Some(d.max_kernel as f64),
            format!("kernel side {k} exceeds {}", d.max_kernel),
        );
    }
    for s in cv.stride {
        if !d.strides.contains(&s) {
            push(
                "stride",
                Some(s as f64),
                None,
                format!("stride {s} is not one of {:?}", d.strides),
            );
            break;
        }
    }
    for (a, b) in cv.padding {
        if a != b {
            push(
                "padding",
                Some(a.max(b) as f64),
                None,
                format!("asymmetric padding ({a}, {b}) is not supported"),
            );
            break;
        }
        if a > d.max_padding {
            push(
                "padding",
                Some(a as f64),
                Some(d.max_padding as f64),
                format!("padding {a} exceeds {}", d.max_padding),
            );
            break;
        }
    }
    let [oh, ow] = cv.out_hw;
    if oh > d.max_output_hw[0] || ow > d.max_output_hw[1] {
        push(
            "output_size",
            Some(oh.max(ow) as f64),
            Some(d.max_output_hw[0].min(d.max_output_hw[1]) as f64),
            format!(
                "output map {oh}x{ow} exceeds {}x{}",
                d.max_output_hw[0], d.max_output_hw[1]
            ),
        );
    }
    // Consecutive poolings on a layer's output are one pooling on the chip, of the product
    // size per axis (probed on sinabs 3.1.3: `consolidate_dest_pooling` multiplies them, so
    // 2 then 2 is a 4x4 pooling and 2x1 then 1x2 a square 2x2); the square and size rules
    // apply to that product, stride == size to each pooling layer.
    let mut pool_names: Vec<&str> = Vec::new();
    let mut product = [1usize, 1];
    for &m in &g.layers[1..] {
        if let Op::Pool(pool) = &net.layers[m].op {
            let pname = &net.layers[m].name;
            pool_names.push(pname);
            product[0] *= pool.kernel[0];
            product[1] *= pool.kernel[1];
            if pool.stride != pool.kernel {
                push(
                    "pool_stride",
                    None,
                    None,
                    format!(
                        "pooling `{pname}` has stride {:?} != size {:?}",
                        pool.stride, pool.kernel
                    ),
                );
            }
        }
    }
    if !pool_names.is_empty() {
        let what = if pool_names.len() == 1 {
            format!("pooling `{}`", pool_names[0])
        } else {
            format!(
                "poolings `{}` (consecutive poolings are merged into one)",
                pool_names.join("`, `")
            )
        };
        if product[0] != product[1] {
            push(
                "square_pool",
                None,
                None,
                format!("{what} {}x{} is not square", product[0], product[1]),
            );
        } else if !d.pool_sizes.contains(&product[0]) {
            push(
                "pool_size",
                Some(product[0] as f64),
                None,
                format!(
                    "{what} size {} is not one of {:?}",
                    product[0], d.pool_sizes
                ),
            );
        }
    }
    if g.outputs.len() > d.max_destinations {
        push(
            "fan_out",
            Some(g.outputs.len() as f64),
            Some(d.max_destinations as f64),
            format!(
                "layer feeds {} layers; a core sends to at most {}",
                g.outputs.len(),
                d.max_destinations
            ),
        );
    }
}

/// One edge of the flow network, as sinabs's `FlowGraphEdge`.
struct Edge {
    s: usize,
    t: usize,
    cap: i32,
    flow: i32,
    rev: usize,
}

/// Edmonds-Karp layer-to-core assignment, replicating sinabs `make_flow_graph` /
/// `edmonds` / `recover_mapping` including adjacency order. `fits[i]` lists (ascending)
/// the cores layer i fits. Returns the core of each layer, `None` when unmatched.
pub fn assign_cores(fits: &[Vec<usize>], n_cores: usize) -> Vec<Option<usize>> {
    let n_layers = fits.len();
    let n = n_layers + n_cores + 2;
    let (source, sink) = (0, n - 1);
    let mut edges: Vec<Edge> = Vec::new();
    let mut adj: Vec<Vec<usize>> = vec![Vec::new(); n];
    let add = |edges: &mut Vec<Edge>, adj: &mut Vec<Vec<usize>>, s: usize, t: usize| {
        let e = edges.len();
        edges.push(Edge {
            s,
            t,
            cap: 1,
            flow: 0,
            rev: e + 1,
        });
        edges.push(Edge {
            s: t,
            t: s,
            cap: 0,
            flow: 0,
            rev: e,
        });
        adj[s].push(e);
        adj[t].push(e + 1);
    };
    for i in 0..n_layers {
        add(&mut edges, &mut adj, source, i + 1);
    }
    let offset = n_layers + 1;
    for (i, cores) in fits.iter().enumerate() {
        for &c in cores {
            if c < n_cores {
                add(&mut edges, &mut adj, i + 1, c + offset);
            }
        }
    }
    for node in offset..sink {
        add(&mut edges, &mut adj, node, sink);
    }
    loop {
        let mut pred: Vec<Option<usize>> = vec![None; n];
        let mut queue = std::collections::VecDeque::from([source]);
        while let Some(cur) = queue.pop_front() {
            for &e in &adj[cur] {
                let edge = &edges[e];
                if pred[edge.t].is_none() && edge.t != source && edge.cap > edge.flow {
                    pred[edge.t] = Some(e);
                    queue.push_back(edge.t);
                }
            }
        }
        let Some(_) = pred[sink] else { break };
        let mut delta = i32::MAX;
        let mut e = pred[sink];
        while let Some(i) = e {
            delta = delta.min(edges[i].cap - edges[i].flow);
            e = pred[edges[i].s];
        }
        let mut e = pred[sink];
        while let Some(i) = e {
            edges[i].flow += delta;
            let r = edges[i].rev;
            edges[r].flow -= delta;
            e = pred[edges[i].s];
        }
    }
    (0..n_layers)
        .map(|i| {
            adj[i + 1]
                .iter()
                .map(|&e| &edges[e])
                .find(|e| e.flow == 1 && e.t >= offset && e.t < sink)
                .map(|e| e.t - offset)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flow_assigns_in_sinabs_order() {
        let all: Vec<usize> = (0..9).collect();
        assert_eq!(
            assign_cores(&vec![all.clone(); 4], 9),
            vec![Some(0), Some(1), Some(2), Some(3)]
        );
    }

    #[test]
    fn flow_reassigns_where_greedy_fails() {
        // Greedy first-fit gives layer 0 core 0 and strands layer 1; max-flow moves layer 0.
        let fits = vec![vec![0, 1], vec![0]];
        assert_eq!(assign_cores(&fits, 2), vec![Some(1), Some(0)]);
    }

    #[test]
    fn flow_reports_unmatched() {
        let fits = vec![vec![0], vec![0]];
        let got = assign_cores(&fits, 1);
        assert_eq!(got.iter().filter(|c| c.is_some()).count(), 1);
    }
}
