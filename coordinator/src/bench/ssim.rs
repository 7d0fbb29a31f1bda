//! The structural similarity index (SSIM) of Wang, Bovik, Sheikh and Simoncelli,
//! "Image quality assessment: from error visibility to structural similarity",
//! IEEE TIP 13(4), 2004, as in their reference implementation `ssim_index.m`:
//!
//! ```text
//! SSIM(x, y) = (2 μx μy + C1)(2 σxy + C2) / ((μx² + μy² + C1)(σx² + σy² + C2))
//! C1 = (K1 L)², C2 = (K2 L)², K1 = 0.01, K2 = 0.03, L = 1 (values in [0, 1])
//! ```
//!
//! with `μ`, `σ²` and `σxy` weighted by an 11×11 circular-symmetric Gaussian window of
//! `σ = 1.5` (normalised to sum 1), evaluated at every position where the window lies
//! wholly inside the image (MATLAB's `filter2(..., 'valid')`), and the mean SSIM
//! (MSSIM, eq. 17) the plain mean over those positions. No down-sampling is applied.
//!
//! Limitation: an image narrower or lower than 11 pixels gets a window truncated to
//! its size in that axis (the Gaussian's central taps, renormalised), so tiny test
//! renders still have a defined value; the paper does not cover that case.

/// Window size of the paper.
pub const WINDOW: usize = 11;
/// Standard deviation of the Gaussian window, pixels.
pub const WINDOW_SIGMA: f64 = 1.5;
pub const K1: f64 = 0.01;
pub const K2: f64 = 0.03;
/// Dynamic range of the values compared.
pub const DYNAMIC_RANGE: f64 = 1.0;

/// A single-channel image of `f64` values, row by row.
#[derive(Clone, Debug, PartialEq)]
pub struct Plane {
    pub width: usize,
    pub height: usize,
    pub values: Vec<f64>,
}

impl Plane {
    pub fn new(width: usize, height: usize, values: Vec<f64>) -> Plane {
        assert_eq!(
            values.len(),
            width * height,
            "plane of {width}x{height} needs {} values",
            width * height
        );
        Plane { width, height, values }
    }

    #[inline]
    fn at(&self, x: usize, y: usize) -> f64 {
        self.values[y * self.width + x]
    }
}

/// The 1-D taps of the separable Gaussian window, `n` of them centred on zero, summing
/// to 1. The 2-D window is their outer product (a separable, circular-symmetric Gaussian).
pub fn gaussian_taps(n: usize) -> Vec<f64> {
    let c = (n as f64 - 1.0) / 2.0;
    let raw: Vec<f64> = (0..n)
        .map(|k| {
            let d = k as f64 - c;
            (-d * d / (2.0 * WINDOW_SIGMA * WINDOW_SIGMA)).exp()
        })
        .collect();
    let sum: f64 = raw.iter().sum();
    raw.into_iter().map(|g| g / sum).collect()
}

/// 'valid' separable filtering of `f(x, y)` computed on the fly: output is
/// `(W − wx + 1) × (H − wy + 1)`.
fn filter_valid(width: usize, height: usize, tx: &[f64], ty: &[f64], f: impl Fn(usize, usize) -> f64) -> Vec<f64> {
    let ow = width - tx.len() + 1;
    let oh = height - ty.len() + 1;
    // Filter rows first, keeping every row, then columns.
    let mut rows = vec![0.0; ow * height];
    for y in 0..height {
        for x in 0..ow {
            rows[y * ow + x] = tx.iter().enumerate().map(|(k, w)| w * f(x + k, y)).sum();
        }
    }
    let mut out = vec![0.0; ow * oh];
    for y in 0..oh {
        for x in 0..ow {
            out[y * ow + x] = ty.iter().enumerate().map(|(k, w)| w * rows[(y + k) * ow + x]).sum();
        }
    }
    out
}

