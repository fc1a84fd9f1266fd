"""`commnav bench train`: end-to-end training speed (env + inference + update) of the default config.

Protocol: the real training loop of ``algo`` (``ppo``: policies.ppo.run_ppo, PPOStage; ``dagger``:
policies.dagger.run_dagger, DAggerStage with the scripted teacher inside the env workers; both through
policies/train_loop.py) on the default config (``ddppo``, scan encoder, GRU 128, 8 envs on 2 env worker
processes, rollout 128), for ``warmup`` + ``updates`` iterations. The warm-up iterations (worker spawn,
house compiles, numba cache loads, allocator warm-up; for DAgger also the filling of the replay buffer,
so each timed update replays as many rollouts as in a long run) are not timed. Printed, over the timed
iterations:
- env-steps/s (wall clock) and the time per 1,000 steps in each phase: env (the learner waits for the
  workers: env step, and for DAgger the teacher's label), inference (observations -> actions, on the
  learner) and update (PPO: GAE + epochs; DAgger: the imitation epochs over the replay buffer);
- CPU seconds per 1,000 steps of the learner and of the env workers (from /proc), and the steps/s those
  CPU costs allow on this machine's cores: with perfect overlap (cores / total), and for this
  synchronous loop (learner + workers / W in a row). CPU time moves much less than wall time on a
  loaded machine (it still grows somewhat: shared caches, hyper-threads), so report them beside the
  wall figure;
- the load average (other jobs on the machine slow the wall figure: it is printed with it), and the
  ratio to the paper's DD-PPO speed (about 390 steps/s on 4 A100s) with its caveats.

With ``baseline`` (another checkout with its own ``.venv``, as `commnav bench eval --baseline`), each
checkout then runs the whole real `commnav train` command (``--bc-steps N`` or ``--bc-steps 0 --ppo-steps
N``, the same config) ``repeats`` times, alternating (A B A B ...) so a load change on the shared machine
hits both alike. Its figure is env-steps/s between the log rows of the last warm-up iteration and the
last iteration (train_log.jsonl's time stamps: logging and TensorBoard included, the start-up not), the
whole command's CPU seconds (it and its env workers) beside it; the ratio is this / baseline, and the
train logs (timing columns aside) and the exported weights are compared: a speed-up that keeps the
semantics must leave them identical.
"""

from __future__ import annotations

import hashlib
import io
import multiprocessing as mp
import os
import resource
import subprocess
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

from commnav.checkout import Checkout
from commnav.cores import resolve_workers

ALGOS = ("ppo", "dagger")
#: Untimed iterations first, by algo (DAgger: its default replay length, so the buffer is full).
DEFAULT_WARMUP = {"ppo": 2, "dagger": 8}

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
    warmup: int | None = None,
    bf16: bool = False,
    update_threads: int | None = None,
    scenes_root=None,
    print_fn=print,
    algo: str = "ppo",
    baseline: Path | str | None = None,
    repeats: int = 1,
    overlap: bool = False,
) -> dict:
    """Run the protocol of the module docstring; returns the figures (and prints them)."""
    if algo not in ALGOS:
        raise ValueError(f"unknown --algo {algo!r}: choose ppo or dagger")
    warmup = DEFAULT_WARMUP[algo] if warmup is None else warmup
    if updates < 1 or warmup < 1:
        raise ValueError(f"--updates and --warmup must be >= 1 (got {updates}, {warmup})")
    if repeats < 1:
        raise ValueError(f"--repeats must be >= 1 (got {repeats})")
    if algo == "dagger" and (bf16 or update_threads):
        raise ValueError("--bf16 and --update-threads are PPO update options: drop them with --algo dagger")
    if overlap and algo != "dagger":
        raise ValueError("--overlap is a DAgger setting (--dagger overlap=true): use it with --algo dagger")
    base = Checkout.baseline(baseline) if baseline is not None else None
    result = _bench_in_process(
        algo, policy, encoder, core, hidden, num_envs, workers, rollout, updates, warmup, bf16,
        update_threads, scenes_root, print_fn, overlap,
    )  # fmt: skip
    if base is not None:
        cmd = _TrainCommand(algo, policy, encoder, core, hidden, num_envs, workers, rollout, updates, warmup,
                            scenes_root, overlap)  # fmt: skip
        result["ab"] = _alternate(cmd, [Checkout.this(), base], repeats, print_fn)
    return result


