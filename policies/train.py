"""`commnav train` / `commnav finetune` as library functions (the CLI commands are thin over these).

Recipes (every checkpoint records which made it, `config.recipe`):
- "dagger+ppo" (`--bc-steps N`, the CPU default): DAgger from the scripted teacher (policies.dagger),
  then PPO (policies.ppo.run_ppo) continues from the student's weights for `--ppo-steps`;
- "dagger": `--ppo-steps 0`;
- "ppo": `--bc-steps 0`, pure RL (the paper's recipe);
- "finetune": `finetune(from_checkpoint, policy="comm"|"comm-l", comm=...)` loads a trained baseline,
  adds the frozen COMM input (zero-initialised, so the loaded behaviour is unchanged at step 0:
  policies.nets.transfer_weights) and continues with the same recipe; with the source's own policy
  ("finetune(ppo)": `--policy ddppo --bc-steps 0 --ppo-steps N`) it continues the same network, e.g. PPO
  after a DAgger student.

Run folder `run_dir`: `dagger/last.pt` (+ its train_log.jsonl, tb/), `ppo/` likewise, and `policy.pt`: the
final weights without optimiser or RNG (what `commnav eval --policy` and the shipped
policies/checkpoints/<policy>.pt are). `--resume` continues a killed run where it stopped.
"""

from __future__ import annotations

import io
from dataclasses import asdict
from pathlib import Path

import torch

from commnav.cores import resolve_workers
from commnav.policies.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from commnav.policies.dagger import (
    CHECKPOINT_KIND,
    TEACHERS,
    DAggerArgs,
    TrainEnvSpec,
    default_dist,
    run_dagger,
)
from commnav.policies.nets import (
    POLICY_INPUTS,
    NetConfig,
    build_actor_critic,
    env_requirements,
    transfer_weights,
)

__all__ = ["COMM_POLICIES", "export_policy", "finetune", "train"]

#: Configs whose input is a COMM estimate, and the COMM kind each needs.
COMM_POLICIES = {"comm": "structured", "comm-l": "language"}
POLICY_FILE = "policy.pt"
#: Where `train` writes a COMM given as checkpoint contents (`finetune` continuing a COMM policy passes
#: the one embedded in it), since the env workers load a file.
SOURCE_COMM_FILE = "source_comm.pt"
#: What `finetune` can start from a trained `ddppo`: the paper's COMM recipe (comm, comm-l), and the
#: message / social baselines from the same start (so comparisons with comm share start, recipe, steps).
FINETUNE_POLICIES = ("comm", "comm-l", "ddppo-int", "sda")
#: comm-l's default voice: the shipped COMM_L (comm_l_precise.pt) learned the `precise` verbaliser's
#: sentences (docs/results/comm.md); the checkpoint records it and `commnav eval` defaults to it.
DEFAULT_VERBALISER = "precise"
#: The COMM checkpoints `--comm` defaults to (shipped).
DEFAULT_COMM = {
    "comm": "policies/checkpoints/comm_st_mlp.pt",
    "comm-l": "policies/checkpoints/comm_l_precise.pt",
}


def _comm_blob(path: str | Path, policy: str) -> dict:
    """The COMM checkpoint, checked and embedded whole in the policy checkpoint (self-contained)."""
    from commnav.policies.comm_net import load_comm

    est = load_comm(path)
    if est.kind != COMM_POLICIES[policy]:
        raise ValueError(
            f"--comm {path} is a {est.kind} COMM but policy {policy!r} needs a {COMM_POLICIES[policy]} "
            f"one: pass e.g. {DEFAULT_COMM[policy]}"
        )
    return load_checkpoint(path, kind="comm")


def _env_fns(
    policy, net_cfg, n_envs, *, teacher, comm_path, num_humans, scenes_root, task_overrides, verbaliser
):
    req = env_requirements(policy, net_cfg)
    spec = TrainEnvSpec(
        obs_mode=req["obs_mode"],
        comm_mode=req["comm_mode"],
        privileged=req["privileged"],
        teacher=teacher,
        comm_checkpoint=str(comm_path) if comm_path else None,
        num_humans=num_humans,
        split="train",
        scenes_root=str(scenes_root) if scenes_root else None,
        task_overrides=dict(task_overrides or {}),
        verbaliser=verbaliser if req["comm_mode"] == "language" else None,
    )
    return [spec] * n_envs, spec


def _obs_space(spec: TrainEnvSpec, keys) -> tuple[dict, dict, dict]:
    """The student's observation spaces (one probe env: exact shapes), their shapes, the task config."""
    from dataclasses import replace

    env = replace(spec, teacher=None)()
    try:
        spaces = {k: env.observation_space[k] for k in keys}
        cfg = env.unwrapped.cfg.to_dict()
    finally:
        env.close()
    return spaces, {k: list(s.shape) for k, s in spaces.items()}, cfg


