//! Statistical helpers for evaluation reports.

/// Wilson score interval for `k` successes in `n` trials at normal quantile `z`.
pub fn wilson(k: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let n_f = n as f64;
    let p = k as f64 / n_f;
    let z2 = z * z;
    let denom = 1.0 + z2 / n_f;
    let centre = (p + z2 / (2.0 * n_f)) / denom;
    let half = z * (p * (1.0 - p) / n_f + z2 / (4.0 * n_f * n_f)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_known_values() {
        // Reference values (R: binom::binom.confint(x, n, method = "wilson")).
        let (lo, hi) = wilson(50, 100, 1.959963984540054);
        assert!(
            (lo - 0.4038315).abs() < 1e-6 && (hi - 0.5961685).abs() < 1e-6,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson(0, 10, 1.959963984540054);
        assert!(lo == 0.0 && (hi - 0.2775328).abs() < 1e-6, "{lo} {hi}");
        let (lo, hi) = wilson(9, 10, 1.959963984540054);
        assert!(
            (lo - 0.5958500).abs() < 1e-6 && (hi - 0.9821238).abs() < 1e-6,
            "{lo} {hi}"
        );
    }
}
