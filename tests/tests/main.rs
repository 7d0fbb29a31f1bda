//! Kugel's integration tests: one binary, a module per topic.

#![allow(clippy::needless_range_loop)]

mod animation;
mod attacks;
mod bad_input;
mod bounds;
mod common;
mod determinism;
mod distributed;
mod formats;
mod hard_cases;
mod invariants;
mod lit;
mod model;
mod scale;
mod serve_frames;
mod transfer;
mod traversal;
