//! `kugel bench …`: the command-line arguments, parsed by clap, and their dispatch.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::{Args, Subcommand};
use kugel_shared::settings::Accuracy;

use kugel_shared::bvh::BvhPreset;

use super::{run_accuracy, run_perf, run_primary, scenes, AccuracyOptions, PerfOptions, PrimaryOptions};

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub command: BenchCommand,
}

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Render SCENE at a ladder of settings and compare each with a converged reference.
    Accuracy {
        scene: PathBuf,
        /// Output folder for accuracy.{md,csv,svg,png} and reference.png.
        #[arg(long, default_value = "bench-accuracy")]
        out: PathBuf,
        /// Adaptive tolerance of the reference render.
        #[arg(long, default_value_t = 1e-10)]
        reference_tolerance: f64,
        /// Riemann node counts (default 4,8,…,1024).
        #[arg(long, value_delimiter = ',')]
        riemann: Option<Vec<u32>>,
        /// Gauss–Legendre node counts (default 1,2,3,4,6,8,12,16,24,32).
        #[arg(long, value_delimiter = ',')]
        gauss: Option<Vec<u32>>,
        /// Adaptive tolerances (default 1e-2,…,1e-8).
        #[arg(long, value_delimiter = ',')]
        tolerances: Option<Vec<f64>>,
        /// Front-k values (default 0,1,2,5,10).
        #[arg(long, value_delimiter = ',')]
        front_k: Option<Vec<u64>>,
        /// Adaptive tolerance of the front-k renders.
        #[arg(long, default_value_t = 1e-6)]
        front_k_tolerance: f64,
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
        /// Image sizes of the size sweep (one light, default accuracy); empty for none.
        #[arg(long, value_parser = parse_size, value_delimiter = ',', default_value = "160x90,320x180,640x360")]
        sweep_sizes: Vec<(u32, u32)>,
        /// Particle count of the size sweep.
        #[arg(long, default_value_t = 100_000)]
        sweep_count: usize,
        /// Also run the target: TARGET_COUNT particles at TARGET_SIZE, one light, default
        /// accuracy, extended and simple model side by side.
        #[arg(long)]
        target: bool,
        #[arg(long, default_value_t = 1_000_000)]
        target_count: usize,
        #[arg(long, value_parser = parse_size, default_value = "1920x1080")]
        target_size: (u32, u32),
        /// The target's extended render covers every N-th pixel per axis (1 = whole image).
        #[arg(long, default_value_t = 8)]
        target_stride: u32,
    },
    /// Time SCENE's primary rays with early exit (and, with --exhaustive, without), side
    /// by side in one run, and the tree's build.
    Primary {
        scene: PathBuf,
        /// The seed's front-k (0: the closed form); default: the scene's, else all.
        #[arg(long)]
        front_k: Option<u64>,
        /// Override the scene's samples per axis.
        #[arg(long)]
        samples_per_axis: Option<u32>,
        /// Renders of each mode, alternating.
        #[arg(long, default_value_t = 1)]
        repeats: usize,
        /// Also render with early exit off, and compare.
        #[arg(long)]
        exhaustive: bool,
        /// Tree presets to time: build, preparation and a single-ray render with each
        /// (fastest,very-fast,fast,medium,slow).
        #[arg(long, value_delimiter = ',')]
        build: Vec<BvhPreset>,
    },
    /// Redraw the plots of an accuracy report from DIR/accuracy.csv.
    Plot {
        dir: PathBuf,
        /// Scene name for the titles.
        #[arg(long, default_value = "dense.toml")]
        name: String,
    },
    /// Print a generated scene file: `dense`, the accuracy report's scene, `perf`, a
    /// cloud of `bench perf`, `mixed`, the half-opaque cloud of issue 14, or `granular`,
    /// a packing of opaque spheres (`perf`, `mixed` and `granular` with `--particles
    /// FILE` for their particles, as CSV).
    Scene {
        name: String,
        /// `perf`, `mixed`, `granular`: particle count.
        #[arg(long, default_value_t = 1_000_000)]
        count: usize,
        /// `perf`: light count.
        #[arg(long, default_value_t = 1)]
        lights: usize,
        /// `perf`, `mixed`, `granular`: image size, WxH (default 1920x1080 for `perf`,
        /// 640x480 for the others).
        #[arg(long, value_parser = parse_size)]
        size: Option<(u32, u32)>,
        /// `perf`, `mixed`, `granular`: the CSV file to write the particles to; the scene
        /// file refers to it.
        #[arg(long)]
        particles: Option<PathBuf>,
    },
}

