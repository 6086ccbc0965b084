//! The arm and its three-finger gripper in the rapier world.
//!
//! Arm links are kinematic bodies moved along the joint trajectory at every physics step (the
//! arm is position controlled, as the reference's was). The fingers are dynamic bodies on
//! revolute impulse joints to the kinematic hand, driven by position motors of limited torque:
//! they stop at contact and squeeze, so a rock is held by contact and friction alone.

pub mod kinematics;

use std::sync::Arc;

use nalgebra::{Isometry3, Vector3};
use rapier3d::prelude::*;
use types::config::env::RobotConfig;

use crate::sim::mesh;
use crate::vision::scene::{Mesh, ObjectId, SceneObject};
use kinematics::{origin, ArmKinematics, Joints, DOF};

/// Collision groups: what touches what.
pub const GROUP_TERRAIN: Group = Group::GROUP_1;
pub const GROUP_ROCK: Group = Group::GROUP_2;
pub const GROUP_ARM: Group = Group::GROUP_3;
pub const GROUP_FINGER: Group = Group::GROUP_4;

/// Finger joint origins on link 7 (kinova-ros `kinova_finger_set.xacro`, 3-finger hand).
const FINGER_ORIGINS: [([f64; 3], [f64; 3]); 3] = [
    (
        [0.00279, 0.03126, -0.11467],
        [-1.7047873384941834, 0.6476144647144773, 1.67317415161155],
    ),
    (
        [0.02226, -0.02707, -0.11482],
        [
            -std::f64::consts::FRAC_PI_2,
            0.649262481663582,
            -1.38614049188413,
        ],
    ),
    (
        [-0.02226, -0.02707, -0.11482],
        [
            -std::f64::consts::FRAC_PI_2,
            0.649262481663582,
            -1.75545216211587,
        ],
    ),
];
/// Finger segments in the finger frame (extends along +x, closes towards +y):
/// proximal 0..0.044 m, distal (tip joint held straight) 0.044..0.088 m.
const PROXIMAL: ([f32; 3], [f32; 3]) = ([0.022, -0.0015, 0.0], [0.022, 0.005, 0.009]);
const DISTAL: ([f32; 3], [f32; 3]) = ([0.066, -0.003, 0.0], [0.022, 0.004, 0.009]);
const FINGER_DENSITY: f32 = 2000.0;
/// Finger limit (URDF: 0 .. 1.51 rad).
const FINGER_UPPER: f32 = 1.51;
/// Closing / opening speed of the finger targets (rad/s).
const FINGER_SPEED: f32 = 4.0;

/// Link shapes: a capsule from the link origin to the next joint origin (link frame), radius.
fn link_segment(i: usize) -> (Vector3<f32>, Vector3<f32>, f32) {
    const NEXT: [[f32; 3]; DOF] = [
        [0.0, 0.0016, -0.11875],
        [0.0, -0.205, 0.0],
        [0.0, 0.0, -0.205],
        [0.0, 0.2073, -0.0114],
        [0.0, 0.0, -0.10375],
        [0.0, 0.10375, 0.0],
        [0.0, 0.0, -0.1],
    ];
    const RADII: [f32; DOF] = [0.045, 0.04, 0.04, 0.035, 0.03, 0.03, 0.035];
    (Vector3::zeros(), Vector3::from(NEXT[i]), RADII[i])
}

fn glam(v: Vector3<f32>) -> Vector {
    Vector::new(v.x, v.y, v.z)
}

pub fn to_pose(iso: &Isometry3<f64>) -> Pose {
    let f: Isometry3<f32> = iso.cast();
    f.into()
}

/// Handles and state of the arm and gripper in one world.
pub struct Robot {
    pub kinematics: ArmKinematics,
    pub joints: Joints,
    pub links: [RigidBodyHandle; DOF],
    pub fingers: [RigidBodyHandle; 3],
    pub finger_colliders: [ColliderHandle; 3],
    pub hand_collider: ColliderHandle,
    finger_joints: [ImpulseJointHandle; 3],
    finger_origins: [Isometry3<f64>; 3],
    /// Current motor target of every finger and where it ramps to.
    finger_target: f32,
    finger_goal: f32,
    cfg: RobotConfig,
    meshes: RobotMeshes,
}

struct RobotMeshes {
    base: Arc<Mesh>,
    links: [Arc<Mesh>; DOF],
    finger: Arc<Mesh>,
}

