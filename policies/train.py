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

Every setting of a run is one :class:`TrainSettings` (policies/settings.py: the CLI flags, `--dagger` /
`--ppo` / `--set` items and an experiment file `--config run.toml` resolve into it); `run_training` checks
all of it before the first write, so a refused run leaves no folder behind.

Run folder `run_dir`: `settings.toml` (the resolved settings: `commnav train --config RUN/settings.toml
--out NEW` runs the same again), `dagger/last.pt` (+ its train_log.jsonl, tb/), `ppo/` likewise, and
`policy.pt`: the final weights without optimiser or RNG (what `commnav eval --policy` and the shipped
policies/checkpoints/<policy>.pt are). `--resume` continues a killed run where it stopped, with the
run's own settings (others are refused by name). Reference: docs/TRAINING_SETTINGS.md.
"""

from __future__ import annotations

import io
import tempfile
from dataclasses import replace
from pathlib import Path

import torch

from commnav.policies.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from commnav.policies.dagger import (
    CHECKPOINT_KIND,
    CONTENT_BLIND_TEACHERS,
    MESSAGE_TEACHERS,
    TEACHERS,
    DAggerArgs,
    TrainEnvSpec,
    default_dist,
    run_dagger,
)
from commnav.policies.nets import (
    NetConfig,
    build_actor_critic,
    deployed_weights,
    env_requirements,
    transfer_weights,
)
from commnav.policies.ppo import run_ppo
from commnav.policies.settings import (
    SETTINGS_FILE,
    SettingError,
    TrainSettings,
    read_settings_file,
    resume_differences,
    write_settings_file,
)
from commnav.policies.settings import to_dict as settings_dict

__all__ = ["COMM_POLICIES", "TrainSettings", "export_policy", "finetune", "run_training", "train"]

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
    policy,
    net_cfg,
    n_envs,
    *,
    teacher,
    comm_path,
    num_humans,
    scenes_root,
    task_overrides,
    verbaliser,
    message_mask="",
):
    req = env_requirements(policy, net_cfg)
    comm_mode = req["comm_mode"]
    if teacher in MESSAGE_TEACHERS and comm_mode == "none":
        if teacher not in CONTENT_BLIND_TEACHERS:
            raise SettingError(
                f"teacher {teacher!r} reads messages but {policy} trains without them: choose a policy with "
                "messages (ddppo-int, comm, comm-l) or a teacher without (explorer, "
                f"{', '.join(CONTENT_BLIND_TEACHERS)})"
            )
        comm_mode = "structured"  # the teacher's channel only: the student's keys have no message
    if message_mask and req["comm_mode"] == "none":
        raise SettingError(f"--message-mask masks messages, but {policy} trains without them")
    spec = TrainEnvSpec(
        obs_mode=req["obs_mode"],
        comm_mode=comm_mode,
        privileged=req["privileged"],
        teacher=teacher,
        comm_checkpoint=str(comm_path) if comm_path else None,
        num_humans=num_humans,
        split="train",
        scenes_root=str(scenes_root) if scenes_root else None,
        task_overrides=dict(task_overrides or {}),
        verbaliser=verbaliser if req["comm_mode"] == "language" else None,
        message_mask=message_mask,
    )
    return [spec] * n_envs, spec


def _obs_space(spec: TrainEnvSpec, keys) -> tuple[dict, dict, dict]:
    """The student's observation spaces (one probe env: exact shapes), their shapes, the task config."""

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


