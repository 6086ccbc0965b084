//! Test comparisons of floating-point results that hold on every processor: libtorch's
//! kernels differ between vector units (AVX-512, AVX2, plain) in the order they sum and in
//! fused multiply-adds, so results agree to a few units in the last place of their magnitude,
//! not to an absolute tolerance.

use tch::Tensor;

/// Asserts `|a - b| <= ulps * ulp(max(|a|, |b|))` element-wise; `what` names the comparison.
pub fn assert_close(a: &[f32], b: &[f32], ulps: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths differ");
    for (i, (&x, &y)) in a.iter().zip(b).enumerate() {
        let scale = x.abs().max(y.abs()).max(f32::MIN_POSITIVE);
        let tol = ulps * scale * f32::EPSILON;
        assert!(
            (x - y).abs() <= tol,
            "{what}[{i}]: {x} vs {y} ({} ulps apart, {ulps} allowed)",
            (x - y).abs() / (scale * f32::EPSILON)
        );
    }
}

/// [`assert_close`] on two tensors of the same shape.
pub fn assert_tensors_close(a: &Tensor, b: &Tensor, ulps: f32, what: &str) {
    assert_eq!(a.size(), b.size(), "{what}: shapes differ");
    let flat = |t: &Tensor| Vec::<f32>::try_from(&t.detach().contiguous().view([-1])).unwrap();
    assert_close(&flat(a), &flat(b), ulps, what);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_ulp_at_large_magnitude_passes_and_a_real_difference_fails() {
        // The pair the AMD EPYC machine gave: one ulp apart at 172.6.
        assert_close(&[172.59167], &[172.59169], 2.0, "adam");
        assert!(std::panic::catch_unwind(|| assert_close(&[1.0], &[1.001], 4.0, "x")).is_err());
        assert_close(&[0.0], &[0.0], 1.0, "zeros");
    }
}
