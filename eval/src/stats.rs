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

/// Means of predictions and outcomes over `(predicted, realised)` pairs and their Pearson
/// correlation (0 when either side is constant or there are no pairs).
pub fn mean_corr(pairs: &[(f32, f32)]) -> (f64, f64, f64) {
    let n = pairs.len().max(1) as f64;
    let mq = pairs.iter().map(|p| p.0 as f64).sum::<f64>() / n;
    let mg = pairs.iter().map(|p| p.1 as f64).sum::<f64>() / n;
    let (mut cov, mut vq, mut vg) = (0.0, 0.0, 0.0);
    for &(q, g) in pairs {
        let (dq, dg) = (q as f64 - mq, g as f64 - mg);
        cov += dq * dg;
        vq += dq * dq;
        vg += dg * dg;
    }
    let corr = if vq > 0.0 && vg > 0.0 {
        cov / (vq * vg).sqrt()
    } else {
        0.0
    };
    (mq, mg, corr)
}

/// One-sided exact McNemar test on paired binary outcomes: `b` pairs where the new policy succeeded
/// and the reference failed, `c` the other way round. Returns P(X >= b) for X ~ Binomial(b + c, 1/2),
/// the p-value of "the new policy is better" against "both are equally good". Concordant pairs carry
/// no information about the difference, so they do not enter.
pub fn mcnemar_one_sided(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    // ln C(n, k) built up term by term, so large n neither overflows nor underflows.
    let ln_half_n = n as f64 * 0.5f64.ln();
    let mut ln_c = 0.0f64; // ln C(n, 0)
    let mut tail = 0.0f64;
    for k in 0..=n {
        if k > 0 {
            ln_c += ((n - k + 1) as f64).ln() - (k as f64).ln();
        }
        if k >= b {
            tail += (ln_c + ln_half_n).exp();
        }
    }
    tail.min(1.0)
}

/// Paired comparison of two policies on the same seeds (`new[i]` and `reference[i]` are the
/// successes of episode `i`).
#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct PairedDiff {
    pub episodes: usize,
    /// Success-rate difference new − reference.
    pub diff: f64,
    /// One-sided 95% lower bound of `diff` (paired bootstrap percentile, 10,000 resamples, fixed seed).
    pub lo95_one_sided: f64,
    /// Pairs where only the new policy succeeded / only the reference did.
    pub only_new: usize,
    pub only_reference: usize,
    /// Exact one-sided McNemar p-value of "new is better than reference".
    pub p_better: f64,
    /// Exact one-sided McNemar p-value of "new is worse than reference".
    pub p_worse: f64,
}

/// Compare paired binary outcomes. Panics if the slices differ in length (the pairing would be a lie).
pub fn paired(new: &[bool], reference: &[bool]) -> PairedDiff {
    use rand::{Rng, SeedableRng};
    assert_eq!(
        new.len(),
        reference.len(),
        "paired outcomes must cover the same episodes"
    );
    let n = new.len();
    let d: Vec<i32> = new.iter().zip(reference).map(|(&a, &b)| a as i32 - b as i32).collect();
    let only_new = d.iter().filter(|&&x| x > 0).count();
    let only_reference = d.iter().filter(|&&x| x < 0).count();
    let diff = if n > 0 {
        (only_new as f64 - only_reference as f64) / n as f64
    } else {
        0.0
    };
    let lo95_one_sided = if n == 0 {
        0.0
    } else {
        // The discordant pairs are all that varies; resample episode indices with replacement.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed_b007);
        let mut means: Vec<f64> = (0..10_000)
            .map(|_| (0..n).map(|_| d[rng.gen_range(0..n)] as i64).sum::<i64>() as f64 / n as f64)
            .collect();
        means.sort_by(f64::total_cmp);
        means[(0.05 * means.len() as f64) as usize]
    };
    PairedDiff {
        episodes: n,
        diff,
        lo95_one_sided,
        only_new,
        only_reference,
        p_better: mcnemar_one_sided(only_new, only_reference),
        p_worse: mcnemar_one_sided(only_reference, only_new),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_corr_of_lines_and_constants() {
        let up: Vec<(f32, f32)> = (0..10).map(|i| (i as f32, 2.0 * i as f32 + 1.0)).collect();
        let (mq, mg, r) = mean_corr(&up);
        assert!((mq - 4.5).abs() < 1e-12 && (mg - 10.0).abs() < 1e-12 && (r - 1.0).abs() < 1e-12);
        let down: Vec<(f32, f32)> = up.iter().map(|&(q, g)| (q, -g)).collect();
        assert!((mean_corr(&down).2 + 1.0).abs() < 1e-12);
        assert_eq!(mean_corr(&[(0.3, 1.0), (0.7, 1.0)]).2, 0.0, "a constant side");
        assert_eq!(mean_corr(&[]), (0.0, 0.0, 0.0));
    }

    #[test]
    fn mcnemar_known_values() {
        // b = 10, c = 2: (C(12,10) + C(12,11) + C(12,12)) / 2^12 = 79 / 4096.
        assert!((mcnemar_one_sided(10, 2) - 79.0 / 4096.0).abs() < 1e-10);
        // Symmetric: P(X >= 5 | n = 10) = 638 / 1024.
        assert!((mcnemar_one_sided(5, 5) - 638.0 / 1024.0).abs() < 1e-10);
        assert!((mcnemar_one_sided(0, 7) - 1.0).abs() < 1e-10);
        assert_eq!(mcnemar_one_sided(0, 0), 1.0);
        // Large n stays finite and sane: 600 vs 400 is overwhelming evidence.
        let p = mcnemar_one_sided(600, 400);
        assert!(p > 0.0 && p < 1e-9, "{p}");
        assert!((mcnemar_one_sided(3, 0) - 0.125).abs() < 1e-10);
    }

    #[test]
    fn paired_difference_and_bound() {
        // 1000 episodes: new wins 120 discordant pairs, loses 40, the rest agree.
        let mut new = vec![true; 1000];
        let mut reference = vec![true; 1000];
        for v in new.iter_mut().take(40) {
            *v = false;
        }
        for v in reference.iter_mut().skip(40).take(120) {
            *v = false;
        }
        let p = paired(&new, &reference);
        assert_eq!((p.only_new, p.only_reference), (120, 40));
        assert!((p.diff - 0.08).abs() < 1e-12);
        // Normal approximation of the same bound: d − 1.645·sd/√n with sd² = E[d²] − d̄².
        let sd = ((160.0 / 1000.0) - 0.08f64 * 0.08).sqrt();
        let normal = 0.08 - 1.6449 * sd / (1000f64).sqrt();
        assert!(
            (p.lo95_one_sided - normal).abs() < 0.005,
            "{} vs {normal}",
            p.lo95_one_sided
        );
        assert!(p.p_better < 1e-9 && p.p_worse > 0.99);
        // Identical outcomes: no difference, bound exactly 0, nothing significant.
        let q = paired(&new, &new);
        assert_eq!((q.diff, q.lo95_one_sided, q.p_better), (0.0, 0.0, 1.0));
    }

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
