//! A rate limiter with DeepMind Reverb's semantics (`SampleToInsertRatio` / `MinSize`).
//!
//! With `diff = credit - samples` (samples count sampled items) and `credit = inserts *
//! samples_per_insert + episodes * samples_per_episode`:
//! - an insert of `n` may proceed while the size after it is `<= min_size_to_sample`, or
//!   when the diff after it (with the credit of the episodes it ends) is `<= max_diff`;
//! - a sample of `n` may proceed once `inserts - deletes >= min_size_to_sample` and
//!   `diff - n >= min_diff`;
//! - `min_diff = offset - error_buffer`, `max_diff = offset + error_buffer`, where `offset`
//!   is the credit earned by the time sampling opens (Reverb: `spi * min_size`).
//!
//! Per episode (`samples_per_episode > 0`, SB3's `train_freq = (1, "episode")` with
//! `gradient_steps`): a transition earns nothing and each episode that ends once sampling is
//! open earns `batch_size * gradient_steps` samples, whatever its length, as SB3 runs that
//! many gradient steps after every episode; episodes of the warm-up earn nothing (SB3 trains
//! only after `learning_starts`), so `offset = 0`. Per insert (Reverb's own ratio): every
//! transition earns `samples_per_insert`.

use proto::v1 as pb;

#[derive(Clone, Debug, PartialEq)]
pub struct RateLimiter {
    samples_per_insert: f64,
    samples_per_episode: f64,
    min_size_to_sample: u64,
    min_diff: f64,
    max_diff: f64,
    inserts: u64,
    deletes: u64,
    samples: u64,
    /// Episodes that ended while sampling was open (each earns `samples_per_episode`).
    episodes: u64,
}

impl RateLimiter {
    /// Reverb's `SampleToInsertRatio(samples_per_insert, min_size_to_sample, error_buffer)`.
    pub fn sample_to_insert_ratio(
        samples_per_insert: f64,
        min_size_to_sample: u64,
        error_buffer: f64,
    ) -> Self {
        let offset = samples_per_insert * min_size_to_sample as f64;
        Self {
            samples_per_insert,
            samples_per_episode: 0.0,
            min_size_to_sample,
            min_diff: offset - error_buffer,
            max_diff: offset + error_buffer,
            inserts: 0,
            deletes: 0,
            samples: 0,
            episodes: 0,
        }
    }

    /// `samples_per_episode` samples for every episode that ends once the table holds
    /// `min_size_to_sample` items (see the module's doc).
    pub fn sample_to_episode_ratio(
        samples_per_episode: f64,
        min_size_to_sample: u64,
        error_buffer: f64,
    ) -> Self {
        Self {
            samples_per_insert: 0.0,
            samples_per_episode,
            min_diff: -error_buffer,
            max_diff: error_buffer,
            ..Self::sample_to_insert_ratio(0.0, min_size_to_sample, 0.0)
        }
    }

    /// Reverb's `MinSize(min_size_to_sample)`: no ratio, sampling starts at the size.
    pub fn min_size(min_size_to_sample: u64) -> Self {
        Self {
            samples_per_insert: 1.0,
            min_diff: f64::NEG_INFINITY,
            max_diff: f64::INFINITY,
            ..Self::sample_to_insert_ratio(1.0, min_size_to_sample, 0.0)
        }
    }

    /// From the config: `samples_per_episode > 0` selects the episode ratio, else
    /// `samples_per_insert > 0` the insert ratio, else `MinSize`.
    pub fn from_config(c: &types::config::replay::ReplayConfig) -> Self {
        if c.samples_per_episode > 0.0 {
            Self::sample_to_episode_ratio(
                c.samples_per_episode,
                c.min_size_to_sample,
                c.error_buffer,
            )
        } else if c.samples_per_insert > 0.0 {
            Self::sample_to_insert_ratio(c.samples_per_insert, c.min_size_to_sample, c.error_buffer)
        } else {
            Self::min_size(c.min_size_to_sample)
        }
    }

    pub fn size(&self) -> u64 {
        self.inserts - self.deletes
    }

    fn diff(&self, inserts: u64, episodes: u64) -> f64 {
        inserts as f64 * self.samples_per_insert + episodes as f64 * self.samples_per_episode
            - self.samples as f64
    }

    /// Whether `n` items, ending `episode_ends` episodes, may be inserted now.
    pub fn can_insert(&self, n: u64, episode_ends: u64) -> bool {
        let size_after = self.inserts + n - self.deletes;
        if size_after <= self.min_size_to_sample {
            return true;
        }
        let credited = if self.size() >= self.min_size_to_sample {
            episode_ends
        } else {
            0
        };
        self.diff(self.inserts + n, self.episodes + credited) <= self.max_diff
    }

    pub fn can_sample(&self, n: u64) -> bool {
        if self.size() < self.min_size_to_sample {
            return false;
        }
        self.diff(self.inserts, self.episodes) - n as f64 >= self.min_diff
    }

    /// `n` items stored, ending `episode_ends` episodes (credited once sampling is open).
    pub fn record_insert(&mut self, n: u64, episode_ends: u64) {
        if self.size() >= self.min_size_to_sample {
            self.episodes += episode_ends;
        }
        self.inserts += n;
    }
    pub fn record_delete(&mut self, n: u64) {
        self.deletes += n;
    }
    pub fn record_sample(&mut self, n: u64) {
        self.samples += n;
    }

