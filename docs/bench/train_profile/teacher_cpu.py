"""One env + TeacherWrapper in one process: CPU time per step of the env and of the teacher's label.

    .venv/bin/python docs/bench/train_profile/teacher_cpu.py explorer 3000 --random [--prof]

--random drives with uniform random actions (a student's mistakes: more searching), else the teacher
drives; --prof adds a cProfile table (tottime).
"""

from __future__ import annotations

import cProfile
import io
import pstats
import sys
import time

import numpy as np

from commnav.policies.dagger import TrainEnvSpec


def main(teacher: str, steps: int, random_driver: bool, profile: bool) -> None:
    comm = "structured" if teacher == "explorer-comm" else "none"
    env = TrainEnvSpec(obs_mode="scan", comm_mode=comm, privileged=False, teacher=teacher)()
    _obs, info = env.reset(seed=1)
    for _ in range(50):  # warm-up: kernels loaded, first frontier
        _obs, _r, te, tr, info = env.step(info["teacher_action"])
        if te or tr:
            _obs, info = env.reset(seed=2)
    label, spent = env._label, [0.0]

    def timed_label(obs, inf):
        t = time.process_time()
        out = label(obs, inf)
        spent[0] += time.process_time() - t
        return out

    env._label = timed_label
    profiler = cProfile.Profile()
    drive = np.random.default_rng(0)
    episode = 3
    t0 = time.process_time()
    if profile:
        profiler.enable()
    for _ in range(steps):
        a = drive.uniform(-1, 1, 2).astype(np.float32) if random_driver else info["teacher_action"]
        _obs, _r, te, tr, info = env.step(a)
        if te or tr:
            _obs, info = env.reset(seed=episode)
            episode += 1
    profiler.disable()
    total = time.process_time() - t0
    per = 1e3 / steps
    print(
        f"{teacher}: {steps} steps ({episode - 3} resets), CPU per step: total {total * per:.3f} ms, "
        f"teacher {spent[0] * per:.3f} ms, env {(total - spent[0]) * per:.3f} ms"
    )
    if profile:
        out = io.StringIO()
        pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(25)
        print(out.getvalue())


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(args[0] if args else "explorer", int(args[1]) if len(args) > 1 else 3000, "--random" in sys.argv,
         "--prof" in sys.argv)  # fmt: skip