def _settings_from_keywords(
    policy: str,
    *,
    bc_steps: int = 1_000_000,
    ppo_steps: int = 0,
    net_cfg: NetConfig | None = None,
    dagger: DAggerArgs | None = None,
    ppo_args=None,
    num_envs: int = 4,
    workers: int = 2,
    num_humans: int = 2,
    seed: int | None = None,
    scenes_root: Path | str | None = None,
    task_overrides: dict | None = None,
    comm: str | Path | dict | None = None,
    verbaliser: str | None = None,
    device: str = "cpu",
    finetune_from: str | None = None,
) -> TrainSettings:
    if seed is None:  # the run's one seed; a DAggerArgs / PPOArgs given with its own carries it
        seed = next((a.seed for a in (dagger, ppo_args) if a is not None), 0)
    return TrainSettings(
        policy=policy,
        bc_steps=bc_steps,
        ppo_steps=ppo_steps,
        num_envs=num_envs,
        workers=workers,
        num_humans=num_humans,
        seed=seed,
        device=device,
        scenes=str(scenes_root) if scenes_root is not None else None,
        verbaliser=verbaliser,
        comm=None if comm is None or isinstance(comm, dict) else str(comm),
        finetune_from=finetune_from,
        task=dict(task_overrides or {}),
        net=net_cfg or NetConfig(),
        dagger=dagger,
        ppo=ppo_args,
    )


#: train()'s keywords that are settings (the rest say how to run: resume, force, progress, tests).
_RUN_KEYWORDS = ("resume", "force", "log_progress", "stop_after")


def train(policy: str, run_dir: Path | str, **kwargs) -> Path:
    """Train `policy` into `run_dir`; returns `run_dir/policy.pt`.

    Keywords: the settings (`bc_steps`, `ppo_steps`, `net_cfg`, `dagger` (DAggerArgs), `ppo_args`
    (PPOArgs), `num_envs`, `workers`, `num_humans`, `seed`, `scenes_root`, `task_overrides`, `comm` (a
    path, or a COMM checkpoint's contents), `verbaliser`, `device`), which build one
    :class:`TrainSettings` (policies/settings.py), and `resume`, `force`, `log_progress`, `stop_after`
    (tests: stop as if killed after that DAgger iteration's checkpoint). :func:`run_training` takes a
    TrainSettings directly."""
    run_kw = {k: kwargs.pop(k) for k in _RUN_KEYWORDS if k in kwargs}
    comm = kwargs.get("comm")
    return run_training(
        _settings_from_keywords(policy, **kwargs),
        run_dir,
        comm_blob=comm if isinstance(comm, dict) else None,
        **run_kw,
    )