/// `WxH` with positive integers.
pub fn parse_size(s: &str) -> Result<(u32, u32), String> {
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

/// Run a `kugel bench` command; progress goes to stderr, files to the output folder.
pub fn run(args: &BenchArgs) -> Result<()> {
    let command = std::env::args().collect::<Vec<_>>().join(" ");
    let mut stderr = std::io::stderr();
    match &args.command {
        BenchCommand::Accuracy {
            scene,
            out,
            reference_tolerance,
            riemann,
            gauss,
            tolerances,
            front_k,
            front_k_tolerance,
            size,
            target_error,
        } => {
            // The ranges a scene's [render] table allows.
            let tolerance = |name: &str, t: f64| -> Result<()> {
                if !(1e-12..1.0).contains(&t) {
                    bail!("{name} must be in [1e-12, 1), got {t}");
                }
                Ok(())
            };
            tolerance("--reference-tolerance", *reference_tolerance)?;
            tolerance("--front-k-tolerance", *front_k_tolerance)?;
            for &t in tolerances.iter().flatten() {
                tolerance("--tolerances", t)?;
            }
            for (name, nodes) in [("--riemann", riemann), ("--gauss", gauss)] {
                if let Some(&n) = nodes.iter().flatten().find(|n| !(1..=1024).contains(*n)) {
                    bail!("{name}: node counts must be in 1..=1024, got {n}");
                }
            }
            if !(target_error.is_finite() && *target_error > 0.0) {
                bail!("--target-error must be a positive number, got {target_error}");
            }
            let mut o = AccuracyOptions::standard(scene.clone(), out.clone());
            o.reference_tolerance = *reference_tolerance;
            o.riemann_nodes = riemann.clone().unwrap_or(o.riemann_nodes);
            o.gauss_nodes = gauss.clone().unwrap_or(o.gauss_nodes);
            o.tolerances = tolerances.clone().unwrap_or(o.tolerances);
            o.front_k = front_k.clone().unwrap_or(o.front_k);
            o.front_k_tolerance = *front_k_tolerance;
            o.size = *size;
            o.target_error = *target_error;
            o.command = command;
            run_accuracy(&o, &mut stderr)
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
            target_stride,
        } => {
            let o = PerfOptions {
                out: out.clone(),
                counts: counts.clone(),
                lights: lights.clone(),
                accuracies: accuracy.clone(),
                size: *size,
                sweep_sizes: sweep_sizes.clone(),
                sweep_count: *sweep_count,
                target: target.then_some((*target_count, *target_size)),
                target_stride: *target_stride,
                command,
            };
            run_perf(&o, &mut stderr)
        }
        BenchCommand::Primary {
            scene,
            front_k,
            samples_per_axis,
            repeats,
            exhaustive,
            build,
        } => {
            if let Some(s) = samples_per_axis.filter(|s| !(1..=64).contains(s)) {
                bail!("--samples-per-axis must be in 1..=64, as in a scene's [image], got {s}");
            }
            if *repeats == 0 {
                bail!("--repeats must be at least 1");
            }
            run_primary(
                &PrimaryOptions {
                    scene: scene.clone(),
                    front_k: *front_k,
                    samples_per_axis: *samples_per_axis,
                    repeats: *repeats,
                    exhaustive: *exhaustive,
                    build_presets: build.clone(),
                },
                &mut stderr,
            )
        }
        BenchCommand::Plot { dir, name } => {
            if !super::plots_from_csv(dir, name)? {
                eprintln!("no TrueType font found: the plots have no text");
            }
            Ok(())
        }
        BenchCommand::Scene {
            name,
            count,
            lights,
            size,
            particles,
        } => match name.as_str() {
            "dense" => {
                print!("{}", scenes::dense_toml());
                Ok(())
            }
            "perf" => {
                let Some(path) = particles else {
                    bail!("the perf scene writes its particles to a file: give --particles FILE.csv");
                };
                print!(
                    "{}",
                    scenes::perf_files(*count, *lights, size.unwrap_or((1920, 1080)), path)?
                );
                Ok(())
            }
            "mixed" => {
                let Some(path) = particles else {
                    bail!("the mixed scene writes its particles to a file: give --particles FILE.csv");
                };
                print!("{}", scenes::mixed_files(*count, size.unwrap_or((640, 480)), path)?);
                Ok(())
            }
            "granular" => {
                let Some(path) = particles else {
                    bail!("the granular scene writes its particles to a file: give --particles FILE.csv");
                };
                print!("{}", scenes::granular_files(*count, size.unwrap_or((640, 480)), path)?);
                Ok(())
            }
            _ => bail!("unknown scene {name:?}: the generated scenes are: dense, perf, mixed, granular"),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse() {
        assert_eq!(parse_size("1920x1080"), Ok((1920, 1080)));
        assert!(parse_size("0x5").is_err());
        assert!(parse_size("64").unwrap_err().contains("WxH"));
    }
}
