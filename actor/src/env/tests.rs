use super::*;
use crate::scripted;
use types::config::env::RandomizeConfig;

fn env(seed: u64) -> GraspEnv {
    GraspEnv::new(EnvConfig::default(), seed).unwrap()
}

fn random_actions(n: usize, seed: u64) -> Vec<[f32; ACTION_DIM]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)))
        .collect()
}

#[test]
fn seeded_episodes_are_identical() {
    let actions = random_actions(15, 5);
    let run = |e: &mut GraspEnv| {
        let first = e.reset(Some(42));
        let mut out = vec![first.newest().vector.clone()];
        for a in &actions {
            let r = e.step(*a);
            out.push(r.obs.newest().vector.clone());
            out.push(vec![r.reward]);
            out.push(
                (0..e.sim().rocks.len())
                    .flat_map(|i| e.sim().rock_position(i).as_slice().to_vec())
                    .collect(),
            );
        }
        out
    };
    let mut a = env(1);
    let mut b = env(2);
    let ra = run(&mut a);
    assert_eq!(ra, run(&mut b), "different envs, same episode seed");
    assert_eq!(ra, run(&mut a), "same env again");
    let rocks = |e: &GraspEnv| e.sim().rock_position(0);
    let mut c = env(3);
    c.reset(Some(42));
    let same = rocks(&c);
    c.reset(Some(43));
    assert_ne!(same, rocks(&c), "another seed gives another episode");
}

#[test]
fn observation_layout_and_truncation() {
    let mut cfg = EnvConfig::default();
    cfg.physics.max_episode_steps = 5;
    cfg.randomize.joint_noise = false;
    let mut e = GraspEnv::new(cfg, 9).unwrap();
    let obs = e.observation().clone();
    assert_eq!(obs.frames.len(), 2);
    assert_eq!(
        obs.frames[0], obs.frames[1],
        "first frame repeated after reset"
    );
    let p = &obs.newest().vector;
    assert_eq!(p.len(), PROPRIO_DIM);
    assert_eq!(p[0], 1.0, "gripper starts open");
    assert!(
        (p[1] - 0.51).abs() < 0.01 && (p[3] - 0.082).abs() < 0.01,
        "{p:?}"
    );
    // Pointing down: rotation x column (1, 0, 0), y column (0, -1, 0).
    assert!(
        (p[4] - 1.0).abs() < 1e-3 && (p[8] + 1.0).abs() < 1e-3,
        "{p:?}"
    );
    let mut last = None;
    for k in 0..5 {
        let r = e.step([-1.0, 0.3, 0.0, -0.5, 0.2]);
        assert_eq!(
            r.obs.frames[1],
            if k == 0 {
                obs.frames[0].clone()
            } else {
                last.clone().unwrap()
            }
        );
        assert_eq!(r.obs.newest().vector[0], -1.0, "closed");
        assert!(!r.terminated);
        assert_eq!(r.truncated, k == 4);
        last = Some(r.obs.frames[0].clone());
    }
}

#[test]
fn actions_move_the_tcp_and_clip_to_workspace() {
    let mut e = env(4);
    let before = e.sim().robot.tcp().translation.vector;
    e.step([1.0, 0.5, 0.0, 0.0, 0.0]);
    let after = e.sim().robot.tcp().translation.vector;
    assert!(
        (after - before - Vector3::new(0.05, 0.0, 0.0)).norm() < 0.01,
        "{before} -> {after}"
    );
    for _ in 0..8 {
        e.step([1.0, 0.0, 0.0, 1.0, f32::NAN]);
    }
    let top = e.sim().robot.tcp().translation.vector;
    assert!(
        (top.z - 0.33).abs() < 0.01,
        "clipped at the workspace top: {top}"
    );
}

#[test]
fn scripted_policy_grasps_and_lifts() {
    let mut e = env(0);
    let report = scripted::evaluate(
        &mut e,
        crate::curriculum::EvalProtocol::Final,
        6,
        1000,
        false,
    );
    println!("{report:?}");
    assert!(report.success_rate.value >= 0.8, "{report:?}");
}

