//! Hardware layers compiled for the event loop: kernels re-laid out so that the output
//! channels of one kernel tap are contiguous (one tight loop per reached position), and the
//! neurons split over the cores of the layout.
//!
//! Convolution weights stay one shared kernel per layer; synapse lists are never unrolled.

use super::{EngineError, GroupLayout};
use crate::model::{Shape, TileBox, Tiling};
use crate::neuron::dynapcnn::{Rule16, ROW_SLACK};
use crate::neuron::{Arith, HwLayer, HwNeuron, Synapses};

/// The neurons one core holds: a contiguous range of C-order indices `f * P + p`, or a
/// spatial tile (then `lo..hi` is unused).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Slot {
    pub core: usize,
    pub lo: usize,
    pub hi: usize,
    pub tile: Option<TileBox>,
}

impl Slot {
    /// Neurons on the slot.
    pub fn neurons(&self) -> usize {
        match self.tile {
            Some(b) => b.len(),
            None => self.hi - self.lo,
        }
    }
}

#[derive(Debug, Clone)]
pub(crate) enum Geo {
    Conv {
        h: usize,
        w: usize,
        kh: usize,
        kw: usize,
        sh: usize,
        sw: usize,
        ph: usize,
        pw: usize,
        oh: usize,
        ow: usize,
        /// Per residue `r` of `kx mod sw`: where its taps start in a row of [`PLayer::wspan`]
        /// and its largest `kx`.
        res: Vec<(usize, usize)>,
    },
    /// Weight column of each C-order input position.
    Linear { col: Vec<u32> },
}

#[derive(Debug, Clone)]
pub(crate) struct PLayer {
    pub geo: Geo,
    /// Output channels.
    pub f: usize,
    /// Output channels per kernel tap in the weight tables (`wt`, `wspan`, [`Self::rf`]
    /// offsets): `f`, or a group's channels where a grouped conv keeps only its own
    /// ([`Self::gcompact`]).
    pub wf: usize,
    /// Grouped conv whose weight tables hold, per input channel, only the `wf` output
    /// channels of its group (a depthwise filter touches its own channel only: a dense
    /// `C x k x k x C` table would be C times larger, mostly zeros, and slow to build).
    pub gcompact: bool,
    /// Largest weight magnitude, where every span weight fits 16 bits
    /// ([`Self::span_weights16`] is then filled on every arithmetic); `u32::MAX` otherwise.
    pub wmax16: u32,
    /// Output positions per channel.
    pub p: usize,
    /// Conv `[c][ky][kx][wf]`, linear `[j][f]`.
    pub wt: Vec<i32>,
    /// Conv: `wt` with each kernel row regrouped by `kx mod sw`, largest `kx` first, so that
    /// the taps one input event meets along an output row are contiguous, in output order
    /// (see [`Self::for_spans`]). Empty for linear layers, whose spans read `wt`.
    pub wspan: Vec<i32>,
    /// DynapCNN chip rule: `wt` and `wspan` as 16-bit words (the state's width), so that one
    /// SSE vector holds eight neurons. Akida and the sinabs rule: the same where every
    /// weight fits 16 bits (an event whose value times [`Self::wmax16`] fits too multiplies
    /// in 16 bits, exactly, twice the lanes of 32-bit products), empty otherwise. Loihi:
    /// empty (unit spikes add the 32-bit weights).
    pub wt16: Vec<i16>,
    /// See [`Self::wt16`].
    pub wspan16: Vec<i16>,
    pub slots: Vec<Slot>,
    /// One slot holding every neuron.
    pub full: bool,
    /// The spatial tiling of the slots, if tiled (slot `k` holds tile `k`).
    pub tiling: Option<Tiling>,
    /// Output shape (before pooling).
    pub out_shape: Shape,
    /// Per slot, per output position: the channel range it holds (multi-slot layers).
    pub franges: Vec<Vec<(u32, u32)>>,
    /// Per slot, `P + 1` prefix sums over positions of the channels it holds (multi-slot
    /// layers): the neurons of a run of positions in one subtraction.
    pub fcum: Vec<u32>,
    /// Per slot, the channel range it holds where that range is the same at every output
    /// position (a slot of whole channels, as Akida splits a layer by filters), `None`
    /// otherwise: the neurons an event reaches there are its positions times the range,
    /// with no per-position lookup.
    pub funi: Vec<Option<(u32, u32)>>,
    /// The neuron state (channel-last `q = pos * f + o`) cut into maximal runs held by one
    /// slot, as `(end, slot)` in order: the update pass attributes its work to slots a run
    /// at a time instead of looking up each neuron's slot.
    pub runs: Vec<(u32, u32)>,
    /// Per output channel, the slot holding all its neurons, where slots hold whole
    /// channels (empty otherwise; see [`Self::channel_slot`]).
    pub chan_slot: Vec<u32>,
    /// DynapCNN: the chip rule of the layer's neurons, worked out once.
    pub rule: Option<Rule16>,
    /// Loihi: [`HwLayer::lif_bias`] channel-last, as the state (empty: uniform bias).
    pub lif_bias: Vec<i64>,
    /// DynapCNN: the post-pool C-order targets of channel-last neuron `q = pos * f + o` are
    /// `post_tg[post_off[q]..post_off[q + 1]]`: tabulated, so that a spike costs no
    /// division. Empty for other arithmetics.
    pub post_off: Vec<u32>,
    /// See [`Self::post_off`].
    pub post_tg: Vec<u32>,
    /// DynapCNN, where no neuron has more than one post-pool target (DynapCNN's sum pools
    /// do not overlap: every shipped network): neuron `q`'s one target, [`NO_TARGET`] where
    /// pooling drops it. What [`Self::post_of`] gives, in one load a spike instead of two
    /// offsets and a slice. Empty otherwise (overlapping pools keep [`Self::post_of`]).
    pub post1: Vec<u32>,
    /// Conv: per input position of one channel (`h * w` of them), the output rows an event
    /// there reaches, the weight offset for channel 0 (see [`Self::rf_at`]).
    pub rf: Vec<Rf>,
    /// Conv: an input index's channel and position within it, `idx / (h * w)` and the
    /// remainder, without a division per event.
    pub rf_div: DivBy,
    /// Conv: the weight offset of one input channel to the next, `kh * kw * wf`.
    pub rf_chan: usize,
    /// Conv: weight offset from one reached output row to the next, `sh * kw * f`.
    pub rf_step: usize,
    /// Conv: the most output positions any input position reaches in one output row (the
    /// largest [`Rf::n`]): with [`Self::f`], the longest row an event updates.
    pub rf_n_max: usize,
    /// Grouped conv: `(input channels per group, output channels per group, input positions
    /// per channel)`; an event at input channel `c` reaches only output channels
    /// `g * fpg .. (g + 1) * fpg`, `g = c / cpg`. `None` for dense layers.
    pub grouped: Option<(usize, usize, usize)>,
}