def run_training(
    settings: TrainSettings,
    run_dir: Path | str,
    *,
    resume: bool = False,
    force: bool = False,
    log_progress: bool = True,
    stop_after: int | None = None,
    comm_blob: dict | None = None,
) -> Path:
    """Run the training `settings` describe into `run_dir`; returns `run_dir/policy.pt`.

    Everything is checked before the first write (a refused run leaves no folder behind): the settings,
    the finetune source and COMM, the run folder, and on `resume` that the settings equal the run's
    `settings.toml` (docs/TRAINING_SETTINGS.md). `comm_blob`: a COMM checkpoint's contents (finetune
    continuing a COMM policy passes the one embedded in its source; `settings.comm` stays None)."""
    run_dir = Path(run_dir)
    settings, init_state, comm_blob = _resolve_source(settings, comm_blob)
    policy, net_cfg = settings.policy, settings.net
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"--out {run_dir} is a file: give a folder for the run")
    if run_dir.exists() and any(run_dir.iterdir()) and not (resume or force):
        raise ValueError(f"{run_dir} already holds a run: pass --resume to continue it or --force to restart")
    if resume:
        _check_resume(run_dir, settings)
    comm_path = None
    if policy in COMM_POLICIES:
        comm_path = Path(settings.comm or DEFAULT_COMM[policy])
        if comm_blob is None:
            comm_blob = _comm_blob(comm_path, policy)
        else:
            comm_path = run_dir / SOURCE_COMM_FILE  # written below, after every check
    verbaliser = settings.verbaliser
    if policy == "comm-l" and verbaliser is None:
        verbaliser = DEFAULT_VERBALISER  # the voice the shipped COMM_L was trained on
    dist = default_dist() if settings.device == "cpu" else _cuda_dist(settings.device)
    bc_steps, ppo_steps = settings.bc_steps, settings.ppo_steps
    teacher = (settings.teacher or TEACHERS[policy]) if bc_steps else None
    fns, spec = _env_fns(
        policy,
        net_cfg,
        settings.num_envs,
        teacher=teacher,
        comm_path=comm_path,
        num_humans=settings.num_humans,
        scenes_root=settings.scenes,
        task_overrides=settings.task,
        verbaliser=verbaliser,
        message_mask=settings.message_mask,
    )
    torch.manual_seed(settings.seed)
    with tempfile.TemporaryDirectory() as tmp:  # the probe env reads a COMM file, not yet in run_dir
        probe = spec
        if comm_path == run_dir / SOURCE_COMM_FILE:
            probe = replace(
                spec, comm_checkpoint=str(save_checkpoint(Path(tmp) / SOURCE_COMM_FILE, comm_blob))
            )
        spaces, shapes, task_cfg = _obs_space(probe, _keys(policy, net_cfg))  # checks scenes, task, COMM
    # The first write comes after every check: a refused run leaves nothing behind.
    if dist.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        write_settings_file(run_dir, settings)
        if comm_path == run_dir / SOURCE_COMM_FILE:
            save_checkpoint(comm_path, comm_blob)  # the env workers load a file
    dist.barrier()
    model = build_actor_critic(policy, spaces, net_cfg)
    if init_state is not None:
        transfer_weights(model, init_state)
    meta = {
        "policy": policy,
        "net": net_cfg.to_dict(),
        "obs_shapes": shapes,
        "env": env_requirements(policy, net_cfg),
        "task": task_cfg,
        "num_humans": settings.num_humans,
        "recipe": _recipe(bc_steps, ppo_steps, init_state is not None),
        "teacher": teacher,
        "message_mask": settings.message_mask,
        "finetuned_from": settings.finetune_from,
        "comm_checkpoint": str(comm_path) if comm_path else None,
        "verbaliser": verbaliser,
        "settings": settings_dict(settings),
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
                    settings.dagger,
                    model,
                    fns,
                    dagger_last.parent,
                    dist,
                    log,
                    workers=settings.workers,
                    meta=meta,
                    resume=resume and dagger_last.is_file(),
                    stop_after=stop_after,
                )
                ck = load_checkpoint(last, kind=CHECKPOINT_KIND)
                model.load_state_dict(ck["model"])
                if not ck["train"]["done"]:
                    return last  # stop_after (tests): stopped as if killed
            if ppo_steps:
                start = ppo_last if resume and ppo_last.is_file() else None
                last = run_ppo(
                    settings.ppo, model, ppo_env_fns(spec, settings), run_dir / "ppo", dist, log,
                    start_checkpoint=start, config=meta,
                )  # fmt: skip
    finally:
        log.close()
    out = export_policy(last, run_dir / POLICY_FILE, comm_blob=comm_blob, meta=meta)
    return out


def _resolve_source(settings: TrainSettings, comm_blob: dict | None):
    """A finetune's source: (settings with the source's network, its weights, the COMM to keep)."""
    if settings.finetune_from is None:
        return settings, None, comm_blob
    src = load_policy_checkpoint(settings.finetune_from)
    src_policy = src["config"]["policy"]
    if settings.policy not in FINETUNE_POLICIES and settings.policy != src_policy:
        raise ValueError(
            f"finetune adds an input to a trained policy (or continues the source's own, here "
            f"{src_policy!r}): --policy must be one of {', '.join(FINETUNE_POLICIES)}"
        )
    net_cfg = NetConfig.from_dict(src["config"]["net"])
    if settings.net not in (net_cfg, NetConfig()):
        raise ValueError("finetune keeps the source's network: do not pass another --encoder/--core/--hidden")
    settings = replace(settings, net=net_cfg)
    if (
        comm_blob is None
        and settings.comm is None
        and settings.policy in COMM_POLICIES
        and settings.policy == src_policy
        and "comm" in src
    ):
        comm_blob = src["comm"]  # continuing a COMM policy keeps its embedded COMM (the default may change)
    return settings, src["model"], comm_blob


