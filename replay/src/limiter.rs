//! A rate limiter with DeepMind Reverb's semantics (`SampleToInsertRatio` / `MinSize`).
//!
//! With `diff = inserts * samples_per_insert - samples` (samples count sampled items):
//! - an insert of `n` may proceed while the size after it is `<= min_size_to_sample`, or
//!   when `(inserts + n) * samples_per_insert - samples <= max_diff`;
//! - a sample of `n` may proceed once `inserts - deletes >= min_size_to_sample` and
//!   `inserts * samples_per_insert - samples - n >= min_diff`;
//! - `min_diff = spi * min_size - error_buffer`, `max_diff = spi * min_size + error_buffer`.

use proto::v1 as pb;

#[derive(Clone, Debug, PartialEq)]
pub struct RateLimiter {
    samples_per_insert: f64,
    min_size_to_sample: u64,
    min_diff: f64,
    max_diff: f64,
    inserts: u64,
    deletes: u64,
    samples: u64,
}

impl RateLimiter {
    /// Reverb's `SampleToInsertRatio(samples_per_insert, min_size_to_sample, error_buffer)`.
    pub fn sample_to_insert_ratio(samples_per_insert: f64, min_size_to_sample: u64, error_buffer: f64) -> Self {
        let offset = samples_per_insert * min_size_to_sample as f64;
        Self {
            samples_per_insert,
            min_size_to_sample,
            min_diff: offset - error_buffer,
            max_diff: offset + error_buffer,
            inserts: 0,
            deletes: 0,
            samples: 0,
        }
    }

    /// Reverb's `MinSize(min_size_to_sample)`: no ratio, sampling starts at the size.
    pub fn min_size(min_size_to_sample: u64) -> Self {
        Self {
            samples_per_insert: 1.0,
            min_size_to_sample,
            min_diff: f64::NEG_INFINITY,
            max_diff: f64::INFINITY,
            inserts: 0,
            deletes: 0,
            samples: 0,
        }
    }

    /// From the config: `samples_per_insert == 0` selects `MinSize`.
    pub fn from_config(c: &common::config::replay::ReplayConfig) -> Self {
        if c.samples_per_insert > 0.0 {
            Self::sample_to_insert_ratio(c.samples_per_insert, c.min_size_to_sample, c.error_buffer)
        } else {
            Self::min_size(c.min_size_to_sample)
        }
    }

    pub fn size(&self) -> u64 {
        self.inserts - self.deletes
    }

    pub fn can_insert(&self, n: u64) -> bool {
        if self.inserts + n - self.deletes <= self.min_size_to_sample {
            return true;
        }
        let diff = (self.inserts + n) as f64 * self.samples_per_insert - self.samples as f64;
        diff <= self.max_diff
    }

    pub fn can_sample(&self, n: u64) -> bool {
        if self.size() < self.min_size_to_sample {
            return false;
        }
        let diff = self.inserts as f64 * self.samples_per_insert - self.samples as f64 - n as f64;
        diff >= self.min_diff
    }

    pub fn record_insert(&mut self, n: u64) {
        self.inserts += n;
    }
    pub fn record_delete(&mut self, n: u64) {
        self.deletes += n;
    }
    pub fn record_sample(&mut self, n: u64) {
        self.samples += n;
    }

    /// Counters restored from a checkpoint.
    pub fn restore(&mut self, inserts: u64, deletes: u64, samples: u64) {
        (self.inserts, self.deletes, self.samples) = (inserts, deletes, samples);
    }

