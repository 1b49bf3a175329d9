//! Akida 1.0 (AKD1000, AKD1500): the HRC runs the input convolution, CNPs run
//! convolutions, FNPs run fully-connected layers (FNP3 with on-chip weights, FNP2 with
//! weights in external memory).
//!
//! Rules follow BrainChip's "1.0 hardware constraints" table; the two mapping modes follow
//! `akida/mapping.py`: Minimal maps once with the fewest NPs; AllNps searches the largest
//! number of filters per CNP and keeps the mapping that needs the fewest hardware
//! sequences, then passes, and among those uses the most NPs. A network that needs more
//! NPs than the device has runs as several passes of one sequence on a multi-pass device
//! (AKD1500), else as several sequences (each reprograms the chip; reported as a note);
//! see [`super::akida_passes`].

use std::collections::BTreeMap;

use super::{check_support, skeleton, AkidaMode, Group, Placement, Violation};
use crate::chip::{Akida, ChipSpec, NpType};
use crate::model::{Layer, Network, Neuron, Op, Padding, PoolKind};

/// Which unit runs a group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Unit {
    Hrc,
    /// A convolution of `filters` filters, at most `cap` per CNP, its input split over
    /// `spatial` NPs per filter block.
    Cnp {
        filters: usize,
        cap: usize,
        spatial: usize,
        /// What one NP's filter memory depends on (see [`CnpMem::bytes`]).
        mem: CnpMem,
        /// Input SRAM bytes of the largest spatial part on one NP.
        input_bytes: u64,
        /// A plain convolution over one input channel (see [`one_channel_split_ok`]).
        one_channel: bool,
    },
    /// A fully-connected layer on an FNP3 (on-chip weights) or an FNP2.
    Fnp {
        on_chip: bool,
        /// Weight bytes (FNP3 SRAM layout, also counted for an FNP2's external memory).
        bytes: u64,
    },
    /// Nothing to place (flatten) or not placeable (already a violation).
    None,
}

/// A CNP layer's filter geometry, for its weight SRAM per NP.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct CnpMem {
    cin: usize,
    k: usize,
    wb: u32,
    separable: bool,
}

impl CnpMem {
    /// Bytes `f` filters take on one NP.
    fn bytes(self, f: usize) -> u64 {
        if self.separable {
            separable_weight_bytes(self.cin, self.k, self.wb, f)
        } else {
            cnp_weight_bytes(self.cin, self.k, self.wb, f)
        }
    }
}

/// Weight bytes a placed unit programs into its NPs, with at most `filter_cap` filters per
/// CNP (the filters split evenly over the filter blocks, each block on `spatial` NPs).
fn unit_bytes(u: &Unit, filter_cap: usize) -> u64 {
    match *u {
        Unit::Cnp {
            filters,
            cap,
            spatial,
            mem,
            ..
        } => {
            let blocks = filters.div_ceil(cap.min(filter_cap).max(1));
            let per = filters.div_ceil(blocks.max(1));
            mem.bytes(per) * (blocks * spatial) as u64
        }
        Unit::Fnp { bytes, .. } => bytes,
        _ => 0,
    }
}

fn act_bits(layer: &Layer) -> Option<u32> {
    match layer.neuron {
        Neuron::Akida { act_bits, .. } => Some(act_bits),
        _ => None,
    }
}

/// Bits of the values a group reads: the network input's, or its source group's output
/// bits, looking through groups with no weights (a flatten ahead of the first
/// fully-connected layer reads the input unchanged: [vde] InputData of 4 bits into a
/// FullyConnected maps on the akida 2.19.3 virtual AKD1000); 32 for raw potentials.
fn input_bits(net: &Network, groups: &[Group], g: &Group) -> u32 {
    let Some(&src) = g.inputs.first() else {
        return net.input_spec.bits;
    };
    let s = &groups[src];
    match group_act_bits(net, s) {
        Some(b) => b,
        None if s.weight_layer(net).is_none() => input_bits(net, groups, s),
        None => 32,
    }
}

/// Output bits of a group: its activation's, wherever in the group it sits (on the weight
/// layer or on a pooling folded after it); `None` when the group outputs raw potentials.
fn group_act_bits(net: &Network, g: &Group) -> Option<u32> {
    g.layers.iter().find_map(|&i| act_bits(&net.layers[i]))
}

fn weight_bits(layer: &Layer, default: u32) -> u32 {
    layer.quant.map(|q| q.weight_bits).unwrap_or(default)
}

/// True for a depthwise convolution (one filter per input channel) with nothing after it
/// on its own path: the first half of a separable layer. Over one input channel that is a
/// plain one-filter convolution without activation, which with the pointwise half after it
/// is the same separable layer ([vde] akida 2.19.3 maps SeparableConvolutional over one
/// input channel as one CNP layer, without the one-channel filter rule of a plain one).
fn is_depthwise(l: &Layer) -> bool {
    matches!(&l.op, Op::Conv2d(c) if c.groups == l.in_shape.c
        && c.out_channels == l.in_shape.c)
        && matches!(l.neuron, Neuron::None)
}

/// True for a pointwise (1x1, stride 1, ungrouped) convolution.
fn is_pointwise(l: &Layer) -> bool {
    matches!(&l.op, Op::Conv2d(c) if c.kernel == [1, 1] && c.stride == [1, 1] && c.groups == 1
        && matches!(c.padding, Padding::Same | Padding::Explicit([0, 0])))
}

/// Merges each depthwise group that feeds only a pointwise group (and that the pointwise
/// group reads alone) into it, as akida's `SeparableConvolutional` runs the pair on one
/// set of CNPs. The merged group lists the pointwise layer first (its name, neurons and
/// output are the layer's), then the depthwise one, then what was folded after it.
pub fn fuse_separable(net: &Network, groups: Vec<Group>) -> Vec<Group> {
    let n = groups.len();
    let mut into = vec![None; n]; // depthwise group -> pointwise group
    for (gi, g) in groups.iter().enumerate() {
        let dw = &net.layers[g.layers[0]];
        if g.layers.len() != 1 || !is_depthwise(dw) || g.outputs.len() != 1 {
            continue;
        }
        let go = g.outputs[0];
        let pw = &net.layers[groups[go].layers[0]];
        if groups[go].inputs == [gi] && is_pointwise(pw) && pw.inputs.len() == 1 {
            into[gi] = Some(go);
        }
    }
    let mut new_index = vec![0; n];
    let mut k = 0;
    for gi in 0..n {
        new_index[gi] = k;
        if into[gi].is_none() {
            k += 1;
        }
    }
    // A fused depthwise group takes the index of its pointwise group.
    for gi in 0..n {
        if let Some(go) = into[gi] {
            new_index[gi] = new_index[go];
        }
    }
    let mut out: Vec<Group> = Vec::with_capacity(k);
    for (gi, g) in groups.iter().enumerate() {
        if into[gi].is_some() {
            continue;
        }
        let fused_dw = (0..n).find(|&d| into[d] == Some(gi));
        let mut layers = g.layers.clone();
        let mut inputs = g.inputs.clone();
        if let Some(d) = fused_dw {
            layers.insert(1, groups[d].layers[0]);
            inputs = groups[d].inputs.clone();
        }
        let mut inputs: Vec<usize> = inputs.iter().map(|&i| new_index[i]).collect();
        inputs.dedup();
        let mut outputs: Vec<usize> = g.outputs.iter().map(|&o| new_index[o]).collect();
        outputs.dedup();
        out.push(Group {
            layers,
            inputs,
            outputs,
        });
    }
    out
}

