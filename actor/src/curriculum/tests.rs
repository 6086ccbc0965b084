use super::*;

fn far() -> ObjectState {
    ObjectState {
        tcp_distance: 1.0,
        ..Default::default()
    }
}
fn near() -> ObjectState {
    ObjectState {
        tcp_distance: 0.05,
        ..Default::default()
    }
}
fn touched() -> ObjectState {
    ObjectState {
        touched: true,
        ..near()
    }
}
fn grasped(lift: f32) -> ObjectState {
    ObjectState {
        grasped: true,
        lift,
        ..touched()
    }
}
const MOVING: f32 = 1.0;

fn close(a: f32, b: f32) -> bool {
    (a - b).abs() < 1e-5
}

#[test]
fn stages_pay_once_in_order() {
    let mut c = Curriculum::new(CurriculumConfig::default());
    assert!(close(c.step(&[far()], MOVING).reward, -0.1));
    // Touching without having reached first pays Reach and Touch together (1 + 8).
    let o = c.step(&[touched()], MOVING);
    assert!(close(o.reward, 1.0 + 8.0 - 0.1), "{}", o.reward);
    assert_eq!(o.stages, Stages(0b0011));
    assert!(
        close(c.step(&[touched()], MOVING).reward, -0.1),
        "paid twice"
    );
    // Grasp (64), then Lift at the dynamic height 7.5 cm with a zero success rate (512).
    assert!(close(c.step(&[grasped(0.01)], MOVING).reward, 64.0 - 0.1));
    let o = c.step(&[grasped(0.074)], MOVING);
    assert!(!o.success && close(o.reward, -0.1));
    let o = c.step(&[grasped(0.076)], MOVING);
    assert!(
        o.success && close(o.reward, 512.0),
        "no persistent reward on success: {}",
        o.reward
    );
    assert_eq!(o.stages.count(), 4);
    // Thesis example: stage 3 in a 100-step episode totals -10 + 1 + 8 + 64 = 63.
    let mut c = Curriculum::new(CurriculumConfig::default());
    let mut total = 0.0;
    for t in 0..100 {
        total += c
            .step(&[if t == 50 { grasped(0.0) } else { far() }], MOVING)
            .reward;
    }
    assert!((total - 63.0).abs() < 1e-3, "{total}");
}

#[test]
fn later_stage_needs_the_earlier_ones() {
    let mut c = Curriculum::new(CurriculumConfig::default());
    // Grasped far from the TCP (no Reach) earns nothing.
    let o = c.step(
        &[ObjectState {
            tcp_distance: 0.5,
            touched: true,
            grasped: true,
            lift: 0.2,
        }],
        MOVING,
    );
    assert_eq!(o.stages, Stages(0));
    assert!(close(o.reward, -0.1));
}

fn schedule(s: PersistentSchedule) -> Curriculum {
    Curriculum::new(CurriculumConfig {
        persistent_schedule: s,
        ..Default::default()
    })
}

fn penalty_at(c: &mut Curriculum, t: u64) -> f32 {
    c.set_training_step(t);
    c.persistent_reward()
}

#[test]
fn linear_penalty_adds_the_initial_value_every_interval() {
    let mut c = schedule(PersistentSchedule::Linear);
    for (t, want) in [
        (0u64, -0.1),
        (62_500, -0.1),
        (124_999, -0.1),
        (125_000, -0.2),
        (249_999, -0.2),
        (250_000, -0.3),
        (374_999, -0.3),
        (375_000, -0.4),
        (500_000, -0.5),
    ] {
        let got = penalty_at(&mut c, t);
        assert!(close(got, want), "linear at {t}: {got}");
    }
}

#[test]
fn exponential_penalty_doubles_every_interval() {
    let mut c = schedule(PersistentSchedule::Exponential);
    for (t, want) in [
        (0u64, -0.1),
        (62_500, -0.1),
        (124_999, -0.1),
        (125_000, -0.2),
        (249_999, -0.2),
        (250_000, -0.4),
        (374_999, -0.4),
        (375_000, -0.8),
        (500_000, -1.6),
    ] {
        let got = penalty_at(&mut c, t);
        assert!(close(got, want), "exponential at {t}: {got}");
    }
    for p in [EvalProtocol::Periodic, EvalProtocol::Final] {
        c.set_evaluation(Some(p));
        assert!(
            close(c.persistent_reward(), -0.1),
            "{p:?} evaluation uses the initial value"
        );
    }
}

#[test]
fn ramp_penalties_grow_between_the_steps() {
    let mut lin = schedule(PersistentSchedule::LinearRamp);
    let mut exp = schedule(PersistentSchedule::ExponentialRamp);
    for (t, l, e) in [
        (0u64, -0.1, -0.1),
        (62_500, -0.15, -0.141_421_36),
        (125_000, -0.2, -0.2),
        (250_000, -0.3, -0.4),
    ] {
        let (gl, ge) = (penalty_at(&mut lin, t), penalty_at(&mut exp, t));
        assert!(close(gl, l) && close(ge, e), "ramps at {t}: {gl} {ge}");
    }
    let mut con = schedule(PersistentSchedule::Constant);
    assert!(close(penalty_at(&mut con, 400_000), -0.1));
}

