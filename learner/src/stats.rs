//! The inferential statistics of `learner summary`, `learner plot` and `lunar-grasp
//! experiment`: 95% confidence intervals, Welch's t-test and a seeded bootstrap of the
//! difference of two means, on the descriptive ones of `types::stats` (re-exported here).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

pub use types::stats::{mean, percentile, sample_std, sample_variance};

/// 95% confidence interval of the mean from Student's t: mean ± t(0.975, n − 1) · s / √n.
/// NaN bounds for fewer than 2 values.
pub fn ci95(x: &[f64]) -> [f64; 2] {
    if x.len() < 2 {
        return [f64::NAN; 2];
    }
    let n = x.len() as f64;
    let half = student_t_quantile(0.975, n - 1.0) * sample_std(x) / n.sqrt();
    let m = mean(x);
    [m - half, m + half]
}

/// Welch's unequal-variance t-test of `mean(a) = mean(b)`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Welch {
    /// (mean(a) − mean(b)) / √(s²a/na + s²b/nb).
    pub t: f64,
    /// Welch–Satterthwaite degrees of freedom.
    pub df: f64,
    /// Two-sided p-value from Student's t distribution with `df` degrees of freedom.
    pub p: f64,
}

/// Welch's t-test; `None` unless both samples have at least 2 values. Two samples without
/// spread give t = ±∞ (p = 0) or, with equal means, t = 0 (p = 1), at df = na + nb − 2.
pub fn welch_t_test(a: &[f64], b: &[f64]) -> Option<Welch> {
    if a.len() < 2 || b.len() < 2 {
        return None;
    }
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let (va, vb) = (sample_variance(a) / na, sample_variance(b) / nb);
    let diff = mean(a) - mean(b);
    let se2 = va + vb;
    if se2 == 0.0 {
        let (t, p) = if diff == 0.0 {
            (0.0, 1.0)
        } else {
            (diff.signum() * f64::INFINITY, 0.0)
        };
        return Some(Welch {
            t,
            df: na + nb - 2.0,
            p,
        });
    }
    let t = diff / se2.sqrt();
    let df = se2 * se2 / (va * va / (na - 1.0) + vb * vb / (nb - 1.0));
    Some(Welch {
        t,
        df,
        p: student_t_two_sided_p(t, df),
    })
}

/// P(|T| ≥ |t|) for Student's t with `df` degrees of freedom: I_{df/(df+t²)}(df/2, 1/2).
pub fn student_t_two_sided_p(t: f64, df: f64) -> f64 {
    if t.is_infinite() {
        return 0.0;
    }
    reg_inc_beta(df / 2.0, 0.5, df / (df + t * t))
}

/// The CDF of Student's t with `df` degrees of freedom.
pub fn student_t_cdf(t: f64, df: f64) -> f64 {
    let tail = student_t_two_sided_p(t, df) / 2.0;
    if t >= 0.0 {
        1.0 - tail
    } else {
        tail
    }
}