#[test]
fn grasped_rock_is_held_by_the_fingers_while_moving() {
    let mut cfg = EnvConfig::default();
    // Unreachable success height: the episode goes on after the lift.
    cfg.curriculum.lift_mode = types::config::env::LiftMode::Incremental;
    cfg.curriculum.lift_height_max = 1.0;
    let mut e = GraspEnv::new(cfg, 21).unwrap();
    let mut policy = scripted::ScriptedPolicy::default();
    let mut lifted_at = None;
    for t in 0..40 {
        let r = e.step(policy.act(&e));
        if r.info.lift > 0.15 && lifted_at.is_none() {
            lifted_at = Some(t);
        }
        if lifted_at.is_some() {
            break;
        }
    }
    assert!(lifted_at.is_some(), "never lifted");
    let target = (0..e.sim().rocks.len())
        .max_by(|&a, &b| e.sim().rock_lift(a).total_cmp(&e.sim().rock_lift(b)))
        .unwrap();
    // Carry it around: sideways, turn, and back.
    for a in [
        [-1.0, 0.5, 0.5, 0.0, 0.0],
        [-1.0, -0.5, -1.0, 0.0, 0.5],
        [-1.0, 0.0, 0.5, 0.0, -0.5],
        [-1.0, 0.0, 0.0, 0.0, 0.0],
    ] {
        e.step(a);
    }
    let sim = e.sim();
    let rock = sim.rock_position(target);
    let tcp = sim.robot.tcp().translation.vector.cast::<f32>();
    assert!(
        sim.rock_lift(target) > 0.1,
        "dropped: lift {}",
        sim.rock_lift(target)
    );
    assert!((rock - tcp).norm() < 0.06, "rock {rock} far from tcp {tcp}");
    let c = sim.rock_contact(target);
    assert!(
        c.links[..3].iter().filter(|&&b| b).count() >= 2,
        "held by fingers: {:?}",
        c.links
    );
    let angles = sim.robot.finger_angles(&sim.world.bodies);
    assert!(
        angles.iter().filter(|&&a| a < 1.25).count() >= 2,
        "fingers stopped at the rock, not closed: {angles:?}"
    );
}

#[test]
fn bad_config_is_rejected() {
    let mut cfg = EnvConfig::default();
    cfg.physics.dt = 0.0;
    let e = GraspEnv::new(cfg, 0).err().expect("rejected");
    assert!(e.to_string().contains("env.physics.dt"), "{e}");
}

#[test]
fn randomisation_switches_off_piece_by_piece() {
    let mut cfg = EnvConfig {
        randomize: types::config::env::RandomizeConfig::none(),
        ..Default::default()
    };
    let mut e = GraspEnv::new(cfg.clone(), 0).unwrap();
    let world = |e: &GraspEnv| {
        (
            e.sim().gravity_z,
            e.sim().rock_position(0),
            e.sim().terrain.height_at(0.3, 0.2),
        )
    };
    let a = world(&e);
    e.reset(Some(77));
    assert_eq!(a, world(&e), "nothing random left");
    assert_eq!(a.0, -1.625);
    // Gravity alone back on: only it changes between seeds.
    cfg.randomize.gravity = true;
    let mut e = GraspEnv::new(cfg, 0).unwrap();
    let b = world(&e);
    e.reset(Some(78));
    let c = world(&e);
    assert_ne!(b.0, c.0);
    assert_eq!(b.2, c.2, "same terrain");
    // Same spawn; the settled rest differs only by how it rolled under the other gravity.
    assert!((b.1 - c.1).norm() < 0.02, "{} vs {}", b.1, c.1);
}

#[test]
fn random_actions_keep_the_world_finite() {
    let mut e = env(8);
    for a in random_actions(250, 3) {
        let r = e.step(a);
        assert!(r.obs.newest().vector.iter().all(|v| v.is_finite()) && r.reward.is_finite());
        if r.terminated || r.truncated {
            e.reset(None);
        }
    }
    for i in 0..e.sim().rocks.len() {
        let p = e.sim().rock_position(i);
        assert!(
            p.iter().all(|v| v.is_finite()) && p.z > -1.0,
            "rock {i} at {p}"
        );
    }
}

/// From every corner of the workspace (and with the wrist wound up), the arm can move back:
/// the IK never leaves it stuck where a policy's actions have driven it. Near full extension
/// the joint speed limit may cut a step short, so half the way is enough.
#[test]
fn arm_leaves_every_workspace_corner() {
    for corner in 0..8u32 {
        for yaw in [0.0f32, 1.0, -1.0] {
            let mut e = env(7);
            e.reset(Some(3));
            let s = |bit: u32| {
                if corner & (1 << bit) != 0 {
                    1.0f32
                } else {
                    -1.0
                }
            };
            for _ in 0..15 {
                e.step([1.0, s(0), s(1), s(2), yaw]);
            }
            let at = e.sim().robot.tcp().translation.vector;
            e.step([1.0, -s(0) * 0.5, -s(1) * 0.5, -s(2) * 0.5, 0.0]);
            let moved = e.sim().robot.tcp().translation.vector - at;
            let wanted = Vector3::new(-s(0), -s(1), -s(2)).cast::<f64>() * 0.05;
            let along = moved.dot(&wanted) / wanted.norm();
            let across = (moved - wanted.normalize() * along).norm();
            assert!(
                along > 0.5 * wanted.norm() && across < 0.02,
                "corner {corner}, yaw {yaw}: at {at}, moved {moved} instead of {wanted}"
            );
        }
    }
}

