//! Integration tests: one binary, a module per area.

mod bad_input;
mod common;
mod map_golden;
mod map_props;
mod nir;
mod trace;
