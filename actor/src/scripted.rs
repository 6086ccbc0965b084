//! A scripted grasping policy with privileged state (true rock and TCP positions): above the
//! nearest rock, descend, close, lift. It proves that grasping and lifting work in the physics.

use common::obs::{Stages, ACTION_DIM, PROPRIO_DIM};
use nalgebra::Vector3;
use serde::Serialize;

use crate::env::GraspEnv;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Approach,
    Descend,
    Close,
    Lift,
}

/// Height of the hover point above the rock (m).
const HOVER: f32 = 0.08;
/// Lowest TCP height above the ground under the rock, so the open fingertips clear it (m).
const TCP_ABOVE_GROUND: f32 = 0.036;
/// Agent steps with the gripper closing before lifting.
const CLOSE_STEPS: u32 = 2;

pub struct ScriptedPolicy {
    phase: Phase,
    target: Option<usize>,
    timer: u32,
    /// Aim where the observation's (estimated) object state puts the nearest rock.
    pub perceived: bool,
}

impl Default for ScriptedPolicy {
    fn default() -> Self {
        Self {
            phase: Phase::Approach,
            target: None,
            timer: 0,
            perceived: false,
        }
    }
}

/// Proportional move towards `goal`, in action units (0.1 m per unit by default).
fn towards(env: &GraspEnv, tcp: Vector3<f32>, goal: Vector3<f32>) -> [f32; 3] {
    let scale = env.config().action.translation_scale.max(1e-6);
    let d = (goal - tcp) / scale;
    [
        d.x.clamp(-1.0, 1.0),
        d.y.clamp(-1.0, 1.0),
        d.z.clamp(-1.0, 1.0),
    ]
}

impl ScriptedPolicy {
    pub fn reset(&mut self) {
        *self = Self {
            perceived: self.perceived,
            ..Self::default()
        };
    }

    pub fn act(&mut self, env: &GraspEnv) -> [f32; ACTION_DIM] {
        let sim = env.sim();
        let tcp = sim.robot.tcp().translation.vector.cast::<f32>();
        let target = *self.target.get_or_insert_with(|| {
            (0..sim.rocks.len())
                .min_by(|&a, &b| {
                    let da = (sim.rock_position(a) - tcp).xy().norm();
                    let db = (sim.rock_position(b) - tcp).xy().norm();
                    da.total_cmp(&db)
                })
                .unwrap_or(0)
        });
        let rock = if self.perceived {
            let v = &env.observation().newest().vector;
            let d = &v[PROPRIO_DIM..PROPRIO_DIM + 3];
            tcp + Vector3::new(d[0], d[1], d[2])
        } else {
            sim.rock_position(target)
        };
        let ground = sim.terrain.height_at(rock.x, rock.y);
        let grasp_z = (rock.z + 0.008).max(ground + TCP_ABOVE_GROUND);
        let (gripper, goal) = match self.phase {
            Phase::Approach => {
                let goal = Vector3::new(rock.x, rock.y, grasp_z + HOVER);
                if (goal - tcp).xy().norm() < 0.01 && (goal.z - tcp.z).abs() < 0.03 {
                    self.phase = Phase::Descend;
                }
                (1.0, goal)
            }
            Phase::Descend => {
                let goal = Vector3::new(rock.x, rock.y, grasp_z);
                if (goal - tcp).norm() < 0.006 {
                    self.phase = Phase::Close;
                    self.timer = 0;
                }
                (1.0, goal)
            }
            Phase::Close => {
                self.timer += 1;
                if self.timer >= CLOSE_STEPS {
                    self.phase = Phase::Lift;
                    self.timer = 0;
                }
                (-1.0, tcp)
            }
            Phase::Lift => {
                self.timer += 1;
                let rest = sim.rocks[target].rest_z;
                let slipped = self.timer > 3
                    && sim.rock_lift(target) < 0.02
                    && !sim.rock_contact(target).finger_touch();
                if slipped {
                    // Lost it: open and try again from above.
                    self.phase = Phase::Approach;
                }
                (
                    if slipped { 1.0 } else { -1.0 },
                    Vector3::new(tcp.x, tcp.y, rest + 0.22),
                )
            }
        };
        tracing::trace!(
            phase = ?self.phase,
            ?tcp,
            ?rock,
            ?goal,
            fingers = ?sim.robot.finger_angles(&sim.world.bodies),
            contact = ?sim.rock_contact(target).links,
            "scripted step"
        );
        let m = towards(env, tcp, goal);
        [gripper, m[0], m[1], m[2], 0.0]
    }
}

/// Results of scripted episodes.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ScriptedReport {
    pub episodes: u32,
    pub success_rate: f64,
    pub mean_steps: f64,
    pub mean_return: f64,
    /// Fraction of episodes reaching each stage.
    pub stage_rates: StageRates,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct StageRates {
    pub reach: f64,
    pub touch: f64,
    pub grasp: f64,
    pub lift: f64,
}

/// Runs `episodes` episodes with seeds `seed, seed + 1, ...`.
/// `perceived`: see [`ScriptedPolicy::perceived`].
pub fn evaluate(env: &mut GraspEnv, episodes: u32, seed: u64, perceived: bool) -> ScriptedReport {
    let mut policy = ScriptedPolicy {
        perceived,
        ..Default::default()
    };
    let mut counts = [0u32; 4];
    let (mut successes, mut steps, mut ret) = (0u32, 0u64, 0.0f64);
    for e in 0..episodes {
        env.reset(Some(seed + e as u64));
        policy.reset();
        loop {
            let action = policy.act(env);
            let r = env.step(action);
            ret += r.reward as f64;
            if r.terminated || r.truncated {
                for (i, bit) in [Stages::REACH, Stages::TOUCH, Stages::GRASP, Stages::LIFT]
                    .iter()
                    .enumerate()
                {
                    if r.info.stages.contains(*bit) {
                        counts[i] += 1;
                    }
                }
                successes += r.info.success as u32;
                steps += r.info.steps as u64;
                tracing::debug!(
                    episode = e,
                    success = r.info.success,
                    steps = r.info.steps,
                    "scripted episode"
                );
                break;
            }
        }
    }
    let n = episodes.max(1) as f64;
    ScriptedReport {
        episodes,
        success_rate: successes as f64 / n,
        mean_steps: steps as f64 / n,
        mean_return: ret / n,
        stage_rates: StageRates {
            reach: counts[0] as f64 / n,
            touch: counts[1] as f64 / n,
            grasp: counts[2] as f64 / n,
            lift: counts[3] as f64 / n,
        },
    }
}
