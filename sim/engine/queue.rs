//! The deterministic event queue: a min-queue keyed `(time, phase, seq)`.
//!
//! The insertion counter `seq` makes the order total: events with equal time and phase pop
//! in the order they were pushed (FIFO), so a run never depends on the queue's internals.
//!
//! It is a merge of sorted runs rather than a heap of entries. A core that serves a burst
//! pushes its output packets in time order, so consecutive pushes mostly extend one sorted
//! run; a pop takes the smallest head among a handful of runs. A binary heap instead paid
//! a sift through every level per pop, with a branch per level its predictor loses, and
//! that was a fifth of a DynapCNN frame. Pushes out of order only start more runs: any
//! push order is correct, a random one just degrades to a heap of one-entry runs.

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

/// Top bit of the low half of a key: `Update` sorts before `Deliver`.
fn phase_bit(phase: Phase) -> u64 {
    match phase {
        Phase::Update => 0,
        Phase::Deliver => 1 << 63,
    }
}

/// Time in the high 64 bits; below it the phase bit, then the insertion count: one
/// comparison orders all three.
type Key = u128;

/// A sorted run: arena entries `head..end`, the first (smallest) key cached.
#[derive(Debug, Clone, Copy)]
struct Run {
    head: usize,
    end: usize,
    key: Key,
}

/// Below this many arena entries the arena is never compacted.
const COMPACT_MIN: usize = 4096;

/// A min-queue of `T` by `(time, phase, insertion order)`.
pub struct Queue<T> {
    /// Entries of all runs, each run contiguous and sorted; taken ones are `None`.
    arena: Vec<(Key, Option<T>)>,
    /// Runs by id (ids of drained runs are reused).
    runs: Vec<Run>,
    free_runs: Vec<u32>,
    /// Min-heap of the live runs' ids by head key.
    heap: Vec<u32>,
    /// The run that ends at the arena's end: a push with a larger key extends it.
    tail: Option<u32>,
    /// Entries not yet popped.
    live: usize,
    seq: u64,
}