impl PLayer {
    pub fn new(hw: &HwLayer, gl: &GroupLayout, arith: Arith) -> Result<PLayer, EngineError> {
        let f = hw.out_shape.c;
        let p = hw.out_shape.h * hw.out_shape.w;
        let n = f * p;
        let cin = hw.in_shape.c;
        let (geo, wt, wspan, wf) = match hw.synapses {
            Synapses::Conv {
                kernel: [kh, kw],
                stride: [sh, sw],
                pad: [ph, pw],
                ..
            } => {
                // Only the input channels of each output channel's group: dense tables hold
                // zeros elsewhere (a depthwise layer's C x C pairs would cost C times the
                // work); compact ones hold the group's channels only. The chip rule's rows
                // read dense tables.
                let groups = hw.groups.max(1);
                let fpg = (f / groups).max(1);
                let compact = groups > 1 && arith != Arith::Dynapcnn;
                let wf = if compact { fpg } else { f };
                let res = span_residues(kw, sw);
                // The chip rule reads `wt` itself (its rows follow `for_targets`); the other
                // arithmetics read only the span table, built straight from the weights.
                let wt = if arith == Arith::Dynapcnn {
                    let ident: Vec<usize> = (0..kw).collect();
                    conv_table(hw, wf, &ident)
                } else {
                    Vec::new()
                };
                let wspan = conv_table(hw, wf, &span_columns(kw, &res));
                let geo = Geo::Conv {
                    res,
                    h: hw.in_shape.h,
                    w: hw.in_shape.w,
                    kh,
                    kw,
                    sh,
                    sw,
                    ph,
                    pw,
                    oh: hw.out_shape.h,
                    ow: hw.out_shape.w,
                };
                (geo, wt, wspan, wf)
            }
            Synapses::Linear { .. } => {
                let nin = hw.in_shape.len();
                let mut wt = vec![0i32; nin * f];
                for o in 0..f {
                    for j in 0..nin {
                        wt[j * f + o] = hw.weight[o * nin + j];
                    }
                }
                let col = (0..nin).map(|i| hw.column_of(i) as u32).collect();
                (Geo::Linear { col }, wt, Vec::new(), f)
            }
        };
        if gl.cores.is_empty() {
            return Err(EngineError::Layout(format!(
                "hardware layer `{}` has no cores",
                hw.name
            )));
        }
        let mut slots = Vec::new();
        if let Some(t) = gl.tile {
            if !matches!(geo, Geo::Conv { .. }) {
                return Err(EngineError::Layout(format!(
                    "hardware layer `{}` is not a convolution: it cannot be tiled",
                    hw.name
                )));
            }
            let need = t.count(hw.out_shape);
            if need > gl.cores.len() {
                return Err(EngineError::Layout(format!(
                    "hardware layer `{}` is cut into {need} tiles, {} cores given",
                    hw.name,
                    gl.cores.len()
                )));
            }
            for k in 0..need {
                slots.push(Slot {
                    core: gl.cores[k],
                    lo: 0,
                    hi: 0,
                    tile: Some(t.tile(hw.out_shape, k)),
                });
            }
        } else if arith == Arith::Akida {
            let per = f.div_ceil(gl.cores.len());
            for (k, &core) in gl.cores.iter().enumerate() {
                let (a, b) = (k * per, ((k + 1) * per).min(f));
                if a < b {
                    slots.push(Slot {
                        core,
                        lo: a * p,
                        hi: b * p,
                        tile: None,
                    });
                }
            }
        } else {
            let npc = gl.neurons_per_core.max(1);
            let need = n.div_ceil(npc);
            if need > gl.cores.len() {
                return Err(EngineError::Layout(format!(
                    "hardware layer `{}` has {n} neurons: {need} cores of {npc} needed, {} given",
                    hw.name,
                    gl.cores.len()
                )));
            }
            for k in 0..need {
                slots.push(Slot {
                    core: gl.cores[k],
                    lo: k * npc,
                    hi: ((k + 1) * npc).min(n),
                    tile: None,
                });
            }
        }
        let full = slots.len() == 1 && slots[0].neurons() == n;
        // What `span_weights` hands out: the span table of a conv, `wt` of a linear layer.
        let spanw = match geo {
            Geo::Conv { .. } => &wspan,
            Geo::Linear { .. } => &wt,
        };
        let wmax = spanw.iter().map(|x| x.unsigned_abs()).max().unwrap_or(0);
        let (wt16, wspan16) = if arith == Arith::Dynapcnn {
            (narrow(hw, &wt)?, narrow(hw, &wspan)?)
        } else if arith != Arith::Loihi && wmax <= i16::MAX as u32 {
            // (`narrow` cannot fail here.) Not for Loihi: its events are unit spikes, which
            // add the 32-bit weights as they are (the 16-bit tables would never be read).
            match geo {
                Geo::Conv { .. } => (Vec::new(), narrow(hw, &wspan)?),
                Geo::Linear { .. } => (narrow(hw, &wt)?, Vec::new()),
            }
        } else {
            (Vec::new(), Vec::new())
        };
        let wmax16 = if wt16.is_empty() && wspan16.is_empty() {
            u32::MAX
        } else {
            wmax
        };
        let mut pl = PLayer {
            geo,
            f,
            wf,
            gcompact: wf != f,
            wmax16,
            p,
            wt,
            wspan,
            wt16,
            wspan16,
            rule: match hw.neuron {
                HwNeuron::If(params) => Some(Rule16::new(&params)),
                _ => None,
            },
            lif_bias: (0..hw.lif_bias.len())
                .map(|q| hw.lif_bias[(q % f) * p + q / f])
                .collect(),
            post_off: Vec::new(),
            post_tg: Vec::new(),
            post1: Vec::new(),
            slots,
            full,
            tiling: gl.tile,
            out_shape: hw.out_shape,
            franges: Vec::new(),
            fcum: Vec::new(),
            funi: Vec::new(),
            runs: Vec::new(),
            chan_slot: Vec::new(),
            rf: Vec::new(),
            rf_div: DivBy::new(1),
            rf_chan: 0,
            rf_step: 0,
            rf_n_max: 0,
            grouped: (hw.groups > 1 && matches!(hw.synapses, Synapses::Conv { .. })).then(|| {
                (
                    cin / hw.groups,
                    f / hw.groups,
                    hw.in_shape.h * hw.in_shape.w,
                )
            }),
        };
        pl.set_receptive_fields(hw.in_shape.len());
        if arith == Arith::Dynapcnn {
            pl.post_off.push(0);
            for q in 0..n {
                post_targets(hw, q % f, q / f, |t| pl.post_tg.push(t as u32));
                pl.post_off.push(pl.post_tg.len() as u32);
            }
            pl.post1 = single_targets(&pl.post_off, &pl.post_tg);
        }
        if !full {
            pl.franges = pl
                .slots
                .iter()
                .map(|s| {
                    (0..p)
                        .map(|pos| {
                            let (a, b) = pl.frange_calc(s, pos);
                            (a as u32, b as u32)
                        })
                        .collect()
                })
                .collect();
            for fr in &pl.franges {
                let mut sum = 0;
                pl.fcum.push(0);
                for &(a, b) in fr {
                    sum += b - a;
                    pl.fcum.push(sum);
                }
            }
            pl.funi = pl
                .franges
                .iter()
                .map(|fr| {
                    let first = fr.first().copied().unwrap_or((0, 0));
                    fr.iter().all(|&r| r == first).then_some(first)
                })
                .collect();
        } else {
            pl.funi = vec![Some((0, f as u32))];
        }
        // Slots of whole channels (every one uniform): a neuron's slot is its channel's,
        // looked up once per channel instead of searched for per neuron.
        let chan_slot: Option<Vec<u32>> = (pl.tiling.is_none()
            && pl.funi.iter().all(Option::is_some))
        .then(|| (0..f).map(|o| pl.slot_of(o * p) as u32).collect());
        let extend = |runs: &mut Vec<(u32, u32)>, end: usize, s: u32| match runs.last_mut() {
            Some(r) if r.1 == s => r.0 = end as u32,
            _ => runs.push((end as u32, s)),
        };
        match &chan_slot {
            Some(cs) => {
                // The channels' runs of one slot, `(end channel, slot)`, repeat at every
                // position: merged a run at a time, not a neuron at a time.
                let mut segs: Vec<(usize, u32)> = Vec::new();
                for (o, &s) in cs.iter().enumerate() {
                    match segs.last_mut() {
                        Some(g) if g.1 == s => g.0 = o + 1,
                        _ => segs.push((o + 1, s)),
                    }
                }
                for pos in 0..p {
                    for &(end, s) in &segs {
                        extend(&mut pl.runs, pos * f + end, s);
                    }
                }
            }
            None => {
                for q in 0..n {
                    let s = pl.slot_of((q % f) * p + q / f) as u32;
                    extend(&mut pl.runs, q + 1, s);
                }
            }
        }
        pl.chan_slot = chan_slot.unwrap_or_default();
        Ok(pl)
    }

