//! `lunar-grasp status`: the training status as a readable table, or JSON.

use proto::v1 as pb;

fn ago(unix_ms: u64) -> String {
    let now = types::clock::unix_ms();
    if unix_ms == 0 {
        return "never".into();
    }
    format!("{:.1}s ago", now.saturating_sub(unix_ms) as f64 / 1000.0)
}

/// The status as a JSON object (field names as in `proto/v1/status.proto`).
pub fn to_json(s: &pb::TrainingStatus) -> serde_json::Value {
    let stages = s.stage_rates.unwrap_or_default();
    let losses = s.losses.unwrap_or_default();
    let rl = s.rate_limiter.unwrap_or_default();
    serde_json::json!({
        "run_id": s.run_id,
        "global_env_steps": s.global_env_steps,
        "gradient_steps": s.gradient_steps,
        "episodes": s.episodes,
        "env_steps_per_sec": s.env_steps_per_sec,
        "gradient_steps_per_sec": s.gradient_steps_per_sec,
        "replay": {"size": s.replay_size, "insert_rate": s.replay_insert_rate, "sample_rate": s.replay_sample_rate},
        "rate_limiter": {
            "inserts": rl.inserts, "samples": rl.samples, "min_size_to_sample": rl.min_size_to_sample,
            "samples_per_insert": rl.samples_per_insert, "samples_per_episode": rl.samples_per_episode,
            "episodes": rl.episodes, "can_insert": rl.can_insert, "can_sample": rl.can_sample,
            "blocked_inserts": rl.blocked_inserts, "blocked_samples": rl.blocked_samples,
        },
        "success_rate": s.success_rate,
        "mean_reward": s.mean_reward,
        "mean_ep_length": s.mean_ep_length,
        "stage_rates": {"reach": stages.reach, "touch": stages.touch, "grasp": stages.grasp, "lift": stages.lift},
        "losses": {
            "actor_loss": losses.actor_loss, "critic_loss": losses.critic_loss, "ent_coef": losses.ent_coef,
            "ent_coef_loss": losses.ent_coef_loss, "learning_rate": losses.learning_rate,
        },
        "policy_version": s.policy_version,
        "live_actors": s.live_actors,
        "actors": s.actors.iter().map(|a| serde_json::json!({
            "actor_id": a.actor_id, "host": a.host, "steps": a.steps, "episodes": a.episodes,
            "last_seen_unix_ms": a.last_seen_unix_ms, "policy_version": a.policy_version,
            "alive": a.alive,
        })).collect::<Vec<_>>(),
        "evaluations": s.evaluations.iter().map(|e| serde_json::json!({
            "at_timesteps": e.at_timesteps, "episodes": e.episodes, "mean_reward": e.mean_reward,
            "mean_ep_length": e.mean_ep_length, "success_rate": e.success_rate,
        })).collect::<Vec<_>>(),
        "updated_unix_ms": s.updated_unix_ms,
    })
}

