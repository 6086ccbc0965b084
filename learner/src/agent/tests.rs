//! Cross-module tests: seeded determinism and exact checkpoint resumption.

use nets::policy::ExtractorSpec;
use tch::{nn, Device, Tensor};
use types::config::learner::{Algo, LearnerConfig};

use crate::agent::Agent;
use crate::bench::random_transitions;
use crate::buffer::ReplayBuffer;
use crate::checkpoint;

const OBS: usize = 6;

fn small(algo: Algo, seed: u64) -> Agent {
    small_averaged(algo, seed, 0.0)
}

/// [`small`] exporting the Polyak average of its policy (`learner.policy_average_tau`).
fn small_averaged(algo: Algo, seed: u64, policy_average_tau: f64) -> Agent {
    let cfg = LearnerConfig {
        algo,
        seed,
        net_arch: vec![32, 32],
        batch_size: 16,
        total_timesteps: 1000,
        policy_average_tau,
        ..Default::default()
    };
    Agent::new(cfg, ExtractorSpec::flat(OBS as i64), 5, Device::Cpu).unwrap()
}

fn buffer() -> ReplayBuffer {
    let mut b = ReplayBuffer::new(256, 9);
    random_transitions(256, OBS, 4)
        .into_iter()
        .for_each(|t| b.push(t));
    b
}

/// A deep copy of every variable and optimiser moment, by name.
fn state(a: &Agent) -> Vec<(String, Tensor)> {
    let mut out = Vec::new();
    let mut add = |p: &str, vs: &nn::VarStore| {
        let mut v: Vec<_> = vs
            .variables()
            .into_iter()
            .map(|(n, t)| (format!("{p}/{n}"), t))
            .collect();
        v.sort_by(|x, y| x.0.cmp(&y.0));
        out.extend(v);
    };
    add("actor", &a.actor_vs);
    add("critic", &a.critic_vs);
    add("target", &a.critic_target_vs);
    if let Some((vs, _)) = &a.actor_target {
        add("actor_target", vs);
    }
    if let Some(vs) = &a.policy_average {
        add("policy_average", vs);
    }
    out.push(("log_ent_coef".into(), a.log_ent_coef.detach()));
    out.extend(a.actor_opt.state_tensors("actor_opt"));
    out.extend(a.critic_opt.state_tensors("critic_opt"));
    out.into_iter()
        .map(|(n, t)| (n, t.detach().copy()))
        .collect()
}

fn assert_same(a: &Agent, b: &Agent) {
    let (sa, sb) = (state(a), state(b));
    assert_eq!(sa.len(), sb.len());
    for ((na, ta), (nb, tb)) in sa.iter().zip(&sb) {
        assert_eq!(na, nb);
        assert!(ta.equal(tb), "`{na}` differs");
    }
}

#[test]
fn seeded_update_is_deterministic() {
    for algo in [Algo::Tqc, Algo::Sac, Algo::Td3] {
        let (mut a, mut b) = (small(algo, 5), small(algo, 5));
        let sa = a.train(&mut buffer(), 4, 100).unwrap();
        let sb = b.train(&mut buffer(), 4, 100).unwrap();
        assert_eq!(sa, sb);
        assert_same(&a, &b);
        let mut c = small(algo, 6);
        let sc = c.train(&mut buffer(), 4, 100).unwrap();
        assert_ne!(
            sa.critic_loss, sc.critic_loss,
            "{algo:?}: another seed gives other updates"
        );
    }
}

#[test]
fn updates_change_networks_and_targets_slowly() {
    let mut a = small(Algo::Tqc, 1);
    let before = state(&a);
    a.train(&mut buffer(), 2, 0).unwrap();
    let after = state(&a);
    let changed = |prefix: &str| {
        before
            .iter()
            .zip(&after)
            .filter(|(x, _)| x.0.starts_with(prefix))
            .any(|(x, y)| !x.1.equal(&y.1))
    };
    assert!(
        changed("actor/") && changed("critic/") && changed("target/") && changed("log_ent_coef")
    );
    // tau = 4e-5: targets move by at most tau * |critic - target| per step.
    let (c, t) = (a.critic_vs.variables(), a.critic_target_vs.variables());
    let max_gap = (&c["q.0.weight"] - &t["q.0.weight"])
        .abs()
        .max()
        .double_value(&[]);
    assert!(max_gap > 0.0 && max_gap < 0.01, "{max_gap}");
}