impl<T> Default for Queue<T> {
    fn default() -> Self {
        Queue {
            arena: Vec::new(),
            runs: Vec::new(),
            free_runs: Vec::new(),
            heap: Vec::new(),
            tail: None,
            live: 0,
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
        debug_assert!(self.seq < 1 << 63);
        let key = (time as Key) << 64 | (phase_bit(phase) | self.seq) as Key;
        self.seq += 1;
        self.live += 1;
        if self.arena.len() >= COMPACT_MIN && self.arena.len() > 4 * self.live {
            self.compact();
        }
        if let Some(t) = self.tail {
            let r = &mut self.runs[t as usize];
            if r.end == self.arena.len() && self.arena[r.end - 1].0 < key {
                r.end += 1;
                self.arena.push((key, Some(item)));
                return;
            }
        }
        let head = self.arena.len();
        self.arena.push((key, Some(item)));
        let run = Run {
            head,
            end: head + 1,
            key,
        };
        let id = match self.free_runs.pop() {
            Some(id) => {
                self.runs[id as usize] = run;
                id
            }
            None => {
                self.runs.push(run);
                (self.runs.len() - 1) as u32
            }
        };
        self.tail = Some(id);
        self.heap.push(id);
        self.sift_up(self.heap.len() - 1);
    }

    /// The earliest event, FIFO among equal keys.
    pub fn pop(&mut self) -> Option<(Ps, Phase, T)> {
        let &id = self.heap.first()?;
        let r = &mut self.runs[id as usize];
        let (key, item) = std::mem::take(&mut self.arena[r.head]);
        r.head += 1;
        self.live -= 1;
        if r.head < r.end {
            r.key = self.arena[r.head].0;
        } else {
            // Drained: the last run takes the root's place.
            self.free_runs.push(id);
            if self.tail == Some(id) {
                self.tail = None;
            }
            let last = self.heap.pop().unwrap_or(id);
            if self.heap.is_empty() {
                self.arena.clear();
                self.tail = None;
            } else {
                self.heap[0] = last;
            }
        }
        self.sift_down(0);
        let order = key as u64;
        let phase = if order >> 63 == 0 {
            Phase::Update
        } else {
            Phase::Deliver
        };
        Some(((key >> 64) as Ps, phase, item?))
    }

    fn key_at(&self, i: usize) -> Key {
        self.runs[self.heap[i] as usize].key
    }

    fn sift_up(&mut self, mut i: usize) {
        while i > 0 {
            let parent = (i - 1) / 2;
            if self.key_at(parent) <= self.key_at(i) {
                break;
            }
            self.heap.swap(i, parent);
            i = parent;
        }
    }

    fn sift_down(&mut self, mut i: usize) {
        let n = self.heap.len();
        loop {
            let c = 2 * i + 1;
            if c >= n {
                return;
            }
            let c = if c + 1 < n && self.key_at(c + 1) < self.key_at(c) {
                c + 1
            } else {
                c
            };
            if self.key_at(i) <= self.key_at(c) {
                return;
            }
            self.heap.swap(i, c);
            i = c;
        }
    }

    /// Moves the live runs to the front of a fresh arena (keys and heap order unchanged),
    /// so that a queue that never drains does not grow by every entry it ever held.
    fn compact(&mut self) {
        let mut arena = Vec::with_capacity(self.live * 2);
        for &id in &self.heap {
            let r = &mut self.runs[id as usize];
            let head = arena.len();
            arena.extend(
                self.arena[r.head..r.end]
                    .iter_mut()
                    .map(|e| (e.0, e.1.take())),
            );
            (r.head, r.end) = (head, arena.len());
        }
        self.arena = arena;
        self.tail = None;
    }

    /// Drops every pending event and restarts the insertion count (keeps the allocations).
    pub fn clear(&mut self) {
        self.arena.clear();
        self.runs.clear();
        self.free_runs.clear();
        self.heap.clear();
        self.tail = None;
        self.live = 0;
        self.seq = 0;
    }

    /// Number of pending events.
    pub fn len(&self) -> usize {
        self.live
    }

    /// True when nothing is pending.
    pub fn is_empty(&self) -> bool {
        self.live == 0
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

    /// A queue that never drains (a long sorted run, as spread input events are, with
    /// pops and random pushes interleaved) compacts its arena and keeps the order.
    #[test]
    fn long_lived_queue_compacts_and_keeps_the_order() {
        use rand::{RngExt, SeedableRng};
        use std::cmp::Reverse;
        use std::collections::BinaryHeap;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut q = Queue::new();
        let mut want = BinaryHeap::new();
        let mut seq = 0u64;
        let mut push = |q: &mut Queue<u64>, want: &mut BinaryHeap<_>, t: Ps, ph: Phase| {
            q.push(t, ph, seq);
            want.push(Reverse((t, ph, seq)));
            seq += 1;
        };
        for t in 0..10_000 {
            push(&mut q, &mut want, t * 10, Phase::Deliver);
        }
        let mut now = 0;
        let mut peak = 0;
        for _ in 0..300_000 {
            if rng.random_range(0..2) == 0 && !want.is_empty() {
                let Reverse(w) = want.pop().unwrap();
                assert_eq!(q.pop(), Some(w));
                now = w.0;
            } else {
                let t = now + rng.random_range(0..500);
                let ph = if rng.random_range(0..4) == 0 {
                    Phase::Update
                } else {
                    Phase::Deliver
                };
                push(&mut q, &mut want, t, ph);
            }
            assert_eq!(q.len(), want.len());
            // Compaction bounds the arena by the most entries ever live, not by every
            // entry ever pushed (~160,000 here).
            peak = peak.max(q.len());
            assert!(
                q.arena.len() <= 4 * peak + COMPACT_MIN,
                "{} {peak}",
                q.arena.len()
            );
        }
        while let Some(Reverse(w)) = want.pop() {
            assert_eq!(q.pop(), Some(w));
        }
        assert!(q.is_empty() && q.pop().is_none());
        assert!(q.arena.is_empty());
    }
}