def spaces_from_shapes(shapes: dict) -> dict:
    import gymnasium as gym
    import numpy as np

    return {k: gym.spaces.Box(-np.inf, np.inf, tuple(v), np.float32) for k, v in shapes.items()}


def _recipe(bc_steps: int, ppo_steps: int, finetune: bool) -> str:
    base = "+".join(s for s, n in (("dagger", bc_steps), ("ppo", ppo_steps)) if n > 0)
    return f"finetune({base})" if finetune else base


def train(
    policy: str,
    run_dir: Path | str,
    *,
    bc_steps: int = 1_000_000,
    ppo_steps: int = 0,
    net_cfg: NetConfig | None = None,
    dagger: DAggerArgs | None = None,
    ppo_args=None,
    num_envs: int = 4,
    workers: int = 2,
    num_humans: int = 2,
    scenes_root: Path | str | None = None,
    task_overrides: dict | None = None,
    comm: str | Path | dict | None = None,
    verbaliser: str | None = None,
    resume: bool = False,
    force: bool = False,
    device: str = "cpu",
    log_progress: bool = True,
    _init_state: dict | None = None,
    _source: str | None = None,
    stop_after: int | None = None,
) -> Path:
    """Train `policy` into `run_dir`; returns `run_dir/policy.pt`."""
    if policy not in POLICY_INPUTS:
        raise ValueError(f"unknown learned policy {policy!r}: choose one of {', '.join(POLICY_INPUTS)}")
    if bc_steps < 0 or ppo_steps < 0 or bc_steps + ppo_steps == 0:
        raise ValueError("--bc-steps and --ppo-steps must be >= 0 and not both 0")
    if num_envs < 1:
        raise ValueError(f"--num-envs must be >= 1 (got {num_envs})")
    workers = resolve_workers(workers)
    if policy in COMM_POLICIES and _init_state is None:
        raise ValueError(
            f"policy {policy!r} reads a frozen COMM: train it with `commnav finetune --from CKPT --policy "
            f"{policy}` (the paper's recipe; a trained ddppo is the start)"
        )
    run_dir = Path(run_dir)
    if run_dir.exists() and any(run_dir.iterdir()) and not (resume or force):
        raise ValueError(f"{run_dir} already holds a run: pass --resume to continue it or --force to restart")
    net_cfg = net_cfg or NetConfig()
    dagger = dagger or DAggerArgs(steps=max(bc_steps, 1))
    if bc_steps:
        dagger = DAggerArgs(**{**asdict(dagger), "steps": bc_steps})
    comm_path = None
    comm_blob = None
    if policy in COMM_POLICIES:
        if isinstance(comm, dict):  # a COMM checkpoint's contents: the env workers load a file
            comm = save_checkpoint(run_dir / SOURCE_COMM_FILE, comm)
        comm_path = Path(comm or DEFAULT_COMM[policy])
        comm_blob = _comm_blob(comm_path, policy)
    if policy == "comm-l" and verbaliser is None:
        verbaliser = DEFAULT_VERBALISER  # the voice the shipped COMM_L was trained on
    dist = default_dist() if device == "cpu" else _cuda_dist(device)
    fns, spec = _env_fns(
        policy,
        net_cfg,
        num_envs,
        teacher=TEACHERS[policy] if bc_steps else None,
        comm_path=comm_path,
        num_humans=num_humans,
        scenes_root=scenes_root,
        task_overrides=task_overrides,
        verbaliser=verbaliser,
    )
    torch.manual_seed(dagger.seed)
    spaces, shapes, task_cfg = _obs_space(spec, _keys(policy, net_cfg))
    model = build_actor_critic(policy, spaces, net_cfg)
    if _init_state is not None:
        transfer_weights(model, _init_state)
    meta = {
        "policy": policy,
        "net": net_cfg.to_dict(),
        "obs_shapes": shapes,
        "env": env_requirements(policy, net_cfg),
        "task": task_cfg,
        "num_humans": num_humans,
        "recipe": _recipe(bc_steps, ppo_steps, _init_state is not None),
        "teacher": TEACHERS[policy] if bc_steps else None,
        "finetuned_from": _source,
        "comm_checkpoint": str(comm_path) if comm_path else None,
        "verbaliser": verbaliser,
    }
    last = None
    dagger_last = run_dir / "dagger" / "last.pt"
    ppo_last = run_dir / "ppo" / "last.pt"
    if not resume:
        for p in (dagger_last, ppo_last):
            p.unlink(missing_ok=True)  # --force: a fresh run in a reused folder
    log = _make_log(run_dir, dist, resume)
    try:
        with _progress(log, bc_steps + ppo_steps, log_progress):
            if bc_steps:
                last = run_dagger(
                    dagger,
                    model,
                    fns,
                    dagger_last.parent,
                    dist,
                    log,
                    workers=workers,
                    meta=meta,
                    resume=resume and dagger_last.is_file(),
                    stop_after=stop_after,
                )
                ck = load_checkpoint(last, kind=CHECKPOINT_KIND)
                model.load_state_dict(ck["model"])
                if not ck["train"]["done"]:
                    return last  # stop_after (tests): stopped as if killed
            if ppo_steps:
                last = _run_ppo(
                    model,
                    ppo_args,
                    ppo_steps,
                    num_envs,
                    workers,
                    fns_no_teacher(spec, num_envs),
                    run_dir,
                    dist,
                    log,
                    meta,
                    resume and ppo_last.is_file(),
                )
    finally:
        log.close()
    out = export_policy(last, run_dir / POLICY_FILE, comm_blob=comm_blob, meta=meta)
    return out