#[test]
fn checkpoint_resume_gives_identical_next_updates() {
    for (algo, average) in [
        (Algo::Tqc, 0.0),
        (Algo::Sac, 0.0),
        (Algo::Td3, 0.0),
        (Algo::Tqc, 0.1),
    ] {
        let dir = std::env::temp_dir().join(format!(
            "learner-ckpt-test-{}-{}-{average}",
            std::process::id(),
            algo.name()
        ));
        let mut a = small_averaged(algo, 3, average);
        let mut buf_a = buffer();
        a.train(&mut buf_a, 3, 10).unwrap();
        let progress = checkpoint::Progress {
            num_timesteps: 10,
            episodes: 1,
        };
        checkpoint::save(&a, &progress, &dir).unwrap();
        let mut buf_b = buf_a.clone();
        let next_a = a.train(&mut buf_a, 3, 20).unwrap();

        let (mut b, manifest) = checkpoint::load(&dir, Device::Cpu).unwrap();
        assert_eq!(manifest.progress, progress);
        assert_eq!(checkpoint::trained_timesteps(&dir), Some(10));
        assert_eq!(b.n_updates, 3);
        let next_b = b.train(&mut buf_b, 3, 20).unwrap();
        assert_eq!(next_a, next_b, "{algo:?}");
        assert_same(&a, &b);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// `learner.policy_average_tau`: the export is the Polyak average of the actor's weights,
/// moved once per actor step, while the actor itself learns as without it.
#[test]
fn the_export_is_the_polyak_average_of_the_policy() {
    use nets::policy::Policy;
    let sorted = |vs: &nn::VarStore| {
        let mut v: Vec<_> = vs.variables().into_iter().collect();
        v.sort_by(|x, y| x.0.cmp(&y.0));
        v.into_iter()
            .map(|(n, t)| (n, t.copy()))
            .collect::<Vec<_>>()
    };
    let exported = |a: &Agent| {
        let p = Policy::from_safetensors(&a.export_policy().unwrap(), Device::Cpu).unwrap();
        sorted(p.var_store())
    };
    let (mut a, mut plain) = (small_averaged(Algo::Tqc, 4, 0.25), small(Algo::Tqc, 4));
    let mut average = sorted(&a.actor_vs);
    assert_eq!(
        exported(&a),
        average,
        "the average starts at the actor's weights"
    );
    let (mut buf, mut plain_buf) = (buffer(), buffer());
    for _ in 0..3 {
        a.train(&mut buf, 1, 0).unwrap();
        plain.train(&mut plain_buf, 1, 0).unwrap();
        for ((_, avg), (_, now)) in average.iter_mut().zip(sorted(&a.actor_vs)) {
            *avg = avg.lerp(&now, 0.25);
        }
    }
    let export = exported(&a);
    for ((name, got), (_, want)) in export.iter().zip(&average) {
        assert!(got.allclose(want, 1e-6, 1e-7, false), "`{name}`");
    }
    assert_ne!(export, sorted(&a.actor_vs), "the actor moved on");
    assert_eq!(sorted(&a.actor_vs), sorted(&plain.actor_vs));
    assert_eq!(exported(&plain), sorted(&plain.actor_vs));
}

#[test]
fn separate_critic_extractor_is_wired() {
    let cfg = LearnerConfig {
        share_features_extractor: false,
        net_arch: vec![16],
        batch_size: 8,
        ..Default::default()
    };
    let mut a = Agent::new(cfg, ExtractorSpec::flat(OBS as i64), 5, Device::Cpu).unwrap();
    assert!(a.critic.extractor.is_some() && a.critic_target.extractor.is_some());
    assert!(a
        .train(&mut buffer(), 2, 0)
        .unwrap()
        .critic_loss
        .is_finite());
}

/// An asymmetric critic (Pinto et al. 2018): the critics read all `OBS` values, the actor
/// only the first 4; training runs and a checkpoint brings the same agent back.
#[test]
fn asymmetric_critic_reads_what_the_actor_does_not() {
    use nets::extractor::ObsBatch;
    let cfg = LearnerConfig {
        share_features_extractor: false,
        net_arch: vec![16],
        batch_size: 8,
        total_timesteps: 1000,
        ..Default::default()
    };
    let actor = ExtractorSpec::flat_columns(&[0, 1, 2, 3]);
    let critic = Some(ExtractorSpec::flat(OBS as i64));
    let new = |cfg: LearnerConfig| {
        Agent::with_critic_extractor(cfg, actor.clone(), critic.clone(), 5, Device::Cpu)
    };
    let mut a = new(cfg.clone()).unwrap();
    assert_eq!(a.actor.extractor.features_dim(), 4);
    for vs in [&a.critic_vs, &a.critic_target_vs] {
        assert_eq!(
            vs.variables()["q.0.weight"].size(),
            vec![2, OBS as i64 + 5, 16]
        );
    }
    let clean = Tensor::randn([3, OBS as i64], (tch::Kind::Float, Device::Cpu));
    let changed = clean.copy();
    let _ = changed.narrow(1, 4, 2).fill_(9.0);
    let obs = |v: &Tensor| ObsBatch::flat(v.shallow_clone());
    let (pc, pd) = (
        a.actor.features(&obs(&clean)),
        a.actor.features(&obs(&changed)),
    );
    assert!(
        pc.equal(&pd),
        "the policy never reads the privileged columns"
    );
    let act = Tensor::zeros([3, 5], (tch::Kind::Float, Device::Cpu));
    let q = |v: &Tensor| {
        a.critic
            .forward(&a.critic.features(&obs(v), &Tensor::new()), &act)
    };
    assert!(!q(&clean).equal(&q(&changed)), "the critics do");

    let mut buf = buffer();
    a.train(&mut buf, 2, 0).unwrap();
    let dir = std::env::temp_dir().join(format!("learner-asym-test-{}", std::process::id()));
    let progress = checkpoint::Progress {
        num_timesteps: 10,
        episodes: 1,
    };
    checkpoint::save(&a, &progress, &dir).unwrap();
    let (b, _) = checkpoint::load(&dir, Device::Cpu).unwrap();
    assert_eq!(b.critic_extractor, critic);
    assert_same(&a, &b);
    std::fs::remove_dir_all(&dir).unwrap();

    let shared = LearnerConfig {
        share_features_extractor: true,
        ..cfg
    };
    let e = new(shared).err().unwrap();
    assert!(e.to_string().contains("share_features_extractor"), "{e}");
}

/// A warm start (`learner.init_policy`): the policy takes an export's weights even where its
/// extractor reads other columns; during `critic_warmup_steps` only the critics move.
#[test]
fn warm_start_copies_the_policy_and_critic_warmup_holds_it() {
    use nets::policy::Policy;
    let cfg = LearnerConfig {
        share_features_extractor: false,
        net_arch: vec![16],
        batch_size: 8,
        total_timesteps: 1000,
        critic_warmup_steps: 3,
        ..Default::default()
    };
    let source = small(Algo::Tqc, 7);
    let export = Policy::from_safetensors(&source.export_policy().unwrap(), Device::Cpu);
    // `small` has net_arch [32, 32]: another architecture is refused, naming the option.
    let mut a = Agent::new(cfg.clone(), ExtractorSpec::flat(OBS as i64), 5, Device::Cpu).unwrap();
    let e = a.warm_start(export.as_ref().unwrap()).unwrap_err();
    assert!(e.to_string().contains("learner.init_policy"), "{e}");

    let donor = Agent::new(
        LearnerConfig {
            seed: 9,
            ..cfg.clone()
        },
        ExtractorSpec::flat(OBS as i64),
        5,
        Device::Cpu,
    )
    .unwrap();
    let export = Policy::from_safetensors(&donor.export_policy().unwrap(), Device::Cpu).unwrap();
    let actor = ExtractorSpec::flat_columns(&(0..OBS as i64).rev().collect::<Vec<_>>());
    let mut a = Agent::with_critic_extractor(cfg, actor, None, 5, Device::Cpu).unwrap();
    a.warm_start(&export).unwrap();
    let actor_vars = |a: &Agent| {
        let mut v: Vec<_> = a.actor_vs.variables().into_iter().collect();
        v.sort_by(|x, y| x.0.cmp(&y.0));
        v.into_iter().map(|(_, t)| t.copy()).collect::<Vec<_>>()
    };
    let started = actor_vars(&a);
    assert!(started
        .iter()
        .zip(actor_vars(&donor))
        .all(|(x, y)| x.equal(&y)));
    let critic_before = a.critic_vs.variables()["q.0.weight"].copy();
    let ent_coef = a.log_ent_coef.copy();
    let mut buf = buffer();
    a.train(&mut buf, 3, 0).unwrap();
    assert!(started.iter().zip(actor_vars(&a)).all(|(x, y)| x.equal(&y)));
    assert!(
        a.log_ent_coef.equal(&ent_coef),
        "the entropy coefficient waits too"
    );
    assert!(!a.critic_vs.variables()["q.0.weight"].equal(&critic_before));
    a.train(&mut buf, 1, 0).unwrap();
    assert!(!started.iter().zip(actor_vars(&a)).all(|(x, y)| x.equal(&y)));
    assert!(!a.log_ent_coef.equal(&ent_coef));
}

/// A teacher's labels drive the policy: DAgger (`bc_coef = 0`) fits them — the imitation error
/// falls well below where it started — and kickstarting (`bc_coef > 0`) clones them through the
/// Q-filter beside the RL objective.
#[test]
fn teacher_labels_are_fitted_by_dagger_and_filtered_by_kickstarting() {
    use crate::teacher::Teacher;
    use nets::policy::{ActorKind, Policy, PolicyMeta, EXPORT_FORMAT};
    let teacher = || {
        tch::manual_seed(5);
        let meta = PolicyMeta {
            format: EXPORT_FORMAT,
            algo: "tqc".into(),
            kind: ActorKind::SquashedGaussian,
            action_dim: 5,
            net_arch: vec![8],
            extractor: ExtractorSpec::flat(3),
        };
        // The teacher reads the values the student sees, so its labels can be fitted exactly.
        Teacher::new(Policy::new(meta, Device::Cpu).unwrap(), &[0, 1, 2], 5).unwrap()
    };
    let agent = |bc_coef: f64| {
        let cfg = LearnerConfig {
            share_features_extractor: false,
            net_arch: vec![32],
            batch_size: 32,
            total_timesteps: 1000,
            learning_rate: 1e-3,
            bc_coef,
            ..Default::default()
        };
        let mut a = Agent::with_critic_extractor(
            cfg,
            ExtractorSpec::flat_columns(&[0, 1, 2]),
            Some(ExtractorSpec::flat(OBS as i64)),
            5,
            Device::Cpu,
        )
        .unwrap();
        a.teacher = Some(teacher());
        a
    };
    let value = |stats: &crate::round::TrainStats, name: &str| {
        stats
            .diagnostics
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
            .unwrap_or_else(|| panic!("no {name}"))
    };
    let mut buf = buffer();
    let mut dagger = agent(0.0);
    let first = value(&dagger.train(&mut buf, 1, 0).unwrap(), "train/teacher_mse");
    dagger.train(&mut buf, 300, 0).unwrap();
    let last = value(&dagger.train(&mut buf, 20, 0).unwrap(), "train/teacher_mse");
    assert!(last < 0.3 * first, "imitation error {first} -> {last}");

    let mut kick = agent(1.0);
    let stats = kick.train(&mut buf, 5, 0).unwrap();
    let kept = value(&stats, "train/bc_kept");
    assert!((0.0..=1.0).contains(&kept), "{kept}");
    value(&stats, "train/teacher_mse");
}

#[test]
fn bad_hyperparameters_are_rejected() {
    let cfg = LearnerConfig {
        batch_size: 0,
        ..Default::default()
    };
    let e = Agent::new(cfg, ExtractorSpec::flat(3), 1, Device::Cpu)
        .err()
        .unwrap();
    assert!(e.to_string().contains("learner.batch_size"), "{e}");
    let bad_spec = ExtractorSpec {
        kind: "nope".into(),
        config: Default::default(),
    };
    assert!(Agent::new(LearnerConfig::default(), bad_spec, 1, Device::Cpu).is_err());
}

#[test]
fn td3_updates_the_actor_every_second_step() {
    let mut a = small(Algo::Td3, 2);
    let actor = |a: &Agent| a.actor_vs.variables()["mu.weight"].detach().copy();
    let target = |a: &Agent| a.critic_target_vs.variables()["q.0.weight"].detach().copy();
    let (actor0, target0) = (actor(&a), target(&a));
    let s = a.train(&mut buffer(), 1, 0).unwrap();
    assert_eq!(s.actor_loss, 0.0, "no actor step after the first update");
    assert!(actor(&a).equal(&actor0) && target(&a).equal(&target0));
    a.train(&mut buffer(), 1, 0).unwrap();
    assert!(!actor(&a).equal(&actor0) && !target(&a).equal(&target0));
    assert!(a.ent_coef_opt.is_none());
}

/// Four transitions of one episode over six synthetic octree frames (seeds `first_octree`, …),
/// each observation stacking frames t + 1 and t as actors send them.
fn octree_episode(
    first_octree: u64,
    action: impl Fn(usize) -> f32,
    reward: impl Fn(usize) -> f32,
) -> Vec<types::obs::Transition> {
    use nets::synthetic::surface_octree;
    use std::sync::Arc;
    use types::obs::{Frame, Observation, Transition, Visual, ACTION_DIM, PROPRIO_DIM};

    let frames: Vec<Arc<Frame>> = (0..6u64)
        .map(|t| {
            Arc::new(Frame {
                visual: Visual::Octree(surface_octree(first_octree + t)),
                vector: vec![0.1 * t as f32; PROPRIO_DIM],
            })
        })
        .collect();
    let stack = |t: usize| Observation {
        frames: vec![frames[t + 1].clone(), frames[t].clone()],
    };
    (0..4)
        .map(|t| Transition {
            actor_id: 0,
            episode_id: 0,
            step: t as u32,
            policy_version: 0,
            obs: stack(t),
            action: [action(t); ACTION_DIM],
            reward: reward(t),
            terminated: t == 3,
            truncated: false,
            next_obs: stack(t + 1),
            stages: Default::default(),
        })
        .collect()
}

/// TQC with the octree extractor: the update that encodes only the new frame of each next
/// observation (`ObsBatch::following`) moves every weight as the plain update does.
#[test]
fn octree_update_reusing_the_obs_frames_matches_the_plain_update() {
    use types::config::extractor::ExtractorConfig;
    use types::obs::{ACTION_DIM, PROPRIO_DIM, STACK};

    let transitions = octree_episode(0, |t| 0.1 * t as f32, |_| -0.1);
    let agent = || {
        let cfg = LearnerConfig {
            seed: 3,
            net_arch: vec![16, 16],
            batch_size: 4,
            ..Default::default()
        };
        let spec =
            ExtractorSpec::configured(&ExtractorConfig::default(), (STACK * PROPRIO_DIM) as i64);
        Agent::new(cfg, spec, ACTION_DIM as i64, Device::Cpu).unwrap()
    };
    // The same weights in both, copied rather than drawn twice from the seed: torch's global
    // generator is shared with the tests running beside this one.
    let (mut reusing, mut plain) = (agent(), agent());
    for (dst, src) in [
        (&mut reusing.actor_vs, &plain.actor_vs),
        (&mut reusing.critic_vs, &plain.critic_vs),
        (&mut reusing.critic_target_vs, &plain.critic_target_vs),
    ] {
        dst.copy(src).unwrap();
    }
    let batch = crate::batch::collate(&transitions, ACTION_DIM, Device::Cpu).unwrap();
    assert!(batch.next_obs.after.is_some());
    let mut alone = crate::batch::collate(&transitions, ACTION_DIM, Device::Cpu).unwrap();
    alone.next_obs.after = None;
    let start = state(&plain);
    for step in 0..2 {
        let (r, p) = (reusing.update(&batch), plain.update(&alone));
        let (r, p) = (
            r.critic_loss.double_value(&[]),
            p.critic_loss.double_value(&[]),
        );
        assert!(
            (r - p).abs() <= 1e-5 * p.abs(),
            "step {step}: critic loss {r} vs {p}"
        );
    }
    // Each weight's change over the two updates, not only its value, agrees.
    let (after_r, after_p) = (state(&reusing), state(&plain));
    for (((name, r), (_, p)), (_, s)) in after_r.iter().zip(&after_p).zip(&start) {
        let moved = (p - s).abs().max().double_value(&[]);
        let diff = (r - p).abs().max().double_value(&[]);
        assert!(
            diff <= 1e-3 * moved + 1e-7,
            "`{name}`: {diff} apart, moved {moved}"
        );
    }
}

/// `learner.pooled_conv_backward` (the octree CNN's own conv backward, with the records the
/// optimisers take) moves every weight as libtorch's autograd does, the convolutions included,
/// with an actor and a critic extractor of their own.
#[test]
fn octree_update_with_the_pooled_conv_backward_matches_autograd() {
    use types::config::extractor::ExtractorConfig;
    use types::obs::{ACTION_DIM, PROPRIO_DIM, STACK};

    let transitions = octree_episode(10, |t| 0.2 - 0.1 * t as f32, |t| t as f32);
    let agent = |pooled_conv_backward| {
        let cfg = LearnerConfig {
            seed: 4,
            net_arch: vec![16, 16],
            batch_size: 4,
            share_features_extractor: false,
            pooled_conv_backward,
            ..Default::default()
        };
        let spec =
            ExtractorSpec::configured(&ExtractorConfig::default(), (STACK * PROPRIO_DIM) as i64);
        Agent::new(cfg, spec, ACTION_DIM as i64, Device::Cpu).unwrap()
    };
    let (mut pooled, mut autograd) = (agent(true), agent(false));
    for (dst, src) in [
        (&mut pooled.actor_vs, &autograd.actor_vs),
        (&mut pooled.critic_vs, &autograd.critic_vs),
        (&mut pooled.critic_target_vs, &autograd.critic_target_vs),
    ] {
        dst.copy(src).unwrap();
    }
    let batch = crate::batch::collate(&transitions, ACTION_DIM, Device::Cpu).unwrap();
    let start = state(&autograd);
    for step in 0..2 {
        let (p, a) = (pooled.update(&batch), autograd.update(&batch));
        let (p, a) = (
            p.critic_loss.double_value(&[]),
            a.critic_loss.double_value(&[]),
        );
        assert!(
            (p - a).abs() <= 1e-5 * a.abs(),
            "step {step}: critic loss {p} vs {a}"
        );
    }
    let (after_p, after_a) = (state(&pooled), state(&autograd));
    let mut convs = 0;
    for (((name, p), (_, a)), (_, s)) in after_p.iter().zip(&after_a).zip(&start) {
        let moved = (a - s).abs().max().double_value(&[]);
        let diff = (p - a).abs().max().double_value(&[]);
        if name.contains("conv_d") && !name.starts_with("target") {
            assert!(moved > 0.0, "`{name}` must learn");
            convs += 1;
        }
        assert!(
            diff <= 1e-3 * moved + 1e-7,
            "`{name}`: {diff} apart, moved {moved}"
        );
    }
    // conv_d4 and conv_d3 of the actor's and the critics' extractors, and their Adam moments.
    assert_eq!(convs, 12);
}

#[test]
fn policy_diagnostics_on_hand_computed_values() {
    let t = |v: &[f32]| Tensor::from_slice(v).view([2, 2]);
    // Means 0, 3 (tanh 0.995: saturated), -0.5, 2.0 (tanh 0.964: not); stds e^-1, e^0, e^1, e^0.
    let mean = t(&[0.0, 3.0, -0.5, 2.0]);
    let log_std = t(&[-1.0, 0.0, 1.0, 0.0]);
    let actions = t(&[0.995, -1.0, 0.2, 0.98]);
    let log_prob = Tensor::from_slice(&[-1.5f32, 0.5]).view([2, 1]);
    let got: Vec<(&str, f64)> =
        crate::agent::policy_diagnostics(&mean, &log_std, &actions, &log_prob)
            .into_iter()
            .map(|(name, v)| (name, v.double_value(&[])))
            .collect();
    let std = ((-1f64).exp() + 1.0 + 1f64.exp() + 1.0) / 4.0;
    let want = [
        ("train/std", std),
        ("train/entropy", 0.5),
        ("train/action_saturation", 0.5),
        ("train/mean_action_saturation", 0.25),
    ];
    assert_eq!(got.len(), want.len());
    for ((name, v), (want_name, w)) in got.iter().zip(want) {
        assert_eq!(*name, want_name);
        assert!((v - w).abs() < 1e-6, "{name}: {v} != {w}");
    }
}

#[test]
fn tqc_and_sac_report_the_policy_diagnostics() {
    for algo in [Algo::Tqc, Algo::Sac] {
        let stats = small(algo, 3).train(&mut buffer(), 2, 100).unwrap();
        let value = |name: &str| {
            let found = stats.diagnostics.iter().find(|d| d.0 == name);
            found.unwrap_or_else(|| panic!("{algo:?}: no {name}")).1
        };
        // A fresh policy: std near 1 (log-std head near 0), no mean at the bounds.
        assert!((0.3..3.0).contains(&value("train/std")), "{algo:?}");
        assert_eq!(value("train/mean_action_saturation"), 0.0, "{algo:?}");
        assert!(
            (0.0..1.0).contains(&value("train/action_saturation")),
            "{algo:?}"
        );
        assert!(value("train/entropy").is_finite(), "{algo:?}");
    }
}

/// The first SAC implementations' penalty on the policy's means and log-stds: with a large weight, a few
/// updates pull both towards 0 further than the plain update does.
#[test]
fn the_policy_regularization_pulls_means_and_log_stds_to_zero() {
    let obs = Tensor::randn([64, OBS as i64], (tch::Kind::Float, Device::Cpu)) * 3.0;
    let spread = |reg: f64| {
        let mut agent = small(Algo::Tqc, 4);
        (agent.cfg.policy_mean_reg, agent.cfg.policy_std_reg) = (reg, reg);
        agent.cfg.learning_rate = 3e-3;
        agent.train(&mut buffer(), 200, 100).unwrap();
        let features = agent
            .actor
            .features(&nets::extractor::ObsBatch::flat(obs.shallow_clone()));
        let (mean, log_std) = agent.actor.mean_log_std(&features);
        let rms = |t: &Tensor| t.square().mean(tch::Kind::Float).sqrt().double_value(&[]);
        (rms(&mean), rms(&log_std.unwrap()))
    };
    let (plain, regularized) = (spread(0.0), spread(100.0));
    assert!(
        regularized.0 < 0.5 * plain.0,
        "means: {regularized:?} vs {plain:?}"
    );
    assert!(
        regularized.1 < 0.5 * plain.1,
        "log-stds: {regularized:?} vs {plain:?}"
    );
}
