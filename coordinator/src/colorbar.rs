//! The colour bar of `kugel render --colorbar`: an SVG of a colour map with its range and
//! column name.
//!
//! SVG carries its text as text, so the bar needs no font file and scales for print. The
//! gradient is drawn as 256 abutting strips in the map's own sRGB colours (the space the
//! map is defined in, and the one an SVG viewer displays), low values on the left.

use std::fmt::Write;

use kugel_shared::colormap::{Colormap, Sampler};

/// Strips in the gradient.
const STRIPS: usize = 256;

/// An SVG colour bar of `map` over `range`, titled with `column`.
pub fn svg(map: Colormap, range: [f64; 2], column: &str) -> String {
    let sampler = Sampler::new(map);
    let (x0, y0, w, h) = (20.0, 34.0, 512.0, 32.0);
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="552" height="100" viewBox="0 0 552 100" font-family="sans-serif" font-size="14">"#
    );
    let _ = writeln!(s, r#"<rect width="552" height="100" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="276" y="22" text-anchor="middle">{} ({})</text>"#,
        escape(column),
        map.name()
    );
    let sw = w / STRIPS as f64;
    for k in 0..STRIPS {
        let t = (k as f64 + 0.5) / STRIPS as f64;
        let [r, g, b] = sampler.srgb8(t);
        // Each strip overlaps the next by a hair so that no background shows between them.
        let _ = writeln!(
            s,
            r##"<rect x="{:.3}" y="{y0}" width="{:.3}" height="{h}" fill="#{r:02x}{g:02x}{b:02x}"/>"##,
            x0 + k as f64 * sw,
            sw + 0.05
        );
    }
    let _ = writeln!(
        s,
        r#"<rect x="{x0}" y="{y0}" width="{w}" height="{h}" fill="none" stroke="black" stroke-width="1"/>"#
    );
    let mid = 0.5 * (range[0] + range[1]);
    for (x, anchor, v) in [
        (x0, "start", range[0]),
        (x0 + w / 2.0, "middle", mid),
        (x0 + w, "end", range[1]),
    ] {
        let _ = writeln!(
            s,
            r#"<line x1="{x}" y1="{}" x2="{x}" y2="{}" stroke="black"/><text x="{x}" y="{}" text-anchor="{anchor}">{}</text>"#,
            y0 + h,
            y0 + h + 6.0,
            y0 + h + 22.0,
            label(v)
        );
    }
    s.push_str("</svg>\n");
    s
}

/// A tick label: plain decimals for moderate magnitudes, else scientific notation.
fn label(v: f64) -> String {
    let a = v.abs();
    if a == 0.0 || (1e-3..1e5).contains(&a) {
        let s = format!("{v:.4}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.to_owned()
    } else {
        format!("{v:.3e}")
    }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bar_has_title_range_and_the_map_ends() {
        let s = svg(Colormap::Viridis, [-2.5, 7.0], "c_pe<1>");
        assert!(s.contains("c_pe&lt;1&gt; (viridis)"), "{s}");
        assert!(s.contains(">-2.5<") && s.contains(">2.25<") && s.contains(">7<"), "{s}");
        assert_eq!(s.matches("<rect").count(), STRIPS + 2);
        // The first strip is near viridis' dark purple start (#440154).
        let first = s.lines().find(|l| l.contains("height=\"32\" fill=\"#")).unwrap();
        assert!(first.contains("fill=\"#44") || first.contains("fill=\"#45"), "{first}");
    }

    #[test]
    fn labels_switch_to_scientific_notation() {
        assert_eq!(label(0.0), "0");
        assert_eq!(label(12.5), "12.5");
        assert_eq!(label(1.5e-7), "1.500e-7");
    }
}