    /// Output channels an event at C-order input position `idx` reaches: `(lo, hi)`.
    #[inline]
    pub fn group_of(&self, idx: usize) -> (usize, usize) {
        match self.grouped {
            None => (0, self.f),
            Some((cpg, fpg, hw)) => {
                let g = idx / hw / cpg;
                (g * fpg, (g + 1) * fpg)
            }
        }
    }

    /// Channels of position `pos` that slot number `s` holds.
    #[inline]
    pub fn frange(&self, s: usize, pos: usize) -> (usize, usize) {
        if self.full {
            return (0, self.f);
        }
        let (a, b) = self.franges[s][pos];
        (a as usize, b as usize)
    }

    /// The channel range slot number `s` holds at every position, if it is one range
    /// (see [`Self::funi`]).
    #[inline]
    pub fn uniform_range(&self, s: usize) -> Option<(usize, usize)> {
        self.funi
            .get(s)
            .copied()
            .flatten()
            .map(|(a, b)| (a as usize, b as usize))
    }

    /// Neurons slot number `s` holds at positions `pos .. pos + n` (all channels).
    #[inline]
    pub fn reach(&self, s: usize, pos: usize, n: usize) -> usize {
        if self.full {
            return n * self.f;
        }
        let cum = &self.fcum[s * (self.p + 1)..];
        (cum[pos + n] - cum[pos]) as usize
    }

    fn frange_calc(&self, s: &Slot, pos: usize) -> (usize, usize) {
        if let Some(b) = s.tile {
            let (y, x) = (pos / self.out_shape.w, pos % self.out_shape.w);
            return if (b.y0..b.y1).contains(&y) && (b.x0..b.x1).contains(&x) {
                (b.c0, b.c1)
            } else {
                (0, 0)
            };
        }
        let up = |b: usize| {
            if b > pos {
                (b - pos).div_ceil(self.p).min(self.f)
            } else {
                0
            }
        };
        (up(s.lo), up(s.hi))
    }

    /// The slot holding every neuron of output channel `o`, where slots hold whole channels.
    #[inline]
    pub fn channel_slot(&self, o: usize) -> Option<usize> {
        self.chan_slot.get(o).map(|&s| s as usize)
    }