impl RobotMeshes {
    fn new() -> Self {
        let grey = [0.25, 0.25, 0.27];
        let base = Arc::new(mesh::prism(
            Vector3::zeros(),
            Vector3::new(0.0, 0.0, 0.15675),
            0.045,
            12,
            grey,
        ));
        let links = std::array::from_fn(|i| {
            let (a, b, r) = link_segment(i);
            let mut m = mesh::prism(
                a,
                b,
                r,
                12,
                if i % 2 == 0 { grey } else { [0.3, 0.3, 0.32] },
            );
            if i == DOF - 1 {
                // The hand's palm plate.
                mesh::merge(
                    &mut m,
                    mesh::cuboid(
                        Vector3::new(0.0, 0.0, -0.105),
                        Vector3::new(0.035, 0.04, 0.008),
                        grey,
                    ),
                );
            }
            Arc::new(m)
        });
        let dark = [0.12, 0.12, 0.13];
        let mut finger = mesh::cuboid(PROXIMAL.0.into(), PROXIMAL.1.into(), dark);
        mesh::merge(
            &mut finger,
            mesh::cuboid(DISTAL.0.into(), DISTAL.1.into(), [0.18, 0.18, 0.2]),
        );
        Self {
            base,
            links,
            finger: Arc::new(finger),
        }
    }
}

