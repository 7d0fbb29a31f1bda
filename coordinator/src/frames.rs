//! `kugel render --frames`: an animation rendered frame by frame on this machine, with
//! the colour bar (`--colorbar`) and the video (`--video`, through `ffmpeg`).
//!
//! Each frame is a still scene ([`kugel_shared::animation`]) rendered exactly as a
//! one-frame `kugel render` renders it, so its EXR is bit-identical to that render's.
//! Every check that can fail for some frame runs before the first frame renders.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use kugel_shared::animation::{frame_path, Animation, FrameSelection, Plan};

use crate::cli::{render_still, stage, RenderArgs, Still};
use crate::local::{render_scene_distributed, LocalOptions};
use crate::outputs::{check_output_path, check_output_paths};
use crate::serve::FrameOutput;

/// The animation options of `kugel render`.
#[derive(Clone, Debug, Default, clap::Args)]
pub struct FramesArgs {
    /// Render these frames, each to its own EXR and PNG: A..B (B inclusive), A..B:STEP, N
    /// or all. The -o path needs a run of # for the zero-padded frame number
    /// (out_####.exr) when more than one frame is rendered.
    #[arg(long)]
    pub frames: Option<FrameSelection>,
    /// Write a colour bar (SVG) of the color_by map with its range and column name.
    #[arg(long, value_name = "SVG")]
    pub colorbar: Option<PathBuf>,
    /// Assemble the frames' PNGs into a video with ffmpeg (must be on the PATH).
    #[arg(long, value_name = "MP4")]
    pub video: Option<PathBuf>,
    /// Frames per second of --video.
    #[arg(long, default_value_t = 24.0)]
    pub fps: f64,
}

/// The EXR and PNG paths of every frame.
fn output_paths(args: &RenderArgs, frames: &[u64]) -> Result<Vec<(PathBuf, Option<PathBuf>)>> {
    let many = frames.len() > 1;
    let pick = |pattern: &Path, frame: u64, what: &str| -> Result<PathBuf> {
        match frame_path(pattern, frame) {
            Some(p) => Ok(p),
            None if !many => Ok(pattern.to_owned()),
            None => bail!(
                "{what} {} has no # for the frame number, but {} frames are rendered: write e.g. out_####.exr",
                pattern.display(),
                frames.len()
            ),
        }
    };
    frames
        .iter()
        .map(|&f| {
            let exr = pick(&args.output, f, "-o")?;
            let png = if args.no_png {
                None
            } else {
                Some(match &args.png {
                    Some(p) => pick(p, f, "--png")?,
                    None => exr.with_extension("png"),
                })
            };
            Ok((exr, png))
        })
        .collect()
}