    /// Slot holding C-order neuron `i`.
    #[inline]
    pub fn slot_of(&self, i: usize) -> usize {
        if self.slots.len() == 1 {
            return 0;
        }
        if let Some(t) = self.tiling {
            let o = self.out_shape;
            let (c, y, x) = (i / (o.h * o.w), (i / o.w) % o.h, i % o.w);
            return t.tile_of(o, c, y, x);
        }
        self.slots.iter().position(|s| i < s.hi).unwrap_or(0)
    }

    /// The `(position, weight row offset)` pairs [`Self::for_targets`] visits, into `buf`
    /// (cleared first): lets a heavy per-row body run as a plain loop in its caller.
    #[inline]
    pub fn targets_into(&self, idx: usize, buf: &mut Vec<(u32, u32)>) {
        buf.clear();
        self.for_targets(idx, |pos, wb| buf.push((pos as u32, wb as u32)));
    }

    /// Calls `visit(position, weight row offset)` for every output position that input
    /// position `idx` (C order over the input map) reaches.
    #[inline]
    pub fn for_targets(&self, idx: usize, mut visit: impl FnMut(usize, usize)) {
        match &self.geo {
            &Geo::Conv {
                kh, kw, sh, sw, ow, ..
            } => {
                // Iterate the reached output rows and columns directly (two divisions per
                // axis instead of one per kernel tap).
                let r = self.geo.reach(idx);
                for oy in r.oy_lo..r.oy_hi {
                    let ky = r.t - oy * sh;
                    let row = (r.c * kh + ky) * kw;
                    for ox in r.ox_lo..r.ox_hi {
                        let kx = r.u - ox * sw;
                        visit(oy * ow + ox, (row + kx) * self.wf);
                    }
                }
            }
            Geo::Linear { col } => visit(0, col[idx] as usize * self.f),
        }
    }

    /// Tabulates [`Self::rf`] for `nin` input positions.
    fn set_receptive_fields(&mut self, nin: usize) {
        if let Geo::Conv {
            h, w, kh, sh, kw, ..
        } = self.geo
        {
            self.rf_step = sh * kw * self.wf;
            self.rf_chan = kh * kw * self.wf;
            self.rf_div = DivBy::new(h * w);
        }
        self.rf = receptive_fields(self, nin);
        self.rf_n_max = self.rf.iter().map(|r| r.n as usize).max().unwrap_or(0);
    }

    /// Conv: [`Self::rf`]'s entry for input index `idx` (any channel): the entry of its
    /// position, the weight offset moved to its channel's kernels.
    #[inline]
    pub fn rf_at(&self, idx: usize) -> Rf {
        self.rf_chan_at(idx).1
    }

    /// [`Self::rf_at`] with the input channel of `idx`.
    #[inline]
    pub fn rf_chan_at(&self, idx: usize) -> (usize, Rf) {
        let (c, i) = self.rf_div.div_rem(idx);
        let r = self.rf[i];
        let w = if r.rows == 0 {
            r.w
        } else {
            r.w + (c * self.rf_chan) as u32
        };
        (c, Rf { w, ..r })
    }

    /// The weights [`Self::for_spans`] offsets point into.
    #[inline]
    pub fn span_weights(&self) -> &[i32] {
        match self.geo {
            Geo::Conv { .. } => &self.wspan,
            Geo::Linear { .. } => &self.wt,
        }
    }

    /// The post-pool C-order targets of channel-last neuron `q` (DynapCNN only).
    #[inline]
    pub fn post_of(&self, q: usize) -> &[u32] {
        &self.post_tg[self.post_off[q] as usize..self.post_off[q + 1] as usize]
    }

    /// [`Self::span_weights`] as 16-bit words (DynapCNN; other arithmetics where every
    /// weight fits 16 bits, empty otherwise).
    #[inline]
    pub fn span_weights16(&self) -> &[i16] {
        match self.geo {
            Geo::Conv { .. } => &self.wspan16,
            Geo::Linear { .. } => &self.wt16,
        }
    }

    /// [`Self::for_targets`] with the reached positions of one output row merged: calls
    /// `visit(first position, positions, weight offset)` where the positions are consecutive
    /// and their `positions x f` weights start at the offset in [`Self::span_weights`]. Same
    /// positions and weights, in the same order, as `for_targets`; a few long rows instead of
    /// many rows of `f`, and no divisions (convolutions read [`Self::rf`]).
    #[inline]
    pub fn for_spans(&self, idx: usize, mut visit: impl FnMut(usize, usize, usize)) {
        let (pos, n, wb, rows, dpos, dw) = self.spans(idx);
        for r in 0..rows {
            visit(pos + r * dpos, n, wb - r * dw);
        }
    }

    /// The spans of [`Self::for_spans`] as `(first position, positions, weight offset, rows,
    /// position step, weight step)`: row `r` starts at `pos + r * position step` with weights
    /// at `w - r * weight step`. For a caller whose per-row body is better as its own loop.
    #[inline]
    pub fn spans(&self, idx: usize) -> (usize, usize, usize, usize, usize, usize) {
        match &self.geo {
            Geo::Conv { ow, .. } => {
                let r = self.rf_at(idx);
                let (pos, n, w, rows) =
                    (r.pos as usize, r.n as usize, r.w as usize, r.rows as usize);
                (pos, n, w, rows, *ow, self.rf_step)
            }
            Geo::Linear { col } => (0, 1, col[idx] as usize * self.f, 1, 0, 0),
        }
    }

    /// A convolution's position step (`ow`) and weight step ([`Self::rf_step`]) of one
    /// reached row to the next, as [`Self::spans`] reads them with [`Self::rf_at`]: for a
    /// loop over many events that looks the geometry up once. `None` for linear layers.
    #[inline]
    pub fn conv_spans(&self) -> Option<(usize, usize)> {
        match self.geo {
            Geo::Conv { ow, .. } => Some((ow, self.rf_step)),
            Geo::Linear { .. } => None,
        }
    }

    /// The largest event magnitude whose products with every weight are exact in 16 bits
    /// (`|val| * wmax16 <= i16::MAX`, see [`Self::wmax16`]); `None` without 16-bit tables.
    #[inline]
    pub fn val_max16(&self) -> Option<u32> {
        match self.wmax16 {
            u32::MAX => None,
            0 => Some(u32::MAX),
            w => Some(i16::MAX as u32 / w),
        }
    }

