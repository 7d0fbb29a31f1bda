//! The `kugel` command's library: each subcommand is a module with a `run` function
//! that returns a `Result`; `main.rs` only parses arguments.

pub mod bench;
pub mod cli;
