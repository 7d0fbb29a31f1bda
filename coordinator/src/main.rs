//! `kugel`: render particle scenes with the exact emission–absorption model.

use clap::{Parser, Subcommand};
use kugel_coordinator::{bench, cli};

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
    /// Render a scene to an RGBA f32 EXR (and an sRGB PNG preview).
    Render(cli::RenderArgs),
    /// Print one pixel as a JSON line: f64 radiance, alpha, error bound, effects.
    Probe(cli::ProbeArgs),
    /// Describe a scene and what a render of it will simulate.
    Info(cli::InfoArgs),
    /// Benchmarks: the accuracy report, the performance report, generated scenes.
    Bench(bench::args::BenchArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Render(a) => cli::run_render(a),
        Command::Probe(a) => cli::run_probe(a).map(|s| println!("{s}")),
        Command::Info(a) => cli::run_info(a).map(|s| print!("{s}")),
        Command::Bench(a) => bench::args::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("kugel: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
