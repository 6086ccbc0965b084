//! Evaluation over fixed seeds: success, reward and per-stage rates with 95% confidence
//! intervals (Wilson score for rates, normal approximation for the mean reward), and with
//! `observation = "estimated_state"` the perception's errors against the true object state
//! per stage of the episode, distance to the rock and rock count.

use serde::Serialize;
use types::config::vision::ObservationKind;
use types::obs::{Stages, ACTION_DIM, OBJECT_STATE_DIM, PROPRIO_DIM};
use types::stats::percentile;

use crate::curriculum::EvalProtocol;
use crate::env::{clip_action, GraspEnv};

/// An estimate with its 95% confidence interval.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Estimate {
    pub value: f64,
    pub ci95: [f64; 2],
}

/// Wilson score interval of `k` successes in `n` trials.
pub fn wilson(k: u32, n: u32) -> Estimate {
    if n == 0 {
        return Estimate::default();
    }
    Estimate {
        value: k as f64 / n as f64,
        ci95: types::stats::wilson_ci95(k.into(), n.into()),
    }
}

/// Mean with a normal-approximation interval (sample standard deviation).
pub fn mean_ci(xs: &[f64]) -> Estimate {
    let n = xs.len() as f64;
    if xs.is_empty() {
        return Estimate::default();
    }
    let mean = xs.iter().sum::<f64>() / n;
    let var = if xs.len() > 1 {
        xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    let half = 1.959_964 * (var / n).sqrt();
    Estimate {
        value: mean,
        ci95: [mean - half, mean + half],
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct StageEstimates {
    pub reach: Estimate,
    pub touch: Estimate,
    pub grasp: Estimate,
    pub lift: Estimate,
}

/// Results of evaluation episodes.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct EvalReport {
    pub protocol: EvalProtocol,
    /// The lift height success required (m).
    pub lift_height: f32,
    /// The arm-stuck failure applied: joints moving less than `threshold` rad in each of
    /// `steps` steps (the final protocol: the thesis' 20 and pi/32, whatever training used).
    pub arm_stuck: ArmStuckRule,
    /// The task rules that differ from the thesis', `env.FIELD = VALUE (thesis VALUE)`
    /// (`EnvConfig::differences_from_thesis`); empty: judged as the thesis judged.
    pub differs_from_thesis: Vec<String>,
    pub episodes: u32,
    /// First episode seed; episode `i` used `seed + i`.
    pub seed: u64,
    pub success_rate: Estimate,
    pub mean_reward: Estimate,
    pub mean_ep_length: f64,
    pub stage_rates: StageEstimates,
    /// What the policy did, by the stages its episode had reached when it acted.
    pub actions_by_stage: Vec<(String, ActionSummary)>,
    /// The perception's errors (`observation = "estimated_state"` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub perception: Option<PerceptionErrors>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct ArmStuckRule {
    pub steps: usize,
    pub threshold: f32,
}

/// The actions of a set of steps (after clipping to [-1, 1]; component 0 is the gripper,
/// closing below 0, then the TCP translation x, y, z and the yaw turn).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ActionSummary {
    pub steps: u64,
    /// Mean of each component.
    pub mean: [f64; ACTION_DIM],
    /// Standard deviation of each component over the steps (with `--stochastic`, the
    /// sampling's spread as well as the states').
    pub std: [f64; ACTION_DIM],
    /// Share of steps with each component beyond 0.99 in magnitude (at the tanh bound).
    pub saturated: [f64; ACTION_DIM],
    /// Share of steps commanding the gripper closed.
    pub gripper_closed: f64,
}

impl ActionSummary {
    /// The actions of the steps taken after reaching 0 (`none`) .. 4 (`lift`) stages in order.
    fn by_stage(actions: &[(usize, [f32; ACTION_DIM])]) -> Vec<(String, Self)> {
        let names = ["none", "reach", "touch", "grasp", "lift"];
        let mut sums = vec![Self::default(); names.len()];
        for &(stage, a) in actions {
            let s = &mut sums[stage];
            s.steps += 1;
            for (k, &v) in a.iter().enumerate() {
                s.mean[k] += v as f64;
                s.std[k] += (v as f64).powi(2);
                s.saturated[k] += (v.abs() > 0.99) as u8 as f64;
            }
            s.gripper_closed += (a[0] < 0.0) as u8 as f64;
        }
        names
            .iter()
            .zip(sums)
            .filter(|(_, s)| s.steps > 0)
            .map(|(name, mut s)| {
                let n = s.steps as f64;
                s.mean
                    .iter_mut()
                    .chain(&mut s.std)
                    .chain(&mut s.saturated)
                    .for_each(|v| *v /= n);
                for (sd, m) in s.std.iter_mut().zip(s.mean) {
                    *sd = (*sd - m * m).max(0.0).sqrt();
                }
                s.gripper_closed /= n;
                (name.to_string(), s)
            })
            .collect()
    }
}

/// Errors of the perception's estimate (the newest frame's) against the true state of the
/// nearest rock, over the evaluation's frames.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct PerceptionErrors {
    pub all: ErrorSummary,
    /// By the last stage the episode had reached when the frame was taken: `none`, `reach`,
    /// `touch`, `grasp`, `lift`.
    pub by_stage: Vec<(String, ErrorSummary)>,
    /// By the true distance from the TCP to the rock: `< 3 cm`, `3-10 cm`, `>= 10 cm`.
    pub by_distance: Vec<(String, ErrorSummary)>,
    /// By the number of rocks in the episode (the nearest one's identity can switch).
    pub by_rocks: Vec<(String, ErrorSummary)>,
    /// Over the frames of failed episodes only, by the stage reached.
    pub failed_by_stage: Vec<(String, ErrorSummary)>,
}