    /// [`Self::for_spans`] computed from the geometry (what [`Self::rf`] tabulates, checked
    /// against it in the tests).
    #[cfg(test)]
    fn spans_calc(&self, idx: usize, mut visit: impl FnMut(usize, usize, usize)) {
        match &self.geo {
            Geo::Conv {
                kh,
                kw,
                sh,
                sw,
                ow,
                res,
                ..
            } => {
                let r = self.geo.reach(idx);
                if r.ox_lo >= r.ox_hi {
                    return;
                }
                // The first position meets the largest tap `kx0`; each next one the tap `sw`
                // smaller, which is the next one in its residue group of `wspan`.
                let kx0 = r.u - r.ox_lo * sw;
                let (start, last) = res[kx0 % sw];
                let col = start + (last - kx0) / sw;
                let n = r.ox_hi - r.ox_lo;
                for oy in r.oy_lo..r.oy_hi {
                    let ky = r.t - oy * sh;
                    visit(oy * ow + r.ox_lo, n, ((r.c * kh + ky) * kw + col) * self.wf);
                }
            }
            Geo::Linear { col } => visit(0, 1, col[idx] as usize * self.f),
        }
    }
}

/// [`PLayer::post1`] of the target table `post_tg[post_off[q]..post_off[q + 1]]`: each
/// neuron's one target or [`NO_TARGET`]; empty where a neuron has two or more, or a target
/// is [`NO_TARGET`] itself.
fn single_targets(post_off: &[u32], post_tg: &[u32]) -> Vec<u32> {
    let mut one = Vec::with_capacity(post_off.len().saturating_sub(1));
    for w in post_off.windows(2) {
        match &post_tg[w[0] as usize..w[1] as usize] {
            [] => one.push(NO_TARGET),
            &[t] if t != NO_TARGET => one.push(t),
            _ => return Vec::new(),
        }
    }
    one
}

/// [`PLayer::post1`]'s entry for a neuron that pooling drops (a target index no layer
/// reaches: a layer's outputs are counted in `u32`).
pub(crate) const NO_TARGET: u32 = u32::MAX;

/// Post-pool C-order targets of neuron `(f, pos)`.
#[inline]
pub(crate) fn post_targets(hw: &HwLayer, f: usize, pos: usize, mut visit: impl FnMut(usize)) {
    let ow = hw.out_shape.w;
    match &hw.pool {
        None => visit(f * hw.out_shape.h * ow + pos),
        Some(pl) => {
            let (y, x) = (pos / ow, pos % ow);
            let (ph, pw) = (hw.post_shape.h, hw.post_shape.w);
            for py in pl.windows(0, y, ph) {
                for px in pl.windows(1, x, pw) {
                    visit((f * ph + py) * pw + px);
                }
            }
        }
    }
}

/// The output rows `oy_lo..oy_hi` and columns `ox_lo..ox_hi` a conv input position reaches,
/// with its channel `c` and padded coordinates `(t, u)` (kernel tap = `t - oy * sh`).
#[derive(Default)]
struct Reach {
    c: usize,
    t: usize,
    u: usize,
    oy_lo: usize,
    oy_hi: usize,
    ox_lo: usize,
    ox_hi: usize,
}

impl Geo {
    /// [`Reach`] of C-order input position `idx` (convolutions; a linear layer reaches
    /// everything and has no geometry, so it gets an empty reach).
    #[inline]
    fn reach(&self, idx: usize) -> Reach {
        let &Geo::Conv {
            h,
            w,
            kh,
            kw,
            sh,
            sw,
            ph,
            pw,
            oh,
            ow,
            ..
        } = self
        else {
            return Reach::default();
        };
        let hw = h * w;
        let (c, y, x) = (idx / hw, (idx % hw) / w, idx % w);
        let (t, u) = (y + ph, x + pw);
        Reach {
            c,
            t,
            u,
            oy_lo: (t + 1).saturating_sub(kh).div_ceil(sh),
            oy_hi: (t / sh + 1).min(oh),
            ox_lo: (u + 1).saturating_sub(kw).div_ceil(sw),
            ox_hi: (u / sw + 1).min(ow),
        }
    }
}

/// Where an event at one input position lands in a conv layer (see [`PLayer::for_spans`]):
/// `rows` output rows of `n` consecutive positions, the first at `pos`, each next one `ow`
/// further; weights at `w`, each next row [`PLayer::rf_step`] lower (one kernel row up).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct Rf {
    pub pos: u32,
    pub n: u32,
    pub w: u32,
    pub rows: u32,
}

/// [`PLayer::rf`] for a layer of `nin` inputs (empty for linear layers).
///
/// An event's spans depend on its channel only through the weight offset, which moves by
/// one channel's kernel (`kh * kw * wf`) per channel: the spans of channel 0's positions are
/// worked out once and shifted for the others as they are looked up ([`PLayer::rf_at`]; a
/// table over every channel was 2 M entries, 34 MB, for AkidaNet 0.5/224).
fn receptive_fields(pl: &PLayer, nin: usize) -> Vec<Rf> {
    let &Geo::Conv {
        h,
        w,
        kh,
        kw,
        sh,
        sw,
        ph,
        pw,
        oh,
        ow,
        ref res,
    } = &pl.geo
    else {
        return Vec::new();
    };
    // The reach is separable: the rows an input row meets (and the kernel row of the first)
    // depend on `y` only, the columns (and the regrouped tap of the first) on `x` only, as
    // `Geo::reach` and `PLayer::spans_calc` work them out; `h + w` of those, then one entry
    // per position, instead of the whole walk per position.
    let ys: Vec<Option<(usize, usize, usize)>> = (0..h)
        .map(|y| {
            let t = y + ph;
            let lo = (t + 1).saturating_sub(kh).div_ceil(sh);
            let hi = (t / sh + 1).min(oh);
            (lo < hi).then(|| (lo, hi - lo, t - lo * sh))
        })
        .collect();
    let xs: Vec<Option<(usize, usize, usize)>> = (0..w)
        .map(|x| {
            let u = x + pw;
            let lo = (u + 1).saturating_sub(kw).div_ceil(sw);
            let hi = (u / sw + 1).min(ow);
            (lo < hi).then(|| {
                let kx0 = u - lo * sw;
                let (start, last) = res[kx0 % sw];
                (lo, hi - lo, start + (last - kx0) / sw)
            })
        })
        .collect();
    let wf = pl.wf;
    let mut rf = Vec::with_capacity((h * w).min(nin));
    for y in ys {
        for &x in &xs {
            rf.push(match (y, x) {
                (Some((oy, rows, ky)), Some((ox, n, col))) => Rf {
                    pos: (oy * ow + ox) as u32,
                    n: n as u32,
                    w: ((ky * kw + col) * wf) as u32,
                    rows: rows as u32,
                },
                _ => Rf::default(),
            });
        }
    }
    rf.truncate(nin);
    rf
}

