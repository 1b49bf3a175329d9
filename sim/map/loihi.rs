//! Loihi and Loihi 2: a layer is split across cores so that every core respects its
//! neuron count, synapse memory, input axons and output fan-out; cores are laid along
//! the mesh in a serpentine so that consecutive layers sit on neighbouring tiles.
//!
//! Synapse memory follows nengo-loihi's accounting: each synapse costs weight + delay +
//! tag bits (+ index bits for sparse, i.e. convolutional, connections); the synapses of
//! one input axon form a block with a fixed header, rounded up to whole memory words.

use super::{check_support, check_weight_bits, skeleton, Group, Placement, Violation};
use crate::chip::{ChipSpec, Loihi};
use crate::model::{Layer, Network, Op};

/// Per-core needs of one chunk of a layer's output neurons.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CoreNeed {
    /// Neurons on the core.
    pub neurons: usize,
    /// Synapse memory words.
    pub words: u64,
    /// Distinct input axons.
    pub axons: usize,
}

/// Bits one synapse of `layer` costs on this chip.
pub fn synapse_bits(l: &Loihi, layer: &Layer) -> u64 {
    let wb = layer
        .quant
        .map(|q| q.weight_bits)
        .unwrap_or(l.max_weight_bits) as u64;
    let sparse = matches!(layer.op, Op::Conv2d(_));
    wb + l.delay_bits + l.tag_bits + if sparse { l.index_bits } else { 0 }
}

fn block_words(l: &Loihi, synapses: u64, bits: u64) -> u64 {
    (synapses * bits + l.block_header_bits).div_ceil(l.synapse_word_bits)
}

/// Needs of every core when the layer's outputs are split into chunks of `s` neurons.
/// `reach`, if given, counts for each input how many chunks it reaches (output fan-out
/// of the source neuron).
pub fn chunk_needs(
    l: &Loihi,
    layer: &Layer,
    s: usize,
    mut reach: Option<&mut Vec<u32>>,
) -> Vec<CoreNeed> {
    let n = layer.out_shape.len();
    let bits = synapse_bits(l, layer);
    let n_in = layer.in_shape.len();
    let mut needs = Vec::with_capacity(n.div_ceil(s));
    if let Op::Linear(_) = layer.op {
        for start in (0..n).step_by(s) {
            let len = s.min(n - start);
            needs.push(CoreNeed {
                neurons: len,
                words: n_in as u64 * block_words(l, len as u64, bits),
                axons: n_in,
            });
            if let Some(r) = reach.as_deref_mut() {
                r.iter_mut().for_each(|x| *x += 1);
            }
        }
        return needs;
    }
    let Op::Conv2d(c) = &layer.op else {
        return needs;
    };
    // Every input channel of a group sees the same spatial pattern, so count per
    // (group, input position) and multiply by the channels of the group: this saves a
    // factor of in_channels / groups over enumerating each synapse.
    let (i, o) = (layer.in_shape, layer.out_shape);
    let plane = i.h * i.w;
    let cin_g = i.c / c.groups;
    let cout_g = c.out_channels / c.groups;
    let k0 = (c.kernel[0] - 1) * c.dilation[0] + 1;
    let k1 = (c.kernel[1] - 1) * c.dilation[1] + 1;
    let (pt, _) = c.padding.before_after(0, i.h, k0, c.stride[0]);
    let (pl, _) = c.padding.before_after(1, i.w, k1, c.stride[1]);
    let mut count = vec![0u32; c.groups * plane];
    let mut touched: Vec<usize> = Vec::new();
    let out_plane = o.h * o.w;
    for start in (0..n).step_by(s) {
        let end = (start + s).min(n);
        for idx in start..end {
            let (co, pos) = (idx / out_plane, idx % out_plane);
            let (yo, xo) = (pos / o.w, pos % o.w);
            let base = (co / cout_g) * plane;
            for ky in 0..c.kernel[0] {
                let yi = (yo * c.stride[0] + ky * c.dilation[0]) as isize - pt as isize;
                if yi < 0 || yi >= i.h as isize {
                    continue;
                }
                let row = base + yi as usize * i.w;
                for kx in 0..c.kernel[1] {
                    let xi = (xo * c.stride[1] + kx * c.dilation[1]) as isize - pl as isize;
                    if xi < 0 || xi >= i.w as isize {
                        continue;
                    }
                    let at = row + xi as usize;
                    if count[at] == 0 {
                        touched.push(at);
                    }
                    count[at] += 1;
                }
            }
        }
        let mut words = 0;
        for &at in &touched {
            words += cin_g as u64 * block_words(l, count[at] as u64, bits);
            count[at] = 0;
            if let Some(r) = reach.as_deref_mut() {
                let (g, p) = (at / plane, at % plane);
                for ci in g * cin_g..(g + 1) * cin_g {
                    r[ci * plane + p] += 1;
                }
            }
        }
        needs.push(CoreNeed {
            neurons: end - start,
            words,
            axons: touched.len() * cin_g,
        });
        touched.clear();
    }
    needs
}

