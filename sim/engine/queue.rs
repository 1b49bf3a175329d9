//! The deterministic event queue: a 4-ary min-heap keyed `(time, phase, seq)`, over items
//! that wait in a slab.
//!
//! The insertion counter `seq` makes the order total: events with equal time and phase pop
//! in the order they were pushed (FIFO), so a run never depends on heap internals.
//!
//! The heap is our own rather than `std`'s `BinaryHeap`: the key is one `u128`, and a pop
//! walks the hole down choosing the smallest child by arithmetic, not a branch (Floyd's
//! bottom-up pop). Which child is smaller is a coin toss the branch predictor loses, and the
//! lost guesses were most of a frame's queue time.

/// Picoseconds since the start of an inference.
pub type Ps = u64;

/// Order of work that happens at the same instant.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Phase {
    /// Neuron updates and firing (a time step's start, or a layer that has all its input).
    Update,
    /// Spike packets arriving at a core.
    Deliver,
}

/// A heap entry: the key and where the item waits. Kept small because the heap moves
/// entries on every push and pop; the items stay put in [`Queue::items`].
#[derive(Clone, Copy)]
struct Entry {
    /// Time in the high 64 bits; below it the phase bit, then the insertion count: one
    /// comparison orders all three.
    key: u128,
    slot: u32,
}

/// Children per heap node: half the levels of a binary heap, for three comparisons per
/// level that do not branch on each other.
const ARITY: usize = 4;

/// Top bit of the low half of [`Entry::key`]: `Update` sorts before `Deliver`.
fn phase_bit(phase: Phase) -> u64 {
    match phase {
        Phase::Update => 0,
        Phase::Deliver => 1 << 63,
    }
}

/// A min-queue of `T` by `(time, phase, insertion order)`.
pub struct Queue<T> {
    /// Min-heap: every entry's key is at most its children's (`4i + 1 ..= 4i + 4`).
    heap: Vec<Entry>,
    /// Items by slot; `None` where free.
    items: Vec<Option<T>>,
    /// Free slots of `items`.
    free: Vec<u32>,
    seq: u64,
}

impl<T> Default for Queue<T> {
    fn default() -> Self {
        Queue {
            heap: Vec::new(),
            items: Vec::new(),
            free: Vec::new(),
            seq: 0,
        }
    }
}

impl<T> Queue<T> {
    /// An empty queue.
    pub fn new() -> Self {
        Self::default()
    }

    /// Schedules `item` at `time` in `phase`.
    pub fn push(&mut self, time: Ps, phase: Phase, item: T) {
        let slot = match self.free.pop() {
            Some(k) => {
                self.items[k as usize] = Some(item);
                k
            }
            None => {
                self.items.push(Some(item));
                (self.items.len() - 1) as u32
            }
        };
        debug_assert!(self.seq < 1 << 63);
        let e = Entry {
            key: (time as u128) << 64 | (phase_bit(phase) | self.seq) as u128,
            slot,
        };
        self.seq += 1;
        self.heap.push(e);
        self.sift_up(self.heap.len() - 1, e);
    }

    /// Moves `e`, which belongs at index `i`, up to its place.
    #[inline]
    fn sift_up(&mut self, mut i: usize, e: Entry) {
        while i > 0 {
            let parent = (i - 1) / ARITY;
            if self.heap[parent].key <= e.key {
                break;
            }
            self.heap[i] = self.heap[parent];
            i = parent;
        }
        self.heap[i] = e;
    }

    /// The earliest event, FIFO among equal keys.
    pub fn pop(&mut self) -> Option<(Ps, Phase, T)> {
        let last = self.heap.pop()?;
        let top = if self.heap.is_empty() {
            last
        } else {
            let top = self.heap[0];
            // The hole at the root goes down to a leaf, always to the smallest child; the
            // last entry then fills it and rises (rarely far: it came from the bottom).
            let n = self.heap.len();
            let mut i = 0;
            loop {
                let c = ARITY * i + 1;
                if c + ARITY <= n {
                    let k = |j: usize| self.heap[j].key;
                    let a = c + (k(c + 1) < k(c)) as usize;
                    let b = c + 2 + (k(c + 3) < k(c + 2)) as usize;
                    let m = if k(b) < k(a) { b } else { a };
                    self.heap[i] = self.heap[m];
                    i = m;
                } else {
                    if c < n {
                        let m = (c..n).min_by_key(|&j| self.heap[j].key).unwrap_or(c);
                        self.heap[i] = self.heap[m];
                        i = m;
                    }
                    break;
                }
            }
            self.sift_up(i, last);
            top
        };
        let item = self.items[top.slot as usize].take()?;
        self.free.push(top.slot);
        let order = top.key as u64;
        let phase = if order >> 63 == 0 {
            Phase::Update
        } else {
            Phase::Deliver
        };
        Some(((top.key >> 64) as Ps, phase, item))
    }

    /// Drops every pending event and restarts the insertion count (keeps the allocations).
    pub fn clear(&mut self) {
        self.heap.clear();
        self.items.clear();
        self.free.clear();
        self.seq = 0;
    }

    /// Number of pending events.
    pub fn len(&self) -> usize {
        self.heap.len()
    }

    /// True when nothing is pending.
    pub fn is_empty(&self) -> bool {
        self.heap.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pops_by_time_then_phase_then_fifo() {
        let mut q = Queue::new();
        q.push(5, Phase::Deliver, "d5a");
        q.push(5, Phase::Update, "u5");
        q.push(1, Phase::Deliver, "d1");
        q.push(5, Phase::Deliver, "d5b");
        q.push(5, Phase::Deliver, "d5c");
        let order: Vec<_> = std::iter::from_fn(|| q.pop().map(|e| e.2)).collect();
        assert_eq!(order, vec!["d1", "u5", "d5a", "d5b", "d5c"]);
    }

    #[test]
    fn reused_slots_keep_the_order() {
        let mut q = Queue::new();
        q.push(3, Phase::Deliver, 30);
        q.push(1, Phase::Deliver, 10);
        assert_eq!(q.pop(), Some((1, Phase::Deliver, 10)));
        // Takes the freed slot; still pops after the earlier push of equal key.
        q.push(3, Phase::Deliver, 31);
        q.push(3, Phase::Update, 32);
        let order: Vec<_> = std::iter::from_fn(|| q.pop().map(|e| e.2)).collect();
        assert_eq!(order, vec![32, 30, 31]);
        assert!(q.is_empty());
    }

    /// Interleaved pushes and pops against a sorted reference: the heap pops exactly the
    /// smallest `(time, phase, seq)` each time.
    #[test]
    fn matches_a_sorted_reference() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for round in 0..50 {
            let mut q = Queue::new();
            let mut want: Vec<(Ps, Phase, u64)> = Vec::new();
            let mut seq = 0u64;
            for _ in 0..400 {
                if rng.random_range(0..3) > 0 || want.is_empty() {
                    // Few distinct times, so that phase and FIFO order decide often.
                    let t = rng.random_range(0..(round % 7 + 2) as u64 * 3);
                    let ph = if rng.random_range(0..2) == 0 {
                        Phase::Update
                    } else {
                        Phase::Deliver
                    };
                    q.push(t, ph, seq);
                    want.push((t, ph, seq));
                    seq += 1;
                } else {
                    want.sort();
                    let w = want.remove(0);
                    assert_eq!(q.pop(), Some(w));
                }
            }
            want.sort();
            let rest: Vec<_> = std::iter::from_fn(|| q.pop()).collect();
            assert_eq!(rest, want);
        }
    }
}