/// Quotient and remainder by a divisor fixed per layer, for 32-bit numerators (event
/// indices): Lemire's fastdiv, `q = (M * n) >> 64` with `M = ceil(2^64 / d)`, exact for
/// every `n, d < 2^32`; a multiplication per event instead of a division.
#[derive(Debug, Clone, Copy)]
pub(crate) struct DivBy {
    d: u64,
    m: u64,
}

impl DivBy {
    /// Division by `d` (at least 1, below 2^32).
    pub fn new(d: usize) -> DivBy {
        let d = d.max(1) as u64;
        DivBy {
            d,
            // `u64::MAX / d + 1` is `ceil(2^64 / d)`; it wraps to 0 for `d = 1` only.
            m: (u64::MAX / d).wrapping_add(1),
        }
    }

    /// `(n / d, n % d)` for `n < 2^32`.
    #[inline]
    pub fn div_rem(self, n: usize) -> (usize, usize) {
        if self.d == 1 {
            return (n, 0);
        }
        let q = ((u128::from(self.m) * n as u128) >> 64) as u64;
        (q as usize, n - (q * self.d) as usize)
    }

    /// `n % d` for `n < 2^32`, in two multiplications (Lemire's fastmod: the low 64 bits of
    /// `M * n` are the fraction `n / d` scaled by 2^64; times `d`, the high bits are the
    /// remainder). Exact for `d = 1` too (`M` wraps to 0).
    #[inline]
    pub fn rem(self, n: usize) -> usize {
        let low = self.m.wrapping_mul(n as u32 as u64);
        ((u128::from(low) * u128::from(self.d)) >> 64) as usize
    }
}

/// Per residue `r < sw` of `kx mod sw`: `(first column in a regrouped kernel row, largest kx)`
/// (taps `kx = r, r + sw, ... < kw`; a residue without taps is never looked up).
fn span_residues(kw: usize, sw: usize) -> Vec<(usize, usize)> {
    let mut start = 0;
    (0..sw)
        .map(|r| {
            let m = if r < kw { (kw - 1 - r) / sw + 1 } else { 0 };
            let e = (start, r + sw * m.saturating_sub(1));
            start += m;
            e
        })
        .collect()
}

/// `w` as 16-bit words, plus [`ROW_SLACK`] zeros of slack for a row kernel's last block.
/// DynapCNN weights are 8-bit after quantisation, so a wider one is a bug upstream, reported
/// rather than wrapped.
///
/// [`Rule16::row`]: crate::neuron::dynapcnn::Rule16::row
fn narrow(hw: &HwLayer, w: &[i32]) -> Result<Vec<i16>, EngineError> {
    // Checked first (a reduction without an early exit, which vectorises), then converted
    // in a plain loop: collecting `Result`s one weight at a time cost a tenth of an AkidaNet
    // engine's set-up (callgrind).
    let bad = w.iter().fold(false, |b, &x| b | (i32::from(x as i16) != x));
    if let Some(x) = w.iter().find(|&&x| bad && i16::try_from(x).is_err()) {
        return Err(EngineError::Layout(format!(
            "hardware layer `{}`: weight {x} does not fit the 16-bit state",
            hw.name
        )));
    }
    let mut out = Vec::with_capacity(w.len() + ROW_SLACK);
    out.extend(w.iter().map(|&x| x as i16));
    out.extend([0; ROW_SLACK]);
    Ok(out)
}

/// Per kernel column `kx`, its column in a row of [`PLayer::wspan`] (see
/// [`span_residues`]): the taps of residue `r` from the largest down.
fn span_columns(kw: usize, res: &[(usize, usize)]) -> Vec<usize> {
    let sw = res.len();
    (0..kw)
        .map(|kx| {
            let (start, last) = res[kx % sw];
            start + (last - kx) / sw
        })
        .collect()
}

/// A conv layer's weights as a `[c][ky][column][wf]` table, tap `kx` of a kernel row in
/// column `cols[kx]` (identity: [`PLayer::wt`]; [`span_columns`]: [`PLayer::wspan`]), in one
/// pass over the stored weights `[o][c / groups][ky][kx]`: `wf` is `f`, or a group's
/// channels where the table is compact (zeros between groups in a dense one).
fn conv_table(hw: &HwLayer, wf: usize, cols: &[usize]) -> Vec<i32> {
    let Synapses::Conv {
        kernel: [kh, kw],
        flip,
        ..
    } = hw.synapses
    else {
        return Vec::new();
    };
    let (cin, f) = (hw.in_shape.c, hw.out_shape.c);
    let groups = hw.groups.max(1);
    let (cpg, fpg) = (cin / groups, (f / groups).max(1));
    let mut t = vec![0i32; cin * kh * kw * wf];
    let kk = kh * kw;
    // The table offset of each stored tap `(sy, sx)` within one input channel's block.
    let tap: Vec<usize> = (0..kk)
        .map(|i| {
            let (sy, sx) = (i / kw, i % kw);
            let (ky, kx) = if flip {
                (kh - 1 - sy, kw - 1 - sx)
            } else {
                (sy, sx)
            };
            (ky * kw + cols[kx]) * wf
        })
        .collect();
    // ... and of each stored weight of one output channel, from its group's first channel.
    let offs: Vec<usize> = (0..cpg * kk)
        .map(|j| (j / kk) * kk * wf + tap[j % kk])
        .collect();
    for (o, wo) in hw.weight.chunks_exact(cpg * kk).enumerate().take(f) {
        let g = o / fpg;
        let col = if wf == f { o } else { o - g * fpg };
        let base = g * cpg * kk * wf + col;
        // Input channels past `cin` (a group cut short) have no weights.
        let take = (((g + 1) * cpg).min(cin)).saturating_sub(g * cpg) * kk;
        let (wo, offs) = (&wo[..take], &offs[..take]);
        for j in 0..take {
            t[base + offs[j]] = wo[j];
        }
    }
    t
}