fn fits(l: &Loihi, needs: &[CoreNeed]) -> bool {
    needs.iter().all(|c| {
        c.neurons <= l.neurons_per_core
            && c.words <= l.synapse_memory_words
            && c.axons <= l.input_axons
    })
}

/// Largest chunk size whose cores all fit, or `None` when even one neuron per core does
/// not.
pub fn best_split(l: &Loihi, layer: &Layer) -> Option<usize> {
    let n = layer.out_shape.len();
    let hi = n.min(l.neurons_per_core).max(1);
    if fits(l, &chunk_needs(l, layer, hi, None)) {
        return Some(hi);
    }
    if !fits(l, &chunk_needs(l, layer, 1, None)) {
        return None;
    }
    let (mut lo, mut hi) = (1, hi);
    // Invariant: lo fits, hi does not.
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if fits(l, &chunk_needs(l, layer, mid, None)) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(lo)
}

/// Physical core id of the k-th core in serpentine order (rows of tiles alternate
/// direction, so consecutive cores are never more than one hop apart).
pub fn serpentine(chip: &ChipSpec, k: usize) -> usize {
    let cpn = chip.mesh.cores_per_node;
    let (node, slot) = (k / cpn, k % cpn);
    let cols = chip.mesh.columns;
    let (row, i) = (node / cols, node % cols);
    let col = if row % 2 == 0 { i } else { cols - 1 - i };
    (row * cols + col) * cpn + slot
}

