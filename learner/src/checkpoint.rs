//! Exact checkpoints: `learner.safetensors` (all networks, targets, Adam moments, the entropy
//! coefficient) and `manifest.json` (config, policy metadata, counters, optimiser steps, the
//! noise stream's position, the schedule position). Resuming gives the same next updates.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use nets::policy::copy_checked;
use nets::policy::{read_tensors, write_tensors, ExtractorSpec, PolicyMeta};
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Tensor};
use types::config::learner::LearnerConfig;

use crate::agent::Agent;
use crate::batch::{NoiseRng, RngState};

pub const FORMAT: u32 = 1;
pub const TENSORS_FILE: &str = "learner.safetensors";
pub const MANIFEST_FILE: &str = "manifest.json";

/// Where the run stands, kept by the caller's loop (environment steps drive the lr schedule).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub num_timesteps: u64,
    pub episodes: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    pub config: LearnerConfig,
    pub policy: PolicyMeta,
    /// The critics' extractor where it is not the policy's (an asymmetric critic).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub critic_extractor: Option<ExtractorSpec>,
    pub progress: Progress,
    /// `1 - num_timesteps / total_timesteps`, for readers (the schedule recomputes it).
    pub progress_remaining: f64,
    pub n_updates: u64,
    pub actor_opt_step: u64,
    pub critic_opt_step: u64,
    pub ent_coef_opt_step: Option<u64>,
    pub learning_rate: f64,
    pub noise: RngState,
}

/// Writes a checkpoint into `dir` (created if needed; files replaced atomically).
pub fn save(agent: &Agent, progress: &Progress, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut named = Vec::new();
    let mut add = |prefix: &str, vs: &nn::VarStore| {
        for (name, t) in vs.variables() {
            named.push((format!("{prefix}/{name}"), t));
        }
    };
    add("actor", &agent.actor_vs);
    add("critic", &agent.critic_vs);
    add("critic_target", &agent.critic_target_vs);
    if let Some((vs, _)) = &agent.actor_target {
        add("actor_target", vs);
    }
    if let Some(vs) = &agent.policy_average {
        add("policy_average", vs);
    }
    named.push(("log_ent_coef".into(), agent.log_ent_coef.detach()));
    named.extend(agent.actor_opt.state_tensors("opt.actor"));
    named.extend(agent.critic_opt.state_tensors("opt.critic"));
    if let Some(o) = &agent.ent_coef_opt {
        named.extend(o.state_tensors("opt.ent_coef"));
    }
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let cfg = &agent.cfg;
    let manifest = Manifest {
        format: FORMAT,
        config: cfg.clone(),
        policy: agent.meta.clone(),
        critic_extractor: agent.critic_extractor.clone(),
        progress: progress.clone(),
        progress_remaining: 1.0 - progress.num_timesteps as f64 / cfg.total_timesteps as f64,
        n_updates: agent.n_updates,
        actor_opt_step: agent.actor_opt.step,
        critic_opt_step: agent.critic_opt.step,
        ent_coef_opt_step: agent.ent_coef_opt.as_ref().map(|o| o.step),
        learning_rate: agent.actor_opt.lr,
        noise: agent.noise.state(),
    };
    write_atomic(&dir.join(TENSORS_FILE), &write_tensors(&named, None)?)?;
    write_atomic(
        &dir.join(MANIFEST_FILE),
        serde_json::to_string_pretty(&manifest)?.as_bytes(),
    )
}

/// The environment steps a checkpoint in `dir` has seen (its manifest's `progress`), read
/// without loading the networks; `None` without a readable manifest.
pub fn trained_timesteps(dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(dir.join(MANIFEST_FILE)).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    v["progress"]["num_timesteps"].as_u64()
}

/// Rebuilds the agent of a checkpoint on `device`.
pub fn load(dir: &Path, device: Device) -> Result<(Agent, Manifest)> {
    let text = std::fs::read_to_string(dir.join(MANIFEST_FILE))
        .with_context(|| format!("cannot read {}", dir.join(MANIFEST_FILE).display()))?;
    let m: Manifest = serde_json::from_str(&text).context("bad checkpoint manifest")?;
    if m.format != FORMAT {
        bail!("checkpoint format {} (this build reads {FORMAT})", m.format);
    }
    let bytes = std::fs::read(dir.join(TENSORS_FILE))?;
    let tensors: HashMap<String, Tensor> = read_tensors(&bytes)?.0.into_iter().collect();
    let mut agent = Agent::with_critic_extractor(
        m.config.clone(),
        m.policy.extractor.clone(),
        m.critic_extractor.clone(),
        m.policy.action_dim,
        device,
    )?;
    if agent.meta != m.policy {
        bail!("checkpoint policy metadata does not match its config");
    }
    fill(&agent.actor_vs, "actor", &tensors)?;
    fill(&agent.critic_vs, "critic", &tensors)?;
    fill(&agent.critic_target_vs, "critic_target", &tensors)?;
    if let Some((vs, _)) = &agent.actor_target {
        fill(vs, "actor_target", &tensors)?;
    }
    if let Some(vs) = &agent.policy_average {
        fill(vs, "policy_average", &tensors)?;
    }
    copy_into(
        &mut agent.log_ent_coef.shallow_clone(),
        "log_ent_coef",
        &tensors,
    )?;
    agent
        .actor_opt
        .load_state(&tensors, "opt.actor", m.actor_opt_step)?;
    agent
        .critic_opt
        .load_state(&tensors, "opt.critic", m.critic_opt_step)?;
    match (&mut agent.ent_coef_opt, m.ent_coef_opt_step) {
        (Some(o), Some(step)) => o.load_state(&tensors, "opt.ent_coef", step)?,
        (None, None) => {}
        _ => bail!("checkpoint and config disagree on the entropy-coefficient optimiser"),
    }
    agent.set_learning_rate(m.learning_rate);
    agent.n_updates = m.n_updates;
    agent.noise = NoiseRng::from_state(&m.noise)?;
    Ok((agent, m))
}

fn fill(vs: &nn::VarStore, prefix: &str, tensors: &HashMap<String, Tensor>) -> Result<()> {
    for (name, mut var) in vs.variables() {
        copy_into(&mut var, &format!("{prefix}/{name}"), tensors)?;
    }
    Ok(())
}

fn copy_into(dst: &mut Tensor, key: &str, tensors: &HashMap<String, Tensor>) -> Result<()> {
    copy_checked(dst, key, tensors.get(key), "checkpoint")
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))?;
    Ok(())
}
