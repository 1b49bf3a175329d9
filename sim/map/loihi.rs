//! Loihi and Loihi 2: a layer is split across cores so that every core respects its
//! neuron count, synapse memory, input axons and output fan-out; cores are laid along
//! the mesh in a serpentine so that consecutive layers sit on neighbouring tiles.
//!
//! Synapse memory of dense (linear) layers, and of convolutions on a chip with
//! `conv_synapses = "per_synapse"` (Loihi 1), follows nengo-loihi's accounting: each
//! synapse costs weight + delay + tag bits (+ index bits for sparse, i.e. convolutional,
//! connections); the synapses of one input axon form a block with a fixed header, rounded
//! up to whole memory words. With `conv_synapses = "shared_kernel"` (Loihi 2's
//! convolutional connectivity) a core stores the kernel of the output channels it holds
//! once, plus a per-input-axon entry and a per-core descriptor ([`shared_kernel_words`]).
//!
//! Splitting: linear layers, and convolutions on a chip with `partition = "chunks"`, are
//! cut into contiguous C-order chunks of neurons (the largest chunk that fits). With
//! `partition = "spatial"` a convolution is cut into spatial tiles ([`Tiling`]): a patch
//! of output rows and columns with all its channels, so that a spike reaches only the
//! few cores whose patches its receptive field overlaps ([`search_tiling`]).

use serde::Serialize;

use super::{check_support, check_weight_bits, skeleton, Group, Placement, Violation};
use crate::chip::{ChipSpec, ConvSynapses, Loihi, Partition};
use crate::model::{Layer, Network, Neuron, Op, Shape, TileBox, Tiling};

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