/// The depthwise half of a fused separable group (see [`fuse_separable`]).
fn depthwise_of(net: &Network, g: &Group) -> Option<usize> {
    let &d = g.layers.get(1)?;
    matches!(net.layers[d].op, Op::Conv2d(_)).then_some(d)
}

/// Weights outside the layer's declared bit width: `weight_bits` violations naming the
/// layer and the first offending value. Akida stores 1-bit weights as {0, 1}; wider ones
/// in two's complement (signed) or from 0 (unsigned). Seeded random weights are drawn
/// inside the range (see `neuron::HwNet`) and are not checked.
fn check_weight_values(layer: &Layer, name: &str, bits: u32, v: &mut Vec<Violation>) {
    let (Some(w), false) = (&layer.weight, layer.drawn) else {
        return;
    };
    let signed = layer.quant.map(|q| q.signed).unwrap_or(true);
    let (lo, hi) = if bits <= 1 {
        (0.0, 1.0)
    } else if signed {
        (
            -(2f64.powi(bits as i32 - 1)),
            2f64.powi(bits as i32 - 1) - 1.0,
        )
    } else {
        (0.0, 2f64.powi(bits as i32) - 1.0)
    };
    if let Some((i, &x)) = w
        .data
        .iter()
        .enumerate()
        .find(|(_, &x)| !((lo..=hi).contains(&f64::from(x.round_ties_even()))))
    {
        v.push(Violation::new(
            "weight_bits",
            Some(name),
            Some(f64::from(x)),
            Some(hi),
            format!(
                "layer `{}` declares {bits}-bit weights ({lo}..{hi}) but holds {x} at flat index {i}",
                layer.name
            ),
        ));
    }
}

/// Maps onto an Akida 1.0 chip.
pub fn map(
    chip: &ChipSpec,
    a: &Akida,
    net: &Network,
    groups: &[Group],
    mode: AkidaMode,
) -> Placement {
    let mut p = skeleton(chip, net, groups);
    p.mode = Some(match mode {
        AkidaMode::Minimal => "minimal".into(),
        AkidaMode::AllNps => "all-nps".into(),
    });
    let mut v = Vec::new();
    check_support(chip, net, groups, &mut v);
    let units: Vec<Unit> = groups
        .iter()
        .enumerate()
        .map(|(gi, g)| classify(a, net, groups, gi, g, &mut v))
        .collect();
    let chosen = match mode {
        AkidaMode::Minimal => allocate(a, &units, a.cnp_max_filters),
        AkidaMode::AllNps => all_nps(a, &units),
    };
    for (gi, g) in groups.iter().enumerate() {
        if depthwise_of(net, g).is_some() {
            p.layers[gi].kind = "separable_conv2d".into();
        }
    }
    if net.input_spec.kind == crate::model::InputKind::Convolutional
        && !net
            .layers
            .first()
            .is_some_and(|l| matches!(l.op, Op::Conv2d(_)))
    {
        v.push(Violation::new(
            "unsupported_layer",
            net.layers.first().map(|l| l.name.as_str()),
            None,
            None,
            "`[input] type = \"convolutional\"` needs a convolution as the first layer (the HRC)",
        ));
    }
    let mut by_type: BTreeMap<String, usize> = BTreeMap::new();
    let mut nps = 0;
    for (gi, unit) in units.iter().enumerate() {
        let gp = &mut p.layers[gi];
        match unit {
            Unit::Hrc => {
                gp.np_types = vec!["hrc".into()];
                gp.sequence = Some(1);
                gp.pass = Some(1);
            }
            Unit::None => {}
            _ => {
                if let Some((seq, ids, role, pass)) = &chosen.placed[gi] {
                    gp.cores = ids.clone();
                    gp.np_types = vec![role.name().to_string(); ids.len()];
                    gp.sequence = Some(*seq);
                    gp.pass = Some(*pass);
                    gp.neurons_per_core = gp.neurons.div_ceil(ids.len().max(1));
                    *by_type.entry(role.name().to_string()).or_default() += ids.len();
                    nps += ids.len();
                }
            }
        }
    }
    for &gi in &chosen.failed {
        let name = groups[gi].name(net);
        let (need, what) = match units[gi] {
            Unit::Cnp {
                filters,
                cap,
                spatial,
                ..
            } => (filters.div_ceil(cap.max(1)) * spatial, "CNP"),
            Unit::Fnp { on_chip: true, .. } => (1, "FNP3"),
            Unit::Fnp { on_chip: false, .. } => (1, "FNP2"),
            _ => (0, "NP"),
        };
        let have = a
            .nps
            .iter()
            .filter(|n| match units[gi] {
                Unit::Cnp { .. } => {
                    n.types.contains(&NpType::Cnp1) || n.types.contains(&NpType::Cnp2)
                }
                Unit::Fnp { on_chip: true, .. } => n.types.contains(&NpType::Fnp3),
                _ => n.types.contains(&NpType::Fnp2),
            })
            .count();
        let constraint = if what == "FNP2" { "fnp2_count" } else { "nps" };
        v.push(Violation::new(
            constraint,
            Some(name),
            Some(need as f64),
            Some(have as f64),
            format!("layer `{name}` needs {need} {what}(s); the chip has {have}"),
        ));
    }
    for &(gi, per) in &chosen.refused {
        let name = groups[gi].name(net);
        let filters = match units[gi] {
            Unit::Cnp { filters, .. } => filters,
            _ => 0,
        };
        v.push(Violation::new(
            "one_channel_filters",
            Some(name),
            Some(per as f64),
            None,
            format!(
                "layer `{name}` convolves one input channel with {filters} filters, {per} per NP; with one input channel and more than 16 filters the vendor needs an even number of groups of 8 filters on every NP"
            ),
        ));
    }
    p.resources.cores = nps;
    p.resources.nps = Some(nps);
    p.resources.sequences = Some(chosen.sequences.max(1));
    p.resources.nps_by_type = Some(by_type);
    p.resources.hrc = Some(units.iter().filter(|u| matches!(u, Unit::Hrc)).count());
    let bytes: Vec<u64> = units
        .iter()
        .map(|u| unit_bytes(u, chosen.filter_cap))
        .collect();
    p.resources.passes = Some(super::akida_passes::passes(a, &p.layers, &bytes));
    for (gp, u) in p.layers.iter_mut().zip(&units) {
        gp.np_weight_bytes = np_weight_bytes(u, chosen.filter_cap);
        if let Unit::Cnp { input_bytes, .. } = *u {
            gp.np_input_bytes = Some(input_bytes);
        }
    }
    if a.multi_pass && chosen.passes > 1 {
        p.notes.push(format!(
            "the network runs as {} hardware passes of one sequence: the NPs are reprogrammed between passes in every inference",
            chosen.passes
        ));
    }
    if chosen.sequences > 1 {
        p.notes.push(format!(
            "the network needs {} hardware sequences: each reprograms the chip, and hardware-only mode would refuse it",
            chosen.sequences
        ));
    }
    p.violations = v;
    p
}

