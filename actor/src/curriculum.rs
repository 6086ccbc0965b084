//! The thesis curriculum (section 4.3.6) with the reference's stage definitions: stages
//! Reach, Touch, Grasp, Lift paid r0 * rb^(s-1) once each, in order; a persistent per-step
//! reward on a schedule of the (externally counted) training steps; a dynamic or a fixed,
//! incrementally paid lift height; optional single-object focus; success and arm-stuck ends;
//! an optional dense reach reward (off in the thesis). In evaluation it judges episodes under
//! an [`EvalProtocol`].

pub use types::config::env::EvalProtocol;
use types::config::env::{CurriculumConfig, LiftMode, PersistentSchedule, StageName};
pub use types::curriculum::SuccessRate;
use types::obs::Stages;

/// What the curriculum needs to know about one object after a step.
#[derive(Clone, Copy, Debug, Default)]
pub struct ObjectState {
    /// Distance from the TCP to the object's origin (m).
    pub tcp_distance: f32,
    /// A finger touches it.
    pub touched: bool,
    /// Gripper commanded closed, >= 2 gripper links touch it with normals > pi/8 apart.
    pub grasped: bool,
    /// Height above its resting height (m).
    pub lift: f32,
}

/// The outcome of one step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepOutcome {
    pub reward: f32,
    pub stages: Stages,
    /// The object of the latest stage reached.
    pub object: Option<u8>,
    pub success: bool,
    pub arm_stuck: bool,
}

const STAGE_BITS: [u8; 4] = [Stages::REACH, Stages::TOUCH, Stages::GRASP, Stages::LIFT];

fn stage_index(s: StageName) -> usize {
    match s {
        StageName::Reach => 0,
        StageName::Touch => 1,
        StageName::Grasp => 2,
        StageName::Lift => 3,
    }
}

#[derive(Clone, Debug)]
pub struct Curriculum {
    cfg: CurriculumConfig,
    training_step: u64,
    evaluation: Option<EvalProtocol>,
    pub success_rate: SuccessRate,
    /// The success rate is the run's (all actors', kept by the replay service): this
    /// curriculum's own episodes no longer update it.
    run_wide: bool,
    // Episode state.
    stages: Stages,
    object: Option<u8>,
    /// Lift increments (tenths of the height) already paid, incremental mode.
    lift_tenths_paid: u32,
    /// Joint motion norms of the recent steps.
    recent_motion: Vec<f32>,
    /// TCP distance to the nearest object after the previous step (dense reach reward).
    nearest: Option<f32>,
}

/// Distances beyond this (m) count as this in the dense reach reward: a rock knocked far
/// away costs a bounded amount.
const DENSE_REACH_RANGE: f32 = 1.0;

fn nearest_distance(objects: &[ObjectState]) -> Option<f32> {
    objects
        .iter()
        .map(|o| o.tcp_distance.min(DENSE_REACH_RANGE))
        .min_by(f32::total_cmp)
}

impl Curriculum {
    pub fn new(cfg: CurriculumConfig) -> Self {
        Self {
            cfg,
            training_step: 0,
            evaluation: None,
            success_rate: SuccessRate::default(),
            run_wide: false,
            stages: Stages::default(),
            object: None,
            lift_tenths_paid: 0,
            recent_motion: Vec::new(),
            nearest: None,
        }
    }

    pub fn set_training_step(&mut self, step: u64) {
        self.training_step = step;
    }

    /// Adopts the run's success rate (every actor's episodes, thesis §4.3.6's one
    /// environment); from now on only such updates change it.
    pub fn set_run_success_rate(&mut self, rate: SuccessRate) {
        (self.success_rate, self.run_wide) = (rate, true);
    }

    /// Evaluation under `protocol` (none: training): the persistent reward keeps its initial
    /// value, episodes leave the success rate alone; `Final` also requires the full lift height,
    /// drops the single-object focus and ends arm-stuck episodes by the thesis' rule whatever
    /// training relaxed, while `Periodic` keeps the curriculum's current lift height (from
    /// `success_rate`), focus and arm-stuck rule.
    pub fn set_evaluation(&mut self, protocol: Option<EvalProtocol>) {
        self.evaluation = protocol;
    }

    /// Starts an episode; `objects` as they are at its start.
    pub fn reset(&mut self, objects: &[ObjectState]) {
        self.stages = Stages::default();
        self.object = None;
        self.lift_tenths_paid = 0;
        self.recent_motion.clear();
        self.nearest = nearest_distance(objects);
    }

    pub fn stages(&self) -> Stages {
        self.stages
    }

    /// Reward of stage `s` (0-based): r0 * rb^s.
    pub fn stage_reward(&self, s: usize) -> f32 {
        self.cfg.stage_reward_base * self.cfg.stage_reward_multiplier.powi(s as i32)
    }

    /// The persistent per-step reward at the current training step.
    pub fn persistent_reward(&self) -> f32 {
        let base = self.cfg.persistent_reward;
        if self.evaluation.is_some() {
            return base;
        }
        let interval = self.cfg.persistent_interval;
        let t = self.training_step as f64 / interval as f64;
        let k = (self.training_step / interval) as f64;
        let factor = match self.cfg.persistent_schedule {
            PersistentSchedule::Constant => 1.0,
            PersistentSchedule::Linear => 1.0 + k,
            PersistentSchedule::Exponential => 2f64.powf(k),
            PersistentSchedule::LinearRamp => 1.0 + t,
            PersistentSchedule::ExponentialRamp => 2f64.powf(t),
        };
        (base as f64 * factor) as f32
    }