/// Synapse memory words of a core holding `channels` output channels of convolution
/// `layer` under the shared-kernel encoding, with `axons` input axons: the kernel of those
/// channels once (`in_channels / groups x kh x kw` weights each, of weight + delay + tag
/// bits), one `conv_axon_bits` entry per input axon, and `conv_core_words` of descriptor.
/// Not a per-(input, output) expansion: the weights do not grow with the core's patch.
pub fn shared_kernel_words(l: &Loihi, layer: &Layer, channels: usize, axons: usize) -> u64 {
    let Op::Conv2d(c) = &layer.op else {
        return 0;
    };
    let wb = layer
        .quant
        .map(|q| q.weight_bits)
        .unwrap_or(l.max_weight_bits) as u64;
    let weights = ((layer.in_shape.c / c.groups) * c.kernel[0] * c.kernel[1] * channels) as u64;
    let kernel = (weights * (wb + l.delay_bits + l.tag_bits)).div_ceil(l.synapse_word_bits);
    kernel + (axons as u64 * l.conv_axon_bits).div_ceil(l.synapse_word_bits) + l.conv_core_words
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
        let shared = l.conv_synapses == ConvSynapses::SharedKernel;
        for &at in &touched {
            if !shared {
                words += cin_g as u64 * block_words(l, count[at] as u64, bits);
            }
            count[at] = 0;
            if let Some(r) = reach.as_deref_mut() {
                let (g, p) = (at / plane, at % plane);
                for ci in g * cin_g..(g + 1) * cin_g {
                    r[ci * plane + p] += 1;
                }
            }
        }
        let axons = touched.len() * cin_g;
        if shared {
            let channels = (end - 1) / out_plane - start / out_plane + 1;
            words = shared_kernel_words(l, layer, channels, axons);
        }
        needs.push(CoreNeed {
            neurons: end - start,
            words,
            axons,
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

/// The geometry of a convolution, as the tile arithmetic reads it.
#[derive(Debug, Clone, Copy)]
struct ConvGeo {
    i: Shape,
    o: Shape,
    cin_g: usize,
    cout_g: usize,
    k: [usize; 2],
    s: [usize; 2],
    d: [usize; 2],
    pad: [usize; 2],
}

impl ConvGeo {
    fn of(layer: &Layer) -> Option<ConvGeo> {
        let Op::Conv2d(c) = &layer.op else {
            return None;
        };
        let i = layer.in_shape;
        let keff = |a: usize| (c.kernel[a] - 1) * c.dilation[a] + 1;
        Some(ConvGeo {
            i,
            o: layer.out_shape,
            cin_g: i.c / c.groups,
            cout_g: c.out_channels / c.groups,
            k: c.kernel,
            s: c.stride,
            d: c.dilation,
            pad: [
                c.padding.before_after(0, i.h, keff(0), c.stride[0]).0,
                c.padding.before_after(1, i.w, keff(1), c.stride[1]).0,
            ],
        })
    }

    /// Calls `visit(input coordinate)` along axis `a` (0 rows, 1 columns) for every
    /// (output coordinate `o`, kernel tap) pair of output coordinate `o`.
    fn taps(&self, a: usize, o: usize, mut visit: impl FnMut(usize)) {
        let n = if a == 0 { self.i.h } else { self.i.w };
        for t in 0..self.k[a] {
            let x = (o * self.s[a] + t * self.d[a]) as isize - self.pad[a] as isize;
            if (0..n as isize).contains(&x) {
                visit(x as usize);
            }
        }
    }

    /// Per input coordinate along axis `a`: how many (output coordinate in `o0..o1`,
    /// kernel tap) pairs reach it, into `cnt`.
    fn hits(&self, a: usize, o0: usize, o1: usize, cnt: &mut Vec<u32>) {
        cnt.clear();
        cnt.resize(if a == 0 { self.i.h } else { self.i.w }, 0);
        for o in o0..o1 {
            self.taps(a, o, |x| cnt[x] += 1);
        }
    }

    /// Groups whose output channels overlap `c0..c1`, as `(group, channels of c0..c1 in it)`.
    fn groups_of(&self, c0: usize, c1: usize) -> impl Iterator<Item = (usize, usize)> + '_ {
        let (g0, g1) = (c0 / self.cout_g, (c1 - 1) / self.cout_g);
        (g0..=g1).map(move |g| {
            let (a, b) = (g * self.cout_g, (g + 1) * self.cout_g);
            (g, b.min(c1) - a.max(c0))
        })
    }
}

/// Output axons per neuron of a layer (`reach`, C order) as prefix sums along each output
/// row, so that a tile's total is a sum over its rows rather than over its neurons: the
/// tiling search checks many candidate tilings, each over the whole layer.
struct ReachSums {
    /// Output columns.
    w: usize,
    /// Per row `(c, y)`: `w + 1` prefix sums.
    pre: Vec<u64>,
}

impl ReachSums {
    fn of(o: crate::model::Shape, reach: &[u32]) -> ReachSums {
        let mut pre = Vec::with_capacity(o.c * o.h * (o.w + 1));
        for row in reach.chunks(o.w.max(1)) {
            let mut sum = 0u64;
            pre.push(0);
            for &x in row {
                sum += x as u64;
                pre.push(sum);
            }
        }
        ReachSums { w: o.w, pre }
    }

    /// The summed reach of row `row` (`c * H + y`), columns `x0..x1`.
    fn row(&self, row: usize, x0: usize, x1: usize) -> u64 {
        let r = &self.pre[row * (self.w + 1)..];
        r[x1] - r[x0]
    }
}

/// What one tile of a tiled layer needs, and its output axons (summed `reach`); `cy` and
/// `cx` are the non-zero [`ConvGeo::hits`] of its rows and columns, in input order.
#[allow(clippy::too_many_arguments)]
fn tile_need(
    l: &Loihi,
    layer: &Layer,
    g: &ConvGeo,
    b: &TileBox,
    reach: Option<&ReachSums>,
    cy: &[u32],
    cx: &[u32],
) -> (CoreNeed, u64) {
    let (rows, cols) = (cy.len(), cx.len());
    let chans_in = g.groups_of(b.c0, b.c1).count() * g.cin_g;
    let axons = chans_in * rows * cols;
    let words = match l.conv_synapses {
        ConvSynapses::SharedKernel => shared_kernel_words(l, layer, b.c1 - b.c0, axons),
        ConvSynapses::PerSynapse => {
            let bits = synapse_bits(l, layer);
            let mut words = 0;
            for (_, fg) in g.groups_of(b.c0, b.c1) {
                for &ny in cy {
                    for &nx in cx {
                        let syn = ny as u64 * nx as u64 * fg as u64;
                        words += g.cin_g as u64 * block_words(l, syn, bits);
                    }
                }
            }
            words
        }
    };
    let out = reach.map_or(0, |r| {
        let o = g.o;
        let mut sum = 0u64;
        for c in b.c0..b.c1 {
            for y in b.y0..b.y1 {
                sum += r.row(c * o.h + y, b.x0, b.x1);
            }
        }
        sum
    });
    (
        CoreNeed {
            neurons: b.len(),
            words,
            axons,
        },
        out,
    )
}

/// Totals of a tiling whose every tile fits.
#[derive(Debug, Clone, Copy, Default)]
struct TilingStats {
    cores: usize,
    words: u64,
    axons_max: usize,
    axons_total: u64,
    out_max: u64,
    neurons_max: usize,
}

/// Checks every tile of `t` against the chip's limits (`reach`: output axons per neuron,
/// when known): the totals, or the first limit a tile breaks (the stable constraint
/// names `neurons_per_core`, `synapse_memory`, `input_axons`, `output_axons`).
fn check_tiling(
    l: &Loihi,
    layer: &Layer,
    t: Tiling,
    reach: Option<&ReachSums>,
) -> Result<TilingStats, &'static str> {
    let Some(g) = ConvGeo::of(layer) else {
        return Err("neurons_per_core");
    };
    let mut st = TilingStats {
        cores: t.count(g.o),
        ..TilingStats::default()
    };
    // Tiles in one band of rows (of columns) see the same input rows (columns): the hits
    // are worked out once per band, when a tile of it is first checked, not once per tile.
    let [_, nr, nx] = t.blocks(g.o);
    let mut ybands: Vec<Option<Vec<u32>>> = vec![None; nr];
    let mut xbands: Vec<Option<Vec<u32>>> = vec![None; nx];
    for k in 0..st.cores {
        let b = t.tile(g.o, k);
        if b.len() > l.neurons_per_core {
            return Err("neurons_per_core");
        }
        // Only the input rows (columns) a band reaches count, the others are dropped
        // once here rather than filtered out for every tile.
        let cy = ybands[(k / nx) % nr].get_or_insert_with(|| {
            let mut v = Vec::new();
            g.hits(0, b.y0, b.y1, &mut v);
            v.retain(|&n| n > 0);
            v
        });
        let cx = xbands[k % nx].get_or_insert_with(|| {
            let mut v = Vec::new();
            g.hits(1, b.x0, b.x1, &mut v);
            v.retain(|&n| n > 0);
            v
        });
        let (need, out) = tile_need(l, layer, &g, &b, reach, cy, cx);
        if need.words > l.synapse_memory_words {
            return Err("synapse_memory");
        }
        if need.axons > l.input_axons {
            return Err("input_axons");
        }
        if out > l.output_axons as u64 {
            return Err("output_axons");
        }
        st.words += need.words;
        st.axons_max = st.axons_max.max(need.axons);
        st.axons_total += need.axons as u64;
        st.out_max = st.out_max.max(out);
        st.neurons_max = st.neurons_max.max(need.neurons);
    }
    Ok(st)
}

/// Largest `x` in `1..=hi` with `ok(x)`, given `ok(1)`; binary search, so it assumes `ok`
/// is monotone (needs grow with a tile's size), and what it returns always fits.
fn largest(hi: usize, ok: impl Fn(usize) -> bool) -> usize {
    if ok(hi) {
        return hi;
    }
    let (mut lo, mut hi) = (1, hi);
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if ok(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

/// The spatial tiling of convolution `layer` with the fewest cores: all channels of a
/// patch together (fewer only when one position's channels do not fit a core), and for
/// each patch height the widest patch that fits; ties go to the fewest input axons
/// summed over cores (the least halo), then to the lower patch. `None` when not even one
/// neuron per core fits.
pub fn search_tiling(l: &Loihi, layer: &Layer, reach: Option<&[u32]>) -> Option<Tiling> {
    let o = layer.out_shape;
    let sums = reach.map(|r| ReachSums::of(o, r));
    let reach = sums.as_ref();
    // Each fitting tiling's totals, kept: the widest patch of each height is checked
    // again for its totals after the search that found it.
    let fits = std::cell::RefCell::new(std::collections::HashMap::<Tiling, TilingStats>::new());
    let check = |t: Tiling| {
        if let Some(&st) = fits.borrow().get(&t) {
            return Ok(st);
        }
        let r = check_tiling(l, layer, t, reach);
        if let Ok(st) = r {
            fits.borrow_mut().insert(t, st);
        }
        r
    };
    let ok = |t: Tiling| check(t).is_ok();
    let tile = |channels, rows, cols| Tiling {
        channels,
        rows,
        cols,
    };
    if !ok(tile(1, 1, 1)) {
        return None;
    }
    let c = largest(o.c, |c| ok(tile(c, 1, 1)));
    let mut best: Option<((usize, u64, usize), Tiling)> = None;
    for h in 1..=o.h {
        if !ok(tile(c, h, 1)) {
            break;
        }
        let w = largest(o.w, |w| ok(tile(c, h, w)));
        let t = tile(c, h, w);
        let Ok(st) = check(t) else {
            continue;
        };
        let key = (st.cores, st.axons_total, h);
        if best.is_none_or(|(b, _)| key < b) {
            best = Some((key, t));
        }
    }
    best.map(|(_, t)| t)
}

/// For each input of tiled convolution `layer`, adds the number of its tiles the input
/// reaches to `reach` (the cores a spike of that input is sent to).
pub fn tiled_reach(layer: &Layer, t: Tiling, reach: &mut [u32]) {
    let Some(g) = ConvGeo::of(layer) else {
        return;
    };
    // Output coordinates grow with the loop, so the blocks they fall in come in order:
    // count the distinct blocks per input coordinate by comparing with the last one.
    let blocks = |a: usize, n_out: usize, size: usize| {
        let n_in = if a == 0 { g.i.h } else { g.i.w };
        let mut count = vec![0u32; n_in];
        let mut last = vec![usize::MAX; n_in];
        for o in 0..n_out {
            g.taps(a, o, |x| {
                if last[x] != o / size {
                    last[x] = o / size;
                    count[x] += 1;
                }
            });
        }
        count
    };
    let rb = blocks(0, g.o.h, t.rows.max(1));
    let xb = blocks(1, g.o.w, t.cols.max(1));
    let ch = t.channels.max(1);
    for ci in 0..g.i.c {
        let grp = ci / g.cin_g;
        let (a, b) = (grp * g.cout_g, (grp + 1) * g.cout_g);
        let cb = ((b - 1) / ch - a / ch + 1) as u32;
        let plane = &mut reach[ci * g.i.h * g.i.w..(ci + 1) * g.i.h * g.i.w];
        for (row, &r) in plane.chunks_exact_mut(g.i.w).zip(&rb) {
            for (x, &c) in row.iter_mut().zip(&xb) {
                *x += r * c * cb;
            }
        }
    }
}

/// How a layer's neurons are split over cores.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// Contiguous C-order chunks of this many neurons.
    Chunks(usize),
    /// Spatial tiles.
    Tiles(Tiling),
}

/// Adds to `reach` (one entry per input of `consumer`) how many of its cores each input
/// reaches under `split`.
fn add_reach(l: &Loihi, consumer: &Layer, split: Split, reach: &mut Vec<u32>) {
    match split {
        Split::Chunks(s) => {
            chunk_needs(l, consumer, s, Some(reach));
        }
        Split::Tiles(t) => tiled_reach(consumer, t, reach),
    }
}

/// How many destination cores each output neuron of group `gi` reaches, given the
/// consumers' splits (only `only`'s, when given).
fn reach_of(
    l: &Loihi,
    net: &Network,
    groups: &[Group],
    splits: &[Option<Split>],
    gi: usize,
    n: usize,
    only: Option<usize>,
) -> Vec<u32> {
    let mut reach = vec![0u32; n];
    for &h in &groups[gi].outputs {
        if only.is_some_and(|o| o != h) {
            continue;
        }
        let (Some(hs), Some(hw)) = (splits[h], groups[h].weight_layer(net)) else {
            continue;
        };
        let consumer = &net.layers[hw];
        if consumer.in_shape.len() == n {
            add_reach(l, consumer, hs, &mut reach);
        }
    }
    reach
}

/// Mean and largest number of a consumer's cores that one neuron of a source layer sends
/// its spikes to (each spike is multicast once per destination core it reaches).
#[derive(Debug, Clone, Serialize)]
pub struct FanOut {
    /// Source hardware layer.
    pub from: String,
    /// Destination hardware layer.
    pub to: String,
    /// Mean over the source's neurons of the destination cores each reaches.
    pub mean_cores: f64,
    /// Largest over the source's neurons.
    pub max_cores: u32,
}

/// Which limit stopped a chunk split from growing: the first that `s + 1` neurons per
/// core would break, `output_axons` when the chunk was cut for fan-out, `none` when the
/// layer is on one core.
fn chunk_bound(l: &Loihi, layer: &Layer, s: usize, own: usize) -> &'static str {
    let n = layer.out_shape.len();
    if s >= n {
        return "none";
    }
    if s < own {
        return "output_axons";
    }
    if s + 1 > l.neurons_per_core {
        return "neurons_per_core";
    }
    let needs = chunk_needs(l, layer, s + 1, None);
    if needs.iter().any(|c| c.words > l.synapse_memory_words) {
        "synapse_memory"
    } else if needs.iter().any(|c| c.axons > l.input_axons) {
        "input_axons"
    } else {
        "none"
    }
}

/// Which limit stopped a tiling from growing: what a patch one column wider (else one row
/// taller, else with more channels) breaks; `none` for one tile.
fn tile_bound(l: &Loihi, layer: &Layer, t: Tiling, reach: Option<&ReachSums>) -> &'static str {
    let o = layer.out_shape;
    if t.count(o) == 1 {
        return "none";
    }
    let grown = if t.cols < o.w {
        Tiling {
            cols: t.cols + 1,
            ..t
        }
    } else if t.rows < o.h {
        Tiling {
            rows: t.rows + 1,
            ..t
        }
    } else {
        Tiling {
            channels: t.channels + 1,
            ..t
        }
    };
    check_tiling(l, layer, grown, reach).err().unwrap_or("none")
}