#[test]
fn final_protocol_judges_dynamic_lift_at_full_height() {
    let mut c = Curriculum::new(CurriculumConfig::default());
    // Low success rate: 1 in 100 episodes.
    for i in 0..100 {
        c.end_episode(i == 0);
    }
    let training = c.required_lift_height();
    assert!(close(training, 0.075 + 0.075 * 0.01 / 0.33), "{training}");
    c.set_evaluation(Some(EvalProtocol::Periodic));
    assert!(
        close(c.required_lift_height(), training),
        "periodic follows the curriculum"
    );
    c.set_evaluation(Some(EvalProtocol::Final));
    assert!(close(c.required_lift_height(), 0.15));
    // A grasp at 8 cm succeeds in training but not under the final protocol.
    let lifted = |c: &mut Curriculum| {
        c.reset(&[grasped(0.0)]);
        c.step(&[grasped(0.0)], MOVING);
        c.step(&[grasped(0.08)], MOVING).success
    };
    assert!(!lifted(&mut c));
    c.set_evaluation(Some(EvalProtocol::Periodic));
    assert!(lifted(&mut c));
    c.set_evaluation(None);
    assert!(lifted(&mut c));
    // Zero success rate: exactly the minimum in training and periodic evaluation.
    let mut c = Curriculum::new(CurriculumConfig::default());
    c.set_evaluation(Some(EvalProtocol::Periodic));
    assert!(close(c.required_lift_height(), 0.075));
    c.set_evaluation(Some(EvalProtocol::Final));
    assert!(close(c.required_lift_height(), 0.15));
}

#[test]
fn final_protocol_drops_single_object_focus() {
    let cfg = CurriculumConfig {
        single_object_after: Some(StageName::Touch),
        ..Default::default()
    };
    let grasp_other = |protocol| {
        let mut c = Curriculum::new(cfg.clone());
        c.set_evaluation(protocol);
        c.step(&[touched(), far()], MOVING);
        c.step(&[touched(), grasped(0.0)], MOVING).stages.count()
    };
    assert_eq!(grasp_other(None), 2, "training keeps the focus");
    assert_eq!(grasp_other(Some(EvalProtocol::Periodic)), 2);
    assert_eq!(grasp_other(Some(EvalProtocol::Final)), 3);
}

#[test]
fn dynamic_lift_height_follows_success_rate() {
    let mut c = Curriculum::new(CurriculumConfig::default());
    assert!(close(c.required_lift_height(), 0.075));
    // 1 success in the first 10 episodes: rate 0.1 -> 0.075 + 0.075 * 0.1 / 0.33.
    for i in 0..10 {
        c.end_episode(i == 0);
    }
    assert!(close(c.success_rate.value, 0.1));
    assert!(close(c.required_lift_height(), 0.075 + 0.075 * 0.1 / 0.33));
    // Fill the 100-episode warm-up with successes: plain mean (1 + 90) / 100.
    for _ in 10..100 {
        c.end_episode(true);
    }
    assert!(close(c.success_rate.value, 0.91));
    assert!(close(c.required_lift_height(), 0.15), "saturates at 15 cm");
    // From episode 101 on: EMA with alpha 0.01.
    c.end_episode(false);
    assert!(close(c.success_rate.value, 0.91 * 0.99));
    // Evaluation episodes do not count.
    for p in [EvalProtocol::Periodic, EvalProtocol::Final] {
        c.set_evaluation(Some(p));
        c.end_episode(false);
        assert!(close(c.success_rate.value, 0.91 * 0.99));
    }
}

#[test]
fn incremental_lift_pays_tenths_once() {
    let cfg = CurriculumConfig {
        lift_mode: LiftMode::Incremental,
        ..Default::default()
    };
    let mut c = Curriculum::new(cfg);
    c.step(&[grasped(0.0)], MOVING); // Reach + Touch + Grasp
    let r = |c: &mut Curriculum, lift: f32| c.step(&[grasped(lift)], MOVING).reward + 0.1;
    assert!(close(r(&mut c, 0.05), 0.0), "below 40% of 15 cm");
    assert!(close(r(&mut c, 0.061), 0.4 * 512.0));
    assert!(close(r(&mut c, 0.061), 0.0), "once");
    assert!(close(r(&mut c, 0.091), 0.2 * 512.0), "60%: two more tenths");
    assert!(close(r(&mut c, 0.08), 0.0), "going down pays nothing");
    let o = c.step(&[grasped(0.151)], MOVING);
    assert!(o.success && close(o.reward, 0.4 * 512.0), "{}", o.reward);
}