    /// The lift height required for success now.
    pub fn required_lift_height(&self) -> f32 {
        let c = &self.cfg;
        if self.evaluation == Some(EvalProtocol::Final) {
            return c.lift_height_max;
        }
        match c.lift_mode {
            LiftMode::Incremental => c.lift_height_max,
            LiftMode::Dynamic => {
                let f = (self.success_rate.value / c.lift_success_rate_full).min(1.0);
                c.lift_height_min + (c.lift_height_max - c.lift_height_min) * f
            }
        }
    }

    /// Call once when an episode ends (success or not).
    pub fn end_episode(&mut self, success: bool) {
        if self.evaluation.is_none() && !self.run_wide {
            self.success_rate.record(
                success,
                self.cfg.success_rate_warmup,
                self.cfg.success_rate_ema,
            );
        }
    }

    /// Steps and joint-motion threshold of the arm-stuck failure: the thesis' (20 steps under
    /// pi/32 rad, the defaults) in a final evaluation, else the configured ones.
    pub fn arm_stuck_rule(&self) -> (usize, f32) {
        let cfg = if self.evaluation == Some(EvalProtocol::Final) {
            &CurriculumConfig::default()
        } else {
            &self.cfg
        };
        (cfg.arm_stuck_steps as usize, cfg.arm_stuck_threshold)
    }

    fn focus_object(&self, next_stage: usize) -> Option<u8> {
        if self.evaluation == Some(EvalProtocol::Final) {
            return None;
        }
        let after = stage_index(self.cfg.single_object_after?);
        if next_stage > after {
            self.object
        } else {
            None
        }
    }

    /// Judges one step: `objects` as they are now, `joint_motion` = norm of the joint change
    /// during the step.
    pub fn step(&mut self, objects: &[ObjectState], joint_motion: f32) -> StepOutcome {
        let mut reward = 0.0;
        let height = self.required_lift_height();
        let nearest = nearest_distance(objects);
        if let (Some(before), Some(now)) = (self.nearest, nearest) {
            if !self.stages.contains(Stages::REACH) {
                reward += self.cfg.reach_dense_reward * (before - now);
            }
        }
        self.nearest = nearest;
        loop {
            let next = self.stages.count();
            if next >= 4 {
                break;
            }
            let focus = self.focus_object(next);
            let holds = |o: &ObjectState| match next {
                0 => o.tcp_distance < self.cfg.reach_distance,
                1 => o.touched,
                2 => o.grasped,
                _ => o.grasped && o.lift >= height,
            };
            let candidate = objects
                .iter()
                .enumerate()
                .filter(|(i, _)| focus.is_none_or(|f| f as usize == *i))
                .find(|(_, o)| holds(o))
                .map(|(i, _)| i as u8);
            // Incremental lift: pay the tenths from 40% on while the grasped object rises.
            if next == 3 && self.cfg.lift_mode == LiftMode::Incremental {
                let best = objects
                    .iter()
                    .enumerate()
                    .filter(|(i, o)| o.grasped && focus.is_none_or(|f| f as usize == *i))
                    .map(|(_, o)| o.lift)
                    .fold(f32::NEG_INFINITY, f32::max);
                let tenths = ((best / height * 10.0 + 1e-4).floor().clamp(0.0, 10.0)) as u32;
                if tenths >= 4 && tenths > self.lift_tenths_paid {
                    let from = self.lift_tenths_paid.max(3);
                    // 40% at the first threshold, 10% per tenth after it (never above 100%).
                    reward += self.stage_reward(3) * (tenths - from) as f32 / 10.0
                        + if self.lift_tenths_paid < 4 {
                            self.stage_reward(3) * 0.3
                        } else {
                            0.0
                        };
                    self.lift_tenths_paid = tenths;
                }
                if let Some(i) = candidate {
                    self.stages.0 |= STAGE_BITS[3];
                    self.object = Some(i);
                }
                break;
            }
            let Some(i) = candidate else { break };
            reward += self.stage_reward(next);
            self.stages.0 |= STAGE_BITS[next];
            self.object = Some(i);
        }
        let success = self.stages.contains(Stages::LIFT);
        if !success {
            reward += self.persistent_reward();
        }
        // Arm stuck: too little motion in each of the last N steps.
        self.recent_motion.push(joint_motion);
        let (n, threshold) = self.arm_stuck_rule();
        if self.recent_motion.len() > n {
            self.recent_motion.drain(..self.recent_motion.len() - n);
        }
        let arm_stuck = !success
            && self.recent_motion.len() == n
            && self.recent_motion.iter().all(|&m| m < threshold);
        if arm_stuck {
            reward += self.cfg.arm_stuck_reward;
        }
        StepOutcome {
            reward,
            stages: self.stages,
            object: self.object,
            success,
            arm_stuck,
        }
    }
}

#[cfg(test)]
mod tests;