fn classify(
    a: &Akida,
    net: &Network,
    groups: &[Group],
    gi: usize,
    g: &Group,
    v: &mut Vec<Violation>,
) -> Unit {
    let Some(w) = g.weight_layer(net) else {
        return Unit::None;
    };
    let layer = &net.layers[w];
    let name = g.name(net).to_string();
    let dw = depthwise_of(net, g).map(|d| &net.layers[d]);
    if let Op::Conv2d(c) = &layer.op {
        if c.groups != 1 {
            v.push(Violation::new(
                "groups",
                Some(&name),
                Some(c.groups as f64),
                Some(1.0),
                format!(
                    "Akida 1.0 runs a grouped convolution only as the depthwise half of a separable layer (depthwise with one filter per channel, then a 1x1 convolution that reads it alone); `{}` has groups = {}",
                    layer.name, c.groups
                ),
            ));
        }
        if c.dilation != [1, 1] {
            super::check_plain_conv(c, &name, v);
        }
    }
    for l in std::iter::once(layer).chain(dw) {
        let default = if g.inputs.is_empty() && net.hrc_input() && dw.is_none() {
            a.hrc_weight_bits
        } else {
            4
        };
        check_weight_values(l, &name, weight_bits(l, default), v);
    }
    let mut push = |c: &str, need: Option<f64>, lim: Option<f64>, msg: String| {
        v.push(Violation::new(c, Some(&name), need, lim, msg));
    };
    let last_neuron = net.layers[*g.layers.last().unwrap()].neuron.clone();
    let bits_out = act_bits(layer).or(match last_neuron {
        Neuron::Akida { act_bits, .. } => Some(act_bits),
        _ => None,
    });
    if let Some(b) = bits_out {
        if !a.act_bits.contains(&b) {
            push(
                "activation_bits",
                Some(b as f64),
                None,
                format!("{b}-bit activations are not one of {:?}", a.act_bits),
            );
        }
    }
    let pools: Vec<&Layer> = g.layers[1..].iter().map(|&i| &net.layers[i]).collect();
    let has_max_pool = pools
        .iter()
        .any(|l| matches!(&l.op, Op::Pool(p) if p.kind == PoolKind::Max));
    match &layer.op {
        Op::Conv2d(c) if g.inputs.is_empty() && net.hrc_input() && dw.is_none() => {
            // The HRC: input conversion complex.
            let k = c.kernel[0];
            if c.kernel[0] != c.kernel[1] {
                push(
                    "square_kernel",
                    None,
                    None,
                    format!("HRC kernel {}x{} is not square", c.kernel[0], c.kernel[1]),
                );
            } else if !a.hrc_kernels.contains(&k) {
                push(
                    "kernel_size",
                    Some(k as f64),
                    None,
                    format!("HRC kernel {k} is not one of {:?}", a.hrc_kernels),
                );
            }
            let s = c.stride[0].max(c.stride[1]);
            if c.stride[0] != c.stride[1] || s > a.hrc_max_stride {
                push(
                    "stride",
                    Some(s as f64),
                    Some(a.hrc_max_stride as f64),
                    format!(
                        "HRC stride {:?} must be square and at most {}",
                        c.stride, a.hrc_max_stride
                    ),
                );
            }
            if !matches!(c.padding, Padding::Same | Padding::Explicit([0, 0])) {
                push(
                    "padding",
                    None,
                    None,
                    "HRC padding must be `same` or `valid`".into(),
                );
            }
            let cin = layer.in_shape.c;
            if !a.hrc_input_channels.contains(&cin) {
                push(
                    "input_channels",
                    Some(cin as f64),
                    None,
                    format!(
                        "HRC input has {cin} channels; it takes {:?}",
                        a.hrc_input_channels
                    ),
                );
            }
            let (h, wd) = (layer.in_shape.h, layer.in_shape.w);
            if h < a.hrc_min_input || wd < a.hrc_min_input {
                push(
                    "input_size",
                    Some(h.min(wd) as f64),
                    Some(a.hrc_min_input as f64),
                    format!(
                        "HRC input {h}x{wd} is smaller than {} in a dimension",
                        a.hrc_min_input
                    ),
                );
            }
            // [vde] "Input first dimension size cannot be smaller than kernel size": akida's
            // first dimension is our h; a narrower w than the kernel maps (probed 8x5, k 7).
            if h < k {
                push(
                    "input_smaller_than_kernel",
                    Some(h as f64),
                    Some(k as f64),
                    format!("HRC input height {h} is smaller than its {k}x{k} kernel"),
                );
            }
            if wd > a.hrc_max_input_width {
                push(
                    "input_size",
                    Some(wd as f64),
                    Some(a.hrc_max_input_width as f64),
                    format!("HRC input width {wd} exceeds {}", a.hrc_max_input_width),
                );
            }
            if let Some(&(_, _, maxf)) = a.hrc_max_filters.iter().find(|e| e.0 == cin && e.1 == k) {
                if c.out_channels > maxf {
                    push(
                        "filters",
                        Some(c.out_channels as f64),
                        Some(maxf as f64),
                        format!(
                            "HRC {k}x{k} with {cin} input channel(s) takes at most {maxf} filters"
                        ),
                    );
                }
            }
            let wb = weight_bits(layer, a.hrc_weight_bits);
            if wb > a.hrc_weight_bits {
                push(
                    "weight_bits",
                    Some(wb as f64),
                    Some(a.hrc_weight_bits as f64),
                    format!("HRC weights are {} bits at most", a.hrc_weight_bits),
                );
            }
            // [vde] "With max pooling, output second dimension size must be at least 2": the
            // pooled output's w (probed: 12x5 -> conv 4x2 -> pool 2x1 refused, 5x12 maps).
            if let Some(pl) = pools
                .iter()
                .find(|l| matches!(&l.op, Op::Pool(p) if p.kind == PoolKind::Max))
            {
                // The pool's own output: a flatten folded after it would read 1 wide ([vde]
                // 16x43 -> 3x3 s3 valid -> 1x1 pool -> FullyConnected maps).
                let out_w = pl.out_shape.w;
                if out_w < 2 {
                    push(
                        "pool_larger_than_input",
                        Some(out_w as f64),
                        Some(2.0),
                        format!(
                            "HRC max pooling `{}` leaves an output {out_w} wide; the HRC needs at least 2",
                            pl.name
                        ),
                    );
                }
            }
            for pl in &pools {
                if let Op::Pool(pool) = &pl.op {
                    if pool.kind == PoolKind::Max
                        && (!a.hrc_pool_sizes.contains(&pool.kernel) || pool.stride != pool.kernel)
                    {
                        push(
                            "pool_size",
                            Some(pool.kernel[0].max(pool.kernel[1]) as f64),
                            None,
                            format!(
                                "HRC max pooling `{}` must be one of {:?} with stride == size",
                                pl.name, a.hrc_pool_sizes
                            ),
                        );
                    }
                } else if matches!(pl.op, Op::GlobalAvgPool) {
                    push(
                        "pool_size",
                        None,
                        None,
                        format!(
                            "the HRC does not run global average pooling (`{}`)",
                            pl.name
                        ),
                    );
                }
            }
            Unit::Hrc
        }
        Op::Conv2d(pw) => {
            // A fused separable layer takes its geometry from its depthwise half.
            let conv_l = dw.unwrap_or(layer);
            let c = match &conv_l.op {
                Op::Conv2d(c) => c,
                _ => pw,
            };
            if g.inputs.is_empty() && dw.is_some() && net.hrc_input() {
                push(
                    "unsupported_layer",
                    None,
                    None,
                    "the HRC (InputConvolutional) runs plain convolutions, not separable ones; give `[input] type = \"data\"`".into(),
                );
            }
            if g.inputs.is_empty() && net.input_spec.bits > a.fnp_max_input_bits {
                push(
                    "input_bits",
                    Some(net.input_spec.bits as f64),
                    Some(a.fnp_max_input_bits as f64),
                    format!(
                        "InputData of {} bits feeds a CNP; CNPs take unsigned inputs of at most {} bits",
                        net.input_spec.bits, a.fnp_max_input_bits
                    ),
                );
            }
            let k = c.kernel[0];
            if c.kernel[0] != c.kernel[1] {
                push(
                    "square_kernel",
                    None,
                    None,
                    format!("kernel {}x{} is not square", c.kernel[0], c.kernel[1]),
                );
            } else if !a.cnp_kernels.contains(&k) {
                push(
                    "kernel_size",
                    Some(k as f64),
                    None,
                    format!("CNP kernel {k} is not one of {:?}", a.cnp_kernels),
                );
            }
            let s = c.stride[0];
            if c.stride[0] != c.stride[1] || !a.cnp_strides.contains(&s) {
                push(
                    "stride",
                    Some(c.stride[0].max(c.stride[1]) as f64),
                    None,
                    format!(
                        "CNP stride {:?} is not one of {:?}",
                        c.stride, a.cnp_strides
                    ),
                );
            } else if s > 1 && k != 3 {
                push(
                    "stride",
                    Some(s as f64),
                    Some(1.0),
                    format!("CNP stride {s} is only allowed with 3x3 kernels (kernel {k})"),
                );
            }
            // [vde] "Only padding same is supported", also for a 1x1 kernel where `valid`
            // computes the same thing (akida 2.19.3, virtual AKD1000, Padding.Valid at 1x1 and
            // 3x3 refused).
            if !matches!(c.padding, Padding::Same) {
                push(
                    "padding",
                    None,
                    None,
                    "CNP convolutions use `same` padding only (the vendor refuses `valid` even for a 1x1 kernel)".into(),
                );
            }
            for pl in &pools {
                if let Op::Pool(pool) = &pl.op {
                    if pool.kind == PoolKind::Max
                        && (pool.kernel != [2, 2]
                            || !(pool.stride == [1, 1] || pool.stride == [2, 2]))
                    {
                        push(
                            "pool_size",
                            Some(pool.kernel[0].max(pool.kernel[1]) as f64),
                            Some(2.0),
                            format!(
                                "CNP max pooling `{}` must be 2x2 with stride 1 or 2",
                                pl.name
                            ),
                        );
                    }
                }
            }
            if has_max_pool {
                let feeds_fc = g.outputs.iter().any(|&o| {
                    groups[o]
                        .weight_layer(net)
                        .is_some_and(|wl| matches!(net.layers[wl].op, Op::Linear(_)))
                });
                if g.outputs.is_empty() || feeds_fc {
                    push("pool_position", None, None, "a convolution with max pooling cannot be the last layer or feed a fully-connected layer".into());
                }
            }
            let wb = weight_bits(layer, 4);
            if !a.cnp_weight_bits.contains(&wb) {
                push(
                    "weight_bits",
                    Some(wb as f64),
                    Some(*a.cnp_weight_bits.iter().max().unwrap() as f64),
                    format!("CNP weights must be {:?} bits", a.cnp_weight_bits),
                );
            } else if dw.is_some() && wb < 2 {
                // [vde] "Separable CNP weights bitwidth must be 2 or 4" (akida 2.19.3,
                // virtual AKD1000: 1-bit SeparableConvolutional refused, 2 and 4 map).
                push(
                    "weight_bits",
                    Some(wb as f64),
                    Some(2.0),
                    format!("separable CNP weights must be 2 or 4 bits, not {wb}"),
                );
            }
            // [vde] "When using Global Average Pooling, the output of the convolution must
            // have at least 3 rows": akida's second dimension, our w (akida 2.19.3, virtual
            // AKD1000: conv outputs 8x2, 3x2 and 5x1 (h x w) refused; 2x8, 2x3 and 1x5 map).
            if let Some(gp) = pools.iter().find(|l| matches!(l.op, Op::GlobalAvgPool)) {
                let ow = layer.out_shape.w;
                if ow < 3 {
                    push(
                        "gap_input_width",
                        Some(ow as f64),
                        Some(3.0),
                        format!(
                            "global average pooling `{}` needs a convolution output at least 3 wide; this one is {ow}",
                            gp.name
                        ),
                    );
                }
            }
            let in_shape = conv_l.in_shape;
            let cin = in_shape.c;
            let mem = CnpMem {
                cin,
                k,
                wb,
                separable: dw.is_some(),
            };
            let bytes = |f: usize| mem.bytes(f);
            let one = bytes(1);
            if one > a.np_weight_memory_bytes {
                push(
                    "cnp_weight_memory",
                    Some(one as f64),
                    Some(a.np_weight_memory_bytes as f64),
                    format!(
                        "one {k}x{k}x{cin} filter at {wb} bits takes {one} B of NP weight SRAM; an NP has {}",
                        a.np_weight_memory_bytes
                    ),
                );
            }
            let filters = pw.out_channels;
            // The vendor splits a layer's filters evenly, ceil(F / n) per NP, and takes the
            // fewest NPs n whose share fits (the packing is not monotone in the filter
            // count: at 1024 channels 72 separable filters fit one NP, 69 do not).
            let limit = a.cnp_max_filters.max(1);
            let cap = (1..=filters.max(1))
                .map(|n| filters.div_ceil(n))
                .find(|&f| f <= limit && bytes(f) <= a.np_weight_memory_bytes)
                .unwrap_or(1);
            let in_bits = input_bits(net, groups, g);
            let (spatial, input_bytes) = spatial_split(a, in_shape, k, in_bits);
            check_cnp_pools(a, &pools, c, in_shape, spatial, &mut push);
            Unit::Cnp {
                filters,
                cap,
                spatial,
                mem,
                input_bytes,
                one_channel: cin == 1 && dw.is_none(),
            }
        }
        Op::Linear(l) => {
            let n_in = layer.in_shape.len();
            if n_in > a.fnp_max_inputs {
                push(
                    "fnp_inputs",
                    Some(n_in as f64),
                    Some(a.fnp_max_inputs as f64),
                    format!("flattened input of {n_in} exceeds {}", a.fnp_max_inputs),
                );
            }
            let wb = weight_bits(layer, 4);
            if !a.fnp_weight_bits.contains(&wb) {
                push(
                    "weight_bits",
                    Some(wb as f64),
                    Some(*a.fnp_weight_bits.iter().max().unwrap() as f64),
                    format!("FNP weights must be {:?} bits", a.fnp_weight_bits),
                );
            }
            let in_bits = input_bits(net, groups, g);
            if in_bits > a.fnp_max_input_bits {
                push(
                    "fnp_input_bits",
                    Some(in_bits as f64),
                    Some(a.fnp_max_input_bits as f64),
                    format!(
                        "input activations of {in_bits} bits; an FNP takes at most {}",
                        a.fnp_max_input_bits
                    ),
                );
            }
            let _ = gi;
            let bytes = fnp3_bytes(n_in, l.out_features, wb);
            Unit::Fnp {
                on_chip: bytes <= a.np_weight_memory_bytes,
                bytes,
            }
        }
        _ => Unit::None,
    }
}

