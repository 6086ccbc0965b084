//! Kinematics of the Kinova Gen2 7-DOF spherical-wrist arm (j2s7s300).
//!
//! The chain is the kinova-ros URDF (`kinova_description/urdf/j2s7s300.xacro`): every joint is a
//! rotation about its local z after a fixed origin (xyz, rpy). It agrees with Kinova's DH table:
//! D1 = 0.15675 + 0.11875 = 0.2755, D2 + D3 = 0.41, D4 + D5 = 0.2073 + 0.10375, D6 + D7 =
//! 0.10375 + 0.16, e2 = 0.0016 + 0.0114 - 0.0032 (the y offsets of joints 2 and 5) = 0.0098 m.
//! In this convention joints at pi are the straight "candle" pose, and the initial joints
//! [0, 2.356, 0, 4.712, 0, 2.356, 0] put the TCP at (0.51, -0.0098, 0.082) pointing down.

use nalgebra::{
    DVector, Isometry3, Matrix6, Matrix6xX, Translation3, UnitQuaternion, Vector3, Vector6,
};

pub const DOF: usize = 7;
pub type Joints = [f64; DOF];

const PI: f64 = std::f64::consts::PI;

/// Joint origins (xyz, rpy) of joints 1..7, parent link frame.
const ORIGINS: [([f64; 3], [f64; 3]); DOF] = [
    ([0.0, 0.0, 0.15675], [0.0, PI, 0.0]),
    ([0.0, 0.0016, -0.11875], [-PI / 2.0, 0.0, PI]),
    ([0.0, -0.205, 0.0], [-PI / 2.0, 0.0, 0.0]),
    ([0.0, 0.0, -0.205], [PI / 2.0, 0.0, PI]),
    ([0.0, 0.2073, -0.0114], [-PI / 2.0, 0.0, PI]),
    ([0.0, 0.0, -0.10375], [PI / 2.0, 0.0, PI]),
    ([0.0, 0.10375, 0.0], [-PI / 2.0, 0.0, PI]),
];

/// Joint limits (rad): the Gen2 7-DOF's hard stops on joints 2, 4, 6; joints 1, 3, 5, 7 are
/// continuous (the hardware turns them endlessly), so an accumulating yaw never blocks.
const FREE: f64 = f64::INFINITY;
pub const LOWER: Joints = [
    -FREE,
    0.820305,
    -FREE,
    std::f64::consts::FRAC_PI_6,
    -FREE,
    1.13446,
    -FREE,
];
pub const UPPER: Joints = [FREE, 5.46288, FREE, 5.75959, FREE, 5.14872, FREE];

