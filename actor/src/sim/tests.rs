use super::*;
use rand::SeedableRng;
use types::config::env::EnvConfig;

const Q0: Joints = [0.0, 2.356, 0.0, 4.712, 0.0, 2.356, 0.0];

fn world(seed: u64) -> SimWorld {
    let cfg = EnvConfig::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    SimWorld::build(&cfg, &mut rng, Q0)
}

#[test]
fn gravity_is_lunar() {
    let s = world(1);
    assert!((s.gravity_z + 1.625).abs() < 0.05, "{}", s.gravity_z);
}

#[test]
fn free_fall_follows_lunar_gravity() {
    let mut s = world(2);
    // Lift rock 0 well above everything and let it drop for 0.5 s.
    let start = Vector3::new(0.5, 0.3, 0.5);
    s.set_rock_pose(0, start, UnitQuaternion::identity());
    s.world.bodies[s.rocks[0].body].set_linvel(Vector::ZERO, true);
    s.world.bodies[s.rocks[0].body].set_angvel(Vector::ZERO, true);
    let steps = 100;
    for _ in 0..steps {
        s.step(Q0);
    }
    let t = steps as f32 * s.world.integration_parameters.dt;
    let expected = start.z + 0.5 * s.gravity_z * t * t;
    let z = s.rock_position(0).z;
    // Linear damping 0.1/s changes the drop by well under a millimetre here.
    assert!((z - expected).abs() < 0.003, "z {z}, expected {expected}");
    let p = s.rock_position(0);
    assert!((p.xy() - start.xy()).norm() < 1e-4);
}

#[test]
fn rocks_rest_on_the_terrain_and_stay_put() {
    let mut s = world(3);
    let before: Vec<_> = (0..s.rocks.len()).map(|i| s.rock_position(i)).collect();
    for (i, &p) in before.iter().enumerate() {
        let ground = s.terrain.height_at(p.x, p.y);
        assert!(
            p.z > ground - 0.01 && p.z < ground + 0.05,
            "rock {i} at {p}, ground {ground}"
        );
    }
    for _ in 0..400 {
        s.step(Q0);
    }
    for (i, b) in before.iter().enumerate() {
        let moved = (s.rock_position(i) - b).norm();
        assert!(moved < 0.005, "rock {i} moved {moved} m");
    }
}

#[test]
fn open_fingers_stay_open_and_close_on_command() {
    let mut s = world(4);
    let open = s.robot.finger_angles(&s.world.bodies);
    for a in open {
        assert!((a - 0.2).abs() < 0.05, "{open:?}");
    }
    s.robot.command_gripper(true);
    for _ in 0..100 {
        s.step(Q0);
    }
    let closed = s.robot.finger_angles(&s.world.bodies);
    for a in closed {
        assert!((a - 1.3).abs() < 0.05, "{closed:?}");
    }
}

#[test]
fn grasp_needs_two_links_with_opposing_normals() {
    let mut c = RockContact::default();
    assert!(!c.opposing(std::f32::consts::PI / 8.0) && !c.finger_touch());
    c.links[0] = true;
    c.normals[0] = Vector3::x();
    assert!(c.finger_touch() && !c.opposing(0.3), "one link is no grasp");
    c.links[1] = true;
    c.normals[1] = Vector3::new(1.0, 0.3, 0.0).normalize(); // 16.7 degrees apart
    assert!(!c.opposing(0.3) && c.opposing(0.2));
    c.normals[1] = -Vector3::x();
    assert!(c.opposing(std::f32::consts::PI / 8.0));
    // The hand alone does not count as a finger touch.
    let hand = RockContact {
        links: [false, false, false, true],
        ..Default::default()
    };
    assert!(!hand.finger_touch());
}