/// The CNP's pooling refusals that depend on the input and on the spatial split, each as
/// the akida 2.19.3 engine words it (probed on the virtual AKD1000, 3x3 convs):
/// - "Pooling size cannot be greater than input dimensions": a max pool wider or taller than
///   the convolution's input (1x4 and 4x1 inputs refused, 2x2 maps, also at stride 2);
/// - "Cannot have convolution stride > 1 and max pooling if the layer is mapped on multiple
///   NPs" and "Cannot have pooling size > pooling stride if the layer is mapped spatially on
///   multiple NPs": only a spatial split counts (64x16x8 at stride 2 with a 2x2 pool is
///   refused on 2 NPs; the same layer split over 16 or 64 NPs by filters maps);
/// - "With average pooling, input height cannot exceed 32": global average pooling takes
///   no split of the first dimension (our h; 33x16 refused, 16x300 maps on 2 NPs).
fn check_cnp_pools(
    a: &Akida,
    pools: &[&Layer],
    c: &crate::model::Conv2d,
    in_shape: crate::model::Shape,
    spatial: usize,
    push: &mut impl FnMut(&str, Option<f64>, Option<f64>, String),
) {
    for pl in pools {
        match &pl.op {
            Op::Pool(pool) if pool.kind == PoolKind::Max => {
                let (ph, pw) = (pool.kernel[0], pool.kernel[1]);
                if ph > in_shape.h || pw > in_shape.w {
                    push(
                        "pool_larger_than_input",
                        Some(ph.max(pw) as f64),
                        Some(in_shape.h.min(in_shape.w) as f64),
                        format!(
                            "max pooling `{}` ({ph}x{pw}) is larger than the layer's {}x{} input",
                            pl.name, in_shape.h, in_shape.w
                        ),
                    );
                }
                if spatial > 1 {
                    let stride = c.stride[0].max(c.stride[1]);
                    if stride > 1 {
                        push(
                            "pool_spatial_split",
                            Some(spatial as f64),
                            Some(1.0),
                            format!(
                                "stride {stride} with max pooling `{}` cannot be split spatially; the {}x{}x{} input needs {spatial} NPs",
                                pl.name, in_shape.h, in_shape.w, in_shape.c
                            ),
                        );
                    }
                    if pool.kernel[0] > pool.stride[0] || pool.kernel[1] > pool.stride[1] {
                        push(
                            "pool_spatial_split",
                            Some(spatial as f64),
                            Some(1.0),
                            format!(
                                "max pooling `{}` with a window larger than its stride cannot be split spatially; the {}x{}x{} input needs {spatial} NPs",
                                pl.name, in_shape.h, in_shape.w, in_shape.c
                            ),
                        );
                    }
                }
            }
            Op::GlobalAvgPool if in_shape.h > a.cnp_max_width => push(
                "gap_input_height",
                Some(in_shape.h as f64),
                Some(a.cnp_max_width as f64),
                format!(
                    "global average pooling `{}` takes an input at most {} high; this one is {}",
                    pl.name, a.cnp_max_width, in_shape.h
                ),
            ),
            _ => {}
        }
    }
}