/// Conv: `wt` regrouped for [`PLayer::for_spans`]; linear: empty (what [`conv_table`] builds
/// directly, kept as its reference).
#[cfg(test)]
fn span_weights(geo: &Geo, wt: &[i32], f: usize) -> Vec<i32> {
    let Geo::Conv { kw, sw, res, .. } = geo else {
        return Vec::new();
    };
    let mut out = vec![0; wt.len()];
    for (krow, orow) in wt.chunks_exact(kw * f).zip(out.chunks_exact_mut(kw * f)) {
        for &(start, last) in res.iter().filter(|&&(_, last)| last < *kw) {
            let taps = (0..=last).rev().step_by(*sw);
            for (j, kx) in taps.enumerate() {
                orow[(start + j) * f..(start + j + 1) * f]
                    .copy_from_slice(&krow[kx * f..(kx + 1) * f]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A conv layer of random weights with every geometry field set.
    #[allow(clippy::too_many_arguments)]
    fn conv(
        cin: usize,
        (h, w): (usize, usize),
        (kh, kw): (usize, usize),
        (sh, sw): (usize, usize),
        (ph, pw): (usize, usize),
        f: usize,
    ) -> PLayer {
        let (oh, ow) = ((h + 2 * ph - kh) / sh + 1, (w + 2 * pw - kw) / sw + 1);
        let wt: Vec<i32> = (0..cin * kh * kw * f)
            .map(|i| (i as i32 * 37 % 101) - 50)
            .collect();
        let geo = Geo::Conv {
            h,
            w,
            kh,
            kw,
            sh,
            sw,
            ph,
            pw,
            oh,
            ow,
            res: span_residues(kw, sw),
        };
        let wspan = span_weights(&geo, &wt, f);
        let mut pl = PLayer {
            geo,
            f,
            wf: f,
            gcompact: false,
            wmax16: u32::MAX,
            p: oh * ow,
            wt,
            wspan,
            wt16: Vec::new(),
            wspan16: Vec::new(),
            rule: None,
            lif_bias: Vec::new(),
            post_off: Vec::new(),
            post_tg: Vec::new(),
            post1: Vec::new(),
            slots: Vec::new(),
            full: true,
            tiling: None,
            out_shape: Shape::new(f, oh, ow),
            franges: Vec::new(),
            fcum: Vec::new(),
            funi: Vec::new(),
            runs: Vec::new(),
            chan_slot: Vec::new(),
            rf: Vec::new(),
            rf_div: DivBy::new(1),
            rf_chan: 0,
            rf_step: 0,
            rf_n_max: 0,
            grouped: None,
        };
        pl.set_receptive_fields(cin * h * w);
        pl
    }

    /// `conv_table` equals the tables it replaced: `wt` tap by tap through
    /// [`HwLayer::conv_weight`] (dense or compact per group, flipped or not), and `wspan` as
    /// `span_weights` regroups that `wt`.
    #[test]
    fn conv_tables_in_one_pass_equal_the_tap_by_tap_ones() {
        let cases = [
            // (cin, f, groups, (kh, kw), (sh, sw), flip, compact)
            (3, 4, 1, (3, 3), (2, 2), true, false),
            (6, 6, 6, (3, 3), (1, 1), true, true),
            (6, 6, 6, (3, 3), (2, 2), false, false),
            (4, 8, 2, (5, 2), (1, 2), false, true),
            (8, 4, 4, (1, 4), (1, 3), true, true),
            (5, 7, 1, (1, 1), (1, 1), false, false),
        ];
        for (cin, f, groups, (kh, kw), (sh, sw), flip, compact) in cases {
            let cpg = cin / groups;
            let weight: Vec<i32> = (0..f * cpg * kh * kw)
                .map(|i| (i as i32 * 29 % 97) - 48)
                .collect();
            let hw = HwLayer {
                name: "t".into(),
                layers: vec![0],
                inputs: Vec::new(),
                outputs: Vec::new(),
                in_shape: Shape::new(cin, 9, 9),
                out_shape: Shape::new(f, 5, 5),
                post_shape: Shape::new(f, 5, 5),
                synapses: Synapses::Conv {
                    kernel: [kh, kw],
                    stride: [sh, sw],
                    pad: [0, 0],
                    flip,
                },
                pool: None,
                weight,
                bias: vec![0; f],
                groups,
                acts: Vec::new(),
                lif_bias: Vec::new(),
                neuron: HwNeuron::None,
                scale: 1.0,
            };
            let fpg = f / groups;
            let wf = if compact { fpg } else { f };
            let mut want = vec![0i32; cin * kh * kw * wf];
            for o in 0..f {
                let g = o / fpg;
                let col = if compact { o - g * fpg } else { o };
                for c in 0..cin {
                    if compact && c / cpg != g {
                        continue;
                    }
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let (sy, sx) = if flip {
                                (kh - 1 - ky, kw - 1 - kx)
                            } else {
                                (ky, kx)
                            };
                            want[((c * kh + ky) * kw + kx) * wf + col] =
                                hw.conv_weight(o, c, sy, sx);
                        }
                    }
                }
            }
            let ident: Vec<usize> = (0..kw).collect();
            assert_eq!(conv_table(&hw, wf, &ident), want, "wt {cin} {f} {groups}");
            let res = span_residues(kw, sw);
            let geo = Geo::Conv {
                h: 9,
                w: 9,
                kh,
                kw,
                sh,
                sw,
                ph: 0,
                pw: 0,
                oh: 5,
                ow: 5,
                res: res.clone(),
            };
            assert_eq!(
                conv_table(&hw, wf, &span_columns(kw, &res)),
                span_weights(&geo, &want, wf),
                "wspan {cin} {f} {groups}"
            );
        }
    }

    #[test]
    fn receptive_fields_shifted_per_channel_equal_the_direct_table() {
        let cases = [
            ((3, 3), (2, 2), (1, 1)),
            ((5, 2), (1, 2), (2, 0)),
            ((5, 5), (2, 2), (0, 0)),
            ((3, 3), (1, 1), (0, 0)),
            ((3, 2), (1, 2), (1, 1)),
            ((4, 5), (3, 3), (2, 1)),
            ((2, 2), (3, 3), (0, 0)),
            ((1, 4), (1, 4), (0, 3)),
            ((1, 1), (1, 1), (0, 0)),
            ((7, 7), (1, 1), (3, 3)),
        ];
        for (k, st, pad) in cases {
            let pl = conv(3, (7, 6), k, st, pad, 4);
            let direct: Vec<(u32, u32, u32, u32)> = (0..3 * 7 * 6)
                .map(|idx| {
                    let mut r = (0, 0, 0, 0);
                    pl.spans_calc(idx, |pos, n, w| {
                        if r.3 == 0 {
                            (r.0, r.1, r.2) = (pos as u32, n as u32, w as u32);
                        }
                        r.3 += 1;
                    });
                    r
                })
                .collect();
            let table: Vec<(u32, u32, u32, u32)> = (0..3 * 7 * 6)
                .map(|idx| pl.rf_at(idx))
                .map(|r| (r.pos, r.n, r.w, r.rows))
                .collect();
            assert_eq!(table, direct, "k {k:?} s {st:?} pad {pad:?}");
        }
    }

    /// `DivBy` equals `/` and `%` (`div_rem` and `rem`): small divisors, powers of two and
    /// their neighbours, the largest ones, over numerators at the ends of the 32-bit range
    /// and near multiples.
    /// [`PLayer::post1`] lists exactly [`PLayer::post_of`]'s one target (or none) of every
    /// neuron of the DynapCNN ball network's layers (sum pools, some neurons cropped), and
    /// is empty for a table where a neuron has two targets.
    #[test]
    fn single_targets_equal_the_target_lists() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let chip = crate::chip::load_path(&root.join("chips/speck2f.toml")).unwrap();
        let net = crate::model::load(&root.join("models/ball-dynapcnn-trained.toml")).unwrap();
        let layout = crate::engine::Layout::sequential(&chip, &net).unwrap();
        let eng =
            crate::engine::Engine::new(&chip, &net, &layout, &crate::engine::RunOptions::default())
                .unwrap();
        let (mut one, mut none) = (0, 0);
        for p in &eng.prog {
            assert_eq!(p.post1.len(), p.post_off.len() - 1);
            for (q, &t) in p.post1.iter().enumerate() {
                match p.post_of(q) {
                    [] => {
                        assert_eq!(t, NO_TARGET);
                        none += 1;
                    }
                    &[u] => {
                        assert_eq!(t, u);
                        one += 1;
                    }
                    more => panic!("neuron {q}: {more:?}"),
                }
            }
        }
        // Not vacuous: both kinds occur (conv2's 13 x 13 map loses its last row and column
        // to the 2 x 2 pool).
        assert!(one > 1000 && none > 0, "{one} {none}");
        assert_eq!(single_targets(&[0, 1, 1, 3], &[7, 8, 9]), Vec::<u32>::new());
        assert_eq!(
            single_targets(&[0, 1, 1, 2], &[7, 9]),
            vec![7, NO_TARGET, 9]
        );
        assert_eq!(single_targets(&[0, 1], &[NO_TARGET]), Vec::<u32>::new());
    }

    #[test]
    fn fast_division_equals_the_division() {
        let mut ds: Vec<u64> = (1..300).collect();
        for k in 1..32 {
            ds.extend([(1u64 << k) - 1, 1 << k, (1 << k) + 1]);
        }
        ds.extend([12544, 50176, 3136, 784, 196, 49, u32::MAX as u64]);
        for d in ds {
            let dv = DivBy::new(d as usize);
            let mut ns: Vec<u64> = (0..200).collect();
            ns.extend([u32::MAX as u64, u32::MAX as u64 - 1, 1 << 31]);
            for m in [1u64, 2, 3, 1000, 65_537, (u32::MAX as u64) / d] {
                let b = m.saturating_mul(d);
                ns.extend(
                    [b.saturating_sub(1), b, b + 1]
                        .into_iter()
                        .filter(|&n| n <= u32::MAX as u64),
                );
            }
            for n in ns {
                assert_eq!(
                    dv.div_rem(n as usize),
                    ((n / d) as usize, (n % d) as usize),
                    "{n} / {d}"
                );
                assert_eq!(dv.rem(n as usize), (n % d) as usize, "{n} % {d}");
            }
        }
    }

    #[test]
    fn spans_visit_the_targets_in_order() {
        let cases = [
            ((5, 5), (2, 2), (0, 0)),
            ((3, 3), (1, 1), (0, 0)),
            ((3, 2), (1, 2), (1, 1)),
            ((4, 5), (3, 3), (2, 1)),
            ((2, 2), (3, 3), (0, 0)),
            ((1, 4), (1, 4), (0, 3)),
            ((1, 1), (1, 1), (0, 0)),
        ];
        for (k, s, pad) in cases {
            let pl = conv(2, (11, 9), k, s, pad, 3);
            for idx in 0..2 * 11 * 9 {
                let mut want = Vec::new();
                pl.for_targets(idx, |pos, wb| {
                    want.push((pos, pl.wt[wb..wb + pl.f].to_vec()));
                });
                let mut got = Vec::new();
                pl.for_spans(idx, |pos, n, wb| {
                    let ws = &pl.span_weights()[wb..wb + n * pl.f];
                    for (i, wr) in ws.chunks(pl.f).enumerate() {
                        got.push((pos + i, wr.to_vec()));
                    }
                });
                assert_eq!(got, want, "k {k:?} s {s:?} pad {pad:?} idx {idx}");
            }
        }
    }
}
