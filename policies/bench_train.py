"""`commnav bench train`: end-to-end training speed (env + inference + update) of the default config.

Protocol: the real training loop (policies.ppo.run_ppo) on the default config (``ddppo``, scan encoder,
GRU 128, 8 envs on 2 env worker processes, rollout 128), for ``warmup`` + ``updates`` PPO updates.
The warm-up updates (worker spawn, house compiles, numba cache loads, allocator warm-up) are not timed.
Printed, over the timed updates:
- env-steps/s (wall clock) and the time per 1,000 steps in each phase: env (the learner waits for the
  workers), inference (observations -> actions, on the learner) and update (GAE + PPO epochs);
- CPU seconds per 1,000 steps of the learner and of the env workers (from /proc), and the steps/s those
  CPU costs allow on this machine's cores: with perfect overlap (cores / total), and for this
  synchronous loop (learner + workers / W in a row). CPU time moves much less than wall time on a
  loaded machine (it still grows somewhat: shared caches, hyper-threads), so report them beside the
  wall figure;
- the load average (other jobs on the machine slow the wall figure: it is printed with it), and the
  ratio to the paper's DD-PPO speed (about 390 steps/s on 4 A100s) with its caveats.
"""

from __future__ import annotations

import io
import multiprocessing as mp
import os
import tempfile
import time
from pathlib import Path

from commnav.cores import resolve_workers

#: The paper's training speed: DD-PPO, about 390 env-steps/s on 4 A100 GPUs (its "Policy Training").
PAPER_STEPS_PER_S = 390.0
PAPER_CAVEAT = (
    "the paper renders Habitat-style depth and detector images and runs a ResNet on 4 A100s; this run "
    "casts a 32-column scan on CPU into an MLP + GRU, on the cores above: a different simulator cost "
    "and network, so the ratio says what a user waits, not that the same computation got faster"
)


def _children_cpu_s() -> float:
    """User + system CPU seconds of this process's live children (the env workers), from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for child in mp.active_children():
        try:
            fields = Path(f"/proc/{child.pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
        except (OSError, IndexError, ValueError):
            continue
    return total


def bench_train(
    policy: str = "ddppo",
    encoder: str = "scan",
    core: str = "gru",
    hidden: int = 128,
    num_envs: int = 8,
    workers: int = 2,
    rollout: int = 128,
    updates: int = 8,
    warmup: int = 2,
    bf16: bool = False,
    update_threads: int | None = None,
    scenes_root=None,
    print_fn=print,
) -> dict:
    """Run the protocol of the module docstring; returns the figures (and prints them)."""
    from commnav.policies.nets import NetConfig, build_actor_critic, env_requirements
    from commnav.policies.ppo import PPOArgs, run_ppo
    from commnav.policies.train_log import TrainLog, read_train_log
    from commnav.scenes.catalog import default_scenes_root
    from commnav.tasks.vector import env_factory

    if updates < 1 or warmup < 1:
        raise ValueError(f"--updates and --warmup must be >= 1 (got {updates}, {warmup})")
    net_cfg = NetConfig(encoder=encoder, core=core, hidden=hidden)
    env_kwargs = {
        **env_requirements(policy, net_cfg),
        "scenes_root": str(scenes_root or default_scenes_root()),
    }
    fns = [env_factory("CommNav-v0", **env_kwargs) for _ in range(num_envs)]
    probe = fns[0]()
    model = build_actor_critic(policy, probe.observation_space, net_cfg)
    probe.close()
    total = warmup + updates
    args = PPOArgs(
        total_steps=total * rollout * num_envs,
        num_envs=num_envs,
        workers=resolve_workers(workers),
        rollout=rollout,
        save_every=total + 1,  # no sync point inside the timed window (one reset at the start)
        bf16=bf16,
        update_threads=update_threads,
    )
    marks: dict[int, tuple[float, float, float]] = {}

    def mark(update: int, _model) -> None:
        marks[update] = (time.perf_counter(), time.process_time(), _children_cpu_s())

    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="commnav-bench-train-") as tmp:
        log = TrainLog(tmp, tensorboard=False, print_every_s=1e9, stream=io.StringIO())
        run_ppo(args, model, fns, tmp, log=log, after_update=mark)
        log.close()
        rows = read_train_log(tmp)[warmup:]
    load_after = os.getloadavg()
    (w0, c0, k0), (w1, c1, k1) = marks[warmup], marks[total]
    steps = updates * rollout * num_envs
    per_k = 1000.0 / steps
    phases = {p: sum(r[f"time/{p}_s"] for r in rows) * per_k for p in ("env", "inference", "update")}
    learner_cpu, worker_cpu = (c1 - c0) * per_k, (k1 - k0) * per_k
    cores = os.cpu_count() or 1
    result = {
        "config": {
            "policy": policy,
            "encoder": encoder,
            "core": core,
            "hidden": hidden,
            "num_envs": num_envs,
            "workers": workers,
            "rollout": rollout,
            "updates_timed": updates,
            "bf16": bf16,
            "update_threads": update_threads,
        },
        "steps_per_s": steps / (w1 - w0),
        "phase_s_per_1k_steps": phases,
        "cpu_s_per_1k_steps": {"learner": learner_cpu, "env_workers": worker_cpu},
        "cpu_bound_steps_per_s": 1000.0 * cores / (learner_cpu + worker_cpu),
        # The loop is synchronous: the workers step in parallel while the learner waits, then the
        # learner infers / updates while they wait. On an idle machine with a core per worker a step
        # then costs about learner + workers / W of CPU time in a row.
        "sync_estimate_steps_per_s": 1000.0 / (learner_cpu + worker_cpu / max(min(workers, cores), 1)),
        "cores": cores,
        "load_before": load_before,
        "load_after": load_after,
        "paper_steps_per_s": PAPER_STEPS_PER_S,
    }
    result["ratio_to_paper"] = result["steps_per_s"] / PAPER_STEPS_PER_S
    print_fn(
        f"bench train: {policy} ({encoder} encoder, {core.upper()} {hidden}), {num_envs} envs on {workers} "
        f"env workers, rollout {rollout}, {updates} timed updates ({steps:,} steps) after {warmup} warm-up"
        + (", bf16 update" if bf16 else "")
    )
    print_fn(f"  end-to-end: {result['steps_per_s']:,.0f} env-steps/s (wall clock)")
    print_fn(
        "  per 1,000 steps (wall s): "
        + ", ".join(f"{p} {v:.3f}" for p, v in phases.items())
        + f"  [sum {sum(phases.values()):.3f}]"
    )
    print_fn(
        f"  CPU s per 1,000 steps: learner {learner_cpu:.3f}, env workers {worker_cpu:.3f} -> at most "
        f"{result['cpu_bound_steps_per_s']:,.0f} steps/s on {cores} cores with perfect overlap; "
        f"~{result['sync_estimate_steps_per_s']:,.0f} steps/s for this synchronous loop on an idle machine "
        "(learner + workers / W, a model, not a measurement)"
    )
    print_fn(
        f"  load average (1/5/15 min): before {'/'.join(f'{x:.1f}' for x in load_before)}, after "
        f"{'/'.join(f'{x:.1f}' for x in load_after)} on {cores} cores"
    )
    ratio = result["ratio_to_paper"]
    print_fn(
        f"  vs the paper's ~{PAPER_STEPS_PER_S:.0f} steps/s (DD-PPO, 4 A100s): {ratio:.1f}x "
        f"wall clock ({result['cpu_bound_steps_per_s'] / PAPER_STEPS_PER_S:.1f}x by the CPU bound). "
        f"Caveat: {PAPER_CAVEAT}"
    )
    return result