/// Bits a weight occupies in NP SRAM, as the akida 2.19.3 engine reports it in the
/// `mem_info` of mapped layers (1 -> 1, 2 -> 2, 4 -> 6).
fn stored_bits(wb: u32) -> u64 {
    match wb {
        4 => 6,
        b => b as u64,
    }
}

/// Inputs of a fully-connected layer take FNP weight SRAM in blocks of this many: probed on
/// the akida 2.19.3 virtual AKD1000 (`mem_info` of FullyConnected layers at 1..39, 48, 56,
/// 64, 80, 100, 128, 200 and 256 inputs, 1, 2 and 4 bits), a unit takes
/// `16 + ceil(n_in / 32) * 32 * bits / 8` bytes (4 bits: 40 B from 1 to 32 inputs, 64 B at
/// 33..64, 112 B at 100 and 128, 184 B at 200).
pub const FNP_INPUT_BLOCK: usize = 32;

/// SRAM bytes a fully-connected layer takes on an FNP3: `units * (n_in * bits / 8 + 16)`
/// with `n_in` rounded up to [`FNP_INPUT_BLOCK`] (that raw size is the engine's
/// `mem_info.weight_size`), packed 48 bits per 50-bit word (akida `virtual_devices.py`), in
/// 4-byte words. The packed size is what must fit the NP: [vde] at 2 inputs, 4 bits, 1025
/// units (41,000 B raw, 42,712 packed) map on an FNP3 and 1100 (44,000 raw, 45,836 packed,
/// over the 44,800 B) go to an FNP2.
pub fn fnp3_bytes(n_in: usize, units: usize, wb: u32) -> u64 {
    let n_in = n_in.div_ceil(FNP_INPUT_BLOCK) * FNP_INPUT_BLOCK;
    let raw = units as u64 * ((n_in as u64 * stored_bits(wb)).div_ceil(8) + 16);
    (50 * raw.div_ceil(4)).div_ceil(48) * 4
}

/// SRAM bytes `f` filters of a `k x k x cin` convolution take on one CNP, as the akida
/// 2.19.3 engine reports them (`NP.mem_info.weight_size` of mapped layers, probed over
/// kernels 1/3/5/7, 1/2/4-bit weights, 2..100 input channels and 8..504 filters; the layout
/// itself is not published). Filters are allocated in groups of 8; each input channel holds
/// its filters' taps at a per-(kernel, bits) width, in blocks of 50 B (1- and 2-bit weights)
/// or 100 B (4-bit); see [`cnp_tap_bits`]. This reproduces every probed `weight_size` and
/// the vendor's refusals (3x3 at 4 bits over 512 channels; 1x1 and 3x3 at 1-2 bits over
/// 1024; 7x7 at 4 bits over 200).
pub fn cnp_weight_bytes(cin: usize, k: usize, wb: u32, f: usize) -> u64 {
    let f = f.div_ceil(8) as u64 * 8;
    let block_bits: u64 = if wb >= 4 { 800 } else { 400 };
    // Tap widths are multiples of 1/8 bit (37.5 and 262.5 bits at 4 bits).
    let bits8 = f * cnp_tap_bits8(k, wb);
    let blocks = bits8.div_ceil(8 * block_bits);
    cin as u64 * blocks * block_bits / 8
}