def _check_resume(run_dir: Path, settings: TrainSettings) -> None:
    """--resume continues the run's own settings: any difference that changes what is computed is
    refused, by name (runs older than settings.toml: the policy and network of their checkpoint)."""
    saved = read_settings_file(run_dir)
    if saved is not None:
        diff = resume_differences(saved, settings)
    else:
        diff = []
        for last in (run_dir / "dagger" / "last.pt", run_dir / "ppo" / "last.pt"):
            if last.is_file():
                config = load_checkpoint(last, kind=CHECKPOINT_KIND).get("config", {})
                if config.get("policy", settings.policy) != settings.policy:
                    diff.append(f"--policy {config['policy']!r} -> {settings.policy!r}")
                if config.get("net", settings.net.to_dict()) != settings.net.to_dict():
                    diff.append(f"network {config['net']} -> {settings.net.to_dict()}")
                break
    if diff:
        raise SettingError(
            f"--resume: {run_dir} was trained with other settings ({'; '.join(diff)}): resume with the "
            f"run's settings (commnav train --config {run_dir / SETTINGS_FILE} --out {run_dir} --resume) "
            "or start a new run (another --out)"
        )


def _keys(policy, net_cfg):
    from commnav.policies.nets import obs_keys

    return obs_keys(policy, net_cfg)


def fns_no_teacher(spec: TrainEnvSpec, n: int) -> list:
    return [replace(spec, teacher=None)] * n


def ppo_env_fns(spec: TrainEnvSpec, settings: TrainSettings) -> list:
    """PPO's training envs: no teacher; with ``--ppo critic=privileged`` the privileged observations too,
    for the critic alone (the checkpoint's `env`, what eval builds, stays the policy's own)."""
    if settings.ppo.critic == "privileged":
        spec = replace(spec, privileged=True)
    return fns_no_teacher(spec, settings.num_envs)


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
        "model": {k: v.clone() for k, v in deployed_weights(ck["model"]).items()},
        "train_summary": {"env_steps": int(train_state.get("env_steps", 0)), "source": str(last)},
    }
    if comm_blob is None and "comm" in ck:
        comm_blob = ck["comm"]
    if comm_blob is not None:
        body["comm"] = comm_blob
    return save_checkpoint(out, body)


def load_policy_checkpoint(path: Path | str) -> dict:
    """A policy checkpoint to use (eval, a finetune's source): its weights without a training-only
    privileged critic (a PPO `last.pt` of `--ppo critic=privileged` holds one)."""
    ck = load_checkpoint(
        path, kind=CHECKPOINT_KIND, fix="train one with `commnav train` (or restore the file)"
    )
    for key in ("policy", "net", "obs_shapes", "env"):
        if key not in ck.get("config", {}):
            raise CheckpointError(
                f"checkpoint {path} lacks config.{key}: it was not written by `commnav train`"
            )
    ck["model"] = deployed_weights(ck["model"])
    return ck


def finetune(
    from_checkpoint: Path | str,
    run_dir: Path | str,
    *,
    policy: str = "comm",
    comm: str | Path | None = None,
    net_cfg: NetConfig | None = None,
    **kwargs,
) -> Path:
    """Load a trained baseline (`ddppo`), add the frozen COMM input (zero-initialised: the loaded policy
    acts the same at step 0) and continue with the same recipe; returns `run_dir/policy.pt`.

    `policy` may also be the source's own config: the same network continues under a new recipe (e.g.
    PPO after a DAgger student, `--bc-steps 0 --ppo-steps N --ppo anchor_coef=10`). Keywords as
    :func:`train`'s; the network is the source's."""
    src = load_policy_checkpoint(from_checkpoint)
    source_net = NetConfig.from_dict(src["config"]["net"])
    if net_cfg is not None and net_cfg != source_net:
        raise ValueError("finetune keeps the source's network: do not pass another --encoder/--core/--hidden")
    run_kw = {k: kwargs.pop(k) for k in _RUN_KEYWORDS if k in kwargs}
    settings = _settings_from_keywords(
        policy, net_cfg=source_net, comm=comm, finetune_from=str(from_checkpoint), **kwargs
    )
    return run_training(settings, run_dir, **run_kw)


def _bytes(obj) -> int:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.tell()
