//! The deterministic event queue: a binary heap keyed `(time, phase, seq)`.
//!
//! The insertion counter `seq` makes the order total: events with equal time and phase pop
//! in the order they were pushed (FIFO), so a run never depends on heap internals.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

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

struct Entry<T> {
    time: Ps,
    phase: Phase,
    seq: u64,
    item: T,
}

impl<T> Entry<T> {
    fn key(&self) -> (Ps, Phase, u64) {
        (self.time, self.phase, self.seq)
    }
}

impl<T> PartialEq for Entry<T> {
    fn eq(&self, o: &Self) -> bool {
        self.key() == o.key()
    }
}
impl<T> Eq for Entry<T> {}
impl<T> PartialOrd for Entry<T> {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl<T> Ord for Entry<T> {
    // Reversed: BinaryHeap is a max-heap and the earliest key must pop first.
    fn cmp(&self, o: &Self) -> Ordering {
        o.key().cmp(&self.key())
    }
}

/// A min-queue of `T` by `(time, phase, insertion order)`.
pub struct Queue<T> {
    heap: BinaryHeap<Entry<T>>,
    seq: u64,
}

impl<T> Default for Queue<T> {
    fn default() -> Self {
        Queue {
            heap: BinaryHeap::new(),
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
        self.heap.push(Entry {
            time,
            phase,
            seq: self.seq,
            item,
        });
        self.seq += 1;
    }

    /// The earliest event, FIFO among equal keys.
    pub fn pop(&mut self) -> Option<(Ps, Phase, T)> {
        self.heap.pop().map(|e| (e.time, e.phase, e.item))
    }

    /// Drops every pending event and restarts the insertion count (keeps the allocation).
    pub fn clear(&mut self) {
        self.heap.clear();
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
}