/// The `q`-quantile (0 < q < 1) of Student's t with `df` degrees of freedom, by bisection.
pub fn student_t_quantile(q: f64, df: f64) -> f64 {
    if q < 0.5 {
        return -student_t_quantile(1.0 - q, df);
    }
    let mut hi = 1.0;
    while student_t_cdf(hi, df) < q && hi < 1e300 {
        hi *= 2.0;
    }
    let mut lo = 0.0;
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if student_t_cdf(mid, df) < q {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Percentile bootstrap 95% confidence interval of mean(a) − mean(b): both samples resampled
/// with replacement `resamples` times from a ChaCha8 generator seeded with `seed`, so the
/// interval is the same on every call. NaN bounds when a sample is empty.
pub fn bootstrap_diff_ci95(a: &[f64], b: &[f64], resamples: usize, seed: u64) -> [f64; 2] {
    if a.is_empty() || b.is_empty() || resamples == 0 {
        return [f64::NAN; 2];
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let resample_mean = |x: &[f64], rng: &mut ChaCha8Rng| {
        (0..x.len())
            .map(|_| x[rng.random_range(0..x.len())])
            .sum::<f64>()
            / x.len() as f64
    };
    let diffs: Vec<f64> = (0..resamples)
        .map(|_| resample_mean(a, &mut rng) - resample_mean(b, &mut rng))
        .collect();
    [percentile(&diffs, 2.5), percentile(&diffs, 97.5)]
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, 9 terms; ~15 significant digits).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Γ(x) Γ(1 − x) = π / sin(πx).
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let a = C[1..]
        .iter()
        .enumerate()
        .fold(C[0], |s, (i, c)| s + c / (x + i as f64 + 1.0));
    let t = x + 7.5;
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The regularized incomplete beta function I_x(a, b), by its continued fraction (Lentz).
fn reg_inc_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front =
        (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    // The fraction converges fast for x < (a + 1) / (a + b + 2); else use the symmetry.
    if x < (a + 1.0) / (a + b + 2.0) {
        front * beta_fraction(a, b, x) / a
    } else {
        1.0 - front * beta_fraction(b, a, 1.0 - x) / b
    }
}

fn beta_fraction(a: f64, b: f64, x: f64) -> f64 {
    const TINY: f64 = 1e-300;
    let tiny = |v: f64| if v.abs() < TINY { TINY } else { v };
    let mut c = 1.0;
    let mut d = 1.0 / tiny(1.0 - (a + b) * x / (a + 1.0));
    let mut h = d;
    for m in 1..1000 {
        let m = m as f64;
        let m2 = 2.0 * m;
        // Even step, then odd step, of the continued fraction.
        let even = m * (b - m) * x / ((a + m2 - 1.0) * (a + m2));
        d = 1.0 / tiny(1.0 + even * d);
        c = tiny(1.0 + even / c);
        h *= d * c;
        let odd = -(a + m) * (a + b + m) * x / ((a + m2) * (a + m2 + 1.0));
        d = 1.0 / tiny(1.0 + odd * d);
        c = tiny(1.0 + odd / c);
        let step = d * c;
        h *= step;
        if (step - 1.0).abs() < 1e-15 {
            break;
        }
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) {
        assert!((a - b).abs() <= tol, "{a} vs {b} (tolerance {tol})");
    }

    #[test]
    fn sample_std_uses_n_minus_one() {
        // mean 5; squared deviations 9+1+1+1+0+0+4+16 = 32; 32 / 7 = 4.571; √ = 2.138.
        let x = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0];
        assert_eq!(mean(&x), 5.0);
        close(sample_std(&x), (32.0f64 / 7.0).sqrt(), 1e-12);
        close(sample_std(&x), 2.138, 5e-4);
        assert_eq!(sample_std(&[3.0]), 0.0);
    }

    #[test]
    fn percentiles_interpolate_between_ranks() {
        let x = [4.0, 1.0, 3.0, 2.0];
        assert_eq!(percentile(&x, 0.0), 1.0);
        assert_eq!(percentile(&x, 100.0), 4.0);
        assert_eq!(percentile(&x, 50.0), 2.5);
        // rank 0.25 · 3 = 0.75 between 1 and 2.
        assert_eq!(percentile(&x, 25.0), 1.75);
    }

    #[test]
    fn student_t_matches_tables_and_closed_forms() {
        // Two-sided 5% critical values from the t table: df 10 → 2.228, df 4 → 2.776.
        close(student_t_two_sided_p(2.228, 10.0), 0.05, 1e-4);
        close(student_t_quantile(0.975, 4.0), 2.776, 5e-4);
        close(student_t_quantile(0.975, 10.0), 2.228, 5e-4);
        // df 1 is Cauchy: p = 1 − 2 atan(t) / π; df 2: p = 1 − t / √(2 + t²).
        for t in [0.3, 1.0, 4.0, 30.0] {
            close(
                student_t_two_sided_p(t, 1.0),
                1.0 - 2.0 * f64::atan(t) / std::f64::consts::PI,
                1e-12,
            );
            close(
                student_t_two_sided_p(t, 2.0),
                1.0 - t / (2.0 + t * t).sqrt(),
                1e-12,
            );
        }
        close(student_t_cdf(-1.0, 1.0), 0.25, 1e-12);
        close(ln_gamma(5.0), 24f64.ln(), 1e-12);
        close(ln_gamma(0.5), std::f64::consts::PI.sqrt().ln(), 1e-12);
    }

    #[test]
    fn ci95_of_the_mean() {
        // mean 3, s = √2.5, s/√5 = √0.5; t(0.975, 4) = 2.7764: 3 ± 1.9632.
        let [lo, hi] = ci95(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        close(lo, 3.0 - 2.776_445 * 0.5f64.sqrt(), 1e-5);
        close(hi, 3.0 + 2.776_445 * 0.5f64.sqrt(), 1e-5);
        assert!(ci95(&[1.0])[0].is_nan());
    }

    #[test]
    fn welch_t_and_df_by_hand() {
        // a = [0.1, 0.2, 0.3]: mean 0.2, s² = (0.01 + 0 + 0.01) / 2 = 0.01.
        // b = [0.4, 0.5, 0.7]: mean 1.6/3, s² = (0.017778 + 0.001111 + 0.027778) / 2 = 0.07/3.
        // s²a/3 = 1/300, s²b/3 = 7/900; se² = 1/300 + 7/900 = 1/90.
        // t = (0.2 − 1.6/3) / √(1/90) = −(1/3)·√90 = −√10 = −3.1623.
        // df = (1/90)² / ((1/300)²/2 + (7/900)²/2) = (100/810000) / (29/810000) = 100/29 = 3.4483.
        // Two-sided p for t = √10 at df = 100/29: 0.041915 (numerical integration of the density).
        let w = welch_t_test(&[0.1, 0.2, 0.3], &[0.4, 0.5, 0.7]).unwrap();
        close(w.t, -(10f64.sqrt()), 1e-12);
        close(w.df, 100.0 / 29.0, 1e-12);
        close(w.p, 0.041_915, 1e-5);
        let same = welch_t_test(&[1.0, 1.0], &[1.0, 1.0]).unwrap();
        assert_eq!((same.t, same.p), (0.0, 1.0));
        assert!(welch_t_test(&[1.0], &[1.0, 2.0]).is_none());
    }

    #[test]
    fn bootstrap_is_deterministic_and_covers_the_true_difference() {
        // Samples around 0.5 and 0.2 (uniform noise ±0.1): the true difference is 0.3.
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let a: Vec<f64> = (0..30).map(|_| 0.5 + rng.random_range(-0.1..0.1)).collect();
        let b: Vec<f64> = (0..30).map(|_| 0.2 + rng.random_range(-0.1..0.1)).collect();
        let ci = bootstrap_diff_ci95(&a, &b, 10_000, 0);
        assert_eq!(ci, bootstrap_diff_ci95(&a, &b, 10_000, 0));
        assert!(ci[0] < 0.3 && 0.3 < ci[1], "{ci:?}");
        let observed = mean(&a) - mean(&b);
        assert!(ci[0] < observed && observed < ci[1]);
        // Narrower than ±0.1 at n = 30 (the std of the difference is ~0.015).
        assert!(ci[1] - ci[0] < 0.1, "{ci:?}");
        assert!(bootstrap_diff_ci95(&[], &b, 100, 0)[0].is_nan());
    }
}
