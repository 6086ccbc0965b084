//! A scripted grasping policy with privileged state (true rock and TCP positions): above the
//! nearest rock, descend, close, lift. It proves that grasping and lifting work in the physics.

use nalgebra::Vector3;
use types::obs::{ACTION_DIM, PROPRIO_DIM};

use crate::curriculum::EvalProtocol;
use crate::env::GraspEnv;
use crate::evaluate::EvalReport;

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

/// Runs `episodes` evaluation episodes (seeds `seed, seed + 1, ...`) under `protocol`, acting
/// with the oracle; `perceived`: see [`ScriptedPolicy::perceived`].
pub fn evaluate(
    env: &mut GraspEnv,
    protocol: EvalProtocol,
    episodes: u32,
    seed: u64,
    perceived: bool,
) -> EvalReport {
    let mut policy = ScriptedPolicy {
        perceived,
        ..Default::default()
    };
    crate::evaluate::evaluate(env, protocol, episodes, seed, |env, first| {
        if first {
            policy.reset();
        }
        policy.act(env)
    })
}