/// Bits (times 8) one filter takes per input channel on a CNP, probed per kernel and weight
/// width on the akida 2.19.3 engine ([`cnp_weight_bytes`]): 1x1: 2, 2, 4; 3x3: 10, 20, 37.5;
/// 5x5: 25, 50, 100; 7x7: 50, 100, 262.5 (1, 2, 4 bits). Kernels and widths between the
/// probed ones (3-bit, even kernels) take the next probed width up.
fn cnp_tap_bits8(k: usize, wb: u32) -> u64 {
    let col = match wb {
        0..=1 => 0,
        2 => 1,
        _ => 2,
    };
    let row: [u64; 3] = match k {
        0..=1 => [16, 16, 32],
        2..=3 => [80, 160, 300],
        4..=5 => [200, 400, 800],
        _ => [400, 800, 2100],
    };
    // Beyond 7x7 (refused by the kernel rule anyway): scale the 7x7 width by the taps.
    let scale = if k > 7 {
        (k * k).div_ceil(49) as u64
    } else {
        1
    };
    row[col] * scale
}

/// How many NPs one filter block of a CNP layer is split over spatially: the fewest parts
/// `n_h x n_w` (akida's first dimension, our `h`, in at most `cnp_max_width` rows; the second
/// in at most `cnp_max_height` columns) whose largest part fits the NP's input SRAM; among
/// equally many, the fewest column parts. A part on a split axis takes `(k - 1) / 2` extra
/// rows or columns per inner edge: `(k - 1) / 2` when the axis is cut in two, `k - 1` when it
/// is cut in three or more (a middle part has two inner edges). A part is stored column by
/// column: per column, each channel's rows packed into whole bytes, `ceil(rows * bits / 8)`,
/// and the channels of a column rounded up to 4 B; so `cols * roundup4(c * ceil(rows * bits
/// / 8))` bytes. Probed on akida 2.19.3, virtual AKD1000 (`mem_info.input_size` and the
/// spatial partitions of single `Conv2D` layers over `InputData`): 8 channels x 10 columns
/// take 80 B for 1..8 rows at 1 bit and 160 B for 9..16, 80 B per 2 rows at 4 bits; 10 x 10
/// at 4 bits takes 80, 120, 160, 200, 280, 360, 480 B for 1, 2, 3, 4, 5, 7, 9 channels
/// (1 bit: 40 B for 1 or 2 channels); 64 x 24 x 100 at 3x3 splits into 2 x 50 columns, each
/// taking 51 columns. 256 x 89 x 296 at 1 bit, 1x1 -> 12 x 2 parts of 8 rows (24 NPs; a
/// bit-for-bit `rows x cols x c x bits` model found 20). The rule matched the vendor's exact
/// split on 120 of 120 random layers it was written from and on 120 of 120 held out
/// (8..160 x 8..300 x 3..300 channels, kernels 1..7, 1..4 bits), and on 60 of 60 separable
/// and stride-2 layers; the previous `rows x cols x c x bits` model with even rows and `k - 1`
/// halo matched the NP count on 105 and 105 of them. Returns the NP count and the input bytes
/// of the largest part (for the memory budget).
fn spatial_split(a: &Akida, s: crate::model::Shape, k: usize, bits: u32) -> (usize, u64) {
    let min_h = s.h.div_ceil(a.cnp_max_width.max(1)).max(1);
    let min_w = s.w.div_ceil(a.cnp_max_height.max(1)).max(1);
    let part = |len: usize, n: usize| {
        let halo = match n {
            0 | 1 => 0,
            2 => k.saturating_sub(1) / 2,
            _ => k.saturating_sub(1),
        };
        len.div_ceil(n.max(1)) + halo
    };
    let part_bytes = |nh: usize, nw: usize| {
        let rows = part(s.h, nh);
        let cols = part(s.w, nw);
        let column = (s.c * (rows * bits as usize).div_ceil(8)).next_multiple_of(4);
        (cols * column) as u64
    };
    let Some(sram) = a.np_input_memory_bytes else {
        return (min_h * min_w, part_bytes(min_h, min_w));
    };
    let mut best: Option<(usize, u64)> = None;
    for nw in min_w..=s.w.max(1) {
        if best.is_some_and(|(n, _)| nw * min_h >= n) {
            break;
        }
        if let Some(nh) = (min_h..=s.h.max(1)).find(|&nh| part_bytes(nh, nw) <= sram) {
            if best.is_none_or(|(n, _)| nh * nw < n) {
                best = Some((nh * nw, part_bytes(nh, nw)));
            }
        }
    }
    // An input too deep for any split: the weight memory rules refuse such layers anyway.
    best.unwrap_or((s.h * s.w, part_bytes(s.h.max(1), s.w.max(1))))
}

/// SRAM bytes `f` filters of a separable layer (depthwise `k x k` over `cin` channels, then
/// pointwise `cin -> f`) take on one CNP, in 50-bit words of 48 data bits, as the akida
/// 2.19.3 engine reports them (`mem_info.weight_size` of `SeparableConvolutional` layers;
/// the layout itself is not published). The depthwise kernels of all channels take
/// [`depthwise_half_words`] each, rounded up to a whole number of words and then to a
/// multiple of 8 words; each channel's pointwise weights take [`pointwise_words`]. At 4 bits
/// and 3x3 that is 1 word a channel plus the pointwise words, so 1024 channels fit 64
/// filters per NP (65 need 8 words per channel, more than the 7 that 44,800 B hold) and 512
/// fit 152. The round-up to 8 words explains the vendor's 63 B floor at 2 channels and its
/// extra 25 B at 100 channels. 4-bit sizes were probed at 64, 256 and 1024 channels for every
/// filter count 1..80 and at 150..204 filters over 256 channels. 2-bit sizes (re-probed
/// on akida 2.19.3, virtual AKD1000) cover 256 channels x 1..80 filters at 3x3/5x5/7x7, and
/// 1..256 channels at 8 filters: 3x3 takes half a word a channel (64 channels: 600 B, 65:
/// 657 B). The rule matched 300 of 300 random layers (1..300 channels, 1..200 filters, 2 and
/// 4 bits, 3x3..7x7, the per-NP filter share where a layer splits).
pub fn separable_weight_bytes(cin: usize, k: usize, wb: u32, f: usize) -> u64 {
    let dw = (cin as u64 * depthwise_half_words(k, wb))
        .div_ceil(2)
        .next_multiple_of(8);
    ((dw + cin as u64 * pointwise_words(f, wb)) * 50).div_ceil(8)
}

