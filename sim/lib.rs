//! neurochip: a cycle-approximate simulator of neuromorphic chips.
#![warn(missing_docs)]

pub mod chip;
pub mod config;
pub mod model;
pub mod neuron;
pub mod trace;