/// Driving the hand straight down into a hill: the arm stops at the ground instead of
/// passing through it; on the flat nominal ground it reaches the workspace floor.
#[test]
fn arm_stops_at_a_hill_instead_of_entering_it() {
    let cfg = EnvConfig {
        randomize: RandomizeConfig::none(),
        ..Default::default()
    };
    let down = [1.0, 0.0, 0.0, -1.0, 0.0];
    let lowest = |e: &mut GraspEnv| {
        let mut lowest_clearance = f64::INFINITY;
        for _ in 0..8 {
            e.step(down);
            lowest_clearance = lowest_clearance.min(e.sim.ground_clearance(&e.sim.robot.joints));
        }
        (e.sim.robot.tcp().translation.z, lowest_clearance)
    };
    let mut flat = GraspEnv::new(cfg.clone(), 3).unwrap();
    let (flat_z, _) = lowest(&mut flat);
    let floor = (cfg.action.workspace_center[2] - cfg.action.workspace_size[2] / 2.0) as f64;
    assert!(
        (flat_z - floor).abs() < 0.01,
        "flat ground: TCP at {flat_z}, floor {floor}"
    );

    let mut hill = GraspEnv::new(cfg, 3).unwrap();
    for h in &mut hill.sim.terrain.heights {
        *h += 0.12;
    }
    let start = hill.sim.ground_clearance(&hill.sim.robot.joints);
    assert!(
        start > 0.0,
        "the raised ground is still below the arm at the start ({start})"
    );
    let (hill_z, clearance) = lowest(&mut hill);
    assert!(
        clearance >= -0.005,
        "a link went {clearance} m into the hill"
    );
    assert!(
        hill_z > flat_z + 0.05,
        "stopped at {hill_z}, the floor is at {flat_z}"
    );
}

/// §4.2: the number of rocks is randomised, 1 to `rocks.count`, unless switched off.
#[test]
fn rock_count_is_drawn_from_one_to_the_most() {
    let counts = |cfg: EnvConfig| {
        let mut e = GraspEnv::new(cfg, 0).unwrap();
        (0..24)
            .map(|s| {
                e.reset(Some(s));
                e.sim().rocks.len()
            })
            .collect::<std::collections::BTreeSet<_>>()
    };
    assert_eq!(counts(EnvConfig::default()), (1..=4).collect());
    let mut fixed = EnvConfig::default();
    fixed.randomize.rock_count = false;
    assert_eq!(counts(fixed), [4].into());
}

/// `privileged_critic`: each estimated-state frame ends with the true object state in
/// training, and with NaN in evaluation (a policy that read it would fail visibly).
#[test]
fn privileged_tail_is_the_true_state_in_training_and_nan_in_evaluation() {
    use types::config::vision::ObservationKind;
    use types::obs::OBJECT_STATE_DIM;
    let mut cfg = EnvConfig::default();
    cfg.vision.observation = ObservationKind::EstimatedState;
    cfg.vision.perception = Some(crate::env::shipped_perception());
    cfg.vision.privileged_critic = true;
    let mut e = GraspEnv::new(cfg, 4).unwrap();
    let seen = PROPRIO_DIM + OBJECT_STATE_DIM;
    let first_step = |e: &mut GraspEnv| {
        e.reset(Some(8));
        let r = e.step([1.0, 0.3, 0.0, -0.2, 0.0]);
        r.obs.newest().vector.clone()
    };
    let v = first_step(&mut e);
    assert_eq!(v.len(), seen + OBJECT_STATE_DIM);
    assert_eq!(v[seen..], e.object_state()[..]);
    e.set_evaluation(Some(crate::curriculum::EvalProtocol::Final));
    let v = first_step(&mut e);
    assert!(v[..seen].iter().all(|x| x.is_finite()));
    assert!(v[seen..].iter().all(|x| x.is_nan()));

    // Octree frames (the end-to-end agent's): proprioception, then the privileged tail.
    let mut cfg = EnvConfig::default();
    cfg.vision.privileged_critic = true;
    let mut e = GraspEnv::new(cfg, 4).unwrap();
    let v = first_step(&mut e);
    assert_eq!(v.len(), PROPRIO_DIM + OBJECT_STATE_DIM);
    assert_eq!(v[PROPRIO_DIM..], e.object_state()[..]);
    assert!(matches!(e.observation().newest().visual, Visual::Octree(_)));
    e.set_evaluation(Some(crate::curriculum::EvalProtocol::Final));
    assert!(first_step(&mut e)[PROPRIO_DIM..].iter().all(|x| x.is_nan()));
}
