use super::*;
use crate::env::GraspEnv;
use crate::record::capture;
use types::config::env::EvalProtocol;

const LIMITS: SessionLimits = SessionLimits {
    max_sessions: 2,
    max_frame_age: Duration::from_secs(2),
};

/// A freshly initialised export of `cfg`'s policy (torch seed 0), written under the temp dir.
fn export(cfg: &TrainConfig, name: &str) -> PathBuf {
    tch::manual_seed(0);
    let meta = nets::configured::policy_meta(cfg).unwrap();
    let policy = nets::policy::Policy::new(meta.clone(), tch::Device::Cpu).unwrap();
    let bytes = nets::policy::export_policy(policy.var_store(), &meta).unwrap();
    let path = std::env::temp_dir().join(format!(
        "lg-serve-{}-{name}.safetensors",
        std::process::id()
    ));
    std::fs::write(&path, bytes).unwrap();
    path
}

fn octree_config() -> TrainConfig {
    TrainConfig::parse("[learner]\nnet_arch = [64, 64]\n").unwrap()
}

/// The server, fed the simulator's own frames (depth with its noise, the cloud's colours, the
/// camera, the joints), answers exactly the simulator actor's deterministic actions.
#[test]
fn served_actions_are_the_simulator_actors_on_the_same_frames() {
    let cfg = octree_config();
    let file = export(&cfg, "same");
    let mut acting = ActingPolicy::for_run(&cfg, 0, 0.0).unwrap();
    acting.load_file(&file).unwrap();
    let mut engine = PolicyEngine::new(&cfg, &file, LIMITS).unwrap();
    let mut env = GraspEnv::new(cfg.env.clone(), 5).unwrap();
    env.set_evaluation(Some(EvalProtocol::Final));
    env.reset(Some(5));
    let now = Instant::now();
    for step in 0..6 {
        let action = clip_action(acting.act(env.observation(), true).unwrap());
        let (frame, depth, color) = capture(&mut env, "f", action, "episode".into(), step);
        let reply = engine.act(&frame.request(&depth, &color), now).unwrap();
        let served = reply.action.unwrap();
        assert_eq!(served.raw, action.to_vec(), "step {step}");
        let expected = if step == 0 {
            pb::StackState::Started
        } else {
            pb::StackState::Continued
        };
        assert_eq!(reply.stack, expected as i32);
        assert!(
            !reply.resampled && reply.points > 100,
            "{} points",
            reply.points
        );
        // The goal is the simulator's: the TCP plus the displacement, in the workspace.
        let (goal, yaw) = tcp_goal(
            &cfg.env.action,
            &env.sim().robot.tcp().translation.vector,
            &action,
        );
        assert_eq!(
            [served.goal_x, served.goal_y, served.goal_z],
            [goal.x, goal.y, goal.z]
        );
        assert_eq!(served.yaw, yaw);
        assert_eq!(
            served.dx,
            (action[1] * cfg.env.action.translation_scale) as f64
        );
        if env.step(action).terminated {
            break;
        }
    }
}

fn one_request(cfg: &TrainConfig, session: &str) -> pb::ActRequest {
    let mut env = GraspEnv::new(cfg.env.clone(), 9).unwrap();
    env.set_evaluation(Some(EvalProtocol::Final));
    env.reset(Some(9));
    let (frame, depth, color) = capture(&mut env, "f", [0.0; ACTION_DIM], session.into(), 0);
    frame.request(&depth, &color)
}

#[test]
fn stacks_restart_after_a_stale_frame_and_on_reset() {
    let cfg = octree_config();
    let mut engine = PolicyEngine::new(&cfg, &export(&cfg, "stale"), LIMITS).unwrap();
    let req = one_request(&cfg, "a");
    let t0 = Instant::now();
    let stack = |e: &mut PolicyEngine, at: Instant| e.act(&req, at).unwrap().stack;
    assert_eq!(stack(&mut engine, t0), pb::StackState::Started as i32);
    let within = t0 + Duration::from_millis(1900);
    assert_eq!(stack(&mut engine, within), pb::StackState::Continued as i32);
    let late = within + Duration::from_millis(2100);
    assert_eq!(
        stack(&mut engine, late),
        pb::StackState::RestartedStale as i32
    );
    assert!(engine.reset("a").unwrap());
    assert!(!engine.reset("a").unwrap());
    assert_eq!(stack(&mut engine, late), pb::StackState::Started as i32);
    assert_eq!(
        engine.reset("").unwrap_err().to_string().split(':').next(),
        Some("session_id")
    );
}

