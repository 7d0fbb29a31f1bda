//! Progress of a distributed render, as `kugel render` and `kugel serve` show it: on a
//! terminal a bar (pixels done, tiles, rate, ETA, workers connected), elsewhere a line
//! every few seconds, so that a log file shows a long render moving.

use std::sync::Mutex;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A snapshot of a job's progress.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Progress {
    pub tiles_total: u64,
    pub tiles_done: u64,
    pub pixels_total: u64,
    pub pixels_done: u64,
    /// Tiles restored from a journal (done before this run started).
    pub resumed_tiles: u64,
    pub workers_connected: u64,
    /// Workers that joined and are still fetching or preparing the scene.
    pub workers_loading: u64,
    pub scene_bytes_sent: u64,
    /// Since the coordinator started.
    pub elapsed: Duration,
    /// Since the first worker was ready to render (the rate is measured over this).
    pub rendering: Option<Duration>,
    /// An animation's frames, and those whose files are written (0 and 0 for a still).
    pub frames_total: u64,
    pub frames_done: u64,
}

impl Progress {
    /// Pixels per second rendered in this run since the first worker was ready, and the
    /// seconds left at that rate.
    pub fn rate_and_eta(&self, pixels_resumed: u64) -> (f64, Option<f64>) {
        let Some(rendering) = self.rendering else {
            return (0.0, None);
        };
        let secs = rendering.as_secs_f64().max(1e-3);
        let rate = self.pixels_done.saturating_sub(pixels_resumed) as f64 / secs;
        let left = self.pixels_total.saturating_sub(self.pixels_done) as f64;
        (rate, (rate > 0.0).then(|| left / rate))
    }

    /// `frames 3/10, ` for an animation, nothing for a still.
    pub fn frames_part(&self) -> String {
        if self.frames_total == 0 {
            String::new()
        } else {
            format!("frames {}/{}, ", self.frames_done, self.frames_total)
        }
    }

    /// One line for logs: `tiles 12/40 (30.0%), 1.2e5 pixels/s, ETA 42 s, 2 worker(s), 1.9 GB sent`
    /// (`frames 3/10, tiles ...` for an animation; the ETA is the whole animation's).
    pub fn line(&self) -> String {
        let (rate, eta) = self.rate_and_eta(0);
        let pct = 100.0 * self.pixels_done as f64 / self.pixels_total.max(1) as f64;
        format!(
            "{}tiles {}/{} ({pct:.1}% of pixels), {rate:.1} pixels/s, ETA {}, {} worker(s) rendering, {} loading the scene, scene files sent {:.1} MB",
            self.frames_part(),
            self.tiles_done,
            self.tiles_total,
            eta.map(|s| format!("{s:.0} s")).unwrap_or_else(|| "unknown".into()),
            self.workers_connected,
            self.workers_loading,
            self.scene_bytes_sent as f64 / 1e6
        )
    }
}

/// Where progress goes; called from the coordinator's event loop, so it must be quick.
pub trait ProgressSink: Send + Sync {
    fn update(&self, p: &Progress);
    /// The job is complete.
    fn finish(&self, p: &Progress);
}

/// The progress display on stderr: a bar on a terminal, a line every `every` otherwise.
pub struct Reporter {
    bar: Option<ProgressBar>,
    every: Duration,
    last: Mutex<Option<Duration>>,
}

impl Reporter {
    /// Decide by whether stderr is a terminal.
    pub fn stderr(every: Duration) -> Reporter {
        if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
            Reporter::bar(ProgressDrawTarget::stderr())
        } else {
            Reporter::lines(every)
        }
    }

    /// A bar drawn to `target`.
    pub fn bar(target: ProgressDrawTarget) -> Reporter {
        let b = ProgressBar::with_draw_target(Some(0), target);
        b.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:40}] {percent}% of pixels, {msg}, {per_sec} px, ETA {eta}",
            )
            .expect("the template is valid")
            .progress_chars("=> "),
        );
        b.set_message("waiting for workers");
        Reporter {
            bar: Some(b),
            every: Duration::MAX,
            last: Mutex::new(None),
        }
    }

    /// A line on stderr every `every`.
    pub fn lines(every: Duration) -> Reporter {
        Reporter {
            bar: None,
            every,
            last: Mutex::new(None),
        }
    }
}

impl ProgressSink for Reporter {
    fn update(&self, p: &Progress) {
        match &self.bar {
            Some(b) => {
                b.set_length(p.pixels_total);
                b.set_position(p.pixels_done);
                b.set_message(format!(
                    "{}tiles {}/{}, {} worker(s) rendering, {} loading",
                    p.frames_part(),
                    p.tiles_done,
                    p.tiles_total,
                    p.workers_connected,
                    p.workers_loading
                ));
            }
            None => {
                let mut last = self.last.lock().unwrap_or_else(|e| e.into_inner());
                if last.is_none_or(|t| p.elapsed >= t + self.every) {
                    *last = Some(p.elapsed);
                    eprintln!("progress: {}", p.line());
                }
            }
        }
    }

    fn finish(&self, p: &Progress) {
        match &self.bar {
            Some(b) => b.finish_and_clear(),
            None => eprintln!("progress: {}", p.line()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_say_tiles_rate_eta_and_workers() {
        let p = Progress {
            tiles_total: 40,
            tiles_done: 10,
            pixels_total: 4000,
            pixels_done: 1000,
            resumed_tiles: 0,
            workers_connected: 2,
            workers_loading: 1,
            scene_bytes_sent: 2_000_000,
            elapsed: Duration::from_secs(30),
            rendering: Some(Duration::from_secs(10)),
            frames_total: 0,
            frames_done: 0,
        };
        let l = p.line();
        assert!(
            l.contains("tiles 10/40") && l.contains("25.0%") && l.contains("100.0 pixels/s"),
            "{l}"
        );
        assert!(
            l.contains("ETA 30 s") && l.contains("2 worker(s) rendering, 1 loading"),
            "{l}"
        );
        assert!(l.contains("2.0 MB"), "{l}");
        assert_eq!(p.rate_and_eta(1000), (0.0, None));
        let before = Progress {
            rendering: None,
            ..p.clone()
        };
        assert_eq!(before.rate_and_eta(0), (0.0, None));
        assert!(!l.contains("frames"), "{l}");
        let anim = Progress {
            frames_total: 10,
            frames_done: 2,
            ..p
        };
        assert!(anim.line().starts_with("frames 2/10, tiles 10/40"), "{}", anim.line());
    }
}
