//! Episode statistics from the transition stream: the replay service sees every transition,
//! so it sums returns per actor episode and keeps the last 100 finished episodes (SB3's
//! `ep_info_buffer`) for `rollout/ep_rew_mean`, `ep_len_mean`, `success_rate` and stage rates.

use std::collections::{HashMap, VecDeque};

use proto::v1 as pb;
use types::curriculum::SuccessRate;
use types::obs::Stages;
use types::wire::TransitionHeader;

/// Finished episodes averaged over (SB3's `stats_window_size`).
pub const WINDOW: usize = 100;

#[derive(Clone, Copy, Debug, PartialEq)]
struct Finished {
    ret: f64,
    len: u32,
    stages: Stages,
}

#[derive(Default)]
pub struct Episodes {
    /// Episodes in progress: (actor, episode) -> (return so far, steps).
    open: HashMap<(u32, u64), (f64, u32)>,
    recent: VecDeque<Finished>,
    pub total: u64,
    /// The run's curriculum success rate over every actor's episodes, in arrival order.
    pub success_rate: SuccessRate,
    /// Its plain-mean episodes and moving-average weight.
    warmup: u32,
    alpha: f32,
}

impl Episodes {
    pub fn new(success_rate_warmup: u32, success_rate_ema: f32) -> Self {
        Self {
            warmup: success_rate_warmup,
            alpha: success_rate_ema,
            ..Self::default()
        }
    }

    /// Adds a stored transition; returns true when it finished an episode.
    pub fn record(&mut self, h: &TransitionHeader) -> bool {
        let key = (h.actor_id, h.episode_id);
        let entry = self.open.entry(key).or_insert((0.0, 0));
        entry.0 += h.reward as f64;
        entry.1 += 1;
        if !(h.terminated || h.truncated) {
            return false;
        }
        let (ret, len) = self.open.remove(&key).unwrap_or_default();
        // An episode whose start was lost (actor restart) still counts with its own length.
        self.recent.push_back(Finished {
            ret,
            len: len.max(h.step + 1),
            stages: h.stages,
        });
        if self.recent.len() > WINDOW {
            self.recent.pop_front();
        }
        self.success_rate
            .record(h.stages.contains(Stages::LIFT), self.warmup, self.alpha);
        self.total += 1;
        true
    }

    /// Forgets the episodes an actor left unfinished (it crashed or restarted).
    pub fn drop_open(&mut self, actor_id: u32, except_episode: u64) {
        self.open
            .retain(|&(a, e), _| a != actor_id || e == except_episode);
    }

    pub fn summary(&self) -> pb::EpisodeStats {
        let n = self.recent.len().max(1) as f64;
        let rate = |bit: u8| {
            self.recent
                .iter()
                .filter(|e| e.stages.contains(bit))
                .count() as f64
                / n
        };
        pb::EpisodeStats {
            episodes: self.total,
            window: self.recent.len() as u32,
            ep_rew_mean: self.recent.iter().map(|e| e.ret).sum::<f64>() / n,
            ep_len_mean: self.recent.iter().map(|e| e.len as f64).sum::<f64>() / n,
            success_rate: rate(Stages::LIFT),
            stage_rates: Some(pb::StageRates {
                reach: rate(Stages::REACH),
                touch: rate(Stages::TOUCH),
                grasp: rate(Stages::GRASP),
                lift: rate(Stages::LIFT),
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn h(
        actor: u32,
        episode: u64,
        step: u32,
        reward: f32,
        done: bool,
        stages: u8,
    ) -> TransitionHeader {
        TransitionHeader {
            actor_id: actor,
            episode_id: episode,
            step,
            policy_version: 0,
            action: [0.0; 5],
            reward,
            terminated: false,
            truncated: done,
            stages: Stages(stages),
        }
    }

    #[test]
    fn returns_lengths_and_rates_over_interleaved_actors() {
        let mut e = Episodes::new(100, 0.01);
        assert!(!e.record(&h(0, 1, 0, 1.0, false, 0)));
        assert!(!e.record(&h(1, 7, 0, -0.1, false, 0)));
        assert!(e.record(&h(0, 1, 1, 8.0, true, 0b0011)));
        assert!(e.record(&h(1, 7, 1, -0.1, true, 0)));
        let s = e.summary();
        assert_eq!(s.episodes, 2);
        assert!((s.ep_rew_mean - (9.0 - 0.2) / 2.0).abs() < 1e-6);
        assert_eq!(s.ep_len_mean, 2.0);
        let r = s.stage_rates.unwrap();
        assert_eq!((r.reach, r.touch, r.grasp), (0.5, 0.5, 0.0));
        assert_eq!(s.success_rate, 0.0);
    }

    #[test]
    fn window_keeps_the_last_hundred() {
        let mut e = Episodes::new(100, 0.01);
        for i in 0..150 {
            e.record(&h(
                0,
                i,
                0,
                if i < 50 { 100.0 } else { 1.0 },
                true,
                Stages::LIFT,
            ));
        }
        let s = e.summary();
        assert_eq!((s.episodes, s.window), (150, 100));
        assert_eq!(s.ep_rew_mean, 1.0);
        assert_eq!(s.success_rate, 1.0);
    }

    /// The run's curriculum success rate follows every actor's finished episodes in order.
    #[test]
    fn run_success_rate_over_all_actors() {
        let mut e = Episodes::new(2, 0.5);
        e.record(&h(0, 1, 0, 0.0, true, Stages::LIFT | Stages::GRASP));
        e.record(&h(1, 1, 0, 0.0, true, 0));
        assert_eq!(e.success_rate.value, 0.5);
        e.record(&h(1, 2, 0, 0.0, false, Stages::LIFT));
        e.record(&h(2, 1, 0, 0.0, true, Stages::LIFT));
        assert_eq!((e.success_rate.episodes, e.success_rate.value), (3, 0.75));
    }
}
