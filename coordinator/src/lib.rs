//! The `kugel` command's library: each subcommand is a module with a `run` function
//! that returns a `Result`; `main.rs` only parses arguments.
//!
//! Distributed rendering: [`serve`] (the coordinator), [`journal`] (resumable renders),
//! [`manifest`] (what made an image), [`local`] (`kugel render` as a coordinator plus
//! local worker processes), [`dist`] (the `serve`, `resume`, `verify` and `status`
//! subcommands).

pub mod bench;
pub mod cli;
pub mod colorbar;
pub mod dist;
pub mod dist_frames;
pub mod frames;
pub mod journal;
pub mod limits;
pub mod local;
pub mod manifest;
pub mod outputs;
pub mod progress;
pub mod serve;
pub mod verify;
