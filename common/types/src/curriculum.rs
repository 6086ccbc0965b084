//! The part of the curriculum's state that outlives an episode and is shared by the whole run:
//! the success rate that drives the dynamic lift height (thesis §4.3.6). The replay service
//! keeps it from every actor's episodes; the actors receive it with the weights.

use proto::v1 as pb;

/// Success rate driving the dynamic lift height: a plain mean for the first `warmup` episodes,
/// then an exponential moving average with `alpha` (the reference's 100 and 0.01).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SuccessRate {
    pub episodes: u64,
    pub value: f32,
}

impl SuccessRate {
    pub fn record(&mut self, success: bool, warmup: u32, alpha: f32) {
        let x = if success { 1.0 } else { 0.0 };
        self.episodes += 1;
        if self.episodes <= warmup as u64 {
            self.value += (x - self.value) / self.episodes as f32;
        } else {
            self.value += alpha * (x - self.value);
        }
    }

    pub fn to_proto(self) -> pb::CurriculumState {
        pb::CurriculumState {
            episodes: self.episodes,
            success_rate: self.value,
        }
    }

    /// The state carried by `s`; out-of-range rates are clamped into [0, 1].
    pub fn from_proto(s: &pb::CurriculumState) -> Self {
        let value = if s.success_rate.is_finite() {
            s.success_rate.clamp(0.0, 1.0)
        } else {
            0.0
        };
        Self {
            episodes: s.episodes,
            value,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_mean_then_moving_average() {
        let mut r = SuccessRate::default();
        for s in [true, false, false, true] {
            r.record(s, 4, 0.5);
        }
        assert_eq!((r.episodes, r.value), (4, 0.5));
        r.record(true, 4, 0.5);
        assert_eq!(r.value, 0.75);
        let back = SuccessRate::from_proto(&r.to_proto());
        assert_eq!(back, r);
        let bad = pb::CurriculumState {
            episodes: 1,
            success_rate: f32::NAN,
        };
        assert_eq!(SuccessRate::from_proto(&bad).value, 0.0);
    }
}
