//! Particle-file load benchmark: writes N-particle files in each format to a temp dir,
//! then loads each in a fresh child process and reports wall time and peak memory.
//!
//! ```text
//! cargo run --release -p kugel-shared --example load_bench -- [N] [format ...]
//! ```
//!
//! `--write DIR N FORMAT` writes one file and keeps it; `--render FILE` loads it through a
//! scene file, prepares it (BVH) and renders 16×16 pixels; `--load FILE` loads one and
//! prints `particles seconds cpu_seconds VmHWM RssAnon RssFile`. `N` defaults to 1000000; formats default to all of `csv lammps xyz pdb ply-ascii
//! ply-binary mmpld`. Each load runs in its own process (this binary re-run with
//! `--load`), so peak RSS (`VmHWM` in /proc/self/status) is that load's alone. Peak RSS
//! counts the memory-mapped file's resident pages (`RssFile`) as well as the heap
//! (`RssAnon`); both are shown at the end of the load, and bytes/particle is
//! `VmHWM / N` (a `Particle` is 64 bytes).

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use kugel_shared::formats::{load_set, mmpld, ParticleSetSpec};

/// A deterministic xorshift generator: the benchmark needs no `rand`.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// One synthetic particle: position in a 100^3 box, radius, colour, opacity.
fn particle(rng: &mut Rng) -> ([f64; 3], f64, [u8; 3], u8) {
    let pos = [rng.next() * 100.0, rng.next() * 100.0, rng.next() * 100.0];
    let r = 0.2 + 0.3 * rng.next();
    let c = [rng.next(), rng.next(), rng.next()].map(|v| (v * 255.0) as u8);
    (pos, r, c, 128 + (rng.next() * 127.0) as u8)
}

fn write_file(dir: &Path, format: &str, n: usize) -> std::io::Result<PathBuf> {
    let ext = match format {
        "csv" => "csv",
        "lammps" => "dump",
        "xyz" => "extxyz",
        "pdb" => "pdb",
        "ply-ascii" | "ply-binary" => "ply",
        "mmpld" => "mmpld",
        _ => return Err(std::io::Error::other(format!("unknown format {format}"))),
    };
    let path = dir.join(format!("{format}_{n}.{ext}"));
    let mut w = BufWriter::with_capacity(1 << 20, std::fs::File::create(&path)?);
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    match format {
        "csv" => {
            writeln!(w, "x,y,z,radius,r,g,b,opacity")?;
            for _ in 0..n {
                let ([x, y, z], r, c, a) = particle(&mut rng);
                let [cr, cg, cb] = c.map(|v| v as f64 / 255.0);
                writeln!(
                    w,
                    "{x:.5},{y:.5},{z:.5},{r:.4},{cr:.4},{cg:.4},{cb:.4},{:.4}",
                    a as f64 / 255.0
                )?;
            }
        }
        "lammps" => {
            write!(
                w,
                "ITEM: TIMESTEP\n0\nITEM: NUMBER OF ATOMS\n{n}\nITEM: BOX BOUNDS pp pp pp\n0 100\n0 100\n0 100\n"
            )?;
            writeln!(w, "ITEM: ATOMS id type xs ys zs vx vy vz radius")?;
            for i in 0..n {
                let ([x, y, z], r, _, _) = particle(&mut rng);
                writeln!(
                    w,
                    "{} {} {:.6} {:.6} {:.6} 0.01 -0.02 0.03 {r:.4}",
                    i + 1,
                    1 + i % 3,
                    x / 100.0,
                    y / 100.0,
                    z / 100.0
                )?;
            }
        }
        "xyz" => {
            write!(w, "{n}\nProperties=species:S:1:pos:R:3:radius:R:1 Time=0\n")?;
            for i in 0..n {
                let ([x, y, z], r, _, _) = particle(&mut rng);
                let species = ["C", "O", "H"][i % 3];
                writeln!(w, "{species} {x:.5} {y:.5} {z:.5} {r:.4}")?;
            }
        }
        "pdb" => {
            writeln!(w, "HEADER    LOAD BENCHMARK")?;
            for i in 0..n {
                let ([x, y, z], _, _, _) = particle(&mut rng);
                let e = ["C", "O", "N"][i % 3];
                writeln!(
                    w,
                    "ATOM  {:>5} {:<4} ALA A{:>4}    {x:>8.3}{y:>8.3}{z:>8.3}  1.00  0.00          {e:>2}",
                    (i + 1) % 100_000,
                    format!(" {e}"),
                    (i / 10) % 10_000
                )?;
            }
            writeln!(w, "END")?;
        }
        "ply-ascii" | "ply-binary" => {
            let enc = if format == "ply-ascii" {
                "ascii"
            } else {
                "binary_little_endian"
            };
            write!(w, "ply\nformat {enc} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty float radius\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\nend_header\n")?;
            for _ in 0..n {
                let ([x, y, z], r, c, a) = particle(&mut rng);
                if format == "ply-ascii" {
                    writeln!(
                        w,
                        "{:.5} {:.5} {:.5} {:.4} {} {} {} {a}",
                        x as f32, y as f32, z as f32, r as f32, c[0], c[1], c[2]
                    )?;
                } else {
                    for v in [x, y, z, r] {
                        w.write_all(&(v as f32).to_le_bytes())?;
                    }
                    w.write_all(&c)?;
                    w.write_all(&[a])?;
                }
            }
        }
        "mmpld" => {
            // Built in memory: the writer helper takes whole lists. Two lists per frame.
            let mut lists = Vec::new();
            for part in [n / 2, n - n / 2] {
                let mut b = Vec::with_capacity(part * 20);
                for _ in 0..part {
                    let ([x, y, z], r, c, a) = particle(&mut rng);
                    for v in [x, y, z, r] {
                        b.extend((v as f32).to_le_bytes());
                    }
                    b.extend(c);
                    b.push(a);
                }
                lists.push((2u8, 2u8, 0.0f32, [0u8; 4], b, part as u64));
            }
            w.write_all(&mmpld::write_for_tests(103, true, &[lists]))?;
        }
        _ => unreachable!("checked above"),
    }
    w.flush()?;
    Ok(path)
}

