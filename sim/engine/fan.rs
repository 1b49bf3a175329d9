//! Per-destination-core multicast tables: which slots (cores) of a layer an input spike
//! reaches, worked out once per engine. A spike is sent once to each core that holds at
//! least one neuron it has a synapse to, and to no other (Loihi's routing tables name
//! destination cores, not layers).

use super::program::{DivBy, Geo, PLayer};

/// The slots of one layer that each of its inputs reaches.
#[derive(Debug, Clone)]
pub(crate) enum Fan {
    /// Every slot: every input reaches every slot (a linear layer, or a layer on one core
    /// that every input reaches), or the mode sends every spike to every core.
    All,
    /// Input `idx` (C order over the layer's input) reaches slots
    /// `slots[off[idx]..off[idx + 1]]`, ascending.
    Some { off: Vec<u32>, slots: Vec<u32> },
}

impl Fan {
    /// The table of layer `p` with `nin` inputs; `targeted` is false where every slot
    /// receives every spike; `reach` is the layer's [`Reach`] table where it has one.
    pub fn of(p: &PLayer, nin: usize, targeted: bool, reach: Option<&Reach>) -> Fan {
        // Grouped convolutions keep the first slot's whole-layer arithmetic, which needs
        // every slot to receive every event.
        if !targeted || matches!(p.geo, Geo::Linear { .. }) || p.grouped.is_some() {
            return Fan::All;
        }
        let mut off = Vec::with_capacity(nin + 1);
        let mut slots = Vec::new();
        off.push(0);
        for idx in 0..nin {
            for s in 0..p.slots.len() {
                let hit = match reach {
                    Some(r) => r.reaches(idx, s),
                    None => {
                        let mut n_reached = 0;
                        p.for_spans(idx, |pos, n, _| n_reached += p.reach(s, pos, n));
                        n_reached > 0
                    }
                };
                if hit {
                    slots.push(s as u32);
                }
            }
            off.push(slots.len() as u32);
        }
        if slots.len() == nin * p.slots.len() {
            // Every input reaches every slot (a stride never skips an input).
            return Fan::All;
        }
        Fan::Some { off, slots }
    }

    /// Slots input `idx` reaches, or `None` for all of them.
    #[inline]
    pub fn slots(&self, idx: usize) -> Option<&[u32]> {
        match self {
            Fan::All => None,
            Fan::Some { off, slots } => Some(&slots[off[idx] as usize..off[idx + 1] as usize]),
        }
    }

    /// Messages `events` become when sent to a layer of `nslots` slots.
    pub fn messages(&self, events: &[(u32, i32)], nslots: usize) -> u64 {
        match self {
            Fan::All => (events.len() * nslots) as u64,
            Fan::Some { off, .. } => events
                .iter()
                .map(|&(i, _)| (off[i as usize + 1] - off[i as usize]) as u64)
                .sum(),
        }
    }
}

/// Entries above which a layer gets no [`Reach`] table (16 MiB): its events' counts are
/// then worked out from the spans as they arrive.
const MAX_REACH_ENTRIES: usize = 1 << 21;

/// Per layer: how many neurons of each slot an input event reaches and the synapse-memory
/// words it reads there, tabulated once per engine so that a delivered event costs the
/// slots that count it one lookup each instead of a walk over its rows.
///
/// A conv event's spans depend on its channel only through the weight offset (see
/// `program::receptive_fields`), so a row of the table serves every channel of one input
/// position; a linear event reaches every neuron of every slot, one row for all inputs.
#[derive(Debug, Clone)]
pub(crate) struct Reach {
    /// Input positions with a row of their own, `h * w` (conv) or 1 (linear), as a divisor:
    /// the row of an input in two multiplications instead of a division per event.
    per: DivBy,
    nslots: usize,
    /// `(neurons reached, words read)` of slot `s` for inputs at position `r`, at
    /// `[r * nslots + s]`; words read are those of the reached weights, rounded up to
    /// whole words, plus the axon's entry (0 where nothing is reached, or without a
    /// step model).
    tab: Vec<(u32, u32)>,
    /// The entries of `tab` that reach any neuron, row by row: those of row `r` at
    /// `hits[hit_off[r]..hit_off[r + 1]]`, in slot order.
    hit_off: Vec<u32>,
    hits: Vec<Hit>,
}