    /// The state for stats; `batch` is the sample size used for `can_sample`.
    pub fn state(&self, batch: u64, blocked_inserts: u32, blocked_samples: u32) -> pb::RateLimiterState {
        pb::RateLimiterState {
            inserts: self.inserts,
            deletes: self.deletes,
            samples: self.samples,
            min_size_to_sample: self.min_size_to_sample,
            samples_per_insert: self.samples_per_insert,
            min_diff: self.min_diff,
            max_diff: self.max_diff,
            can_insert: self.can_insert(1),
            can_sample: self.can_sample(batch),
            blocked_inserts,
            blocked_samples,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (spi, min_size, error_buffer, inserts, deletes, samples, n, can_insert(n), can_sample(n)),
    /// following Reverb's rate_limiter_test cases.
    #[test]
    fn decisions_follow_reverb() {
        #[rustfmt::skip]
        let cases: &[(f64, u64, f64, u64, u64, u64, u64, bool, bool)] = &[
            // Below min size: inserts free, sampling blocked.
            (1.0, 10, 1.0, 0, 0, 0, 1, true, false),
            (1.0, 10, 1.0, 9, 0, 0, 1, true, false),
            // At min size: diff after one more insert = 11 <= max_diff 11; sampling opens
            // (diff after sampling one = 9 >= min_diff 9).
            (1.0, 10, 1.0, 10, 0, 0, 1, true, true),
            // 12 inserts, 0 samples: diff 12 > max 11 -> insert blocked; sample ok.
            (1.0, 10, 1.0, 11, 0, 0, 1, false, true),
            // Learner caught up: 11 inserts, 2 samples -> insert diff 10 ok; sample diff 8 < min 9 -> blocked.
            (1.0, 10, 1.0, 11, 0, 2, 1, true, false),
            // Ratio 2 samples per insert: 20 inserts, 20 samples, min 10, buffer 4:
            // min_diff 16, max_diff 24; insert: 21*2-20=22 <= 24 ok; sample: 40-20-1=19 >= 16 ok.
            (2.0, 10, 4.0, 20, 0, 20, 1, true, true),
            // A batch of 4 leaves diff at 16: ok; 5 at 15: blocked. Inserting 4 at once
            // would reach 24 * 2 - 20 = 28 > 24: blocked.
            (2.0, 10, 4.0, 20, 0, 20, 4, false, true),
            (2.0, 10, 4.0, 20, 0, 20, 5, false, false),
            // Deletes (FIFO eviction) shrink the size below min: sampling blocked again.
            (1.0, 10, 1.0, 20, 11, 10, 1, true, false),
            // Batch inserts count fully: 10 + 3 > min size -> ratio applies: 13 > 11 blocked;
            // a batch sample of 3 would leave diff 7 < min_diff 9: blocked.
            (1.0, 10, 1.0, 10, 0, 0, 3, false, false),
        ];
        for (i, &(spi, min, eb, ins, del, smp, n, ci, cs)) in cases.iter().enumerate() {
            let mut l = RateLimiter::sample_to_insert_ratio(spi, min, eb);
            l.restore(ins, del, smp);
            assert_eq!((l.can_insert(n), l.can_sample(n)), (ci, cs), "case {i}: {l:?} n={n}");
        }
    }

    #[test]
    fn min_size_never_blocks_inserts() {
        let mut l = RateLimiter::min_size(5);
        assert!(!l.can_sample(1));
        l.record_insert(5);
        assert!(l.can_sample(1_000_000) && l.can_insert(1_000_000));
        l.record_sample(1_000_000_000);
        assert!(l.can_sample(1) && l.can_insert(1));
    }

    #[test]
    fn alternation_keeps_ratio() {
        // spi 4, min 2, buffer 4: after warm-up the learner can take at most ~4 per insert.
        let mut l = RateLimiter::sample_to_insert_ratio(4.0, 2, 4.0);
        let (mut ins, mut smp) = (0u64, 0u64);
        for _ in 0..1000 {
            if l.can_insert(1) {
                l.record_insert(1);
                ins += 1;
            }
            while l.can_sample(1) {
                l.record_sample(1);
                smp += 1;
            }
        }
        let ratio = smp as f64 / ins as f64;
        assert!((ratio - 4.0).abs() < 0.1, "ratio {ratio}");
    }
}
