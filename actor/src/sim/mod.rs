//! The rapier world of one episode: lunar gravity, terrain heightfield, rocks and the robot.
//! The world frame is the arm base frame (z up); the terrain is placed by the inverse of the
//! random base pose, so every quantity is already in the observation frame.

pub mod mesh;
pub mod rocks;
pub mod terrain;

use std::sync::Arc;

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_distr::{Distribution, Normal};
use rapier3d::prelude::*;
use types::config::env::EnvConfig;

use crate::robot::kinematics::Joints;
use crate::robot::{to_pose, Robot, GROUP_ARM, GROUP_FINGER, GROUP_ROCK, GROUP_TERRAIN};
use crate::vision::scene::{Mesh, ObjectId, SceneObject};
use rocks::RockSpec;
use terrain::Terrain;

const ROCK_ANGULAR_DAMPING: f32 = 0.5;
const ROCK_LINEAR_DAMPING: f32 = 0.1;
const SETTLE_DAMPING: f32 = 5.0;

/// A rock in the world.
pub struct Rock {
    pub body: RigidBodyHandle,
    pub collider: ColliderHandle,
    pub mesh: Arc<Mesh>,
    /// Resting height of its centre after settling (the lift reference).
    pub rest_z: f32,
}

/// How the gripper touches one rock now.
#[derive(Clone, Copy, Debug, Default)]
pub struct RockContact {
    /// Gripper links (3 fingers, then the hand) in contact.
    pub links: [bool; 4],
    /// Averaged contact normal per link (gripper -> rock), world frame.
    pub normals: [Vector3<f32>; 4],
}

impl RockContact {
    pub fn finger_touch(&self) -> bool {
        self.links[..3].iter().any(|&b| b)
    }

    /// >= 2 links in contact and some pair of their normals more than `angle` apart.
    pub fn opposing(&self, angle: f32) -> bool {
        let idx: Vec<usize> = (0..4).filter(|&i| self.links[i]).collect();
        idx.iter().enumerate().any(|(a, &i)| {
            idx[a + 1..]
                .iter()
                .any(|&j| self.normals[i].angle(&self.normals[j]) > angle)
        })
    }
}

pub struct SimWorld {
    pub world: PhysicsWorld,
    pub terrain: Terrain,
    pub rocks: Vec<Rock>,
    pub robot: Robot,
    pub gravity_z: f32,
}

impl SimWorld {
    /// Builds the episode's world from `rng` (honouring the randomisation switches) and lets
    /// the rocks settle.
    pub fn build<R: Rng>(cfg: &EnvConfig, rng: &mut R, q0: Joints) -> Self {
        let rnd = &cfg.randomize;
        let w = &cfg.world;
        let gravity_z = if rnd.gravity {
            Normal::new(w.gravity_mean, w.gravity_std.max(0.0))
                .map(|n| n.sample(rng))
                .unwrap_or(w.gravity_mean)
        } else {
            w.gravity_mean
        };
        let (base_xy, base_yaw) = if rnd.base_pose {
            let r = w.base_xy_range;
            (
                [rng.random_range(-r..=r), rng.random_range(-r..=r)],
                rng.random_range(-std::f32::consts::PI..std::f32::consts::PI),
            )
        } else {
            ([0.0, 0.0], 0.0)
        };
        let spawn = cfg.rocks.spawn_center;
        let terrain =
            Terrain::generate(w, rng, rnd.terrain, base_xy, base_yaw, [spawn[0], spawn[1]]);

        let mut world = PhysicsWorld::new();
        world.gravity = Vector::new(0.0, 0.0, gravity_z);
        let ip = &mut world.integration_parameters;
        ip.dt = cfg.physics.dt;
        ip.num_solver_iterations = cfg.physics.solver_iterations;
        // Centimetre-sized objects: tighter contact tolerances than the metre defaults.
        ip.length_unit = 0.1;

        let hf_pose: Isometry3<f32> =
            terrain.pose * Isometry3::rotation(Vector3::x() * std::f32::consts::FRAC_PI_2);
        let ground = world.insert_body(RigidBodyBuilder::fixed().pose(hf_pose.into()));
        world.insert_collider(
            ColliderBuilder::heightfield(
                terrain.parry_heights(),
                Vector::new(terrain.size, 1.0, terrain.size),
            )
            .friction(0.9)
            .collision_groups(InteractionGroups::new(
                GROUP_TERRAIN,
                GROUP_ROCK | GROUP_FINGER,
                InteractionTestMode::And,
            )),
            Some(ground),
        );

        let count = match rnd.rock_count {
            true => rng.random_range(1..=cfg.rocks.count),
            false => cfg.rocks.count,
        };
        let mut specs: Vec<RockSpec> = (0..count)
            .map(|_| {
                rocks::random_rock(
                    &cfg.rocks,
                    rng,
                    rnd.rock_shape,
                    rnd.rock_physics,
                    rnd.rock_color,
                )
            })
            .collect();
        rocks::place_rocks(&cfg.rocks, rng, &mut specs, rnd.rock_pose, |x, y| {
            terrain.height_at(x, y)
        });
        let rock_groups = InteractionGroups::new(
            GROUP_ROCK,
            GROUP_TERRAIN | GROUP_ROCK | GROUP_ARM | GROUP_FINGER,
            InteractionTestMode::And,
        );
        let rocks = specs
            .iter()
            .map(|s| {
                let pose = Isometry3::from_parts(s.position.into(), s.rotation);
                let body = world.insert_body(
                    RigidBodyBuilder::dynamic()
                        .pose(pose.into())
                        .angular_damping(ROCK_ANGULAR_DAMPING)
                        .linear_damping(ROCK_LINEAR_DAMPING),
                );
                let pts: Vec<Vector> = s.hull.iter().map(|p| Vector::new(p.x, p.y, p.z)).collect();
                let collider = ColliderBuilder::convex_hull(&pts)
                    .unwrap_or_else(|| ColliderBuilder::ball(s.extent))
                    .density(s.density)
                    .friction(s.friction)
                    .collision_groups(rock_groups);
                let collider = world.insert_collider(collider, Some(body));
                Rock {
                    body,
                    collider,
                    mesh: s.mesh.clone(),
                    rest_z: s.position.z,
                }
            })
            .collect();

        let PhysicsWorld {
            bodies,
            colliders,
            impulse_joints,
            ..
        } = &mut world;
        let robot = Robot::spawn(bodies, colliders, impulse_joints, q0, &cfg.robot);
        let mut sim = Self {
            world,
            terrain,
            rocks,
            robot,
            gravity_z,
        };
        sim.settle(cfg.physics.settle_time);
        sim
    }