/// Error figures of a set of frames (m).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ErrorSummary {
    pub frames: usize,
    /// Median, 90th percentile and maximum of the 3D offset error.
    pub offset_median: f64,
    pub offset_p90: f64,
    pub offset_max: f64,
    /// Root mean squared error of the estimated lift.
    pub lift_rmse: f64,
}

impl ErrorSummary {
    fn of(errors: &[(f64, f64)]) -> Self {
        let offsets: Vec<f64> = errors.iter().map(|e| e.0).collect();
        let lift_sq = errors.iter().map(|e| e.1 * e.1).sum::<f64>();
        Self {
            frames: errors.len(),
            offset_median: percentile(&offsets, 50.0),
            offset_p90: percentile(&offsets, 90.0),
            offset_max: offsets.iter().copied().fold(f64::NAN, f64::max),
            lift_rmse: (lift_sq / errors.len().max(1) as f64).sqrt(),
        }
    }
}

/// One frame's errors (3D offset, lift), the stages reached, the distance to the rock and the
/// episode's rock count.
struct FrameError {
    offset: f64,
    lift: f64,
    stage: usize,
    distance: f64,
    rocks: usize,
}

impl FrameError {
    /// The newest frame's estimate against the truth; `None` without an estimate.
    fn of(env: &GraspEnv, stages: Stages) -> Option<Self> {
        if env.config().vision.observation != ObservationKind::EstimatedState {
            return None;
        }
        let v = &env.observation().newest().vector;
        let estimate = v.get(PROPRIO_DIM..PROPRIO_DIM + OBJECT_STATE_DIM)?;
        let truth = env.object_state();
        let norm = |x: [f32; 3]| x.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt();
        Some(Self {
            offset: norm(std::array::from_fn(|k| estimate[k] - truth[k])),
            lift: (estimate[3] - truth[3]) as f64,
            stage: stages.count(),
            distance: norm([truth[0], truth[1], truth[2]]),
            rocks: env.sim().rocks.len(),
        })
    }
}