/// Half words one input channel's depthwise `k x k` kernel takes in a separable layer's
/// weight SRAM ([`separable_weight_bytes`]), probed on akida 2.19.3: at 4 bits 2, 6, 14
/// (3x3, 5x5, 7x7), at 2 bits 1, 2, 6. 1-bit separable layers are refused (`weight_bits`);
/// ASSUMPTION: 1 bit takes the 2-bit size and 3 bits the 4-bit one, and kernels between
/// the probed ones the next probed size up.
pub fn depthwise_half_words(k: usize, wb: u32) -> u64 {
    let col = usize::from(wb >= 3);
    let row: [u64; 2] = match k {
        0..=3 => [1, 2],
        4..=5 => [2, 6],
        6..=7 => [6, 14],
        // Beyond 7x7 (refused by the kernel rule anyway): scale the 7x7 size by the taps.
        _ => {
            let s = (k * k).div_ceil(49) as u64;
            [6 * s, 14 * s]
        }
    };
    row[col]
}

/// Data bits of one NP weight SRAM word: 48 of every 50 ([vd], the FNP3 and separable
/// layouts above).
pub const WORD_DATA_BITS: u64 = 48;

/// Words one input channel's depthwise `k x k` kernel is read in per event by the cost model
/// (`engine::akida_cost`); at 4 bits the same as its SRAM share. At 2 bits the SRAM packs
/// tighter ([`depthwise_half_words`]); the per-event read cost at 2 bits is not probed.
pub fn depthwise_words(k: usize, wb: u32) -> u64 {
    let wb = wb.clamp(1, 4) as u64;
    match (k, wb) {
        (0..=3, 4) => 1,
        (4..=5, 4) => 3,
        (_, 4) => 7,
        _ => ((k * k) as u64 * wb).div_ceil(WORD_DATA_BITS),
    }
}

/// Words one input channel's pointwise weights to `f` filters take in a separable layer:
/// `8 * wb` bits per group of 8 filters, plus 16 bits for a last partial group at 4 bits and
/// 32 at 2 bits (both probed on akida 2.19.3: at 2 bits 9..15 filters take 2 words, 16 and
/// 24 one; [`separable_weight_bytes`]). ASSUMPTION: `4 * wb` bits at 1 and 3 bits.
pub fn pointwise_words(f: usize, wb: u32) -> u64 {
    let wb = wb.clamp(1, 4) as u64;
    let groups = f.div_ceil(8) as u64;
    let partial = match (f.is_multiple_of(8), wb) {
        (true, _) => 0,
        (false, 2) => 32,
        (false, _) => 4 * wb,
    };
    (groups * 8 * wb + partial).div_ceil(WORD_DATA_BITS)
}

/// Words one input channel's taps to `f` filters of a `k x k` convolution take on a CNP
/// ([`cnp_weight_bytes`]: filters in groups of 8, the probed tap width per filter).
pub fn cnp_channel_words(k: usize, wb: u32, f: usize) -> u64 {
    let bits8 = f.div_ceil(8) as u64 * 8 * cnp_tap_bits8(k, wb);
    bits8.div_ceil(8 * WORD_DATA_BITS)
}

/// Words the weights from one input to `units` outputs of a fully-connected layer take on
/// an FNP ([`fnp3_bytes`]: `stored_bits` per weight).
pub fn fnp_input_words(units: usize, wb: u32) -> u64 {
    (units as u64 * stored_bits(wb)).div_ceil(WORD_DATA_BITS)
}

/// Weight SRAM bytes on a placed unit's fullest NP, with at most `filter_cap` filters per
/// CNP; `None` where no NP weight SRAM holds the weights (HRC, FNP2).
fn np_weight_bytes(u: &Unit, filter_cap: usize) -> Option<u64> {
    match *u {
        Unit::Cnp {
            filters, cap, mem, ..
        } => {
            let blocks = filters.div_ceil(cap.min(filter_cap).max(1));
            Some(mem.bytes(filters.div_ceil(blocks.max(1))))
        }
        Unit::Fnp {
            on_chip: true,
            bytes,
        } => Some(bytes),
        _ => None,
    }
}

/// The vendor's AllNps search (`akida/mapping.py` `_map_search`, akida 2.19.3): start from
/// the minimal mapping, then bisect the most filters per CNP between 0 and
/// `cnp_max_filters`, keeping a cap whenever its mapping is at least as good as the best so
/// far (more layers mapped, then fewer sequences, then fewer passes, then at least as many
/// NPs) and moving up otherwise. Followed step by step, not as "the smallest cap that
/// works": the one-channel rule ([`one_channel_split_ok`]) makes what maps non-monotone in
/// the cap, and the vendor's path decides ([vde] 24 filters over one channel: 2 NPs of 12).
fn all_nps(a: &Akida, units: &[Unit]) -> Allocation {
    let score = |t: &Allocation| {
        (
            std::cmp::Reverse(t.failed.len() + t.refused.len()),
            std::cmp::Reverse(t.sequences),
            std::cmp::Reverse(t.passes),
        )
    };
    let mut best = allocate(a, units, a.cnp_max_filters);
    if !units.iter().any(|u| matches!(u, Unit::Cnp { .. })) {
        return best;
    }
    let (mut lo, mut hi) = (0usize, a.cnp_max_filters);
    while lo + 2 <= hi {
        let cur = (lo + hi) / 2;
        let t = allocate(a, units, cur);
        let better = match score(&t).cmp(&score(&best)) {
            std::cmp::Ordering::Greater => true,
            std::cmp::Ordering::Less => false,
            std::cmp::Ordering::Equal => t.nps >= best.nps,
        };
        if better {
            best = t;
            hi = cur;
        } else {
            lo = cur;
        }
    }
    best
}

/// Whether a plain convolution over ONE input channel may put `per` filters on each of its
/// NPs (the last holding the rest): with more than 16 filters in the layer, every NP must
/// hold an even number of groups of 8. [vde] akida 2.19.3, virtual AKD1000, `Conv2D` over
/// 16x16x1 at every filter count 1..40 and every `cnp_max_filters` 1..F: "With one input
/// channel, the number of neurons per NP / 8 must be even" unless F <= 16 or every NP holds
/// 9..16, 25..32, ... filters (24 as 12 + 12 maps, as 8 + 8 + 8 or 24 is refused; 17 never
/// maps; 32 as 11 + 11 + 10 or 16 + 16 or 32 maps). Separable layers and two or more input
/// channels map at every count.
fn one_channel_split_ok(filters: usize, per: usize) -> bool {
    if filters <= 16 {
        return true;
    }
    let per = per.clamp(1, filters);
    let n = filters.div_ceil(per);
    let per = filters.div_ceil(n);
    let last = filters - per * (n - 1);
    let even = |f: usize| f.div_ceil(8).is_multiple_of(2);
    even(per) && even(last)
}

/// Where one group landed: (sequence, NP ids, role, pass within the sequence).
type Placed = (usize, Vec<usize>, NpType, usize);

