//! `kugel`: render particle scenes with the exact emission–absorption model.

use clap::{Parser, Subcommand};
use kugel_coordinator::{bench, cli, dist};

#[derive(Parser)]
#[command(
    name = "kugel",
    version,
    about = "Ground-truth renderer for particle data (emission–absorption model)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render a scene to an RGBA f32 EXR (and an sRGB PNG preview) on this machine.
    Render(cli::RenderArgs),
    /// Print one pixel as a JSON line: f64 radiance, alpha, error bound, effects.
    Probe(cli::ProbeArgs),
    /// Describe a scene and what a render of it will simulate.
    Info(cli::InfoArgs),
    /// Coordinate a distributed render: lease tiles to `kugel-worker`s, verify, journal, assemble.
    Serve(dist::ServeArgs),
    /// Continue a journalled render (`kugel serve --resume DIR`).
    Resume(dist::ResumeArgs),
    /// Check an image against its manifest (every tile hash), then re-render a seeded sample.
    Verify(dist::VerifyArgs),
    /// Make a new shared token for coordinator and workers (256 random bits).
    Token(dist::TokenArgs),
    /// Show a running coordinator's progress: tiles done, workers, tiles/s, ETA.
    Status(dist::StatusArgs),
    /// Benchmarks: the accuracy report, the performance report, generated scenes.
    Bench(bench::args::BenchArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    match &cli.command {
        Command::Render(a) => dist::init_logging_at(if a.verbose { "info" } else { "warn" }),
        _ => dist::init_logging(),
    }
    let result = match &cli.command {
        Command::Render(a) => cli::run_render(a),
        Command::Probe(a) => cli::run_probe(a).map(|s| println!("{s}")),
        Command::Info(a) => cli::run_info(a).map(|s| print!("{s}")),
        Command::Serve(a) => dist::run_serve(a),
        Command::Resume(a) => dist::run_resume(a),
        Command::Verify(a) => dist::run_verify(a).map(|s| print!("{s}")),
        Command::Status(a) => dist::run_status(a).map(|s| print!("{s}")),
        Command::Token(a) => dist::run_token(a).map(|s| print!("{s}")),
        Command::Bench(a) => bench::args::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("kugel: error: {}", kugel_shared::api::error_text(e.as_ref()));
            std::process::ExitCode::FAILURE
        }
    }
}
