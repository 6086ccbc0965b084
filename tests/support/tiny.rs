//! A tiny `estimated_state` run (one actor, 150 steps, 15-step episodes, one rock) whose
//! perception file is missing: tests append `[env.vision]` keys, then a `[perception_build]`.

pub const ESTIMATED_STATE_RUN: &str = r#"
[run]
actors = 1
eval_every = 0
checkpoint_every = 20
log_every = 100

[learner]
total_timesteps = 150
learning_starts = 60
buffer_size = 500
batch_size = 8
gradient_steps = 2
net_arch = [16, 16]

[extractor]
kind = "flat"

[env.physics]
max_episode_steps = 15

[env.rocks]
count = 1

[env.vision]
observation = "estimated_state"
perception = "missing/perception.safetensors"
"#;