/// A slot that an input event reaches, with what it costs there: an entry of [`Reach`]'s
/// table that is not zero.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Hit {
    pub slot: u32,
    /// Neurons of the slot reached.
    pub reach: u32,
    /// Synapse-memory words read (0 without a step model).
    pub reads: u32,
}

impl Reach {
    /// The table of layer `p`, for a layer of `nin` inputs whose input map has `hw`
    /// positions per channel; `words` turns a reach in neurons into the words its weights
    /// take (`None`: no step model). `None` for grouped convolutions (their events reach
    /// a group of channels only) and where the table would exceed [`MAX_REACH_ENTRIES`].
    pub fn of(
        p: &PLayer,
        nin: usize,
        hw: usize,
        words: Option<&dyn Fn(u64) -> u64>,
    ) -> Option<Reach> {
        if p.grouped.is_some() || nin == 0 {
            return None;
        }
        let per = match p.geo {
            Geo::Conv { .. } => hw.clamp(1, nin),
            Geo::Linear { .. } => 1,
        };
        let nslots = p.slots.len();
        if per.saturating_mul(nslots) > MAX_REACH_ENTRIES || u32::try_from(nin).is_err() {
            return None;
        }
        let mut tab = Vec::with_capacity(per * nslots);
        for idx in 0..per {
            let (_, n, _, rows, _, _) = p.spans(idx);
            for s in 0..nslots {
                // A slot of whole channels: its channels at every position reached (the walk's
                // sum, without the walk).
                let reach = match p.uniform_range(s) {
                    Some((f0, f1)) => n * rows * (f1 - f0),
                    None => {
                        let mut reach = 0;
                        p.for_spans(idx, |pos, n, _| reach += p.reach(s, pos, n));
                        reach
                    }
                };
                let reads = match words {
                    Some(w) if reach > 0 => w(reach as u64) + 1,
                    _ => 0,
                };
                tab.push((u32::try_from(reach).ok()?, u32::try_from(reads).ok()?));
            }
        }
        let mut hit_off = Vec::with_capacity(per + 1);
        let mut hits = Vec::new();
        hit_off.push(0);
        for row in tab.chunks_exact(nslots.max(1)) {
            for (s, &(reach, reads)) in row.iter().enumerate() {
                if reach > 0 {
                    hits.push(Hit {
                        slot: s as u32,
                        reach,
                        reads,
                    });
                }
            }
            hit_off.push(u32::try_from(hits.len()).ok()?);
        }
        Some(Reach {
            per: DivBy::new(per),
            nslots,
            tab,
            hit_off,
            hits,
        })
    }

    /// `(neurons reached, words read)` on slot `s` of an event at input `idx`.
    #[inline]
    pub fn at(&self, idx: usize, s: usize) -> (u32, u32) {
        self.tab[self.per.rem(idx) * self.nslots + s]
    }

    /// The slots an event at input `idx` reaches, in slot order, with its cost on each:
    /// the entries of the event's row that are not zero, so that a walk over them costs
    /// one step per core the event is sent to, however many cores hold the layer.
    #[inline]
    pub fn hits(&self, idx: usize) -> &[Hit] {
        let r = self.per.rem(idx);
        &self.hits[self.hit_off[r] as usize..self.hit_off[r + 1] as usize]
    }

    /// `(neurons reached, words read)` on every slot, in slot order, of an event at input
    /// `idx`.
    #[inline]
    pub fn row(&self, idx: usize) -> &[(u32, u32)] {
        let r = self.per.rem(idx) * self.nslots;
        &self.tab[r..r + self.nslots]
    }

    /// [`Self::row`] where every input has the same one (a linear layer's table).
    #[inline]
    pub fn single_row(&self) -> Option<&[(u32, u32)]> {
        (self.tab.len() == self.nslots).then_some(&self.tab[..])
    }

    /// Whether an event at input `idx` reaches slot `s`.
    #[inline]
    pub fn reaches(&self, idx: usize, s: usize) -> bool {
        self.at(idx, s).0 > 0
    }
}