def _bench_in_process(
    algo, policy, encoder, core, hidden, num_envs, workers, rollout, updates, warmup, bf16, update_threads,
    scenes_root, print_fn, overlap=False,
) -> dict:  # fmt: skip
    from commnav.policies.nets import NetConfig, build_actor_critic, env_requirements
    from commnav.policies.train_log import TrainLog, read_train_log
    from commnav.scenes.catalog import default_scenes_root

    net_cfg = NetConfig(encoder=encoder, core=core, hidden=hidden)
    root = str(scenes_root or default_scenes_root())
    total = warmup + updates
    marks: dict[int, tuple[float, float, float]] = {}

    def mark(update: int, _model) -> None:
        marks[update] = (time.perf_counter(), time.process_time(), _children_cpu_s())

    if algo == "ppo":
        from commnav.policies.ppo import PPOArgs, run_ppo
        from commnav.tasks.vector import env_factory

        env_kwargs = {**env_requirements(policy, net_cfg), "scenes_root": root}
        fns = [env_factory("CommNav-v0", **env_kwargs) for _ in range(num_envs)]
        probe = fns[0]()
        args = PPOArgs(
            total_steps=total * rollout * num_envs,
            num_envs=num_envs,
            workers=resolve_workers(workers),
            rollout=rollout,
            save_every=total + 1,  # no sync point inside the timed window (one reset at the start)
            bf16=bf16,
            update_threads=update_threads,
        )

        def run(model, tmp, log):
            run_ppo(args, model, fns, tmp, log=log, after_update=mark)
    else:
        from commnav.policies.dagger import TEACHERS, DAggerArgs, TrainEnvSpec, run_dagger
        from commnav.policies.nets import COMM_ESTIMATE_KEY, obs_keys

        if COMM_ESTIMATE_KEY in obs_keys(policy, net_cfg):
            raise ValueError(
                "--algo dagger times a policy without a COMM estimator (ddppo, ddppo-int, sda), "
                f"not {policy!r}"
            )
        spec = TrainEnvSpec(**env_requirements(policy, net_cfg), teacher=TEACHERS[policy], scenes_root=root)
        fns = [spec] * num_envs
        probe = replace(spec, teacher=None)()
        args = DAggerArgs(
            steps=total * rollout * num_envs, rollout=rollout, save_every=total + 1, overlap=overlap
        )

        def run(model, tmp, log):
            run_dagger(args, model, fns, tmp, log=log, workers=resolve_workers(workers), after_update=mark)

    model = build_actor_critic(policy, probe.observation_space, net_cfg)
    probe.close()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="commnav-bench-train-") as tmp:
        log = TrainLog(tmp, tensorboard=False, print_every_s=1e9, stream=io.StringIO())
        run(model, tmp, log)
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
            "algo": algo,
            "policy": policy,
            "encoder": encoder,
            "core": core,
            "hidden": hidden,
            "num_envs": num_envs,
            "workers": workers,
            "rollout": rollout,
            "updates_timed": updates,
            "warmup": warmup,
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
    what = "PPO" if algo == "ppo" else f"DAgger (teacher {TEACHERS[policy]} in the env workers)"
    if overlap:
        what += ", overlap on (the next rollout collected during each update)"
        result["config"]["overlap"] = True
        waits = sum(r["time/wait_s"] for r in rows) * per_k
        result["phase_s_per_1k_steps"]["wait"] = waits
    print_fn(
        f"bench train: {what}, {policy} ({encoder} encoder, {core.upper()} {hidden}), {num_envs} envs on "
        f"{workers} env workers, rollout {rollout}, {updates} timed updates ({steps:,} steps) after {warmup} "
        "warm-up" + (", bf16 update" if bf16 else "")
    )
    print_fn(f"  end-to-end: {result['steps_per_s']:,.0f} env-steps/s (wall clock)")
    print_fn(
        "  per 1,000 steps (wall s): "
        + ", ".join(f"{p} {v:.3f}" for p, v in phases.items())
        + (
            "  [env and inference run beside the update; wait: the learner waiting for the rollout after it]"
            if overlap
            else f"  [sum {sum(phases.values()):.3f}]"
        )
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


# --- A/B against another checkout: the whole `commnav train` command, alternating ---------------------------
@dataclass(frozen=True)
class _TrainCommand:
    """The real `commnav train` command both checkouts run (options every checkout has)."""

    algo: str
    policy: str
    encoder: str
    core: str
    hidden: int
    num_envs: int
    workers: int
    rollout: int
    updates: int
    warmup: int
    scenes_root: object
    overlap: bool = False  #: this checkout only (`--dagger overlap=true`): the baseline runs its default

    @property
    def steps(self) -> int:
        return (self.warmup + self.updates) * self.rollout * self.num_envs

    def argv(self, checkout: Checkout, out: Path) -> list[str]:
        cmd = [checkout.python, "-m", "commnav_cli", "train", "--policy", self.policy, "--out", str(out)]
        cmd += ["--force", "--encoder", self.encoder, "--core", self.core, "--hidden", str(self.hidden)]
        cmd += ["--num-envs", str(self.num_envs), "--workers", str(self.workers), "--seed", "0"]
        if self.algo == "dagger":
            cmd += ["--bc-steps", str(self.steps), "--bc-rollout", str(self.rollout)]
            if self.overlap and checkout.label == "this":
                cmd += ["--dagger", "overlap=true"]
        else:
            cmd += ["--bc-steps", "0", "--ppo-steps", str(self.steps), "--ppo", f"rollout={self.rollout}"]
        if self.scenes_root is not None:
            cmd += ["--scenes", str(Path(self.scenes_root).resolve())]
        return cmd


#: train_log columns that are timing, not results (the rest must match between checkouts).
def _is_timing(key: str) -> bool:
    return key in ("time", "steps_per_s") or key.startswith("time/")


def _run_train_once(cmd: _TrainCommand, checkout: Checkout) -> dict:
    from commnav.policies.train_log import read_train_log

    with tempfile.TemporaryDirectory(prefix="commnav-bench-train-ab-") as tmp:
        out = Path(tmp) / "run"
        env = {**os.environ, "PYTHONPATH": ""}  # each checkout imports its own commnav
        cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(
            cmd.argv(checkout, out), cwd=checkout.root, capture_output=True, text=True, env=env
        )
        wall = time.perf_counter() - t0
        cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            last = (proc.stderr.strip() or proc.stdout.strip() or "no output").splitlines()[-1]
            raise RuntimeError(
                f"the {checkout.label} checkout's `commnav train` failed ({proc.returncode}): {last}"
            )
        rows = read_train_log(out)
        weights = _weights_digest(out / "policy.pt")
    first, last = rows[cmd.warmup - 1], rows[-1]
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    return {
        "steps_per_s": (last["steps"] - first["steps"]) / max(last["time"] - first["time"], 1e-9),
        "wall_s": wall,
        "cpu_s_per_1k_steps": 1000.0 * cpu / cmd.steps,
        "load": os.getloadavg(),
        "rows": [{k: v for k, v in r.items() if not _is_timing(k)} for r in rows],
        "weights": weights,
    }


def _weights_digest(path: Path) -> str:
    import torch

    model = torch.load(path, map_location="cpu", weights_only=True)["model"]
    h = hashlib.sha256()
    for k in sorted(model):
        h.update(k.encode())
        h.update(model[k].contiguous().numpy().tobytes())
    return h.hexdigest()


def _alternate(cmd: _TrainCommand, checkouts: list[Checkout], repeats: int, print_fn) -> dict:
    print_fn(
        f"  A/B, the whole `commnav train` command ({cmd.algo}, {cmd.steps:,} steps, the last "
        f"{cmd.updates} iterations timed from train_log.jsonl), {repeats} alternating run(s) per checkout:"
    )
    runs: dict[str, list[dict]] = {c.label: [] for c in checkouts}
    for r in range(repeats):
        for c in checkouts:  # A B A B: a load change hits both alike
            t = _run_train_once(cmd, c)
            runs[c.label].append(t)
            print_fn(
                f"    {c.label} #{r + 1}: {t['steps_per_s']:,.0f} env-steps/s, "
                f"whole command {t['wall_s']:.1f} s, "
                f"CPU {t['cpu_s_per_1k_steps']:.2f} s per 1,000 steps (command + env workers), "
                "load {:.2f} {:.2f} {:.2f}".format(*t["load"])
            )
    best = {k: max(t["steps_per_s"] for t in ts) for k, ts in runs.items()}
    cpu = {k: min(t["cpu_s_per_1k_steps"] for t in ts) for k, ts in runs.items()}
    pairs = list(zip(runs["this"], runs["baseline"], strict=True))
    summary = {
        "best_steps_per_s": best,
        "min_cpu_s_per_1k_steps": cpu,
        "ratio": best["this"] / best["baseline"],
        "cpu_ratio": cpu["baseline"] / cpu["this"],
        "identical_log": all(a["rows"] == b["rows"] for a, b in pairs),
        "identical_weights": all(a["weights"] == b["weights"] for a, b in pairs),
        "runs": {k: [{f: v for f, v in t.items() if f != "rows"} for t in ts] for k, ts in runs.items()},
    }
    print_fn(
        f"  ratio (this / baseline, best of {repeats}): {summary['ratio']:.2f}x env-steps/s "
        f"({best['baseline']:,.0f} -> {best['this']:,.0f}); CPU per step {summary['cpu_ratio']:.2f}x less; "
        f"train log identical (timing aside): {summary['identical_log']}; weights identical: "
        f"{summary['identical_weights']}"
    )
    return summary