/// Violations for a layer that does not fit even one neuron (or one position) per core.
/// A neuron whose state words exceed a core's whole neuron state memory cannot be placed.
fn check_state(l: &Loihi, layer: &Layer, name: &str, v: &mut Vec<Violation>) {
    let words = state_words(l, &layer.neuron);
    if l.neuron_state_words > 0 && words > l.neuron_state_words {
        v.push(Violation::new(
            "neuron_state_memory",
            Some(name),
            Some(words as f64),
            Some(l.neuron_state_words as f64),
            format!(
                "one neuron of `{name}` needs {words} state words; a core has {}",
                l.neuron_state_words
            ),
        ));
    }
}

fn unfit(l: &Loihi, layer: &Layer, name: &str, v: &mut Vec<Violation>) {
    let one = chunk_needs(l, layer, 1, None);
    let words = one.iter().map(|c| c.words).max().unwrap_or(0);
    let axons = one.iter().map(|c| c.axons).max().unwrap_or(0);
    if words > l.synapse_memory_words {
        v.push(Violation::new(
            "synapse_memory",
            Some(name),
            Some(words as f64),
            Some(l.synapse_memory_words as f64),
            format!(
                "even one neuron of `{name}` per core needs {words} synapse words; a core has {}",
                l.synapse_memory_words
            ),
        ));
    }
    if axons > l.input_axons {
        v.push(Violation::new(
            "input_axons",
            Some(name),
            Some(axons as f64),
            Some(l.input_axons as f64),
            format!(
                "a neuron of `{name}` has {axons} inputs; a core has {} input axons",
                l.input_axons
            ),
        ));
    }
}

