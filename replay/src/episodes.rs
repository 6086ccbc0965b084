//! Episode statistics from the transition stream: the replay service sees every transition,
//! so it sums returns per actor episode and keeps the last 100 finished episodes (SB3's
//! `ep_info_buffer`) for `rollout/ep_rew_mean`, `ep_len_mean`, `success_rate` and stage rates;
//! and the run's curriculum success rate, in which no actor weighs more than any other.

use std::collections::{BTreeMap, HashMap, VecDeque};

use proto::v1 as pb;
use types::curriculum::SuccessRate;
use types::obs::Stages;
use types::wire::TransitionHeader;

/// Finished episodes averaged over (SB3's `stats_window_size`).
pub const WINDOW: usize = 100;
/// An actor's own success rate counts in the run's while it finished one of the run's last
/// this many episodes (an actor that stopped does not hold the curriculum back).
pub const ACTIVE_EPISODES: u64 = 200;

/// Unfinished episodes kept per actor.
pub const OPEN_PER_ACTOR: usize = 4;

/// One actor's curriculum success rate and the run's episode count at its last episode.
#[derive(Clone, Copy, Debug, Default)]
struct ActorRate {
    rate: SuccessRate,
    last_episode: u64,
}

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
    /// The run's curriculum success rate: the mean of the active actors' own rates (each
    /// averaged plainly over its first `warmup` episodes, then with weight `alpha`), so one
    /// actor, misbehaving or sending one-step episodes by the thousand, moves it by at most
    /// 1/N of its range; `episodes` counts every actor's.
    pub success_rate: SuccessRate,
    actors: BTreeMap<u32, ActorRate>,
    /// Where a new actor's rate starts after a restart from a checkpoint (which keeps the
    /// run's rate only): the restored rate, already past the plain-mean warm-up.
    prior: Option<SuccessRate>,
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
        if !self.open.contains_key(&key) {
            self.bound_open(h.actor_id);
        }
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
        self.record_success(h.actor_id, h.stages.contains(Stages::LIFT));
        self.total += 1;
        true
    }

    fn record_success(&mut self, actor_id: u32, success: bool) {
        let episodes = self.success_rate.episodes + 1;
        let start = self.prior.map(|p| ActorRate {
            rate: SuccessRate {
                episodes: self.warmup as u64,
                value: p.value,
            },
            last_episode: 0,
        });
        let actor = self
            .actors
            .entry(actor_id)
            .or_insert_with(|| start.unwrap_or_default());
        actor.rate.record(success, self.warmup, self.alpha);
        actor.last_episode = episodes;
        let active: Vec<f32> = self
            .actors
            .values()
            .filter(|a| a.last_episode + ACTIVE_EPISODES > episodes)
            .map(|a| a.rate.value)
            .collect();
        self.success_rate = SuccessRate {
            episodes,
            value: active.iter().sum::<f32>() / active.len() as f32,
        };
    }

    /// Restores the run's success rate from a checkpoint: actors' rates start from it.
    pub fn restore_success_rate(&mut self, rate: SuccessRate) {
        self.success_rate = rate;
        self.prior = Some(rate);
        self.actors.clear();
    }

    /// Makes room for one more open episode of `actor_id`: an actor runs one episode at a
    /// time, so beyond [`OPEN_PER_ACTOR`] (resends of older ones) its oldest is forgotten, and
    /// transitions of ever new episode ids cannot grow this without bound.
    fn bound_open(&mut self, actor_id: u32) {
        let mut own: Vec<u64> = (self.open.keys())
            .filter(|(a, _)| *a == actor_id)
            .map(|(_, e)| *e)
            .collect();
        if own.len() >= OPEN_PER_ACTOR {
            own.sort_unstable();
            for e in &own[..=own.len() - OPEN_PER_ACTOR] {
                self.open.remove(&(actor_id, *e));
            }
        }
    }

    /// Forgets everything of `actor_id` (the service no longer keeps its state).
    pub fn forget(&mut self, actor_id: u32) {
        self.open.retain(|&(a, _), _| a != actor_id);
        self.actors.remove(&actor_id);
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

    /// Transitions of ever new episode ids (never finished) keep at most `OPEN_PER_ACTOR` open
    /// episodes of that actor; the newest are kept and still sum their returns.
    #[test]
    fn unfinished_episodes_are_bounded_per_actor() {
        let mut e = Episodes::new(100, 0.01);
        e.record(&h(1, 0, 0, 1.0, false, 0));
        for episode in 1..10_000 {
            e.record(&h(0, episode, 3, 1.0, false, 0));
        }
        assert_eq!(e.open.len(), OPEN_PER_ACTOR + 1);
        assert!(e.record(&h(0, 9_999, 4, 2.0, true, 0)));
        assert!(e.record(&h(1, 0, 1, 1.0, true, 0)));
        let s = e.summary();
        assert_eq!(s.ep_rew_mean, (3.0 + 2.0) / 2.0);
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

    /// The run's curriculum success rate is the mean of every active actor's own rate.
    #[test]
    fn run_success_rate_over_all_actors() {
        let mut e = Episodes::new(2, 0.5);
        e.record(&h(0, 1, 0, 0.0, true, Stages::LIFT | Stages::GRASP));
        e.record(&h(1, 1, 0, 0.0, true, 0));
        assert_eq!(e.success_rate.value, 0.5);
        e.record(&h(1, 2, 0, 0.0, false, Stages::LIFT));
        e.record(&h(2, 1, 0, 0.0, true, Stages::LIFT));
        // Actors 0 and 2: 1.0 each; actor 1: 0.0 (its second episode is still open).
        assert_eq!(e.success_rate.episodes, 3);
        assert!((e.success_rate.value - 2.0 / 3.0).abs() < 1e-6);
        // Actor 1's next episode, a success, moves its own plain mean to 0.5.
        e.record(&h(1, 2, 1, 0.0, true, Stages::LIFT));
        assert!((e.success_rate.value - 2.5 / 3.0).abs() < 1e-6);
    }

    /// One actor flooding one-step successful episodes moves the run's rate by at most 1/N:
    /// 3 actors succeed in a quarter of their episodes, a fourth sends 5,000 fake successes.
    /// (By arrival order, as before, the rate would be 0.99.)
    #[test]
    fn one_flooding_actor_moves_the_run_rate_by_at_most_its_share() {
        let mut e = Episodes::new(100, 0.01);
        for ep in 0..400u64 {
            for actor in 0..3 {
                let stages = if ep % 4 == 0 { Stages::LIFT } else { 0 };
                e.record(&h(actor, ep, 99, -1.0, true, stages));
            }
            for k in 0..12 {
                e.record(&h(3, ep * 12 + k, 0, 600.0, true, Stages::LIFT));
            }
        }
        let honest = 0.25;
        let bound = honest + (1.0 - honest) / 4.0;
        assert!(
            e.success_rate.value <= bound + 1e-3,
            "{}",
            e.success_rate.value
        );
        assert!(e.success_rate.value >= honest, "{}", e.success_rate.value);
        // Once it stops, after ACTIVE_EPISODES more episodes of the others, it no longer counts.
        for ep in 400..(400 + ACTIVE_EPISODES) {
            for actor in 0..3 {
                let stages = if ep % 4 == 0 { Stages::LIFT } else { 0 };
                e.record(&h(actor, ep, 99, -1.0, true, stages));
            }
        }
        assert!(
            (e.success_rate.value - honest).abs() < 0.05,
            "{}",
            e.success_rate.value
        );
    }

    /// After a restart the restored rate holds until actors report, and each actor's own rate
    /// starts from it (past the warm-up), not from zero.
    #[test]
    fn a_restored_rate_is_every_actors_starting_point() {
        let mut e = Episodes::new(100, 0.1);
        e.restore_success_rate(SuccessRate {
            episodes: 5_000,
            value: 0.6,
        });
        assert_eq!(e.success_rate.value, 0.6);
        e.record(&h(0, 1, 0, 0.0, true, 0));
        assert!((e.success_rate.value - 0.54).abs() < 1e-6);
        assert_eq!(e.success_rate.episodes, 5_001);
    }
}
