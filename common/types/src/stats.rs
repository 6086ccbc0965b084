//! Descriptive statistics shared by the crates (the learner's `stats` builds its tests and
//! intervals on these).

/// The `p`-th percentile (0..=100), interpolating linearly between the closest ranks (numpy's
/// default); NaN for no values.
pub fn percentile(x: &[f64], p: f64) -> f64 {
    if x.is_empty() {
        return f64::NAN;
    }
    let mut s = x.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = (p.clamp(0.0, 100.0) / 100.0) * (s.len() - 1) as f64;
    let (lo, hi) = (rank.floor() as usize, rank.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (rank - lo as f64)
}
