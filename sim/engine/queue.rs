//! The deterministic event queue: a binary heap keyed `(time, phase, seq)`, over items that
//! wait in a slab.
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

/// A heap entry: the key and where the item waits. Kept small (24 bytes) because the heap
/// moves entries on every push and pop; the items stay put in [`Queue::items`].
struct Entry {
    time: Ps,
    /// The phase in the top bit, the insertion count below: one comparison orders both.
    order: u64,
    slot: u32,
}

impl Entry {
    fn key(&self) -> (Ps, u64) {
        (self.time, self.order)
    }
}

impl PartialEq for Entry {
    fn eq(&self, o: &Self) -> bool {
        self.key() == o.key()
    }
}
impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Entry {
    // Reversed: BinaryHeap is a max-heap and the earliest key must pop first.
    fn cmp(&self, o: &Self) -> Ordering {
        o.key().cmp(&self.key())
    }
}

/// Top bit of [`Entry::order`]: `Update` sorts before `Deliver`.
fn phase_bit(phase: Phase) -> u64 {
    match phase {
        Phase::Update => 0,
        Phase::Deliver => 1 << 63,
    }
}

/// A min-queue of `T` by `(time, phase, insertion order)`.
pub struct Queue<T> {
    heap: BinaryHeap<Entry>,
    /// Items by slot; `None` where free.
    items: Vec<Option<T>>,
    /// Free slots of `items`.
    free: Vec<u32>,
    seq: u64,
}

impl<T> Default for Queue<T> {
    fn default() -> Self {
        Queue {
            heap: BinaryHeap::new(),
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
        self.heap.push(Entry {
            time,
            order: phase_bit(phase) | self.seq,
            slot,
        });
        self.seq += 1;
    }

    /// The earliest event, FIFO among equal keys.
    pub fn pop(&mut self) -> Option<(Ps, Phase, T)> {
        let e = self.heap.pop()?;
        let item = self.items[e.slot as usize].take()?;
        self.free.push(e.slot);
        let phase = if e.order >> 63 == 0 {
            Phase::Update
        } else {
            Phase::Deliver
        };
        Some((e.time, phase, item))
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
}