/// `kugel render`, still or animated.
pub fn run_render_frames(args: &RenderArgs) -> Result<()> {
    let fa = &args.frames;
    check_output_path(&args.output, "-o")?;
    if let Some(png) = &args.png {
        check_output_path(png, "--png")?;
    }
    if fa.video.is_some() {
        if args.no_png {
            bail!("--video assembles the PNGs: drop --no-png");
        }
        if !(fa.fps.is_finite() && fa.fps > 0.0) {
            bail!("--fps must be a positive number, got {}", fa.fps);
        }
        ffmpeg().context("--video")?;
        check_output_path(fa.video.as_deref().expect("checked"), "--video")?;
    }
    let t0 = Instant::now();
    let spinner = stage("reading the scene and planning the frames");
    let mut animation = Animation::load(&args.scene).map_err(|e| anyhow!("{e}"))?;
    let plan = animation.plan(fa.frames).map_err(|e| anyhow!("{e}"));
    spinner.finish_and_clear();
    let plan = plan?;
    let outputs = output_paths(args, &plan.frames)?;
    // Every frame's EXR and PNG, before the first frame renders.
    check_output_paths(outputs.iter().map(|(exr, _)| exr.as_path()), "-o")?;
    check_output_paths(outputs.iter().filter_map(|(_, png)| png.as_deref()), "the PNG")?;
    report_ranges(&animation, &plan, fa.frames.is_some());
    if let Some(bar) = &fa.colorbar {
        write_colorbars(&animation, &plan, bar)?;
    }
    let n = plan.frames.len();
    if let (false, Some(sel)) = (args.in_process, fa.frames) {
        // Through local workers: the animation is one job of (frame, tile) work units,
        // as `kugel serve --frames` runs it; the workers load each frame once.
        render_frames_distributed(args, &outputs, sel, t0)?;
        if let Some(video) = &fa.video {
            let pngs: Vec<&Path> = outputs.iter().filter_map(|(_, p)| p.as_deref()).collect();
            make_video(&pngs, fa.fps, video)?;
            eprintln!("video {} ({n} frames at {} frames/s)", video.display(), fa.fps);
        }
        return Ok(());
    }
    // An animation with a moving camera but no --frames, through local workers: the
    // frame as a still scene file of its own, in a folder removed at the end.
    let frame_dir = if !args.in_process && (fa.frames.is_some() || animation.parts.camera_path.is_some()) {
        Some(tempfile::tempdir().context("creating a temporary folder for the frames' scene files")?)
    } else {
        None
    };
    let mut t_load = t0.elapsed();
    let t_frames = Instant::now();
    for (k, (&frame, (exr, png))) in plan.frames.iter().zip(&outputs).enumerate() {
        let t = Instant::now();
        // In process the frame is loaded here; local workers read a still scene file
        // (the scene file itself, or this frame's, written by the animation).
        let still = if args.in_process {
            Still::Loaded(Box::new(animation.scene_at(frame, &plan).map_err(|e| anyhow!("{e}"))?))
        } else if let Some(dir) = &frame_dir {
            let text = animation.scene_file_at(frame, &plan).map_err(|e| anyhow!("{e}"))?;
            let path = dir.path().join(format!("frame-{frame}.toml"));
            std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
            Still::File(path)
        } else {
            Still::File(args.scene.clone())
        };
        t_load += t.elapsed();
        let label = if fa.frames.is_some() {
            let done = k as f64;
            let eta = if k > 0 {
                format!(
                    ", ETA {:.0} s",
                    t_frames.elapsed().as_secs_f64() / done * (n - k) as f64
                )
            } else {
                String::new()
            };
            format!("frame {frame} ({}/{n}{eta}): ", k + 1)
        } else {
            String::new()
        };
        render_still(args, still, exr, png.as_deref(), &label, t.elapsed())?;
    }
    if fa.frames.is_some() {
        let secs = t_frames.elapsed().as_secs_f64();
        eprintln!(
            "rendered {n} frame(s) in {secs:.2} s ({:.3} frames/s, {:.2} s per frame; planning {:.2} s)",
            n as f64 / secs.max(1e-9),
            secs / n as f64,
            (t0.elapsed().as_secs_f64() - secs).max(0.0),
        );
    }
    if let Some(video) = &fa.video {
        let pngs: Vec<&Path> = outputs.iter().filter_map(|(_, p)| p.as_deref()).collect();
        make_video(&pngs, fa.fps, video)?;
        eprintln!("video {} ({n} frames at {} frames/s)", video.display(), fa.fps);
    }
    Ok(())
}

/// `kugel render --frames` through local workers: one job over every frame.
fn render_frames_distributed(
    args: &RenderArgs,
    outputs: &[(PathBuf, Option<PathBuf>)],
    sel: FrameSelection,
    t0: Instant,
) -> Result<()> {
    let spinner = stage("scanning every frame's particles");
    let job = crate::dist_frames::prepare(
        &args.scene,
        crate::dist_frames::Frames::Selection(sel),
        kugel_shared::content::CHUNK_SIZE,
    );
    spinner.finish_and_clear();
    let job = job?;
    let settings = args.settings.settings_for(&job.scan.render)?;
    let n = job.frames.len();
    eprintln!(
        "{n} frame(s) in {} file(s) ({:.1} MB), rendering with {} local worker process(es) as one job",
        job.scan.files.files.len() - 1,
        job.scan.files.total_bytes() as f64 / 1e6,
        args.workers
    );
    let t_plan = t0.elapsed();
    let t = Instant::now();
    let opts = LocalOptions {
        frame_outputs: outputs
            .iter()
            .map(|(exr, png)| FrameOutput {
                exr: exr.clone(),
                png: png.clone(),
            })
            .collect(),
        frames: job.frames,
        ..args.local_options()
    };
    let rendered = render_scene_distributed(job.scan, &args.scene, &settings, &opts)?;
    for f in &rendered.manifest.frames {
        eprintln!("frame {}: {} (image {})", f.frame, f.image.display(), f.image_hash);
    }
    let secs = t.elapsed().as_secs_f64();
    eprintln!(
        "rendered {n} frame(s) in {secs:.2} s ({:.3} frames/s, {:.2} s per frame; planning and scanning {:.2} s)",
        n as f64 / secs.max(1e-9),
        secs / n as f64,
        t_plan.as_secs_f64(),
    );
    Ok(())
}

/// For `kugel info`: each `[[particles]]` file's format, frames and numeric columns (what
/// `color_by` and `opacity_by` can name), one line each.
pub fn describe_files(scene: &Path) -> Result<String> {
    use std::fmt::Write;
    let mut animation = Animation::load(scene).map_err(|e| anyhow!("{e}"))?;
    animation.describe().map_err(|e| anyhow!("{e}"))?;
    let mut out = String::new();
    for f in &animation.files {
        let columns = if f.columns.is_empty() {
            "(none)".to_owned()
        } else {
            f.columns.join(" ")
        };
        let _ = writeln!(
            out,
            "file       {} ({}, {} frame(s)); columns: {columns}",
            f.path.display(),
            f.format,
            f.frames
        );
    }
    if let Some(p) = &animation.parts.camera_path {
        let _ = match (p.last_key_frame(), p.turn_frames()) {
            (Some(last), _) => writeln!(out, "camera     keyframed path to frame {last}"),
            (None, Some(turn)) => writeln!(out, "camera     orbit, {turn} frames per turn"),
            (None, None) => writeln!(out, "camera     orbit at 0 degrees per frame"),
        };
    }
    Ok(out)
}