/// `VmHWM`, `RssAnon`, `RssFile` from /proc/self/status, in bytes.
fn memory() -> [u64; 3] {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    ["VmHWM:", "RssAnon:", "RssFile:"].map(|key| {
        status
            .lines()
            .find(|l| l.starts_with(key))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<u64>().ok())
            .map_or(0, |kb| kb * 1024)
    })
}

/// User plus system CPU time of this process so far, seconds (/proc/self/stat fields 14
/// and 15, in clock ticks of 1/100 s, the Linux default).
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // Fields after the parenthesised command name, which may contain spaces.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<f64> = rest.split_whitespace().filter_map(|x| x.parse().ok()).collect();
    // `rest` starts at field 3 (state, not a number), so utime/stime are at 14-4 and 15-4.
    f.get(10).zip(f.get(11)).map_or(0.0, |(u, s)| (u + s) / 100.0)
}

/// Child: load one file, print `count seconds cpu_seconds hwm anon file`.
fn load_one(path: &Path) -> Result<(), String> {
    let spec = ParticleSetSpec {
        file: path.to_owned(),
        format: None,
        radius: Some(0.5),
        color: None,
        opacity: None,
        frame: None,
        ..Default::default()
    };
    let cpu0 = cpu_seconds();
    let t = Instant::now();
    let ps = load_set(&spec, Path::new(".")).map_err(|e| e.to_string())?;
    let secs = t.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - cpu0;
    let [hwm, anon, file] = memory();
    println!("{} {secs} {cpu} {hwm} {anon} {file}", ps.len());
    Ok(())
}