/// The SSIM map: one value per valid window position, row by row.
pub fn ssim_map(a: &Plane, b: &Plane) -> Vec<f64> {
    assert_eq!(
        (a.width, a.height),
        (b.width, b.height),
        "SSIM compares images of one size"
    );
    assert!(a.width > 0 && a.height > 0, "SSIM of an empty image");
    let tx = gaussian_taps(WINDOW.min(a.width));
    let ty = gaussian_taps(WINDOW.min(a.height));
    let (w, h) = (a.width, a.height);
    let mu_a = filter_valid(w, h, &tx, &ty, |x, y| a.at(x, y));
    let mu_b = filter_valid(w, h, &tx, &ty, |x, y| b.at(x, y));
    let aa = filter_valid(w, h, &tx, &ty, |x, y| a.at(x, y) * a.at(x, y));
    let bb = filter_valid(w, h, &tx, &ty, |x, y| b.at(x, y) * b.at(x, y));
    let ab = filter_valid(w, h, &tx, &ty, |x, y| a.at(x, y) * b.at(x, y));
    let c1 = (K1 * DYNAMIC_RANGE).powi(2);
    let c2 = (K2 * DYNAMIC_RANGE).powi(2);
    (0..mu_a.len())
        .map(|i| {
            let (ma, mb) = (mu_a[i], mu_b[i]);
            let var_a = aa[i] - ma * ma;
            let var_b = bb[i] - mb * mb;
            let cov = ab[i] - ma * mb;
            ((2.0 * ma * mb + c1) * (2.0 * cov + c2)) / ((ma * ma + mb * mb + c1) * (var_a + var_b + c2))
        })
        .collect()
}