/// State the colour and opacity ranges, and where they come from.
fn report_ranges(animation: &Animation, plan: &Plan, animated: bool) {
    let over = if animated {
        format!(" over the {} frame(s) rendered", plan.frames.len())
    } else {
        String::new()
    };
    for (i, set) in animation.sets.iter().enumerate() {
        for (slot, (field, column)) in ["color", "opacity"]
            .into_iter()
            .zip(set.attribute_columns())
            .enumerate()
        {
            let (Some(column), Some([lo, hi])) = (column, plan.ranges[i][slot]) else {
                continue;
            };
            let whence = if plan.ranges_from_data[i][slot] {
                format!("the data's range{over}")
            } else {
                "as given".to_owned()
            };
            eprintln!(
                "{}: {field}_by = \"{column}\", {field}_range = [{lo}, {hi}] ({whence})",
                set.file.display()
            );
        }
    }
}

/// One colour bar per set with `color_by` (`PATH`, or `PATH-N.svg` for the N-th when
/// several sets have one).
fn write_colorbars(animation: &Animation, plan: &Plan, path: &Path) -> Result<()> {
    check_output_path(path, "--colorbar")?;
    let sets: Vec<usize> = (0..animation.sets.len())
        .filter(|&i| animation.sets[i].color_by.is_some())
        .collect();
    if sets.is_empty() {
        bail!("--colorbar: no [[particles]] table has color_by");
    }
    for (k, &i) in sets.iter().enumerate() {
        let set = &animation.sets[i];
        let map = set
            .colormap
            .as_deref()
            .map_or(Some(Default::default()), kugel_shared::colormap::Colormap::from_name)
            .ok_or_else(|| anyhow!("unknown colormap"))?;
        let range = plan.ranges[i][0].expect("a set with color_by has a range in the plan");
        let column = set.color_by.as_deref().expect("filtered on color_by");
        let out = if sets.len() == 1 {
            path.to_owned()
        } else {
            let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("colorbar");
            path.with_file_name(format!("{stem}-{k}.svg"))
        };
        let svg = crate::colorbar::svg(map, range, column);
        kugel_shared::image::write_bytes_atomically(&out, svg.as_bytes())
            .with_context(|| format!("writing the colour bar {}", out.display()))?;
        eprintln!(
            "colour bar {} ({column}, {map}, [{}, {}])",
            out.display(),
            range[0],
            range[1]
        );
    }
    Ok(())
}

/// The `ffmpeg` on the PATH, or an error saying it is needed.
fn ffmpeg() -> Result<PathBuf> {
    let name = format!("ffmpeg{}", std::env::consts::EXE_SUFFIX);
    std::env::var_os("PATH")
        .iter()
        .flat_map(std::env::split_paths)
        .map(|d| d.join(&name))
        .find(|p| p.is_file())
        .ok_or_else(|| {
            anyhow!("ffmpeg is not on the PATH: install it, or render without --video and assemble the PNGs yourself")
        })
}

/// Encode `pngs` (in order) as H.264 at `fps` with ffmpeg. The PNGs are linked under
/// consecutive numbers in a temporary folder, so stepped frame numbers work too.
fn make_video(pngs: &[&Path], fps: f64, out: &Path) -> Result<()> {
    let ffmpeg = ffmpeg()?;
    let dir = tempfile::tempdir().context("creating a temporary folder for the video")?;
    for (k, p) in pngs.iter().enumerate() {
        let link = dir.path().join(format!("{k:08}.png"));
        let target = std::fs::canonicalize(p).with_context(|| format!("finding {}", p.display()))?;
        #[cfg(unix)]
        std::os::unix::fs::symlink(&target, &link)?;
        #[cfg(not(unix))]
        std::fs::copy(&target, &link)?;
    }
    let status = std::process::Command::new(&ffmpeg)
        .args(["-y", "-loglevel", "error", "-framerate", &fps.to_string(), "-i"])
        .arg(dir.path().join("%08d.png"))
        // Even dimensions and 4:2:0 chroma: what players accept.
        .args([
            "-vf",
            "pad=ceil(iw/2)*2:ceil(ih/2)*2",
            "-c:v",
            "libx264",
            "-pix_fmt",
            "yuv420p",
        ])
        .arg(out)
        .stdin(std::process::Stdio::null())
        .status()
        .with_context(|| format!("running {}", ffmpeg.display()))?;
    if !status.success() {
        bail!("ffmpeg failed ({status}) making {}; the PNGs are kept", out.display());
    }
    Ok(())
}