def _keys(policy, net_cfg):
    from commnav.policies.nets import obs_keys

    return obs_keys(policy, net_cfg)


def fns_no_teacher(spec: TrainEnvSpec, n: int) -> list:
    from dataclasses import replace

    return [replace(spec, teacher=None)] * n


def _cuda_dist(device: str):
    from commnav.policies.distributed import Dist

    return Dist.from_env(device=device)


def _make_log(run_dir: Path, dist, resuming: bool):
    from commnav.policies.train_log import TrainLog

    return TrainLog(run_dir, dist.is_main, resume=resuming)


class _NoProgress:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def _progress(log, total: int, on: bool):
    if log is None or not on:
        return _NoProgress()
    return log.progress(total)


def _run_ppo(model, ppo_args, ppo_steps, num_envs, workers, fns, run_dir, dist, log, meta, resuming) -> Path:
    from dataclasses import replace

    from commnav.policies import ppo

    args = replace(ppo_args or ppo.PPOArgs(), total_steps=ppo_steps, num_envs=num_envs, workers=workers)
    stage = Path(run_dir) / "ppo"
    start = stage / "last.pt" if resuming else None
    return ppo.run_ppo(args, model, fns, stage, dist, log, start_checkpoint=start, config=meta)


def export_policy(
    last: Path | str, out: Path | str, comm_blob: dict | None = None, meta: dict | None = None
) -> Path:
    """A usable checkpoint from a training one: weights + config (+ the embedded COMM), without the
    optimiser, RNGs and replay buffer (a few hundred kB instead of MBs)."""
    ck = load_checkpoint(last, kind=CHECKPOINT_KIND, fix="train it again with `commnav train`")
    config = dict(ck["config"])
    if meta:
        config.update(meta)
    train_state = ck.get("train", {})
    body = {
        "kind": CHECKPOINT_KIND,
        "config": config,
        "model": {k: v.clone() for k, v in ck["model"].items()},
        "train_summary": {"env_steps": int(train_state.get("env_steps", 0)), "source": str(last)},
    }
    if comm_blob is None and "comm" in ck:
        comm_blob = ck["comm"]
    if comm_blob is not None:
        body["comm"] = comm_blob
    return save_checkpoint(out, body)


def load_policy_checkpoint(path: Path | str) -> dict:
    ck = load_checkpoint(
        path, kind=CHECKPOINT_KIND, fix="train one with `commnav train` (or restore the file)"
    )
    for key in ("policy", "net", "obs_shapes", "env"):
        if key not in ck.get("config", {}):
            raise CheckpointError(
                f"checkpoint {path} lacks config.{key}: it was not written by `commnav train`"
            )
    return ck


def finetune(
    from_checkpoint: Path | str,
    run_dir: Path | str,
    *,
    policy: str = "comm",
    comm: str | Path | None = None,
    **kwargs,
) -> Path:
    """Load a trained baseline (`ddppo`), add the frozen COMM input (zero-initialised: the loaded policy
    acts the same at step 0) and continue with the same recipe; returns `run_dir/policy.pt`.

    `policy` may also be the source's own config: the same network continues under a new recipe (e.g.
    PPO after a DAgger student, `--bc-steps 0 --ppo-steps N --ppo anchor_coef=10`)."""
    src = load_policy_checkpoint(from_checkpoint)
    if policy not in FINETUNE_POLICIES and policy != src["config"]["policy"]:
        raise ValueError(
            f"finetune adds an input to a trained policy (or continues the source's own, here "
            f"{src['config']['policy']!r}): --policy must be one of {', '.join(FINETUNE_POLICIES)}"
        )
    if comm is None and policy in COMM_POLICIES and policy == src["config"]["policy"] and "comm" in src:
        comm = src["comm"]  # continuing a COMM policy keeps its embedded COMM (the default may have changed)
    net_cfg = NetConfig.from_dict(src["config"]["net"])
    kwargs.setdefault("net_cfg", net_cfg)
    if kwargs["net_cfg"] != net_cfg:
        raise ValueError("finetune keeps the source's network: do not pass another --encoder/--core/--hidden")
    return train(
        policy,
        run_dir,
        comm=comm,
        _init_state=src["model"],
        _source=str(from_checkpoint),
        **kwargs,
    )


def _bytes(obj) -> int:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.tell()