/// The URDF pose of an (xyz, rpy) origin.
pub fn origin(xyz: [f64; 3], rpy: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(xyz[0], xyz[1], xyz[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

/// Forward kinematics, Jacobian and damped-least-squares inverse kinematics.
#[derive(Clone, Debug)]
pub struct ArmKinematics {
    origins: [Isometry3<f64>; DOF],
    /// Link 7 -> TCP (the URDF `end_effector`: 0.16 m along -z, turned so its z points out).
    tcp_offset: Isometry3<f64>,
}

impl Default for ArmKinematics {
    fn default() -> Self {
        Self {
            origins: ORIGINS.map(|(xyz, rpy)| origin(xyz, rpy)),
            tcp_offset: origin([0.0, 0.0, -0.16], [PI, 0.0, 0.0]),
        }
    }
}

/// Result of an IK solve: the best joints found and their remaining errors.
#[derive(Clone, Copy, Debug)]
pub struct IkSolution {
    pub joints: Joints,
    pub position_error: f64,
    pub rotation_error: f64,
    pub iterations: usize,
}

impl ArmKinematics {
    /// Poses of links 1..7 in the base frame.
    pub fn link_poses(&self, q: &Joints) -> [Isometry3<f64>; DOF] {
        let mut pose = Isometry3::identity();
        let mut out = [Isometry3::identity(); DOF];
        for i in 0..DOF {
            pose =
                pose * self.origins[i] * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), q[i]);
            out[i] = pose;
        }
        out
    }

    pub fn tcp_from_link7(&self, link7: &Isometry3<f64>) -> Isometry3<f64> {
        link7 * self.tcp_offset
    }

    pub fn tcp(&self, q: &Joints) -> Isometry3<f64> {
        self.tcp_from_link7(&self.link_poses(q)[DOF - 1])
    }

    /// Geometric Jacobian of the TCP (rows: linear xyz, angular xyz), base frame.
    pub fn jacobian(&self, q: &Joints) -> Matrix6xX<f64> {
        let links = self.link_poses(q);
        let p_tcp = self.tcp_from_link7(&links[DOF - 1]).translation.vector;
        let mut j = Matrix6xX::zeros(DOF);
        for (i, link) in links.iter().enumerate() {
            let z = link.rotation * Vector3::z();
            let p = link.translation.vector;
            let v = z.cross(&(p_tcp - p));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&v);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        j
    }

    /// Damped least squares towards `target` from `q0`, with a null-space pull towards `rest`
    /// and clamping to the joint limits. Returns the best iterate.
    pub fn solve_ik(&self, q0: &Joints, target: &Isometry3<f64>, rest: &Joints) -> IkSolution {
        const MAX_ITERS: usize = 100;
        const DAMPING: f64 = 0.05;
        const ROT_WEIGHT: f64 = 0.5;
        let mut q = *q0;
        let mut best = IkSolution {
            joints: q,
            position_error: f64::INFINITY,
            rotation_error: 0.0,
            iterations: 0,
        };
        for it in 0..MAX_ITERS {
            let tcp = self.tcp(&q);
            let dp = target.translation.vector - tcp.translation.vector;
            let dr = (target.rotation * tcp.rotation.inverse()).scaled_axis();
            let (pe, re) = (dp.norm(), dr.norm());
            if pe + ROT_WEIGHT * re < best.position_error + ROT_WEIGHT * best.rotation_error {
                best = IkSolution {
                    joints: q,
                    position_error: pe,
                    rotation_error: re,
                    iterations: it,
                };
            }
            if pe < 1e-4 && re < 1e-3 {
                break;
            }
            let e = Vector6::new(
                dp.x,
                dp.y,
                dp.z,
                ROT_WEIGHT * dr.x,
                ROT_WEIGHT * dr.y,
                ROT_WEIGHT * dr.z,
            );
            let mut jac = self.jacobian(&q);
            for r in 3..6 {
                for c in 0..DOF {
                    jac[(r, c)] *= ROT_WEIGHT;
                }
            }
            // Damping shrinks near the goal so the last millimetres converge.
            let damping = (0.2 * e.norm()).clamp(0.005, DAMPING);
            let jjt: Matrix6<f64> =
                &jac * jac.transpose() + Matrix6::identity() * damping * damping;
            let Some(inv) = jjt.try_inverse() else { break };
            let pinv = jac.transpose() * inv; // 7x6
            let mut dq: DVector<f64> = &pinv * e;
            // Null space: keep the elbow near the rest configuration.
            let null = nalgebra::DMatrix::<f64>::identity(DOF, DOF) - &pinv * &jac;
            let pull = DVector::from_iterator(DOF, (0..DOF).map(|i| 0.1 * (rest[i] - q[i])));
            dq += null * pull;
            let step = dq.amax();
            let scale = if step > 0.3 { 0.3 / step } else { 1.0 };
            for i in 0..DOF {
                q[i] = (q[i] + scale * dq[i]).clamp(LOWER[i], UPPER[i]);
            }
        }
        best
    }
}

impl ArmKinematics {
    /// The joints that move the TCP to `position`, pointing down, and turn it by `yaw_delta`
    /// about the vertical. The TCP lies on the last joint's axis, so the turn is that joint
    /// alone: the IK solves the position at the current yaw and the wrist adds the turn.
    /// Solving the turn by IK would spread it over the whole arm and, step after step, drift
    /// the posture into the joint limits, where the arm can no longer follow its goals.
    pub fn move_tcp(
        &self,
        q0: &Joints,
        position: &Vector3<f64>,
        yaw_delta: f64,
        rest: &Joints,
    ) -> IkSolution {
        let yaw = yaw_of(&self.tcp(q0).rotation);
        let target = Isometry3::from_parts((*position).into(), pointing_down(yaw));
        // The wrist keeps its winding: pulling it towards rest would turn the whole arm.
        let mut rest = *rest;
        rest[DOF - 1] = q0[DOF - 1];
        let mut sol = self.solve_ik(q0, &target, &rest);
        sol.joints[DOF - 1] += WRIST_YAW_SIGN * yaw_delta;
        sol
    }
}

/// TCP yaw per radian of the last joint (its axis points up through the TCP, which points down).
const WRIST_YAW_SIGN: f64 = 1.0;

/// The TCP orientation pointing down (roll = pi, pitch = 0) at `yaw`.
pub fn pointing_down(yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), PI)
}