impl PerceptionErrors {
    const STAGES: [&'static str; 5] = ["none", "reach", "touch", "grasp", "lift"];
    const DISTANCES: [&'static str; 3] = ["< 3 cm", "3-10 cm", ">= 10 cm"];
    const ROCKS: [&'static str; 5] = ["0", "1", "2", "3", "4"];

    /// `frames` with whether their episode failed.
    fn of(frames: &[(FrameError, bool)]) -> Option<Self> {
        if frames.is_empty() {
            return None;
        }
        let group = |keep: &dyn Fn(&FrameError, bool) -> bool| {
            let e: Vec<(f64, f64)> = frames
                .iter()
                .filter(|(f, failed)| keep(f, *failed))
                .map(|(f, _)| (f.offset, f.lift))
                .collect();
            ErrorSummary::of(&e)
        };
        let distance_bin = |d: f64| (d >= 0.03) as usize + (d >= 0.10) as usize;
        let named = |names: &[&str], keep: &dyn Fn(usize, &FrameError, bool) -> bool| {
            names
                .iter()
                .enumerate()
                .map(|(i, n)| (n.to_string(), group(&|f, failed| keep(i, f, failed))))
                .filter(|(_, s)| s.frames > 0)
                .collect()
        };
        Some(Self {
            all: group(&|_, _| true),
            by_stage: named(&Self::STAGES, &|i, f, _| f.stage == i),
            by_distance: named(&Self::DISTANCES, &|i, f, _| distance_bin(f.distance) == i),
            by_rocks: named(&Self::ROCKS, &|i, f, _| f.rocks == i),
            failed_by_stage: named(&Self::STAGES, &|i, f, failed| failed && f.stage == i),
        })
    }
}

/// Runs `episodes` episodes with seeds `seed, seed + 1, ...` in evaluation mode under
/// `protocol` (the initial persistent penalty, the success-rate average untouched; `Final`:
/// full lift height, no single-object focus, the thesis' arm-stuck rule), acting with `policy`.
pub fn evaluate(
    env: &mut GraspEnv,
    protocol: EvalProtocol,
    episodes: u32,
    seed: u64,
    mut policy: impl FnMut(&GraspEnv, bool) -> [f32; ACTION_DIM],
) -> EvalReport {
    env.set_evaluation(Some(protocol));
    // Fixed for the whole evaluation: its episodes leave the success rate alone.
    let lift_height = env.curriculum().required_lift_height();
    let (steps, threshold) = env.curriculum().arm_stuck_rule();
    let differs_from_thesis = env.config().differences_from_thesis(protocol);
    let (mut returns, mut lengths) = (Vec::new(), 0u64);
    let (mut stage_counts, mut successes) = ([0u32; 4], 0u32);
    let mut frame_errors = Vec::new();
    let mut actions = Vec::new();
    for e in 0..episodes {
        env.reset(Some(seed + e as u64));
        let mut ret = 0.0;
        let mut first = true;
        let mut episode_errors: Vec<FrameError> =
            FrameError::of(env, Stages(0)).into_iter().collect();
        let mut stages = Stages(0);
        loop {
            let action = clip_action(policy(env, first));
            actions.push((stages.count(), action));
            let r = env.step(action);
            first = false;
            stages = r.info.stages;
            ret += r.reward as f64;
            episode_errors.extend(FrameError::of(env, r.info.stages));
            if r.terminated || r.truncated {
                let failed = !r.info.success;
                frame_errors.extend(episode_errors.drain(..).map(|f| (f, failed)));
                for (i, count) in stage_counts.iter_mut().enumerate() {
                    *count += r.info.stages.contains(1 << i) as u32;
                }
                successes += r.info.success as u32;
                lengths += r.info.steps as u64;
                break;
            }
        }
        returns.push(ret);
    }
    env.set_evaluation(None);
    let rate = |i: usize| wilson(stage_counts[i], episodes);
    debug_assert_eq!(Stages::NAMES.len(), 4);
    EvalReport {
        protocol,
        lift_height,
        arm_stuck: ArmStuckRule { steps, threshold },
        differs_from_thesis,
        episodes,
        seed,
        success_rate: wilson(successes, episodes),
        mean_reward: mean_ci(&returns),
        mean_ep_length: lengths as f64 / episodes.max(1) as f64,
        stage_rates: StageEstimates {
            reach: rate(0),
            touch: rate(1),
            grasp: rate(2),
            lift: rate(3),
        },
        actions_by_stage: ActionSummary::by_stage(&actions),
        perception: PerceptionErrors::of(&frame_errors),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_known_values() {
        // 8 of 10: Wilson 95% interval [0.490, 0.943].
        let e = wilson(8, 10);
        assert!((e.value - 0.8).abs() < 1e-12);
        assert!(
            (e.ci95[0] - 0.4902).abs() < 1e-3 && (e.ci95[1] - 0.9433).abs() < 1e-3,
            "{e:?}"
        );
        let zero = wilson(0, 50);
        assert_eq!(zero.ci95[0], 0.0);
        assert!(zero.ci95[1] > 0.05 && zero.ci95[1] < 0.09);
    }

    #[test]
    fn report_names_protocol_and_lift_height() {
        let mut cfg = types::config::env::EnvConfig::default();
        cfg.physics.max_episode_steps = 2;
        let mut env = GraspEnv::new(cfg, 0).unwrap();
        let idle = |_: &GraspEnv, _| [0.0; ACTION_DIM];
        let periodic = evaluate(&mut env, EvalProtocol::Periodic, 1, 5, idle);
        let last = evaluate(&mut env, EvalProtocol::Final, 1, 5, idle);
        assert_eq!(
            (periodic.protocol, periodic.lift_height),
            (EvalProtocol::Periodic, 0.075)
        );
        assert_eq!(
            (last.protocol, last.lift_height),
            (EvalProtocol::Final, 0.15)
        );
        assert_eq!(
            env.curriculum().required_lift_height(),
            0.075,
            "training again"
        );
        let json = serde_json::to_value(&last).unwrap();
        assert_eq!(json["protocol"], "final");
    }

    /// The perception's errors cover every frame of an estimated-state evaluation (the reset's
    /// and each step's) and are absent with the true state as observation.
    #[test]
    fn perception_errors_cover_every_frame_of_estimated_state_episodes() {
        use types::config::vision::ObservationKind;
        let mut cfg = types::config::env::EnvConfig::default();
        cfg.physics.max_episode_steps = 3;
        cfg.vision.observation = ObservationKind::State;
        let idle = |_: &GraspEnv, _| [0.0; ACTION_DIM];
        let state = evaluate(
            &mut GraspEnv::new(cfg.clone(), 0).unwrap(),
            EvalProtocol::Final,
            1,
            5,
            idle,
        );
        assert_eq!(state.perception, None);
        cfg.vision.observation = ObservationKind::EstimatedState;
        cfg.vision.perception = Some(crate::env::shipped_perception());
        let r = evaluate(
            &mut GraspEnv::new(cfg, 0).unwrap(),
            EvalProtocol::Final,
            2,
            5,
            idle,
        );
        let p = r.perception.expect("estimated state reports its errors");
        assert_eq!(p.all.frames, 2 * 4);
        assert!(p.all.offset_median.is_finite() && p.all.offset_median >= 0.0);
        assert!(p.all.offset_p90 >= p.all.offset_median && p.all.offset_max >= p.all.offset_p90);
        let frames = |g: &[(String, ErrorSummary)]| g.iter().map(|(_, s)| s.frames).sum::<usize>();
        assert_eq!(frames(&p.by_stage), 8);
        assert_eq!(frames(&p.by_distance), 8);
        assert_eq!(frames(&p.by_rocks), 8);
        // Idle episodes fail: every frame is a failed episode's.
        assert_eq!(frames(&p.failed_by_stage), 8);
    }

    #[test]
    fn actions_are_summarised_by_the_stage_reached() {
        let a = |g: f32, z: f32| [g, 0.0, 0.0, z, 0.0];
        let steps = [
            (0, a(1.0, -1.0)),
            (0, a(0.5, 0.0)),
            (2, a(-1.0, 0.995)),
            (2, a(-0.2, 0.5)),
        ];
        let by = ActionSummary::by_stage(&steps);
        let names: Vec<&str> = by.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["none", "touch"]);
        let (none, touch) = (&by[0].1, &by[1].1);
        assert_eq!((none.steps, none.mean[0], none.mean[3]), (2, 0.75, -0.5));
        assert_eq!(none.std, [0.25, 0.0, 0.0, 0.5, 0.0]);
        assert_eq!(
            (none.saturated[0], none.saturated[3], none.gripper_closed),
            (0.5, 0.5, 0.0)
        );
        assert_eq!(
            (touch.gripper_closed, touch.saturated[0], touch.saturated[3]),
            (1.0, 0.5, 0.5)
        );
    }

    #[test]
    fn mean_interval_shrinks_with_samples() {
        let e = mean_ci(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(e.value, 2.5);
        // sd = 1.291, half width = 1.96 * 1.291 / 2 = 1.265.
        assert!((e.ci95[1] - e.value - 1.2652).abs() < 1e-3, "{e:?}");
    }
}
