//! neurochip: a cycle-approximate simulator of neuromorphic chips.
#![warn(missing_docs)]

pub mod trace;
