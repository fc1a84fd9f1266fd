"""Old-vs-new env step cost: CPU time per step (process_time, robust to other load), default env.

Run from a checkout:  PYTHONPATH=$PWD COMMNAV_SCENES=<houses> python docs/bench/old_vs_new_step.py LABEL STEPS
"""

import sys
import time

import gymnasium as gym
import numpy as np

import tasks  # noqa: F401  (registers CommNav-v0)

label, steps = sys.argv[1], int(sys.argv[2])
env = gym.make("CommNav-v0", split="train")
rng = np.random.default_rng(0)
cpu = wall = 0.0
n = 0
for ep in range(3):
    env.reset(seed=100 + ep)
    for _ in range(200):  # warm-up (geodesic caches of the old service, JIT)
        env.step(env.action_space.sample())
    t0, w0 = time.process_time(), time.perf_counter()
    for _ in range(steps):
        a = np.clip(rng.normal([0.7, 0.0], [0.3, 0.6]), -1, 1).astype(np.float32)
        _, _, term, trunc, _ = env.step(a)
        n += 1
        if term or trunc:
            env.reset(seed=1000 + n)
    cpu += time.process_time() - t0
    wall += time.perf_counter() - w0
rate = f"CPU {1e6 * cpu / n:.0f} us/step ({n / cpu:.0f} steps/CPU-s), wall {n / wall:.0f} steps/s"
print(f"{label}: {n} steps, {rate}")
