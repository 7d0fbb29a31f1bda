//! Kugel's integration tests: one binary, a module per topic.

mod common;
mod determinism;
mod hard_cases;
mod invariants;
mod model;