impl Robot {
    /// Adds the arm at joints `q` (gripper open) to the world.
    pub fn spawn(
        bodies: &mut RigidBodySet,
        colliders: &mut ColliderSet,
        joints_set: &mut ImpulseJointSet,
        q: Joints,
        cfg: &RobotConfig,
    ) -> Self {
        let kinematics = ArmKinematics::default();
        let poses = kinematics.link_poses(&q);
        let arm_groups = InteractionGroups::new(GROUP_ARM, GROUP_ROCK, InteractionTestMode::And);
        let mut hand_collider = None;
        let links = std::array::from_fn(|i| {
            let body = bodies
                .insert(RigidBodyBuilder::kinematic_position_based().pose(to_pose(&poses[i])));
            let (a, b, r) = link_segment(i);
            let c = colliders.insert_with_parent(
                ColliderBuilder::capsule_from_endpoints(glam(a), glam(b), r)
                    .collision_groups(arm_groups)
                    .friction(0.8),
                body,
                bodies,
            );
            if i == DOF - 1 {
                hand_collider = Some(c);
            }
            body
        });
        let finger_origins = FINGER_ORIGINS.map(|(xyz, rpy)| origin(xyz, rpy));
        let finger_groups = InteractionGroups::new(
            GROUP_FINGER,
            GROUP_ROCK | GROUP_TERRAIN,
            InteractionTestMode::And,
        );
        let mut finger_colliders = Vec::with_capacity(3);
        let mut finger_joints = Vec::with_capacity(3);
        let hand = poses[DOF - 1];
        let fingers = std::array::from_fn(|k| {
            let pose = hand * finger_origins[k] * finger_rotation(cfg.finger_open);
            let body = bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(to_pose(&pose))
                    .can_sleep(false)
                    .angular_damping(1.0),
            );
            let shape = SharedShape::compound(vec![
                (
                    Pose::from_translation(PROXIMAL.0.into()),
                    SharedShape::cuboid(PROXIMAL.1[0], PROXIMAL.1[1], PROXIMAL.1[2]),
                ),
                (
                    Pose::from_translation(DISTAL.0.into()),
                    SharedShape::cuboid(DISTAL.1[0], DISTAL.1[1], DISTAL.1[2]),
                ),
            ]);
            finger_colliders.push(
                colliders.insert_with_parent(
                    ColliderBuilder::new(shape)
                        .density(FINGER_DENSITY)
                        .friction(1.0)
                        .collision_groups(finger_groups),
                    body,
                    bodies,
                ),
            );
            // The joint frames' x axis is the finger axis (the URDF's local z).
            let to_x = Rotation::from_rotation_arc(Vector::X, Vector::Z);
            let mut joint = RevoluteJointBuilder::new(Vector::X)
                .limits([0.0, FINGER_UPPER])
                .motor_model(MotorModel::ForceBased)
                .motor_position(cfg.finger_open, cfg.finger_stiffness, cfg.finger_damping)
                .motor_max_force(cfg.finger_max_force)
                .contacts_enabled(false)
                .build();
            joint
                .data
                .set_local_frame1(to_pose(&finger_origins[k]) * Pose::from_rotation(to_x));
            joint.data.set_local_frame2(Pose::from_rotation(to_x));
            finger_joints.push(joints_set.insert(links[DOF - 1], body, joint, true));
            body
        });
        Self {
            kinematics,
            joints: q,
            links,
            fingers,
            finger_colliders: finger_colliders.try_into().unwrap(),
            hand_collider: hand_collider.unwrap(),
            finger_joints: finger_joints.try_into().unwrap(),
            finger_origins,
            finger_target: cfg.finger_open,
            finger_goal: cfg.finger_open,
            cfg: cfg.clone(),
            meshes: RobotMeshes::new(),
        }
    }

    /// Commands the gripper closed or open; the motors ramp there during the next steps.
    pub fn command_gripper(&mut self, closed: bool) {
        self.finger_goal = if closed {
            self.cfg.finger_closed
        } else {
            self.cfg.finger_open
        };
    }

    pub fn gripper_closed(&self) -> bool {
        self.finger_goal > 0.5 * (self.cfg.finger_open + self.cfg.finger_closed)
    }

    /// Before one physics step of `dt`: move the kinematic links to `q` (reached at the end of
    /// the step) and ramp the finger motors.
    pub fn drive(
        &mut self,
        bodies: &mut RigidBodySet,
        joints_set: &mut ImpulseJointSet,
        q: Joints,
        dt: f32,
    ) {
        self.joints = q;
        let poses = self.kinematics.link_poses(&q);
        for (i, h) in self.links.iter().enumerate() {
            bodies[*h].set_next_kinematic_position(to_pose(&poses[i]));
        }
        let max = FINGER_SPEED * dt;
        let next = self.finger_target + (self.finger_goal - self.finger_target).clamp(-max, max);
        if next != self.finger_target {
            self.finger_target = next;
            for j in &self.finger_joints {
                if let Some(joint) = joints_set.get_mut(*j, true) {
                    joint.data.set_motor_position(
                        JointAxis::AngX,
                        next,
                        self.cfg.finger_stiffness,
                        self.cfg.finger_damping,
                    );
                }
            }
        }
    }

    pub fn tcp(&self) -> Isometry3<f64> {
        self.kinematics.tcp(&self.joints)
    }

    /// Points along the arm's link capsules (hand included) at joints `q`, base frame, each
    /// with its capsule radius: what must stay above the terrain.
    pub fn link_surface_points(&self, q: &Joints) -> impl Iterator<Item = (Vector3<f64>, f64)> {
        const SAMPLES: usize = 5;
        let poses = self.kinematics.link_poses(q);
        (0..DOF).flat_map(move |i| {
            let (a, b, r) = link_segment(i);
            let pose = poses[i];
            (0..SAMPLES).map(move |k| {
                let t = k as f32 / (SAMPLES - 1) as f32;
                let local = (a + (b - a) * t).cast::<f64>();
                (pose.transform_point(&local.into()).coords, r as f64)
            })
        })
    }

    /// Finger joint angles measured from the bodies (rad).
    pub fn finger_angles(&self, bodies: &RigidBodySet) -> [f32; 3] {
        let hand: Isometry3<f32> = (*bodies[self.links[DOF - 1]].position()).into();
        std::array::from_fn(|k| {
            let zero = hand * self.finger_origins[k].cast::<f32>();
            let finger: Isometry3<f32> = (*bodies[self.fingers[k]].position()).into();
            let rel = zero.inverse() * finger;
            let x = rel.rotation * Vector3::x();
            x.y.atan2(x.x)
        })
    }

    /// Appends the base, links and fingers as they are now.
    pub fn scene_objects(&self, bodies: &RigidBodySet, out: &mut Vec<SceneObject>) {
        out.push(SceneObject {
            id: ObjectId::Robot,
            mesh: self.meshes.base.clone(),
            pose: Isometry3::identity(),
        });
        for (i, h) in self.links.iter().enumerate() {
            out.push(SceneObject {
                id: ObjectId::Robot,
                mesh: self.meshes.links[i].clone(),
                pose: (*bodies[*h].position()).into(),
            });
        }
        for h in &self.fingers {
            out.push(SceneObject {
                id: ObjectId::Robot,
                mesh: self.meshes.finger.clone(),
                pose: (*bodies[*h].position()).into(),
            });
        }
    }
}

/// Rotation of a finger about its joint axis (the finger frame's z).
fn finger_rotation(angle: f32) -> Isometry3<f64> {
    Isometry3::rotation(Vector3::z() * angle as f64)
}