/// Yaw of a TCP rotation (angle of its x axis in the base xy plane).
pub fn yaw_of(rotation: &UnitQuaternion<f64>) -> f64 {
    let x = rotation * Vector3::x();
    x.y.atan2(x.x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    const INITIAL: Joints = [0.0, 2.356, 0.0, 4.712, 0.0, 2.356, 0.0];

    #[test]
    fn initial_pose_points_down_in_front() {
        let k = ArmKinematics::default();
        let tcp = k.tcp(&INITIAL);
        let p = tcp.translation.vector;
        assert!(
            (p - Vector3::new(0.51, -0.0098, 0.0817)).norm() < 2e-3,
            "{p}"
        );
        let z = tcp.rotation * Vector3::z();
        assert!((z + Vector3::z()).norm() < 1e-2, "{z}");
        // Candle pose: straight up, 1.2603 m total length.
        let up = k.tcp(&[PI; 7]).translation.vector;
        assert!(
            (up.z - 1.2603).abs() < 1e-4 && up.xy().norm() < 0.02,
            "{up}"
        );
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let k = ArmKinematics::default();
        let j = k.jacobian(&INITIAL);
        let p0 = k.tcp(&INITIAL).translation.vector;
        for i in 0..DOF {
            let mut q = INITIAL;
            q[i] += 1e-6;
            let d = (k.tcp(&q).translation.vector - p0) / 1e-6;
            assert!((d - j.fixed_view::<3, 1>(0, i)).norm() < 1e-4, "joint {i}");
        }
    }

    #[test]
    fn ik_reaches_workspace_targets_within_1cm() {
        let k = ArmKinematics::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut q = INITIAL;
        let mut yaw = 0.0;
        for _ in 0..100 {
            let p = Vector3::new(
                rng.random_range(0.275..0.625),
                rng.random_range(-0.175..0.175),
                rng.random_range(-0.25..0.3),
            );
            // The agent turns by at most 45 degrees per step.
            yaw += rng.random_range(-PI / 4.0..PI / 4.0);
            let target = Isometry3::from_parts(p.into(), pointing_down(yaw));
            let sol = k.solve_ik(&q, &target, &INITIAL);
            let reached = k.tcp(&sol.joints);
            assert!(
                (reached.translation.vector - p).norm() < 0.01,
                "target {p}: error {}",
                sol.position_error
            );
            assert!(
                sol.rotation_error < 0.05,
                "rotation error {} at {p} yaw {yaw} from {q:?} to {:?}",
                sol.rotation_error,
                sol.joints
            );
            for i in 0..DOF {
                assert!(sol.joints[i] >= LOWER[i] && sol.joints[i] <= UPPER[i]);
            }
            q = sol.joints;
        }
    }

    #[test]
    fn move_tcp_turns_the_wrist_only() {
        let k = ArmKinematics::default();
        let start = k.tcp(&INITIAL);
        let p = start.translation.vector + Vector3::new(0.05, -0.03, -0.04);
        let sol = k.move_tcp(&INITIAL, &p, 0.6, &INITIAL);
        let reached = k.tcp(&sol.joints);
        assert!((reached.translation.vector - p).norm() < 1e-3);
        let turned = yaw_of(&reached.rotation) - yaw_of(&start.rotation);
        assert!((turned - 0.6).abs() < 1e-3, "turned {turned}");
        assert!(
            reached
                .rotation
                .angle_to(&pointing_down(yaw_of(&reached.rotation)))
                < 1e-3
        );
    }

    #[test]
    fn yaw_round_trips() {
        for yaw in [-3.0, -1.0, 0.0, 0.5, 2.5] {
            assert!((yaw_of(&pointing_down(yaw)) - yaw).abs() < 1e-9);
        }
    }
}
