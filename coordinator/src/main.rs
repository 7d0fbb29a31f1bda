//! `kugel`: parses arguments and calls the library's `run` functions.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use kugel_coordinator::bench;
use kugel_shared::settings::Accuracy;

#[derive(Parser)]
#[command(
    name = "kugel",
    version,
    about = "Ground-truth renderer for particle data"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Benchmarks: what accuracy costs in time.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Render SCENE at a ladder of settings and compare each with a converged reference.
    Accuracy {
        scene: PathBuf,
        /// Output folder for accuracy.{md,csv,svg,png} and reference.png.
        #[arg(long, default_value = "bench-accuracy")]
        out: PathBuf,
        /// Adaptive tolerance of the reference render.
        #[arg(long, default_value_t = 1e-10)]
        reference_tolerance: f64,
        /// Riemann node counts.
        #[arg(long, value_delimiter = ',')]
        riemann: Option<Vec<u32>>,
        /// Gauss–Legendre node counts.
        #[arg(long, value_delimiter = ',')]
        gauss: Option<Vec<u32>>,
        /// Adaptive tolerances.
        #[arg(long, value_delimiter = ',')]
        tolerances: Option<Vec<f64>>,
        /// Front-k values.
        #[arg(long, value_delimiter = ',')]
        front_k: Option<Vec<u64>>,
        /// Override the image size, WxH.
        #[arg(long, value_parser = parse_size)]
        size: Option<(u32, u32)>,
        /// Max normalised error at which methods are compared for speed.
        #[arg(long, default_value_t = 1e-4)]
        target_error: f64,
    },
    /// Render procedural clouds of particles and report pixels/s and rays/s.
    Perf {
        #[arg(long, default_value = "bench-perf")]
        out: PathBuf,
        /// Particle counts.
        #[arg(long, value_delimiter = ',', default_value = "1000,100000,1000000")]
        counts: Vec<usize>,
        /// Light counts (0 = the simple model).
        #[arg(long, value_delimiter = ',', default_value = "0,1,8")]
        lights: Vec<usize>,
        /// Accuracy presets.
        #[arg(long, value_delimiter = ',', default_value = "default,reference")]
        accuracy: Vec<Accuracy>,
        /// Image size of the matrix, WxH.
        #[arg(long, value_parser = parse_size, default_value = "320x180")]
        size: (u32, u32),
        /// Image sizes of the size sweep (one light, default accuracy).
        #[arg(long, value_parser = parse_size, value_delimiter = ',', default_value = "160x90,320x180,640x360")]
        sweep_sizes: Vec<(u32, u32)>,
        /// Particle count of the size sweep.
        #[arg(long, default_value_t = 100_000)]
        sweep_count: usize,
        /// Also run the target: 1M particles at 1920x1080, one light, default accuracy.
        #[arg(long)]
        target: bool,
        #[arg(long, default_value_t = 1_000_000)]
        target_count: usize,
        #[arg(long, value_parser = parse_size, default_value = "1920x1080")]
        target_size: (u32, u32),
    },
    /// Print a generated scene file (`dense`: the accuracy report's scene).
    Scene { name: String },
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("size must be WxH, got {s:?}"))?;
    let p = |v: &str| {
        v.parse::<u32>()
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| format!("size must be WxH with positive integers, got {s:?}"))
    };
    Ok((p(w)?, p(h)?))
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let mut stderr = std::io::stderr();
    match cli.command {
        Command::Bench { command: bc } => match bc {
            BenchCommand::Accuracy {
                scene,
                out,
                reference_tolerance,
                riemann,
                gauss,
                tolerances,
                front_k,
                size,
                target_error,
            } => {
                let mut o = bench::AccuracyOptions::standard(scene, out);
                o.reference_tolerance = reference_tolerance;
                o.riemann_nodes = riemann.unwrap_or(o.riemann_nodes);
                o.gauss_nodes = gauss.unwrap_or(o.gauss_nodes);
                o.tolerances = tolerances.unwrap_or(o.tolerances);
                o.front_k = front_k.unwrap_or(o.front_k);
                o.size = size;
                o.target_error = target_error;
                o.command = command;
                bench::run_accuracy(&o, &mut stderr)
            }
            BenchCommand::Perf {
                out,
                counts,
                lights,
                accuracy,
                size,
                sweep_sizes,
                sweep_count,
                target,
                target_count,
                target_size,
            } => {
                let o = bench::PerfOptions {
                    out,
                    counts,
                    lights,
                    accuracies: accuracy,
                    size,
                    sweep_sizes,
                    sweep_count,
                    target: target.then_some((target_count, target_size)),
                    command,
                };
                bench::run_perf(&o, &mut stderr)
            }
            BenchCommand::Scene { name } => match name.as_str() {
                "dense" => {
                    print!("{}", bench::scenes::dense_toml());
                    Ok(())
                }
                _ => bail!("unknown scene {name:?}: the generated scenes are: dense"),
            },
        },
    }
}
