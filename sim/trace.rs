//! Event-camera recordings: readers, writers, framing, synthetic flights.