    /// Counters restored from a checkpoint.
    pub fn restore(&mut self, inserts: u64, deletes: u64, samples: u64, episodes: u64) {
        (self.inserts, self.deletes, self.samples, self.episodes) =
            (inserts, deletes, samples, episodes);
    }

    /// The state for stats; `batch` is the sample size used for `can_sample`.
    pub fn state(
        &self,
        batch: u64,
        blocked_inserts: u32,
        blocked_samples: u32,
    ) -> pb::RateLimiterState {
        pb::RateLimiterState {
            inserts: self.inserts,
            deletes: self.deletes,
            samples: self.samples,
            min_size_to_sample: self.min_size_to_sample,
            samples_per_insert: self.samples_per_insert,
            min_diff: self.min_diff,
            max_diff: self.max_diff,
            can_insert: self.can_insert(1, 0),
            can_sample: self.can_sample(batch),
            blocked_inserts,
            blocked_samples,
            samples_per_episode: self.samples_per_episode,
            episodes: self.episodes,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// (spi, min_size, error_buffer, inserts, deletes, samples, n, can_insert(n), can_sample(n)),
    /// following Reverb's rate_limiter_test cases.
    #[test]
    #[allow(clippy::type_complexity)]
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
            l.restore(ins, del, smp, 0);
            assert_eq!(
                (l.can_insert(n, 0), l.can_sample(n)),
                (ci, cs),
                "case {i}: {l:?} n={n}"
            );
        }
    }

    #[test]
    fn min_size_never_blocks_inserts() {
        let mut l = RateLimiter::min_size(5);
        assert!(!l.can_sample(1));
        l.record_insert(5, 0);
        assert!(l.can_sample(1_000_000) && l.can_insert(1_000_000, 0));
        l.record_sample(1_000_000_000);
        assert!(l.can_sample(1) && l.can_insert(1, 0));
    }

    #[test]
    fn alternation_keeps_ratio() {
        // spi 4, min 2, buffer 4: after warm-up the learner can take at most ~4 per insert.
        let mut l = RateLimiter::sample_to_insert_ratio(4.0, 2, 4.0);
        let (mut ins, mut smp) = (0u64, 0u64);
        for _ in 0..1000 {
            if l.can_insert(1, 0) {
                l.record_insert(1, 0);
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

    /// Actors inserting episodes of `lengths` (cycled) while a learner samples all it may, in
    /// batches of 64: the gradient steps per episode, counted after 100 warm-up episodes.
    fn gradient_steps_per_episode(mut l: RateLimiter, lengths: &[u64]) -> f64 {
        let (mut episodes, mut batches) = (0u64, 0u64);
        for e in 0..500 {
            if e == 100 {
                (episodes, batches) = (0, 0);
            }
            let len = lengths[e % lengths.len()];
            for step in 0..len {
                let ends = (step + 1 == len) as u64;
                while !l.can_insert(1, ends) {
                    assert!(l.can_sample(64), "deadlock: {l:?}");
                    l.record_sample(64);
                    batches += 1;
                }
                l.record_insert(1, ends);
            }
            episodes += 1;
            while l.can_sample(64) {
                l.record_sample(64);
                batches += 1;
            }
        }
        batches as f64 / episodes as f64
    }

    /// SB3's `train_freq = (1, "episode")`, `gradient_steps = 100`: 100 gradient steps per
    /// episode, short or long; the per-insert ratio gives short episodes fewer.
    #[test]
    fn episode_ratio_gives_every_episode_its_gradient_steps() {
        for lengths in [&[100u64][..], &[20], &[7, 100, 35]] {
            let per_episode = RateLimiter::sample_to_episode_ratio(6400.0, 1000, 6400.0);
            let g = gradient_steps_per_episode(per_episode, lengths);
            assert!((g - 100.0).abs() < 1.0, "{lengths:?}: {g} per episode");
        }
        let per_insert = RateLimiter::sample_to_insert_ratio(64.0, 1000, 6400.0);
        let g = gradient_steps_per_episode(per_insert, &[20]);
        assert!((g - 20.0).abs() < 1.0, "per insert, 20-step episodes: {g}");
    }

    /// Episodes of the warm-up earn nothing; sampling opens with one round of credit.
    #[test]
    fn episode_ratio_warm_up_and_restore() {
        let mut l = RateLimiter::sample_to_episode_ratio(6400.0, 100, 6400.0);
        for _ in 0..10 {
            l.record_insert(10, 1);
        }
        assert!(l.can_sample(6400) && !l.can_sample(6401));
        l.record_sample(6400);
        assert!(!l.can_sample(1));
        assert!(l.can_insert(1, 1) && l.can_insert(1, 0));
        l.record_insert(1, 1);
        assert!(l.can_sample(6400));
        let mut r = RateLimiter::sample_to_episode_ratio(6400.0, 100, 6400.0);
        let st = l.state(64, 0, 0);
        r.restore(st.inserts, st.deletes, st.samples, st.episodes);
        assert_eq!(r, l);
    }
}
