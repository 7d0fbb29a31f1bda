//! The accuracy report's plots: error against wall time (and against source evaluations
//! per sample) on log–log axes, one curve per method, as SVG and PNG (plotters).
//!
//! Text needs a font. plotters is built with `ab_glyph` (pure Rust, no fontconfig or
//! freetype), which draws only fonts registered from bytes; [`register_system_font`]
//! reads DejaVu Sans or Liberation Sans from the usual Debian paths. Without either the
//! plot is drawn without any text (axes, grid and curves only) and the caller is told.

use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;

/// One curve: a method's name and its `(seconds, error)` points in ladder order.
pub struct Curve {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// Register a system TrueType font as `sans-serif`, once; true if one was found.
pub fn register_system_font() -> bool {
    static FOUND: OnceLock<bool> = OnceLock::new();
    *FOUND.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                // plotters keeps a `&'static` font: leak the one copy for the process.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

const COLORS: [RGBColor; 6] = [
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
];

/// The smallest error drawn: exact zeros sit on this floor instead of vanishing.
pub const ERROR_FLOOR: f64 = 1e-16;

fn log_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite() && *v > 0.0) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (1e-3, 1.0);
    }
    // Whole decades around the data.
    (
        10f64.powf(lo.log10().floor()),
        10f64.powf(hi.log10().ceil().max(lo.log10().floor() + 1.0)),
    )
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    x_label: &str,
    y_label: &str,
    curves: &[Curve],
    labels: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let xs = log_range(curves.iter().flat_map(|c| c.points.iter().map(|p| p.0)));
    let ys = log_range(
        curves
            .iter()
            .flat_map(|c| c.points.iter().map(|p| p.1.max(ERROR_FLOOR))),
    );
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20);
    if labels {
        builder
            .caption(title, ("sans-serif", 22))
            .x_label_area_size(45)
            .y_label_area_size(70);
    }
    let mut chart = builder
        .build_cartesian_2d((xs.0..xs.1).log_scale(), (ys.0..ys.1).log_scale())
        .map_err(|e| anyhow!("{e}"))?;
    let mut mesh = chart.configure_mesh();
    if labels {
        mesh.x_desc(x_label)
            .y_desc(y_label)
            .x_label_formatter(&|v| format!("{v:.0e}"))
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .label_style(("sans-serif", 14));
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw().map_err(|e| anyhow!("{e}"))?;
    for (i, c) in curves.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        // A log axis has no place for x <= 0 (e.g. a render with no evaluations).
        let pts: Vec<(f64, f64)> = c
            .points
            .iter()
            .filter(|p| p.0 > 0.0)
            .map(|&(t, e)| (t, e.max(ERROR_FLOOR)))
            .collect();
        let series = chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
            .map_err(|e| anyhow!("{e}"))?;
        if labels {
            series
                .label(c.name.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        }
        chart
            .draw_series(pts.iter().map(|&p| Circle::new(p, 4, color.filled())))
            .map_err(|e| anyhow!("{e}"))?;
    }
    if labels {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// Write the plot as `stem.svg` and `stem.png` in `dir`. Returns whether text was drawn.
pub fn write_plot(
    dir: &Path,
    stem: &str,
    title: &str,
    (x_label, y_label): (&str, &str),
    curves: &[Curve],
) -> Result<bool> {
    let labels = register_system_font();
    let svg = dir.join(format!("{stem}.svg"));
    let png = dir.join(format!("{stem}.png"));
    draw(
        SVGBackend::new(&svg, (900, 600)).into_drawing_area(),
        title,
        x_label,
        y_label,
        curves,
        labels,
    )
    .with_context(|| format!("drawing {}", svg.display()))?;
    draw(
        BitMapBackend::new(&png, (900, 600)).into_drawing_area(),
        title,
        x_label,
        y_label,
        curves,
        labels,
    )
    .with_context(|| format!("drawing {}", png.display()))?;
    Ok(labels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_range_spans_whole_decades() {
        assert_eq!(log_range([0.02, 3.0].into_iter()), (0.01, 10.0));
        assert_eq!(log_range([0.0, f64::NAN].into_iter()), (1e-3, 1.0));
        let (lo, hi) = log_range([5.0].into_iter());
        assert!(lo < 5.0 && hi > 5.0);
    }

    #[test]
    fn writes_svg_and_png() {
        let dir = tempfile::tempdir().unwrap();
        let curves = vec![
            Curve {
                name: "a".into(),
                points: vec![(0.1, 1e-2), (0.2, 1e-4), (0.4, 0.0)],
            },
            Curve {
                name: "b".into(),
                points: vec![(0.05, 1e-1)],
            },
        ];
        write_plot(dir.path(), "p", "t", ("time", "err"), &curves).unwrap();
        let svg = std::fs::read_to_string(dir.path().join("p.svg")).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("polyline"));
        let png = std::fs::read(dir.path().join("p.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }
}
