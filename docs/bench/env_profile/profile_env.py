"""Where one env step and one ProcessVectorEnv step go (docs/bench/env_profile/README.md).

    python docs/bench/env_profile/profile_env.py cprofile [STEPS]  # self time, calls per step
    python docs/bench/env_profile/profile_env.py phases [STEPS]    # bench env's phase timers
    python docs/bench/env_profile/profile_env.py vector [STEPS] [--main-block]  # CPU per process, /proc

Run from a checkout with its .venv (`.venv/bin/python docs/...`); the default houses (`commnav scenes build`).
"""

from __future__ import annotations

import cProfile
import os
import pstats
import sys
import time

import numpy as np

from commnav.scenes.catalog import default_scenes_root
from commnav.tasks.bench import _episode, _make_env, profile_phases, time_one_env


def cprofile_table(steps: int) -> None:
    env = _make_env("column", default_scenes_root())
    step = _episode(env, 0, 300)
    for _ in range(300):
        step()
    start = time.process_time()
    for _ in range(steps):
        step()
    print(f"without the profiler: {(time.process_time() - start) / steps * 1e6:.1f} CPU us/step")
    profile = cProfile.Profile()
    profile.enable()
    for _ in range(steps):
        step()
    profile.disable()
    rows = sorted(
        (
            (tt, nc, f"{f.split('/')[-1]}:{line}({name})")
            for (f, line, name), (_, nc, tt, _, _) in pstats.Stats(profile).stats.items()
        ),
        reverse=True,
    )
    print(
        f"with it: {sum(r[0] for r in rows) / steps * 1e6:.1f} us/step (the profiler inflates Python calls)"
    )
    print("self us/step  calls/step  function")
    for tt, nc, name in rows[:45]:
        print(f"{tt / steps * 1e6:12.2f}  {nc / steps:10.2f}  {name}")
    env.close()


def phases(steps: int) -> None:
    env = _make_env("column", default_scenes_root())
    print("load", os.getloadavg()[0])
    result = profile_phases(env, steps, 300, episodes=2, seed=100)
    for key, value in result["us_per_step"].items():
        print(f"{key:45s} {value:7.1f}")
    print(f"{'total':45s} {sum(result['us_per_step'].values()):7.1f}")
    wall, cpu = time_one_env(env, steps, 300, episodes=2)
    print(f"one env without timers: {wall:,.0f} steps/s, {cpu:,.0f} steps/CPU-s; load {os.getloadavg()[0]}")
    env.close()


def _cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def vector(steps: int, main_block: bool) -> None:
    from commnav.tasks.vector import make_vector_env

    venv = make_vector_env(
        8,
        mode="processes",
        workers=2,
        main_block=main_block,
        depth_backend="column",
        scenes_root=str(default_scenes_root()),
    )
    rng = np.random.default_rng(0)
    venv.reset(seed=0)
    for _ in range(100):
        venv.step(rng.uniform(-1, 1, (8, 2)))
    pids = [os.getpid()] + [p.pid for p in venv._procs]
    before, start = [_cpu_ticks(p) for p in pids], time.perf_counter()
    for _ in range(steps):
        venv.step(rng.uniform(-1, 1, (8, 2)))
    wall = time.perf_counter() - start
    cpu = [(_cpu_ticks(p) - b) / os.sysconf("SC_CLK_TCK") for p, b in zip(pids, before, strict=True)]
    blocks = [b - a for a, b in zip(venv._bounds[:-1], venv._bounds[1:], strict=True)]
    print(
        f"main_block={main_block}: {steps * 8 / wall:,.0f} steps/s, {steps * 8 / sum(cpu):,.0f} steps/CPU-s; "
        f"load {os.getloadavg()[0]}"
    )
    print(f"main process: {cpu[0] / steps * 1e6:.0f} CPU us per vector step")
    own = blocks[0] if main_block else 0
    if own:
        print(f"  (it steps {own} envs itself: {cpu[0] / steps / own * 1e6:.0f} CPU us per env step)")
    for k, c in enumerate(cpu[1:]):
        n = blocks[k + (1 if main_block else 0)]
        print(f"worker {k}: {c / steps / n * 1e6:.0f} CPU us per env step ({n} envs)")
    venv.close()


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else "cprofile"
    n = int(sys.argv[2]) if len(sys.argv) > 2 and sys.argv[2].isdigit() else 2000
    if what == "cprofile":
        cprofile_table(n)
    elif what == "phases":
        phases(n)
    elif what == "vector":
        vector(n if len(sys.argv) > 2 and sys.argv[2].isdigit() else 300, "--main-block" in sys.argv)
    else:
        raise SystemExit(f"unknown {what!r}: cprofile, phases or vector")
