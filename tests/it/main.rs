//! Integration tests: one binary, a module per area.

mod engine;
mod nets;