/// State words one neuron of `neuron`'s model takes on a core (a layer without a neuron
/// model is counted as `lif`, the chip's standard neuron).
pub fn state_words(l: &Loihi, neuron: &Neuron) -> u64 {
    match neuron {
        Neuron::If { .. } => l.if_state_words,
        _ => l.lif_state_words,
    }
}

/// Neurons of `neuron`'s model that fit one core, and whether the neuron state memory
/// (rather than `neurons_per_core`) sets that number; 0 when one neuron's state does not
/// fit.
pub fn neuron_capacity(l: &Loihi, neuron: &Neuron) -> (usize, bool) {
    if l.neuron_state_words == 0 {
        return (l.neurons_per_core, false);
    }
    let by_state = (l.neuron_state_words / state_words(l, neuron)) as usize;
    if by_state < l.neurons_per_core {
        (by_state, true)
    } else {
        (l.neurons_per_core, false)
    }
}

/// `l` with `neurons_per_core` lowered to what `layer`'s neuron state leaves room for, so
/// that every split and tiling rule of this module honours the state memory too; and
/// whether the state memory is what set it.
fn limits_for(l: &Loihi, layer: &Layer) -> (Loihi, bool) {
    let (cap, by_state) = neuron_capacity(l, &layer.neuron);
    let mut ll = l.clone();
    ll.neurons_per_core = cap.max(1);
    (ll, by_state)
}