/// Largest chunk size `<= s` for which every chunk's summed `reach` (output axons) is at
/// most `limit`; `None` when a single neuron already exceeds it.
fn fan_out_split(reach: &[u32], s: usize, limit: u64) -> Option<usize> {
    if reach.iter().any(|&r| r as u64 > limit) {
        return None;
    }
    let mut prefix = vec![0u64; reach.len() + 1];
    for (i, &r) in reach.iter().enumerate() {
        prefix[i + 1] = prefix[i] + r as u64;
    }
    let ok = |s: usize| {
        (0..reach.len())
            .step_by(s)
            .all(|a| prefix[(a + s).min(reach.len())] - prefix[a] <= limit)
    };
    if ok(s) {
        return Some(s);
    }
    let (mut lo, mut hi) = (1, s);
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if ok(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Some(lo)
}

/// How many destination cores each output neuron of group `gi` reaches, given the
/// consumers' splits.
fn reach_of(
    l: &Loihi,
    net: &Network,
    groups: &[Group],
    splits: &[Option<usize>],
    gi: usize,
    n: usize,
) -> Vec<u32> {
    let mut reach = vec![0u32; n];
    for &h in &groups[gi].outputs {
        let (Some(hs), Some(hw)) = (splits[h], groups[h].weight_layer(net)) else {
            continue;
        };
        let consumer = &net.layers[hw];
        if consumer.in_shape.len() == n {
            chunk_needs(l, consumer, hs, Some(&mut reach));
        }
    }
    reach
}

/// Maps onto a Loihi-family chip.
pub fn map(chip: &ChipSpec, l: &Loihi, net: &Network, groups: &[Group]) -> Placement {
    let mut p = skeleton(chip, net, groups);
    let mut v = Vec::new();
    check_support(chip, net, groups, &mut v);
    // Pass 1: split each layer by its own needs (neurons, synapse memory, input axons).
    let mut splits: Vec<Option<usize>> = vec![None; groups.len()];
    for (gi, g) in groups.iter().enumerate() {
        let Some(w) = g.weight_layer(net) else {
            continue;
        };
        let layer = &net.layers[w];
        let name = g.name(net).to_string();
        check_weight_bits(net, g, l.max_weight_bits, &mut v);
        let s = match best_split(l, layer) {
            Some(s) => s,
            None => {
                let one = chunk_needs(l, layer, 1, None);
                let words = one.iter().map(|c| c.words).max().unwrap_or(0);
                let axons = one.iter().map(|c| c.axons).max().unwrap_or(0);
                if words > l.synapse_memory_words {
                    v.push(Violation::new(
                        "synapse_memory",
                        Some(&name),
                        Some(words as f64),
                        Some(l.synapse_memory_words as f64),
                        format!("even one neuron of `{name}` per core needs {words} synapse words; a core has {}", l.synapse_memory_words),
                    ));
                }
                if axons > l.input_axons {
                    v.push(Violation::new(
                        "input_axons",
                        Some(&name),
                        Some(axons as f64),
                        Some(l.input_axons as f64),
                        format!(
                            "a neuron of `{name}` has {axons} inputs; a core has {} input axons",
                            l.input_axons
                        ),
                    ));
                }
                layer.out_shape.len().min(l.neurons_per_core)
            }
        };
        splits[gi] = Some(s);
    }
    // Pass 2: a source core sends one output axon per (neuron, destination core), so
    // split sources further until their fan-out fits. Consumers' splits do not depend on
    // their sources', so one backward pass settles it.
    let mut reaches: Vec<Vec<u32>> = vec![Vec::new(); groups.len()];
    for gi in (0..groups.len()).rev() {
        let Some(s) = splits[gi] else { continue };
        let n = p.layers[gi].neurons;
        reaches[gi] = reach_of(l, net, groups, &splits, gi, n);
        let reach = &reaches[gi];
        match fan_out_split(reach, s, l.output_axons as u64) {
            Some(s2) => splits[gi] = Some(s2),
            None => {
                let name = groups[gi].name(net);
                let worst = reach.iter().copied().max().unwrap_or(0);
                v.push(Violation::new(
                    "output_axons",
                    Some(name),
                    Some(worst as f64),
                    Some(l.output_axons as f64),
                    format!("a neuron of `{name}` reaches {worst} destination cores; a core has {} output axons", l.output_axons),
                ));
            }
        }
    }
    // Pass 3: lay the cores along the mesh and report.
    let mut next_core = 0usize;
    for (gi, g) in groups.iter().enumerate() {
        let (Some(s), Some(w)) = (splits[gi], g.weight_layer(net)) else {
            continue;
        };
        let needs = chunk_needs(l, &net.layers[w], s, None);
        let n = p.layers[gi].neurons;
        let reach = &reaches[gi];
        let max_out = (0..n)
            .step_by(s)
            .map(|a| {
                reach[a..(a + s).min(n)]
                    .iter()
                    .map(|&x| x as u64)
                    .sum::<u64>()
            })
            .max()
            .unwrap_or(0);
        let gp = &mut p.layers[gi];
        gp.neurons_per_core = s;
        gp.synapse_memory_words = Some(needs.iter().map(|c| c.words).sum());
        gp.input_axons = Some(needs.iter().map(|c| c.axons).max().unwrap_or(0) as u64);
        gp.output_axons = Some(max_out);
        gp.cores = (next_core..next_core + needs.len())
            .map(|k| serpentine(chip, k))
            .collect();
        next_core += needs.len();
    }
    if next_core > l.cores {
        v.push(Violation::new(
            "cores",
            None,
            Some(next_core as f64),
            Some(l.cores as f64),
            format!(
                "the network needs {next_core} cores; {} has {}",
                chip.name, l.cores
            ),
        ));
    }
    p.resources.cores = next_core;
    p.resources.synapse_memory_words =
        Some(p.layers.iter().filter_map(|g| g.synapse_memory_words).sum());
    p.violations = v;
    p
}