#[test]
fn a_frame_without_points_in_the_volume_is_refused_and_the_stack_kept() {
    let cfg = octree_config();
    let mut engine = PolicyEngine::new(&cfg, &export(&cfg, "empty"), LIMITS).unwrap();
    let req = one_request(&cfg, "a");
    let t0 = Instant::now();
    engine.act(&req, t0).unwrap();
    // The camera moved 10 m up (a wrong pose): every point falls outside the volume.
    let mut lost = req.clone();
    lost.camera_pose.as_mut().unwrap().z += 10.0;
    let e = engine.act(&lost, t0).unwrap_err();
    assert_eq!(e.reason(), "no_points");
    assert!(e.to_string().contains("camera_pose"), "{e}");
    // All holes: the same.
    let mut holes = req.clone();
    holes.depth.as_mut().unwrap().data = Some(pb::depth_image::Data::U16Mm(
        vec![0u8; 2 * cfg.env.vision.width * cfg.env.vision.height].into(),
    ));
    assert_eq!(engine.act(&holes, t0).unwrap_err().reason(), "no_points");
    // The session's stack survived both.
    assert_eq!(
        engine.act(&req, t0).unwrap().stack,
        pb::StackState::Continued as i32
    );
}

#[test]
fn another_camera_resolution_is_resampled_and_still_acts() {
    let cfg = octree_config();
    let mut engine = PolicyEngine::new(&cfg, &export(&cfg, "resample"), LIMITS).unwrap();
    let req = one_request(&cfg, "a");
    // The same frame at half the resolution (every other pixel, half the focal length).
    let d = req.depth.as_ref().unwrap();
    let (w, h) = (d.width as usize, d.height as usize);
    let Some(pb::depth_image::Data::F32M(bytes)) = &d.data else {
        unreachable!()
    };
    let mut half = Vec::new();
    for v in (0..h).step_by(2) {
        for u in (0..w).step_by(2) {
            half.extend_from_slice(&bytes[4 * (v * w + u)..4 * (v * w + u) + 4]);
        }
    }
    let mut small = req.clone();
    small.depth = Some(pb::DepthImage {
        width: (w / 2) as u32,
        height: (h / 2) as u32,
        data: Some(pb::depth_image::Data::F32M(half.into())),
    });
    // Colour as a camera sends it: 8 bits a channel.
    small.color = Some(pb::ColorImage {
        width: (w / 2) as u32,
        height: (h / 2) as u32,
        data: Some(pb::color_image::Data::Rgb8(
            vec![128u8; 3 * (w / 2) * (h / 2)].into(),
        )),
    });
    let k = small.intrinsics.as_mut().unwrap();
    (k.fx, k.fy, k.cx, k.cy) = (
        k.fx / 2.0,
        k.fy / 2.0,
        (w / 2) as f64 / 2.0 - 0.5,
        (h / 2) as f64 / 2.0 - 0.5,
    );
    let reply = engine.act(&small, Instant::now()).unwrap();
    assert!(reply.resampled);
    assert!(
        reply.filled > 0.0 && reply.filled <= 0.26,
        "{}",
        reply.filled
    );
    assert!(reply.points > 0);
}

#[test]
fn sessions_beyond_the_limit_forget_the_least_recently_used() {
    let cfg = octree_config();
    let mut engine = PolicyEngine::new(&cfg, &export(&cfg, "lru"), LIMITS).unwrap();
    let t0 = Instant::now();
    for (i, s) in ["a", "b", "c"].iter().enumerate() {
        engine
            .act(&one_request(&cfg, s), t0 + Duration::from_millis(i as u64))
            .unwrap();
    }
    assert_eq!((engine.sessions(), engine.sessions_evicted), (2, 1));
    assert!(!engine.reset("a").unwrap(), "the oldest went");
    assert!(engine.reset("c").unwrap());
}

#[test]
fn configs_a_robot_cannot_feed_fail_at_start_naming_the_field() {
    let state =
        TrainConfig::parse("[extractor]\nkind = \"flat\"\n[env.vision]\nobservation = \"state\"\n")
            .unwrap();
    let file = export(&octree_config(), "state");
    let e = PolicyEngine::new(&state, &file, LIMITS)
        .err()
        .unwrap()
        .to_string();
    assert!(e.starts_with("env.vision.observation = \"state\""), "{e}");
    // An export of another network than the config's.
    let other = TrainConfig::parse("[learner]\nnet_arch = [32]\n").unwrap();
    let e = PolicyEngine::new(&other, &file, LIMITS).err().unwrap();
    assert!(format!("{e:#}").contains("net_arch"), "{e:#}");
}