/// The status as a table for a terminal.
pub fn to_table(s: &pb::TrainingStatus) -> String {
    let stages = s.stage_rates.unwrap_or_default();
    let losses = s.losses.unwrap_or_default();
    let rl = s.rate_limiter.unwrap_or_default();
    let mut out = String::new();
    let mut row = |k: &str, v: String| out.push_str(&format!("  {k:<22} {v}\n"));
    row(
        "run",
        format!("{} (updated {})", s.run_id, ago(s.updated_unix_ms)),
    );
    row(
        "env steps",
        format!("{} ({:.1}/s)", s.global_env_steps, s.env_steps_per_sec),
    );
    row(
        "gradient steps",
        format!("{} ({:.2}/s)", s.gradient_steps, s.gradient_steps_per_sec),
    );
    row("episodes", s.episodes.to_string());
    row(
        "replay",
        format!(
            "{} items, {:.0} inserts/s, {:.0} samples/s",
            s.replay_size, s.replay_insert_rate, s.replay_sample_rate
        ),
    );
    row(
        "rate limiter",
        format!(
            "{}, min size {}, insert {}, sample {} (blocked: {} inserts, {} samples)",
            match rl.samples_per_episode > 0.0 {
                true => format!(
                    "{} samples/episode ({} episodes)",
                    rl.samples_per_episode, rl.episodes
                ),
                false => format!("{} samples/insert", rl.samples_per_insert),
            },
            rl.min_size_to_sample,
            if rl.can_insert { "open" } else { "waiting" },
            if rl.can_sample { "open" } else { "waiting" },
            rl.blocked_inserts,
            rl.blocked_samples
        ),
    );
    row("success rate", format!("{:.3}", s.success_rate));
    row(
        "mean episode reward",
        format!("{:.2} (length {:.1})", s.mean_reward, s.mean_ep_length),
    );
    row(
        "stage rates",
        format!(
            "reach {:.2}  touch {:.2}  grasp {:.2}  lift {:.2}",
            stages.reach, stages.touch, stages.grasp, stages.lift
        ),
    );
    row(
        "losses",
        format!(
            "actor {:.4}  critic {:.4}  ent_coef {:.4}  lr {:.2e}",
            losses.actor_loss, losses.critic_loss, losses.ent_coef, losses.learning_rate
        ),
    );
    row("policy version", s.policy_version.to_string());
    row(
        "actors",
        format!("{} alive of {}", s.live_actors, s.actors.len()),
    );
    out.push_str(&format!(
        "\n  {:<6} {:<20} {:>10} {:>9} {:>8} {:>12}\n",
        "actor", "host", "steps", "episodes", "policy", "last seen"
    ));
    for a in &s.actors {
        out.push_str(&format!(
            "  {:<6} {:<20} {:>10} {:>9} {:>8} {:>12}\n",
            a.actor_id,
            a.host,
            a.steps,
            a.episodes,
            a.policy_version,
            if a.alive {
                ago(a.last_seen_unix_ms)
            } else {
                format!("gone, {}", ago(a.last_seen_unix_ms))
            }
        ));
    }
    if !s.evaluations.is_empty() {
        out.push_str(&format!(
            "\n  {:<12} {:>9} {:>12} {:>9}\n",
            "evaluation", "episodes", "mean reward", "success"
        ));
        for e in &s.evaluations {
            out.push_str(&format!(
                "  {:<12} {:>9} {:>12.2} {:>9.3}\n",
                e.at_timesteps, e.episodes, e.mean_reward, e.success_rate
            ));
        }
    }
    out
}

/// The replay service's own counters (not part of the learner's status): memory against its
/// budget, refusals by token, role and limit.
pub fn replay_counters_table(r: &pb::ReplayStats) -> String {
    let sorted = |m: &std::collections::HashMap<String, u64>| {
        let mut v: Vec<_> = m.iter().map(|(k, n)| format!("{k} {n}")).collect();
        v.sort();
        if v.is_empty() {
            "none".to_string()
        } else {
            v.join(", ")
        }
    };
    let mib = |b: u64| b as f64 / (1u64 << 20) as f64;
    let mut out = String::new();
    let mut row = |k: &str, v: String| out.push_str(&format!("  {k:<22} {v}\n"));
    row(
        "replay memory",
        format!(
            "{:.1} of {:.0} MiB of frames, {} insert streams open",
            mib(r.frame_bytes),
            mib(r.max_bytes),
            r.open_insert_streams
        ),
    );
    row("auth refused", r.auth_refused.to_string());
    row("permission denied", sorted(&r.permission_denied));
    row("refused by limit", sorted(&r.refused_by_limit));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_and_json_show_actors_and_counters() {
        let s = pb::TrainingStatus {
            run_id: "r1".into(),
            global_env_steps: 1234,
            gradient_steps: 56,
            actors: vec![
                pb::ActorRow {
                    actor_id: 3,
                    host: "h".into(),
                    steps: 99,
                    alive: true,
                    ..Default::default()
                },
                pb::ActorRow {
                    actor_id: 4,
                    host: "h".into(),
                    steps: 7,
                    alive: false,
                    last_seen_unix_ms: 1,
                    ..Default::default()
                },
            ],
            live_actors: 1,
            ..Default::default()
        };
        let t = to_table(&s);
        assert!(
            t.contains("1234") && t.contains("56") && t.contains("99"),
            "{t}"
        );
        assert!(t.contains("1 alive of 2") && t.contains("gone,"), "{t}");
        let j = to_json(&s);
        assert_eq!(j["global_env_steps"], 1234);
        assert_eq!(j["actors"][0]["actor_id"], 3);
        assert_eq!(j["live_actors"], 1);
        assert_eq!(j["actors"][1]["alive"], false);
    }
}
