"""Old-vs-new env step cost: CPU time per step (process_time, robust to other load), default env.

Run from a checkout:  PYTHONPATH=$PWD COMMNAV_SCENES=<houses> python docs/bench/old_vs_new_step.py LABEL STEPS

Only `env.step` is timed: the actions are drawn before each timed window (the same seeded draws as
before), so numpy's per-call cost of drawing and clipping one action (~10 us, the same in both
checkouts) does not dilute the ratio; the warm-up actions come from the seeded action space, so both
checkouts step exactly the same episodes.
"""

import sys
import time

import gymnasium as gym
import numpy as np

import commnav.tasks  # noqa: F401  (registers CommNav-v0)

label, steps = sys.argv[1], int(sys.argv[2])
env = gym.make("CommNav-v0", split="train")
env.action_space.seed(0)
rng = np.random.default_rng(0)
cpu = wall = 0.0
n = 0
for ep in range(3):
    env.reset(seed=100 + ep)
    for _ in range(200):  # warm-up (geodesic caches of the old service, JIT)
        env.step(env.action_space.sample())
    actions = [np.clip(rng.normal([0.7, 0.0], [0.3, 0.6]), -1, 1).astype(np.float32) for _ in range(steps)]
    t0, w0 = time.process_time(), time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        n += 1
        if term or trunc:
            env.reset(seed=1000 + n)
    cpu += time.process_time() - t0
    wall += time.perf_counter() - w0
rate = f"CPU {1e6 * cpu / n:.0f} us/step ({n / cpu:.0f} steps/CPU-s), wall {n / wall:.0f} steps/s"
print(f"{label}: {n} steps, {rate}")
