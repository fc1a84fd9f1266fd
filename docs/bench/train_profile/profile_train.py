"""Profile a short real `commnav train` run: cProfile (CPU time) in the main process and in every env
worker, then one table of where the CPU went. Usage (from a checkout, ~1-2 min on 2 cores):

    .venv/bin/python docs/bench/train_profile/profile_train.py dagger 16384 /tmp/prof_dagger
    .venv/bin/python docs/bench/train_profile/profile_train.py ppo 16384 /tmp/prof_ppo

The run is policies.train.train("ddppo", 8 envs, 2 env workers, seed 0) with --bc-steps N (dagger) or
--bc-steps 0 --ppo-steps N (ppo). Each worker's first env turns cProfile on for the whole worker process
(its serving loop included) and dumps it when the env closes. cProfile's own overhead inflates Python-
heavy code (about 2x here), so read shares, not absolute seconds; `commnav bench train` gives the
unprofiled CPU seconds.
"""

from __future__ import annotations

import cProfile
import glob
import multiprocessing as mp
import os
import pstats
import sys
import time
from dataclasses import dataclass

import gymnasium as gym

_ACTIVE: list = []  # the profiler of this worker process, once its first env started it

#: (label, file:function) rows of the table, by process.
MAIN_ROWS = [
    ("whole run", "train.py:run_training"),
    ("start-up: probe env (imports, house compile)", "train.py:_obs_space"),
    ("rollout (DAgger)", "dagger.py:rollout"),
    ("rollout (PPO)", "ppo.py:rollout"),
    ("  network forward per step (nets.forward_step)", "nets.py:forward_step"),
    ("  PPO act: forward + sampling (nets.act)", "nets.py:act"),
    ("  waiting on / talking to workers", "vector.py:step"),
    ("update (DAgger)", "dagger.py:update"),
    ("update (PPO)", "ppo.py:update"),
    ("  backward", "_tensor.py:backward"),
    ("checkpoint (DAgger)", "dagger.py:save"),
    ("checkpoint (PPO)", "ppo.py:save"),
    ("log rows (+ TensorBoard)", "train_log.py:log_update"),
    ("export policy.pt", "train.py:export_policy"),
]
WORKER_ROWS = [
    ("env construction (house compiles)", "env.py:__init__"),
    ("env.step", "env.py:step"),
    ("  physics + people (world.step)", "world.py:step"),
    ("  observations", "env.py:_get_obs"),
    ("  measures (geodesic to target)", "world.py:measure"),
    ("env.reset", "env.py:reset"),
    ("house compiles (at construction and at resets)", "env.py:_compile_house"),
    ("teacher label (TeacherWrapper._label)", "dagger.py:_label"),
    ("  explorer frontier", "scripted.py:frontier"),
    ("  explorer seen-map update", "scripted.py:update"),
    ("pipes: send", "connection.py:send_bytes"),
    ("pipes: receive", "connection.py:recv_bytes"),
]


class _DumpOnClose(gym.Wrapper):
    def __init__(self, env, profiler, out_dir):
        super().__init__(env)
        self._profiler, self._out = profiler, out_dir

    def close(self):
        self._profiler.disable()
        self._profiler.dump_stats(os.path.join(self._out, f"worker-{os.getpid()}.prof"))
        return super().close()


@dataclass(frozen=True)
class ProfiledFactory:
    """Wraps a picklable env factory: in a worker process, the first env profiles the whole process."""

    inner: object
    out_dir: str

    def __call__(self):
        if _ACTIVE or mp.parent_process() is None:  # the learner's probe envs are not workers
            return self.inner()
        profiler = cProfile.Profile(time.process_time)
        _ACTIVE.append(profiler)
        profiler.enable()
        return _DumpOnClose(self.inner(), profiler, self.out_dir)


def _table(path: str, rows) -> None:
    st = pstats.Stats(path)
    cum: dict[str, float] = {}
    for (file, _line, fn), (_cc, _nc, _tt, ct, _callers) in st.stats.items():
        key = f"{os.path.basename(file)}:{fn}"
        cum[key] = cum.get(key, 0.0) + ct
    print(f"{os.path.basename(path)}: {st.total_tt:.2f} s CPU (profiled)")
    for label, key in rows:
        if key in cum:
            print(f"  {label:48s} {cum[key]:7.2f} s  {100 * cum[key] / st.total_tt:5.1f}%")


def main(algo: str, steps: int, out_dir: str) -> None:
    from commnav.policies import train as train_mod

    os.makedirs(out_dir, exist_ok=True)
    for old in glob.glob(os.path.join(out_dir, "*.prof")):
        os.remove(old)
    env_fns, no_teacher = train_mod._env_fns, train_mod.fns_no_teacher

    def profiled_env_fns(*a, **k):
        fns, spec = env_fns(*a, **k)
        return [ProfiledFactory(f, out_dir) for f in fns], spec

    train_mod._env_fns = profiled_env_fns
    train_mod.fns_no_teacher = lambda spec, n: [ProfiledFactory(f, out_dir) for f in no_teacher(spec, n)]
    kw = {"num_envs": 8, "workers": 2, "seed": 0}
    kw.update(
        {"bc_steps": steps, "ppo_steps": 0} if algo == "dagger" else {"bc_steps": 0, "ppo_steps": steps}
    )
    profiler = cProfile.Profile(time.process_time)
    profiler.enable()
    train_mod.train("ddppo", os.path.join(out_dir, "run"), force=True, log_progress=False, **kw)
    profiler.disable()
    profiler.dump_stats(os.path.join(out_dir, "main.prof"))
    _table(os.path.join(out_dir, "main.prof"), MAIN_ROWS)
    for path in sorted(glob.glob(os.path.join(out_dir, "worker-*.prof"))):
        _table(path, WORKER_ROWS)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3])