    /// Steps with the arm still until every rock sleeps or `max_time` has passed; records
    /// the resting heights.
    fn settle(&mut self, max_time: f32) {
        let steps = (max_time / self.world.integration_parameters.dt).ceil() as usize;
        let q = self.robot.joints;
        // Heavy damping while settling (slow lunar rocking would otherwise last seconds).
        for r in &self.rocks {
            let b = &mut self.world.bodies[r.body];
            b.set_angular_damping(SETTLE_DAMPING);
            b.set_linear_damping(ROCK_LINEAR_DAMPING);
        }
        let mut taken = steps;
        for i in 0..steps {
            self.step(q);
            if i > 20
                && self
                    .rocks
                    .iter()
                    .all(|r| self.world.bodies[r.body].is_sleeping())
            {
                taken = i + 1;
                break;
            }
        }
        tracing::debug!(steps = taken, "rocks settled");
        for r in &self.rocks {
            let b = &mut self.world.bodies[r.body];
            b.set_angular_damping(ROCK_ANGULAR_DAMPING);
            b.set_linear_damping(ROCK_LINEAR_DAMPING);
        }
        for r in &mut self.rocks {
            r.rest_z = self.world.bodies[r.body].translation().z;
        }
    }

    /// One physics step with the arm driven to `q` by its end.
    pub fn step(&mut self, q: Joints) {
        let dt = self.world.integration_parameters.dt;
        let PhysicsWorld {
            bodies,
            impulse_joints,
            ..
        } = &mut self.world;
        self.robot.drive(bodies, impulse_joints, q, dt);
        self.world.step();
    }

    /// The smallest height of the arm's link surfaces above the terrain at joints `q` (m;
    /// negative: a link is in the ground). The kinematic links do not collide with the
    /// terrain in the physics, so motions are checked with this.
    pub fn ground_clearance(&self, q: &Joints) -> f64 {
        self.robot
            .link_surface_points(q)
            .map(|(p, r)| p.z - r - self.terrain.height_at(p.x as f32, p.y as f32) as f64)
            .fold(f64::INFINITY, f64::min)
    }

    pub fn rock_position(&self, i: usize) -> Vector3<f32> {
        let t = self.world.bodies[self.rocks[i].body].translation();
        Vector3::new(t.x, t.y, t.z)
    }

    /// Height of rock `i` above its resting height.
    pub fn rock_lift(&self, i: usize) -> f32 {
        self.rock_position(i).z - self.rocks[i].rest_z
    }

    /// Contacts between the gripper links and rock `i`.
    pub fn rock_contact(&self, i: usize) -> RockContact {
        let rock = self.rocks[i].collider;
        let mut out = RockContact::default();
        let links = [
            self.robot.finger_colliders[0],
            self.robot.finger_colliders[1],
            self.robot.finger_colliders[2],
            self.robot.hand_collider,
        ];
        for (k, link) in links.iter().enumerate() {
            let Some(pair) = self.world.narrow_phase.contact_pair(*link, rock) else {
                continue;
            };
            let sign = if pair.collider1 == *link { 1.0 } else { -1.0 };
            let mut sum = Vector3::zeros();
            let mut count = 0;
            for m in pair.manifolds() {
                let n = m.data.normal;
                for p in &m.points {
                    if p.dist <= 1.0e-3 {
                        sum += sign * Vector3::new(n.x, n.y, n.z);
                        count += 1;
                    }
                }
            }
            if count > 0 {
                out.links[k] = true;
                out.normals[k] = sum.try_normalize(1e-9).unwrap_or_else(Vector3::z);
            }
        }
        out
    }

    /// The scene the camera sees now.
    pub fn scene_objects(&self, out: &mut Vec<SceneObject>) {
        out.clear();
        out.push(SceneObject {
            id: ObjectId::Terrain,
            mesh: self.terrain.mesh.clone(),
            pose: self.terrain.pose,
        });
        for (i, r) in self.rocks.iter().enumerate() {
            out.push(SceneObject {
                id: ObjectId::Rock(i as u8),
                mesh: r.mesh.clone(),
                pose: (*self.world.bodies[r.body].position()).into(),
            });
        }
        self.robot.scene_objects(&self.world.bodies, out);
    }

    /// Moves a rock (tests and tools).
    pub fn set_rock_pose(
        &mut self,
        i: usize,
        position: Vector3<f32>,
        rotation: UnitQuaternion<f32>,
    ) {
        let pose = Isometry3::from_parts(position.into(), rotation);
        self.world.bodies[self.rocks[i].body].set_position(to_pose(&pose.cast()), true);
    }
}

#[cfg(test)]
mod tests;