/// Maps onto a Loihi-family chip.
pub fn map(chip: &ChipSpec, l: &Loihi, net: &Network, groups: &[Group]) -> Placement {
    let mut p = skeleton(chip, net, groups);
    let mut v = Vec::new();
    check_support(chip, net, groups, &mut v);
    let tiled =
        |layer: &Layer| l.partition == Partition::Spatial && matches!(layer.op, Op::Conv2d(_));
    // Pass 1: split each layer by its own needs (neurons, synapse memory, input axons).
    let mut splits: Vec<Option<Split>> = vec![None; groups.len()];
    let mut own: Vec<usize> = vec![0; groups.len()];
    for (gi, g) in groups.iter().enumerate() {
        let Some(w) = g.weight_layer(net) else {
            continue;
        };
        let layer = &net.layers[w];
        let name = g.name(net).to_string();
        check_weight_bits(net, g, l.max_weight_bits, &mut v);
        check_state(l, layer, &name, &mut v);
        let (ll, _) = limits_for(l, layer);
        let split = if tiled(layer) {
            search_tiling(&ll, layer, None).map(Split::Tiles)
        } else {
            best_split(&ll, layer).map(Split::Chunks)
        };
        splits[gi] = Some(split.unwrap_or_else(|| {
            unfit(&ll, layer, &name, &mut v);
            Split::Chunks(layer.out_shape.len().min(ll.neurons_per_core))
        }));
        if let Some(Split::Chunks(s)) = splits[gi] {
            own[gi] = s;
        }
    }
    // Pass 2: a source core sends one output axon per (neuron, destination core), so
    // split sources further until their fan-out fits. Consumers' splits do not depend on
    // their sources', so one backward pass settles it.
    let mut reaches: Vec<Vec<u32>> = vec![Vec::new(); groups.len()];
    for gi in (0..groups.len()).rev() {
        let Some(split) = splits[gi] else { continue };
        let n = p.layers[gi].neurons;
        reaches[gi] = reach_of(l, net, groups, &splits, gi, n, None);
        let reach = &reaches[gi];
        let refit = match split {
            Split::Chunks(s) => fan_out_split(reach, s, l.output_axons as u64).map(Split::Chunks),
            Split::Tiles(t) => {
                let layer = &net.layers[groups[gi].layers[0]];
                let (ll, _) = limits_for(l, layer);
                let sums = ReachSums::of(layer.out_shape, reach);
                if check_tiling(&ll, layer, t, Some(&sums)).is_ok() {
                    Some(split)
                } else {
                    search_tiling(&ll, layer, Some(reach)).map(Split::Tiles)
                }
            }
        };
        match refit {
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
        let (Some(split), Some(w)) = (splits[gi], g.weight_layer(net)) else {
            continue;
        };
        let layer = &net.layers[w];
        let n = p.layers[gi].neurons;
        let reach = &reaches[gi];
        let (ll, by_state) = limits_for(l, layer);
        let l = &ll;
        let (ncores, npc, words, axons, max_out, bound) = match split {
            Split::Chunks(s) => {
                let needs = chunk_needs(l, layer, s, None);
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
                (
                    needs.len(),
                    s,
                    needs.iter().map(|c| c.words).sum(),
                    needs.iter().map(|c| c.axons).max().unwrap_or(0),
                    max_out,
                    chunk_bound(l, layer, s, own[gi].max(s)),
                )
            }
            Split::Tiles(t) => {
                let sums = ReachSums::of(layer.out_shape, reach);
                let st = check_tiling(l, layer, t, Some(&sums)).unwrap_or_default();
                (
                    t.count(layer.out_shape),
                    st.neurons_max,
                    st.words,
                    st.axons_max,
                    st.out_max,
                    tile_bound(l, layer, t, Some(&sums)),
                )
            }
        };
        // The neuron limit came from the state memory: name that.
        let bound = match bound {
            "neurons_per_core" if by_state => "neuron_state_memory",
            b => b,
        };
        let gp = &mut p.layers[gi];
        gp.neurons_per_core = npc;
        gp.synapse_memory_words = Some(words);
        gp.neuron_state_words = Some(n as u64 * state_words(l, &layer.neuron));
        gp.input_axons = Some(axons as u64);
        gp.output_axons = Some(max_out);
        gp.split_bound = Some(bound.to_string());
        if let Split::Tiles(t) = split {
            gp.tile = Some(t);
        }
        gp.cores = (next_core..next_core + ncores)
            .map(|k| serpentine(chip, k))
            .collect();
        next_core += ncores;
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
    let mut fan = Vec::new();
    for (gi, g) in groups.iter().enumerate() {
        if splits[gi].is_none() {
            continue;
        }
        let n = p.layers[gi].neurons;
        for &h in &g.outputs {
            let reach = reach_of(l, net, groups, &splits, gi, n, Some(h));
            if splits[h].is_none() || n == 0 {
                continue;
            }
            fan.push(FanOut {
                from: g.name(net).to_string(),
                to: groups[h].name(net).to_string(),
                mean_cores: reach.iter().map(|&x| x as f64).sum::<f64>() / n as f64,
                max_cores: reach.iter().copied().max().unwrap_or(0),
            });
        }
    }
    p.resources.fan_out = Some(fan);
    p.resources.cores = next_core;
    p.resources.synapse_memory_words =
        Some(p.layers.iter().filter_map(|g| g.synapse_memory_words).sum());
    p.violations = v;
    p
}
