//! Descriptive statistics, one definition each for every crate: the mean, the sample standard
//! deviation (always with Bessel's correction, n − 1) and percentiles. The learner's `stats`
//! builds its confidence intervals and tests on these.

/// Arithmetic mean; NaN for no values.
pub fn mean(x: &[f64]) -> f64 {
    x.iter().sum::<f64>() / x.len() as f64
}

/// Sample variance, with Bessel's correction: Σ(x − mean)² / (n − 1); 0 for fewer than 2 values.
pub fn sample_variance(x: &[f64]) -> f64 {
    if x.len() < 2 {
        return 0.0;
    }
    let m = mean(x);
    x.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64
}

/// Sample standard deviation (n − 1), the square root of [`sample_variance`]; 0 for one value.
pub fn sample_std(x: &[f64]) -> f64 {
    sample_variance(x).sqrt()
}

/// The `p`-th percentile (0..=100) of the finite values, interpolating linearly between the
/// closest ranks (numpy's default); NaN for none.
pub fn percentile(x: &[f64], p: f64) -> f64 {
    let mut s: Vec<f64> = x.iter().copied().filter(|v| v.is_finite()).collect();
    if s.is_empty() {
        return f64::NAN;
    }
    s.sort_by(f64::total_cmp);
    let rank = (p.clamp(0.0, 100.0) / 100.0) * (s.len() - 1) as f64;
    let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (rank - lo as f64)
}

/// Wilson score 95% interval of `k` successes in `n` trials, within [0, 1]; [0, 1] for none.
pub fn wilson_ci95(k: u64, n: u64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (k, n, z) = (k as f64, n as f64, 1.959_964);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_and_percentiles() {
        let x = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0];
        assert_eq!(mean(&x), 5.0);
        assert!((sample_variance(&x) - 32.0 / 7.0).abs() < 1e-12);
        assert_eq!(sample_std(&[3.0]), 0.0);
        assert!(mean(&[]).is_nan());
        assert_eq!(percentile(&[3.0, 1.0, 2.0, f64::NAN], 50.0), 2.0);
        assert_eq!(percentile(&[1.0, 2.0], 25.0), 1.25);
        assert_eq!(percentile(&x, 100.0), 9.0);
        assert!(percentile(&[], 50.0).is_nan());
    }
}