#[test]
fn single_object_focus_after_touch() {
    let cfg = CurriculumConfig {
        single_object_after: Some(StageName::Touch),
        ..Default::default()
    };
    let mut c = Curriculum::new(cfg);
    let o = c.step(&[touched(), far()], MOVING);
    assert_eq!((o.stages.count(), o.object), (2, Some(0)));
    // Grasping the other object does not count ...
    let o = c.step(&[touched(), grasped(0.0)], MOVING);
    assert_eq!(o.stages.count(), 2);
    // ... the focused one does.
    let o = c.step(&[grasped(0.0), far()], MOVING);
    assert_eq!((o.stages.count(), o.object), (3, Some(0)));
    // Without focus any object will do.
    let mut c = Curriculum::new(CurriculumConfig::default());
    c.step(&[touched(), far()], MOVING);
    let o = c.step(&[touched(), grasped(0.0)], MOVING);
    assert_eq!((o.stages.count(), o.object), (3, Some(1)));
}

#[test]
fn arm_stuck_after_twenty_still_steps() {
    let mut c = Curriculum::new(CurriculumConfig::default());
    let still = 0.05; // < pi/32
    for _ in 0..19 {
        assert!(!c.step(&[far()], still).arm_stuck);
    }
    let o = c.step(&[far()], still);
    assert!(o.arm_stuck && close(o.reward, -0.1 - 0.001));
    c.reset(&[far()]);
    for _ in 0..19 {
        c.step(&[far()], still);
    }
    assert!(
        !c.step(&[far()], 0.2).arm_stuck,
        "one real move resets the window"
    );
}

/// A run that relaxed the arm-stuck rule (the presets: 100k steps) is judged by the thesis'
/// rule in a final evaluation, by its own in training and periodic evaluations.
#[test]
fn final_protocol_applies_the_thesis_arm_stuck_rule() {
    let relaxed = CurriculumConfig {
        arm_stuck_steps: 100_000,
        arm_stuck_threshold: 0.01,
        ..CurriculumConfig::default()
    };
    let still = 0.05; // under the thesis' pi/32, above the relaxed threshold
    let stuck_at = |protocol: Option<EvalProtocol>| {
        let mut c = Curriculum::new(relaxed.clone());
        c.set_evaluation(protocol);
        c.reset(&[far()]);
        (1..=200).find(|_| c.step(&[far()], still).arm_stuck)
    };
    assert_eq!(stuck_at(Some(EvalProtocol::Final)), Some(20));
    assert_eq!(stuck_at(Some(EvalProtocol::Periodic)), None);
    assert_eq!(stuck_at(None), None);
}

#[test]
fn dense_reach_reward_pays_the_approach_until_reach() {
    let at = |d: f32| ObjectState {
        tcp_distance: d,
        ..Default::default()
    };
    let cfg = CurriculumConfig {
        reach_dense_reward: 5.0,
        ..Default::default()
    };
    let mut c = Curriculum::new(cfg);
    c.reset(&[at(0.5), at(0.9)]);
    // 0.5 -> 0.3: +5 * 0.2, plus the persistent -0.1.
    assert!(close(c.step(&[at(0.3), at(0.9)], MOVING).reward, 1.0 - 0.1));
    // Moving away costs as much.
    assert!(close(
        c.step(&[at(0.4), at(0.9)], MOVING).reward,
        -0.5 - 0.1
    ));
    // Reach (0.4 -> 0.05): the approach plus the stage reward; then no more shaping.
    assert!(close(
        c.step(&[at(0.05), at(0.9)], MOVING).reward,
        5.0 * 0.35 + 1.0 - 0.1
    ));
    assert!(close(c.step(&[at(0.5), at(0.9)], MOVING).reward, -0.1));
    // Off by default (the thesis).
    let mut sparse = Curriculum::new(CurriculumConfig::default());
    sparse.reset(&[at(0.5)]);
    assert!(close(sparse.step(&[at(0.3)], MOVING).reward, -0.1));
}

/// Two actors' curricula on the run's success rate: both require the height it gives, and
/// their own episodes no longer move it.
#[test]
fn actors_share_the_runs_success_rate() {
    let cfg = CurriculumConfig::default();
    let run = SuccessRate {
        episodes: 500,
        value: 0.33,
    };
    let mut actors = [Curriculum::new(cfg.clone()), Curriculum::new(cfg.clone())];
    for c in &mut actors {
        c.set_run_success_rate(run);
        c.end_episode(false);
        assert_eq!(c.success_rate, run);
        assert!((c.required_lift_height() - cfg.lift_height_max).abs() < 1e-6);
    }
    let mut own = Curriculum::new(cfg);
    own.end_episode(true);
    assert_eq!(
        own.success_rate.episodes, 1,
        "without the run's state an actor keeps its own"
    );
}
