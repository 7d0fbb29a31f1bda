//! `kugel`: render particle scenes with the exact emission–absorption model.

use clap::{Parser, Subcommand};
use kugel_coordinator::dist;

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
    /// Coordinate a distributed render: lease tiles to `kugel-worker`s, verify, journal, assemble.
    Serve(dist::ServeArgs),
    /// Continue a journalled render (`kugel serve --resume DIR`).
    Resume(dist::ResumeArgs),
    /// Re-render a seeded sample of tiles and check them against a manifest.
    Verify(dist::VerifyArgs),
    /// Show a running coordinator's progress: tiles done, workers, tiles/s, ETA.
    Status(dist::StatusArgs),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    dist::init_logging();
    let result = match &cli.command {
        Command::Serve(a) => dist::run_serve(a),
        Command::Resume(a) => dist::run_resume(a),
        Command::Verify(a) => dist::run_verify(a).map(|s| print!("{s}")),
        Command::Status(a) => dist::run_status(a).map(|s| print!("{s}")),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("kugel: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
