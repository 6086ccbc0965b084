#!/usr/bin/env python3
"""Baseline for `learner bench`'s `flat_steps_per_sec`: sb3-contrib's TQC gradient steps per
second on the same configuration (520-dim flat observation, 5 actions, [512, 512], batch 64,
2 critics x 25 quantiles, drop 3, 2 threads, 4,096 random transitions in the buffer).

    pip install sb3-contrib==2.9.2 numpy   # torch comes with scripts/setup.sh
    python3 scripts/sb3_tqc_bench.py [STEPS]

Run it alternately with `target/release/learner bench --octree-steps 0 --json` on the same
machine and compare medians.
"""
import time, sys
import numpy as np, torch, gymnasium as gym
from sb3_contrib import TQC
torch.set_num_threads(2)
class Flat(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (520,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (5,), np.float32)
    def reset(self, seed=None, options=None): return self.observation_space.sample(), {}
    def step(self, a): return self.observation_space.sample(), 0.0, False, False, {}
env = Flat()
m = TQC("MlpPolicy", env, batch_size=64, buffer_size=4096, learning_starts=0,
        top_quantiles_to_drop_per_net=3, learning_rate=2e-4, tau=4e-5, device="cpu",
        policy_kwargs=dict(net_arch=[512, 512], n_quantiles=25, n_critics=2), seed=0)
rng = np.random.default_rng(1)
for i in range(4096):
    o = rng.uniform(-1, 1, (1, 520)).astype(np.float32); o2 = rng.uniform(-1, 1, (1, 520)).astype(np.float32)
    a = rng.uniform(-1, 1, (1, 5)).astype(np.float32)
    m.replay_buffer.add(o, o2, a, np.array([rng.uniform(-1, 1)]), np.array([rng.random() < 0.01]), [{}])
m._setup_learn(1000)
m.train(gradient_steps=10, batch_size=64)
steps = int(sys.argv[1]) if len(sys.argv) > 1 else 300
t = time.perf_counter(); m.train(gradient_steps=steps, batch_size=64); dt = time.perf_counter() - t
print(f"sb3-contrib TQC flat: {steps/dt:.1f} steps/s ({1e3*dt/steps:.2f} ms/step), torch {torch.__version__}")
