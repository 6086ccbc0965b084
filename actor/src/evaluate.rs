//! Evaluation over fixed seeds: success, reward and per-stage rates with 95% confidence
//! intervals (Wilson score for rates, normal approximation for the mean reward).

use common::obs::{Stages, ACTION_DIM};
use serde::Serialize;

use crate::curriculum::EvalProtocol;
use crate::env::GraspEnv;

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
    let (k, n, z) = (k as f64, n as f64, 1.959_964);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    Estimate {
        value: p,
        ci95: [(centre - half).max(0.0), (centre + half).min(1.0)],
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
    pub episodes: u32,
    /// First episode seed; episode `i` used `seed + i`.
    pub seed: u64,
    pub success_rate: Estimate,
    pub mean_reward: Estimate,
    pub mean_ep_length: f64,
    pub stage_rates: StageEstimates,
}

/// Runs `episodes` episodes with seeds `seed, seed + 1, ...` in evaluation mode under
/// `protocol` (the initial persistent penalty, the success-rate average untouched; `Final`:
/// full lift height, no single-object focus), acting with `policy`.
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
    let (mut returns, mut lengths) = (Vec::new(), 0u64);
    let (mut stage_counts, mut successes) = ([0u32; 4], 0u32);
    for e in 0..episodes {
        env.reset(Some(seed + e as u64));
        let mut ret = 0.0;
        let mut first = true;
        loop {
            let r = env.step(policy(env, first));
            first = false;
            ret += r.reward as f64;
            if r.terminated || r.truncated {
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
        let mut cfg = common::config::env::EnvConfig::default();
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

    #[test]
    fn mean_interval_shrinks_with_samples() {
        let e = mean_ci(&[1.0, 2.0, 3.0, 4.0]);
        assert_eq!(e.value, 2.5);
        // sd = 1.291, half width = 1.96 * 1.291 / 2 = 1.265.
        assert!((e.ci95[1] - e.value - 1.2652).abs() < 1e-3, "{e:?}");
    }
}
