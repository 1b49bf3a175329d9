//! Akida 1.0 (AKD1000, AKD1500): the HRC runs the input convolution, CNPs run
//! convolutions, FNPs run fully-connected layers (FNP3 with on-chip weights, FNP2 with
//! weights in external memory).
//!
//! Rules follow BrainChip's "1.0 hardware constraints" table; the two mapping modes follow
//! `akida/mapping.py`: Minimal maps once with the fewest NPs; AllNps searches the largest
//! number of filters per CNP and keeps the mapping that needs the fewest hardware
//! sequences and, among those, uses the most NPs. A network that does not fit one
//! sequence is split into several (each reprograms the chip), which is reported as a note.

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
    },
    /// A fully-connected layer on an FNP3 (on-chip weights) or an FNP2.
    Fnp {
        on_chip: bool,
    },
    /// Nothing to place (flatten) or not placeable (already a violation).
    None,
}

fn act_bits(layer: &Layer) -> Option<u32> {
    match layer.neuron {
        Neuron::Akida { act_bits, .. } => Some(act_bits),
        _ => None,
    }
}

fn weight_bits(layer: &Layer, default: u32) -> u32 {
    layer.quant.map(|q| q.weight_bits).unwrap_or(default)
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
    let max_filters = units
        .iter()
        .filter_map(|u| match u {
            Unit::Cnp { filters, .. } => Some(*filters),
            _ => None,
        })
        .max()
        .unwrap_or(1);
    let chosen = match mode {
        AkidaMode::Minimal => allocate(a, &units, usize::MAX),
        AkidaMode::AllNps => {
            let best = allocate(a, &units, usize::MAX);
            // Fewer filters per CNP means more NPs; find the smallest cap that still needs
            // no more sequences (and maps no fewer layers) than the minimal mapping.
            let (mut lo, mut hi) = (1usize, max_filters.max(1));
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                let t = allocate(a, &units, mid);
                if t.failed.len() <= best.failed.len() && t.sequences <= best.sequences {
                    hi = mid;
                } else {
                    lo = mid + 1;
                }
            }
            allocate(a, &units, lo)
        }
    };
    let mut by_type: BTreeMap<String, usize> = BTreeMap::new();
    let mut nps = 0;
    for (gi, unit) in units.iter().enumerate() {
        let gp = &mut p.layers[gi];
        match unit {
            Unit::Hrc => {
                gp.np_types = vec!["hrc".into()];
                gp.sequence = Some(1);
            }
            Unit::None => {}
            _ => {
                if let Some((seq, ids, role)) = &chosen.placed[gi] {
                    gp.cores = ids.clone();
                    gp.np_types = vec![role.name().to_string(); ids.len()];
                    gp.sequence = Some(*seq);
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
            } => (filters.div_ceil(cap.max(1)) * spatial, "CNP"),
            Unit::Fnp { on_chip: true } => (1, "FNP3"),
            Unit::Fnp { on_chip: false } => (1, "FNP2"),
            _ => (0, "NP"),
        };
        let have = a
            .nps
            .iter()
            .filter(|n| match units[gi] {
                Unit::Cnp { .. } => {
                    n.types.contains(&NpType::Cnp1) || n.types.contains(&NpType::Cnp2)
                }
                Unit::Fnp { on_chip: true } => n.types.contains(&NpType::Fnp3),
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
    p.resources.cores = nps;
    p.resources.nps = Some(nps);
    p.resources.sequences = Some(chosen.sequences.max(1));
    p.resources.nps_by_type = Some(by_type);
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
    if let Op::Conv2d(c) = &layer.op {
        super::check_plain_conv(c, &name, v);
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
        Op::Conv2d(c) if g.inputs.is_empty() => {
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
        Op::Conv2d(c) => {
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
            if !(matches!(c.padding, Padding::Same)
                || (k == 1 && c.padding == Padding::Explicit([0, 0])))
            {
                push(
                    "padding",
                    None,
                    None,
                    "CNP convolutions use `same` padding only".into(),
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
            }
            let cin = layer.in_shape.c;
            let one = cnp_weight_bytes(cin, k, wb, 1);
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
            let limit = a.cnp_max_filters.min(c.out_channels).max(1);
            let cap = (1..=limit)
                .rev()
                .find(|&f| cnp_weight_bytes(cin, k, wb, f) <= a.np_weight_memory_bytes)
                .unwrap_or(1);
            // Wide or tall inputs are split spatially across NPs as well.
            let spatial = layer.in_shape.w.div_ceil(a.cnp_max_width)
                * layer.in_shape.h.div_ceil(a.cnp_max_height);
            Unit::Cnp {
                filters: c.out_channels,
                cap,
                spatial,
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
            let in_bits = match g.inputs.first() {
                None => 8,
                Some(&src) => {
                    let sg = &groups[src];
                    let sl = &net.layers[sg.layers[0]];
                    act_bits(sl).unwrap_or(32)
                }
            };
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
            Unit::Fnp {
                on_chip: fnp3_bytes(n_in, l.out_features, wb) <= a.np_weight_memory_bytes,
            }
        }
        _ => Unit::None,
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

/// SRAM bytes a fully-connected layer takes on an FNP3: `units * (n_in * bits / 8 + 16)`
/// packed 48 bits per 50-bit word (akida `virtual_devices.py`), in 4-byte words. The
/// formula reproduces the engine's `mem_info` on every layer probed.
pub fn fnp3_bytes(n_in: usize, units: usize, wb: u32) -> u64 {
    let raw = units as u64 * ((n_in as u64 * stored_bits(wb)).div_ceil(8) + 16);
    (50 * raw.div_ceil(4)).div_ceil(48) * 4
}

/// SRAM bytes `f` filters of a `k x k x cin` convolution take on one CNP: per input
/// channel, the 50/48-packed filter bytes rounded up to 100-byte units, with at least one
/// unit (three for 7x7 kernels). Probed from the akida 2.19.3 engine's `mem_info`
/// (100 B per channel for up to 16 3x3 4-bit filters, 300 B for 64, 600 B for 128) and its
/// "filter too big" refusals (1x1x512 and 7x7x160 at 4 bits refused; 3x3x448, 5x5x256 and
/// 7x7x96 accepted); not from published source.
pub fn cnp_weight_bytes(cin: usize, k: usize, wb: u32, f: usize) -> u64 {
    let packed = (f * k * k) as u64 * wb as u64 * 50;
    let per_channel = packed.div_ceil(8 * 48).div_ceil(100) * 100;
    let min_units = if k == 7 { 300 } else { 100 };
    cin as u64 * per_channel.max(min_units)
}

/// Result of packing the groups into hardware sequences.
struct Allocation {
    sequences: usize,
    /// Per group: (sequence, NP ids, role).
    placed: Vec<Option<(usize, Vec<usize>, NpType)>>,
    /// Groups that cannot be placed even on an empty chip.
    failed: Vec<usize>,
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

fn allocate(a: &Akida, units: &[Unit], filter_cap: usize) -> Allocation {
    let mut out = Allocation {
        sequences: 1,
        placed: vec![None; units.len()],
        failed: vec![],
    };
    let mut free = vec![true; a.nps.len()];
    for (gi, u) in units.iter().enumerate() {
        let (role, n) = match *u {
            Unit::Cnp {
                filters,
                cap,
                spatial,
            } => {
                let per = cap.min(filter_cap).max(1);
                (NpType::Cnp1, filters.div_ceil(per) * spatial)
            }
            Unit::Fnp { on_chip: true } => (NpType::Fnp3, 1),
            Unit::Fnp { on_chip: false } => (NpType::Fnp2, 1),
            _ => continue,
        };
        if let Some(ids) = take(a, &mut free, role, n) {
            out.placed[gi] = Some((out.sequences, ids, role));
            continue;
        }
        let mut fresh = vec![true; a.nps.len()];
        match take(a, &mut fresh, role, n) {
            Some(ids) => {
                out.sequences += 1;
                free = fresh;
                out.placed[gi] = Some((out.sequences, ids, role));
            }
            None => out.failed.push(gi),
        }
    }
    out
}