/// Result of packing the groups into hardware sequences and passes.
struct Allocation {
    /// Most filters per CNP this packing allowed.
    filter_cap: usize,
    sequences: usize,
    /// Hardware passes over all sequences (one per sequence on a chip without multi-pass).
    passes: usize,
    /// Per group, where it landed.
    placed: Vec<Option<Placed>>,
    /// Groups that cannot be placed even on an empty chip.
    failed: Vec<usize>,
    /// One-channel convolutions whose filter split the vendor refuses
    /// ([`one_channel_split_ok`]), with the filters per NP.
    refused: Vec<(usize, usize)>,
    /// NPs placed, over all sequences and passes.
    nps: usize,
}

/// Preference rank of an NP for a role: take NPs that can do nothing else first, so the
/// scarce FNP-capable slots stay free for fully-connected layers.
fn rank(types: &[NpType], role: NpType) -> Option<(u8, u8)> {
    let can = match role {
        NpType::Cnp1 | NpType::Cnp2 => {
            types.contains(&NpType::Cnp1) || types.contains(&NpType::Cnp2)
        }
        r => types.contains(&r),
    };
    if !can {
        return None;
    }
    let scarce = types.contains(&NpType::Fnp3) as u8 + 2 * types.contains(&NpType::Fnp2) as u8;
    // The vendor engine fills the CNP1-only slots first.
    Some((scarce, types.len() as u8))
}

fn take(a: &Akida, free: &mut [bool], role: NpType, n: usize) -> Option<Vec<usize>> {
    let mut cands: Vec<((u8, u8), usize)> = a
        .nps
        .iter()
        .filter(|np| free[np.id])
        .filter_map(|np| rank(&np.types, role).map(|r| (r, np.id)))
        .collect();
    if cands.len() < n {
        return None;
    }
    cands.sort();
    let ids: Vec<usize> = cands[..n].iter().map(|c| c.1).collect();
    for &i in &ids {
        free[i] = false;
    }
    let mut ids = ids;
    ids.sort();
    Some(ids)
}

/// [`take`] for `role`, with the vendor's fallback: a fully-connected layer whose weights fit
/// an FNP3's SRAM goes onto a free FNP2 (weights in external memory) when no FNP3 is free.
/// [vde] akida 2.19.3, virtual AKD1000, `Minimal`, `hw_only=True`: 19 to 22 small
/// FullyConnected layers in a row take the 18 FNP3s and then 1 to 4 FNP2s (23 are refused,
/// "Not enough hardware components of type FNP3"); after 57 and 58 one-NP convolutions
/// (which take FNP3-capable slots before the FNP2 ones) 20 such layers take 17 and 16 FNP3s
/// and 3 and 4 FNP2s; VWW's classifier in AllNps lands on an FNP2 once the CNPs hold every
/// FNP3 slot. An FNP2 layer never moves onto an FNP3 (its weights do not fit there).
///
/// `fnp2_used` bars the NPs that already served as an FNP2 earlier in the sequence from that
/// role: a multi-pass chip reuses its NPs pass after pass, but not its FNP2 (see
/// [`allocate`]).
fn take_role(
    a: &Akida,
    free: &mut [bool],
    role: NpType,
    n: usize,
    fnp2_used: &[bool],
) -> Option<(Vec<usize>, NpType)> {
    let take_fnp2 = |free: &mut [bool]| {
        let mut open: Vec<bool> = free
            .iter()
            .zip(fnp2_used)
            .map(|(&f, &used)| f && !used)
            .collect();
        let ids = take(a, &mut open, NpType::Fnp2, n)?;
        for &i in &ids {
            free[i] = false;
        }
        Some((ids, NpType::Fnp2))
    };
    if role == NpType::Fnp2 {
        return take_fnp2(free);
    }
    if let Some(ids) = take(a, free, role, n) {
        return Some((ids, role));
    }
    if role == NpType::Fnp3 {
        return take_fnp2(free);
    }
    None
}

/// Packs the groups in order onto free NPs. A group that no longer fits starts a new pass
/// of the same sequence on a multi-pass chip ([vde] AKD1500: 100 one-NP convolutions map
/// `hw_only` as one sequence of passes of 32, 32, 32 and 4 layers), a new sequence
/// otherwise ([vde] AKD1000: 78 + 22 in two sequences, refused `hw_only`). The FNP2 is not
/// reused by a later pass: a second FNP2 layer starts a new sequence ([vde] AKD1500, one
/// FNP2: two large FullyConnected layers, or 40 convolutions then two, or one, 8 small ones
/// and another, are refused `hw_only` "Not enough hardware components of type FNP2" and
/// map as 2 sequences otherwise; one large FC after 40 convolutions takes the FNP2 in
/// pass 2, and small ones past the 7 FNP3s take FNP3s in pass 2).
fn allocate(a: &Akida, units: &[Unit], filter_cap: usize) -> Allocation {
    let mut out = Allocation {
        filter_cap,
        sequences: 1,
        passes: 1,
        placed: vec![None; units.len()],
        failed: vec![],
        refused: vec![],
        nps: 0,
    };
    let mut pass = 1;
    let mut free = vec![true; a.nps.len()];
    let none = vec![false; a.nps.len()];
    let mut fnp2_used = none.clone();
    for (gi, u) in units.iter().enumerate() {
        let (role, n) = match *u {
            Unit::Cnp {
                filters,
                cap,
                spatial,
                one_channel,
                ..
            } => {
                let per = cap.min(filter_cap).max(1);
                if one_channel && !one_channel_split_ok(filters, per) {
                    out.refused
                        .push((gi, filters.div_ceil(filters.div_ceil(per.min(filters)))));
                    continue;
                }
                (NpType::Cnp1, filters.div_ceil(per) * spatial)
            }
            Unit::Fnp { on_chip: true, .. } => (NpType::Fnp3, 1),
            Unit::Fnp { on_chip: false, .. } => (NpType::Fnp2, 1),
            _ => continue,
        };
        let mark = |ids: &[usize], role: NpType, used: &mut [bool]| {
            if role == NpType::Fnp2 {
                ids.iter().for_each(|&i| used[i] = true);
            }
        };
        if let Some((ids, role)) = take_role(a, &mut free, role, n, &fnp2_used) {
            mark(&ids, role, &mut fnp2_used);
            out.nps += ids.len();
            out.placed[gi] = Some((out.sequences, ids, role, pass));
            continue;
        }
        if a.multi_pass {
            let mut fresh = vec![true; a.nps.len()];
            if let Some((ids, role)) = take_role(a, &mut fresh, role, n, &fnp2_used) {
                mark(&ids, role, &mut fnp2_used);
                out.passes += 1;
                pass += 1;
                free = fresh;
                out.nps += ids.len();
                out.placed[gi] = Some((out.sequences, ids, role, pass));
                continue;
            }
        }
        let mut fresh = vec![true; a.nps.len()];
        match take_role(a, &mut fresh, role, n, &none) {
            Some((ids, role)) => {
                fnp2_used = none.clone();
                mark(&ids, role, &mut fnp2_used);
                out.passes += 1;
                out.sequences += 1;
                pass = 1;
                free = fresh;
                out.nps += ids.len();
                out.placed[gi] = Some((out.sequences, ids, role, pass));
            }
            None => out.failed.push(gi),
        }
    }
    out
}
