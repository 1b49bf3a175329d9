//! neurochip: a cycle-approximate simulator of neuromorphic chips.
#![warn(missing_docs)]

pub mod chip;
pub mod config;
pub mod dense;
pub mod engine;
pub mod model;
pub mod neuron;
pub mod report;
pub mod trace;