/// Mean SSIM (the paper's MSSIM, eq. 17) of two planes of one size.
pub fn mean_ssim(a: &Plane, b: &Plane) -> f64 {
    let map = ssim_map(a, b);
    map.iter().sum::<f64>() / map.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c1() -> f64 {
        (K1 * DYNAMIC_RANGE).powi(2)
    }
    fn c2() -> f64 {
        (K2 * DYNAMIC_RANGE).powi(2)
    }

    /// A deterministic texture in [0, 1] (an LCG; no RNG crate needed).
    fn texture(w: usize, h: usize, seed: u64) -> Plane {
        let mut s = seed;
        let values = (0..w * h)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (s >> 11) as f64 / (1u64 << 53) as f64
            })
            .collect();
        Plane::new(w, h, values)
    }

    /// The definition evaluated directly with the 2-D window, no separable filtering.
    fn naive_mean_ssim(a: &Plane, b: &Plane) -> f64 {
        let g = gaussian_taps(WINDOW);
        let mut sum = 0.0;
        let mut n = 0;
        for y0 in 0..=a.height - WINDOW {
            for x0 in 0..=a.width - WINDOW {
                let (mut ma, mut mb) = (0.0, 0.0);
                for j in 0..WINDOW {
                    for i in 0..WINDOW {
                        let w = g[i] * g[j];
                        ma += w * a.at(x0 + i, y0 + j);
                        mb += w * b.at(x0 + i, y0 + j);
                    }
                }
                let (mut va, mut vb, mut cov) = (0.0, 0.0, 0.0);
                for j in 0..WINDOW {
                    for i in 0..WINDOW {
                        let w = g[i] * g[j];
                        let (da, db) = (a.at(x0 + i, y0 + j) - ma, b.at(x0 + i, y0 + j) - mb);
                        va += w * da * da;
                        vb += w * db * db;
                        cov += w * da * db;
                    }
                }
                sum += ((2.0 * ma * mb + c1()) * (2.0 * cov + c2())) / ((ma * ma + mb * mb + c1()) * (va + vb + c2()));
                n += 1;
            }
        }
        sum / n as f64
    }

    #[test]
    fn taps_are_a_normalised_symmetric_gaussian() {
        let g = gaussian_taps(11);
        assert!((g.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        for k in 0..11 {
            assert_eq!(g[k], g[10 - k]);
        }
        // Ratio of neighbouring taps is exp(-(2k+1)/(2σ²)).
        assert!((g[6] / g[5] - (-1.0 / 4.5f64).exp()).abs() < 1e-15);
    }

    #[test]
    fn identical_images_give_one() {
        let a = texture(23, 17, 1);
        assert!((mean_ssim(&a, &a) - 1.0).abs() < 1e-12);
        let flat = Plane::new(12, 12, vec![0.3; 144]);
        assert_eq!(mean_ssim(&flat, &flat), 1.0);
    }

    #[test]
    fn symmetric_and_at_most_one() {
        let a = texture(20, 15, 2);
        let b = texture(20, 15, 3);
        let ab = mean_ssim(&a, &b);
        let ba = mean_ssim(&b, &a);
        assert!((ab - ba).abs() < 1e-14, "{ab} vs {ba}");
        assert!(ab < 1.0 && ab > -1.0);
        // Independent noise is nearly uncorrelated: SSIM far below 1.
        assert!(ab < 0.2, "{ab}");
    }

    #[test]
    fn constant_images_have_the_closed_form() {
        // σ = 0 everywhere: SSIM = (2 c d + C1) / (c² + d² + C1) at every position.
        let (c, d) = (0.2, 0.7);
        let a = Plane::new(14, 13, vec![c; 14 * 13]);
        let b = Plane::new(14, 13, vec![d; 14 * 13]);
        let expect = (2.0 * c * d + c1()) / (c * c + d * d + c1());
        let got = mean_ssim(&a, &b);
        // σ² = E[x²] − μ² cancels to ~1e-16, which C2 = 9e-4 magnifies to ~1e-13.
        assert!((got - expect).abs() < 1e-11, "{got} vs {expect}");
    }

    #[test]
    fn single_bright_pixel_against_black_by_hand() {
        // One 11×11 window; x is 1 at the centre, 0 elsewhere; y = 0.
        // μx = w_c, σx² = w_c − w_c², μy = σy = σxy = 0, so
        // SSIM = C1·C2 / ((w_c² + C1)(w_c − w_c² + C2)), w_c = g(0)² / (Σ_k g(k))²,
        // g(k) = exp(−k²/4.5), k = −5..5.
        let norm: f64 = (-5..=5).map(|k: i32| (-(k * k) as f64 / 4.5).exp()).sum();
        let wc = 1.0 / (norm * norm);
        let mut v = vec![0.0; 121];
        v[60] = 1.0;
        let a = Plane::new(11, 11, v);
        let b = Plane::new(11, 11, vec![0.0; 121]);
        let expect = c1() * c2() / ((wc * wc + c1()) * (wc - wc * wc + c2()));
        let got = mean_ssim(&a, &b);
        assert!((got - expect).abs() < 1e-12, "{got} vs {expect}");
        // About 0.0068 for the record: a lone spike against black shares almost nothing.
        assert!(got > 0.0 && got < 0.01);
    }

    #[test]
    fn constant_offset_keeps_structure_and_costs_only_luminance() {
        // y = x + δ: σy = σx and σxy = σx², so the contrast–structure factor is 1 and
        // SSIM is the mean of the luminance factor (2μ(μ+δ) + C1)/(μ² + (μ+δ)² + C1).
        let a = texture(16, 16, 7);
        let delta = 0.05;
        let b = Plane::new(16, 16, a.values.iter().map(|v| v + delta).collect());
        let g = gaussian_taps(WINDOW);
        let mut sum = 0.0;
        for y0 in 0..6 {
            for x0 in 0..6 {
                let mut mu = 0.0;
                for j in 0..WINDOW {
                    for i in 0..WINDOW {
                        mu += g[i] * g[j] * a.at(x0 + i, y0 + j);
                    }
                }
                sum += (2.0 * mu * (mu + delta) + c1()) / (mu * mu + (mu + delta) * (mu + delta) + c1());
            }
        }
        let expect = sum / 36.0;
        assert!((mean_ssim(&a, &b) - expect).abs() < 1e-12);
    }

    #[test]
    fn separable_filter_matches_the_direct_definition() {
        let a = texture(19, 14, 11);
        let b = Plane::new(
            19,
            14,
            texture(19, 14, 12)
                .values
                .iter()
                .zip(&a.values)
                .map(|(n, v)| 0.8 * v + 0.2 * n)
                .collect(),
        );
        let fast = mean_ssim(&a, &b);
        let slow = naive_mean_ssim(&a, &b);
        assert!((fast - slow).abs() < 1e-12, "{fast} vs {slow}");
    }

    #[test]
    fn small_images_use_a_truncated_window() {
        let a = texture(8, 8, 5);
        assert!((mean_ssim(&a, &a) - 1.0).abs() < 1e-12);
        assert_eq!(ssim_map(&a, &a).len(), 1);
    }
}