/// `--render FILE`: the whole path a user takes, through the scene file: load, prepare
/// (spheres and BVH), render a 16×16 image; prints the times and the peak RSS.
fn render_one(path: &Path) -> Result<(), String> {
    use kugel_shared::bvh::BvhPreset;
    use kugel_shared::render::{render_image, PreparedScene};
    use kugel_shared::{RenderSettings, Scene};
    let file = path.canonicalize().map_err(|e| e.to_string())?;
    let text = format!(
        "[image]\nwidth = 16\nheight = 16\n[camera]\neye = [50.0, 50.0, 300.0]\nlook_at = [50.0, 50.0, 50.0]\n\
         [[light]]\nkind = \"directional\"\ndirection = [0.0, -1.0, 0.0]\n\
         [[particles]]\nfile = {:?}\nradius = 0.5\nopacity = 0.5\n",
        file.display().to_string()
    );
    let t = Instant::now();
    let scene =
        Scene::from_toml_str(&text, Path::new("bench-scene.toml"), Path::new("/")).map_err(|e| e.to_string())?;
    let n = scene.particles.len();
    let load = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let prepared = PreparedScene::new(scene, BvhPreset::Fast);
    let prepare = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let image = render_image(&prepared, &RenderSettings::default(), 16);
    let render = t.elapsed().as_secs_f64();
    let [hwm, _, _] = memory();
    println!(
        "{n} particles: load {load:.2} s, prepare {prepare:.2} s, render 16x16 {render:.2} s, prepared {:.0} MB, peak RSS {:.0} MB ({:.0} B/particle), image {}",
        prepared.memory_bytes() as f64 / (1u64 << 20) as f64,
        hwm as f64 / (1u64 << 20) as f64,
        hwm as f64 / n as f64,
        image.hash().to_hex()
    );
    Ok(())
}

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("--load") {
        return load_one(Path::new(args.get(1).ok_or("--load needs a file")?));
    }
    if args.first().map(String::as_str) == Some("--render") {
        return render_one(Path::new(args.get(1).ok_or("--render needs a file")?));
    }
    if args.first().map(String::as_str) == Some("--write") {
        // `--write DIR N FORMAT`: keep a file for loading by hand (`--load FILE`).
        let [_, dir, n, f] = &args[..] else {
            return Err("usage: --write DIR N FORMAT".into());
        };
        let n = n.parse().map_err(|_| format!("N must be an integer, got {n}"))?;
        let path = write_file(Path::new(dir), f, n).map_err(|e| e.to_string())?;
        println!("{}", path.display());
        return Ok(());
    }
    let n: usize = match args.first() {
        Some(a) => a.parse().map_err(|_| format!("N must be an integer, got {a}"))?,
        None => 1_000_000,
    };
    let mut formats: Vec<&str> = args.iter().skip(1).map(String::as_str).collect();
    if formats.is_empty() {
        formats = vec!["csv", "lammps", "xyz", "pdb", "ply-ascii", "ply-binary", "mmpld"];
    }
    let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "threads: {}, N = {n}, load average at start: {}",
        rayon::current_num_threads(),
        load.trim()
    );
    println!("| format | particles | file MB | load s (wall) | CPU s | M particles/s (wall) | peak RSS MB | RssAnon MB | RssFile MB | peak B/particle |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for f in formats {
        let path = write_file(dir.path(), f, n).map_err(|e| format!("writing {f}: {e}"))?;
        let size = std::fs::metadata(&path).map_err(|e| e.to_string())?.len();
        let out = Command::new(&exe)
            .arg("--load")
            .arg(&path)
            .output()
            .map_err(|e| e.to_string())?;
        if !out.status.success() {
            return Err(format!("{f}: {}", String::from_utf8_lossy(&out.stderr)));
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let v: Vec<f64> = text.split_whitespace().filter_map(|x| x.parse().ok()).collect();
        let [count, secs, cpu, hwm, anon, file] = v[..] else {
            return Err(format!("{f}: unexpected child output {text:?}"));
        };
        let mb = |b: f64| b / (1u64 << 20) as f64;
        println!(
            "| {f} | {count} | {:.0} | {secs:.2} | {cpu:.2} | {:.1} | {:.0} | {:.0} | {:.0} | {:.0} |",
            mb(size as f64),
            count / secs / 1e6,
            mb(hwm),
            mb(anon),
            mb(file),
            hwm / count
        );
        std::fs::remove_file(&path).map_err(|e| e.to_string())?;
    }
    Ok(())
}
