"""DAgger warm start (`commnav train --bc-steps N`): a recurrent student imitates a scripted teacher.

The CPU-default recipe (a documented departure from the paper, which trains with PPO alone, see README
"Choices and deviations"): PPO from scratch learns nothing in the budget a CPU affords, while imitation
of the privileged scripted explorer does.

- The student (policies.nets) sees only its own observations; the teacher (policies.scripted:
  `explorer` for ddppo / sda, `explorer-comm` for ddppo-int / comm / comm-l, so that students with and
  without the message are taught alike) runs INSIDE each env worker (:class:`TeacherWrapper`), fed
  every actual step so its memory (seen map, checked people, the bystanders' hints) follows the real
  trajectory, with its privileged MapView, and writes its label `info["teacher_action"]` for the
  observation the step returns.
- The driver moves from teacher to student: each step, each env executes the teacher's action with
  probability beta, else the student's (deterministic: the mean, the action eval takes); beta falls
  linearly from 1 to `beta_final` over the first `beta_fraction` of the iterations. Mostly
  student-driven data is what works: a throwaway study found BC on teacher-driven data alone gave ES
  0.05, DAgger 0.41 (docs/results/training.md).
- Loss: MSE of the Gaussian mean to the teacher's action (or Gaussian NLL, which also fits the
  log-std), truncated BPTT over each rollout chunk (T steps x N envs) from the recurrent state the
  chunk started with.
- Data: on-policy replay of the last `replay` rollouts, `epochs` passes per iteration (not the
  aggregated dataset of the DAgger paper). Why: the aggregate grows without bound (memory and update
  time per iteration) and stays dominated by the early, teacher-driven data, which is exactly the data
  that does not teach recovery; the last few rollouts are the student's own current mistakes, labelled.

Distributed (policies.distributed.Dist): each rank runs its own envs with its own seeds; gradients are
averaged (DD-PPO style), so the replicas stay identical. Checkpoints (policies/checkpoint.py, kind
"policy") every `save_every` iterations are sync points (docs TRAIN_CONTRACT item 7): all envs are
re-seeded from (seed, rank, iteration) and reset there, in-flight episodes are dropped, and model,
optimiser, RNGs and the replay buffer are saved right there, so a killed run resumed with `--resume`
does exactly what the uninterrupted run does. A non-finite loss or gradient stops the run with a clear
message; the last good checkpoint (written before the update that failed) stays.
"""

from __future__ import annotations

import inspect
import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from commnav.policies.checkpoint import capture_rng, load_checkpoint, restore_rng, save_checkpoint
from commnav.policies.distributed import sync_seed
from commnav.policies.nets import COMM_ESTIMATE_KEY, CommFeature, obs_to_tensors
from commnav.tasks.env_spec import EnvSpec

__all__ = [
    "TEACHERS",
    "CommFeatureWrapper",
    "DAggerArgs",
    "TeacherWrapper",
    "TrainingDiverged",
    "run_dagger",
]

#: The scripted teacher of each learned config (the student with the message learns from the
#: teacher that uses it).
TEACHERS = {
    "ddppo": "explorer",
    "sda": "explorer",
    "ddppo-int": "explorer-comm",
    "comm": "explorer-comm",
    "comm-l": "explorer-comm",
}
CHECKPOINT_KIND = "policy"
LAST = "last.pt"
#: Episodes the running S / ES of the log average over.
EPISODE_WINDOW = 100


class TrainingDiverged(RuntimeError):
    """A non-finite loss or gradient: the run stops, its last good checkpoint is kept."""


@dataclass
class DAggerArgs:
    """DAgger options (each a `commnav train` option, `--bc-` prefixed where it would clash)."""

    steps: int = 1_000_000  #: labelled env steps over all ranks (--bc-steps)
    rollout: int = 128  #: T: steps per env per iteration (also the BPTT length)
    lr: float = 5e-4
    replay: int = 8  #: K: the last K rollouts are replayed
    epochs: int = 2  #: passes over the replay buffer per iteration
    beta_fraction: float = 0.3  #: beta goes 1 -> beta_final over this fraction of the iterations
    beta_final: float = 0.0
    loss: str = "mse"  #: mse | nll
    max_grad_norm: float = 1.0
    save_every: int = 100  #: iterations between checkpoints (= sync points)
    keep_snapshots: bool = False  #: also keep each checkpoint's weights as snapshots/it<N>.pt (curves)
    seed: int = 0

    def __post_init__(self) -> None:
        checks = [
            ("steps", self.steps >= 1),
            ("rollout", self.rollout >= 1),
            ("lr", self.lr > 0),
            ("replay", self.replay >= 1),
            ("epochs", self.epochs >= 1),
            ("beta_fraction", 0.0 <= self.beta_fraction <= 1.0),
            ("beta_final", 0.0 <= self.beta_final <= 1.0),
            ("max_grad_norm", self.max_grad_norm > 0),
            ("save_every", self.save_every >= 1),
        ]
        for name, ok in checks:
            if not ok:
                raise ValueError(
                    f"DAgger {name}={getattr(self, name)!r} is out of range: see `commnav train -h`"
                )
        if self.loss not in ("mse", "nll"):
            raise ValueError(f"unknown DAgger loss {self.loss!r}: choose mse or nll")

    def beta(self, iteration: int, iterations: int) -> float:
        span = self.beta_fraction * iterations
        if span <= 0:
            return self.beta_final
        return max(self.beta_final, 1.0 - (1.0 - self.beta_final) * iteration / span)


# --- env side: runs in each env worker -------------------------------------------------------------------
def reset_policy(policy, seed: int | None, map_view) -> None:
    """The one reset protocol `reset(seed, map_view)`, or the older `reset(map_view)` (+ `seed(s)`)."""
    params = list(inspect.signature(policy.reset).parameters)
    if len(params) >= 2:
        policy.reset(seed, map_view)
        return
    if seed is not None and hasattr(policy, "seed"):
        policy.seed(seed)
    policy.reset(map_view)


class TeacherWrapper(gym.Wrapper):
    """Runs a scripted teacher beside the env: every observation the env returns gets the teacher's
    action for it as `info["teacher_action"]` (2,), float32 in [-1, 1].

    The env must carry what the teacher reads: obs_mode "...+state" (the `humans` rows) and, for
    `explorer-comm`, the structured `comm` vector; in comm_mode "language" that vector is encoded here
    from the world's last message, as the env would in "structured" mode."""

    def __init__(self, env: gym.Env, teacher: str):
        super().__init__(env)
        from commnav.policies import make_policy

        base = env.unwrapped
        if not base.env_spec.has("state"):
            raise ValueError(f"the teacher needs obs_mode '...+state' (got {base.obs_mode!r})")
        self.teacher_name = teacher
        self.teacher = make_policy(teacher, base.cfg)
        self.needs_comm = getattr(self.teacher, "uses_messages", False)
        if self.needs_comm and base.comm_mode == "none":
            raise ValueError(f"teacher {teacher!r} reads messages: build the env with a comm_mode")
        from commnav.tasks import comm as comm_lib

        self._layout = comm_lib.message_layout(base.cfg)

    def _map_view(self):
        from commnav.policies.base import MapView

        w = self.env.unwrapped.world
        return MapView(w.scene.navgrid, w.geodesic, np.array(w.episode.robot_start))

    def _teacher_obs(self, obs: dict) -> dict:
        if not self.needs_comm or self.env.unwrapped.comm_mode == "structured":
            return obs
        from commnav.tasks import comm as comm_lib

        w = self.env.unwrapped.world
        msg = w.last_message
        if msg is None:
            comm = np.zeros(self._layout.dim, dtype=np.float32)
        else:
            age = w.step_count - w.last_message_step
            comm = comm_lib.encode_message(
                msg, w.last_message_robot_pose, age, self.env.unwrapped.mask, layout=self._layout
            )
        return {**obs, "comm": comm}

    def _label(self, obs: dict, info: dict) -> np.ndarray:
        a = self.teacher.act(self._teacher_obs(obs), info)
        return np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0)

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        # The reset protocol wants an int seed; auto-resets pass None (the scripted teachers are
        # deterministic, so any fixed value does: the episode counter keeps it reproducible).
        self._episodes = getattr(self, "_episodes", 0) + 1
        reset_policy(self.teacher, seed if seed is not None else self._episodes, self._map_view())
        info["teacher_action"] = self._label(obs, info)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["teacher_action"] = self._label(obs, info)
        return obs, reward, terminated, truncated, info


class CommFeatureWrapper(gym.ObservationWrapper):
    """Adds the held COMM estimate `comm_estimate` (policies.nets.CommFeature) to every observation."""

    def __init__(self, env: gym.Env, comm_checkpoint: str):
        super().__init__(env)
        from commnav.policies.comm_net import load_comm

        self.feature = CommFeature(load_comm(comm_checkpoint), env.unwrapped.cfg.path_length)
        spaces = dict(env.observation_space.spaces)
        spaces[COMM_ESTIMATE_KEY] = gym.spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)

    def reset(self, *, seed=None, options=None):
        self.feature.reset()
        return super().reset(seed=seed, options=options)

    def observation(self, obs):
        return {**obs, COMM_ESTIMATE_KEY: self.feature(obs)}


@dataclass(frozen=True)
class TrainEnvSpec:
    """A picklable factory of one training env (what each vector-env worker builds)."""

    obs_mode: str
    comm_mode: str
    privileged: bool
    teacher: str | None = None
    comm_checkpoint: str | None = None
    num_humans: int = 2
    split: str = "train"
    scenes_root: str | None = None
    task_overrides: dict = field(default_factory=dict)
    verbaliser: str | None = None

    @property
    def env_spec(self) -> EnvSpec:
        """The student's env spec, plus the teacher's person rows (the student never reads them)."""
        spec = EnvSpec.parse(self.obs_mode, self.comm_mode, self.privileged, verbaliser=self.verbaliser)
        return spec.with_parts("state") if self.teacher else spec

    def __call__(self) -> gym.Env:
        import commnav.tasks  # noqa: F401  (registers the env ids in a spawned worker)
        from commnav.tasks.env import make_env

        task = {**self.task_overrides, "num_humans": self.num_humans}
        env: gym.Env = make_env(self.env_spec, task, scenes_root=self.scenes_root, split=self.split)
        if self.comm_checkpoint:
            env = CommFeatureWrapper(env, self.comm_checkpoint)
        if self.teacher:
            env = TeacherWrapper(env, self.teacher)
        return env


# --- the vector env ----------------------------------------------------------------------------------------
def make_vector(env_fns: list, workers: int, info_keys: tuple[str, ...] = ("teacher_action",)):
    """This rank's env workers (tasks.vector: processes, or one process for workers=1), with the
    teacher's label as an info column."""
    from commnav.tasks.vector import make_vector_env

    mode = "processes" if workers > 1 else "sync"
    return make_vector_env(env_fns=env_fns, mode=mode, workers=workers, info_keys=info_keys)


def final_metrics(infos: dict) -> list[dict]:
    """The `evaluate()` metrics of every episode that ended in this step."""
    out = []
    for f in infos.get("final_info") or []:
        if f is not None and f.get("metrics") is not None:
            out.append(f["metrics"])
    return out


def default_dist():
    from commnav.policies.distributed import Dist

    return Dist.from_env()


# --- the loop ----------------------------------------------------------------------------------------------
def _stack_obs(rows: list[dict], keys) -> dict[str, np.ndarray]:
    return {k: np.stack([r[k] for r in rows]) for k in keys}


def _loss(model, chunk: dict, loss_kind: str) -> torch.Tensor:
    obs = {k: torch.from_numpy(v) for k, v in chunk["obs"].items()}
    starts = torch.from_numpy(chunk["starts"])
    target = torch.from_numpy(chunk["teacher"])
    out = model.core_sequence(obs, torch.from_numpy(chunk["state0"]), starts)
    mean = model.actor(out)
    if loss_kind == "mse":
        return ((mean - target) ** 2).sum(-1).mean()
    dist = torch.distributions.Normal(mean, model.log_std.exp().expand_as(mean))
    return -dist.log_prob(target).sum(-1).mean()


def _np_rng_state(g: np.random.Generator) -> dict:
    return g.bit_generator.state


def run_dagger(
    args: DAggerArgs,
    model,
    env_fns: list,
    run_dir: Path | str,
    dist=None,
    log=None,
    *,
    workers: int = 2,
    meta: dict | None = None,
    resume: bool = False,
    stop_after: int | None = None,
) -> Path:
    """Train ``model`` (policies.nets.ActorCritic) by DAgger; returns the last checkpoint's path.

    ``env_fns``: this rank's picklable env factories (TrainEnvSpec with a teacher). ``meta``: what
    the checkpoint's config records beside the DAgger args (policy, net, task, recipe ...).
    ``resume``: continue from ``run_dir/last.pt`` bit for bit. ``stop_after``: stop once iteration
    ``stop_after`` is checkpointed, as if killed right after that save (tests).
    """
    run_dir = Path(run_dir)
    dist = dist or default_dist()
    torch.set_num_threads(1)  # the envs hold the cores: 2 torch threads collapse 10-70x here
    n_envs = len(env_fns)
    per_iter = n_envs * args.rollout * dist.world_size
    iterations = max(1, math.ceil(args.steps / per_iter))
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, eps=1e-5)
    replay: deque = deque(maxlen=args.replay)
    rng = np.random.default_rng([args.seed, dist.rank])
    start_it, env_steps, episodes = 0, 0, deque(maxlen=EPISODE_WINDOW)
    last = run_dir / LAST
    if resume:
        ck = load_checkpoint(last, kind=CHECKPOINT_KIND, fix="start without --resume")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        restore_rng(ck["rng"])
        st = ck["train"]
        start_it, env_steps = st["iteration"], st["env_steps"]
        rng.bit_generator.state = st["driver_rng"]
        episodes.extend(st["episodes"])
        replay.extend(_unpack_replay(st["replay"]))
        if log is not None:
            log.rewind(start_it, env_steps, phase="dagger")
        if st.get("done"):
            return last
    else:
        dist.broadcast_module(model)
    keys = model.keys

    def save(it: int, done: bool = False) -> Path:
        if dist.is_main:
            save_checkpoint(
                last,
                {
                    "kind": CHECKPOINT_KIND,
                    "config": {**(meta or {}), "dagger": asdict(args), "recipe_stage": "dagger"},
                    "model": model.state_dict(),
                    "optimizer": opt.state_dict(),
                    "rng": capture_rng(),
                    "train": {
                        "iteration": it,
                        "env_steps": env_steps,
                        "driver_rng": _np_rng_state(rng),
                        "episodes": list(episodes),
                        "replay": _pack_replay(replay),
                        "done": done,
                    },
                },
            )
            if args.keep_snapshots:  # the weights only (policy.pt format): evaluate with commnav eval
                save_checkpoint(
                    run_dir / "snapshots" / f"it{it:05d}.pt",
                    {
                        "kind": CHECKPOINT_KIND,
                        "config": {**(meta or {}), "dagger": asdict(args), "recipe_stage": "dagger"},
                        "model": model.state_dict(),
                        "train_summary": {"env_steps": int(env_steps), "iteration": it},
                    },
                )
        dist.barrier()
        return last

    envs = make_vector(env_fns, workers)
    t0, steps0 = time.monotonic(), env_steps
    try:
        obs = None
        for it in range(start_it, iterations):
            if it % args.save_every == 0 or obs is None:  # sync point (and the start of a resumed run)
                if it % args.save_every == 0 and it > start_it:
                    save(it)
                    if stop_after is not None and it >= stop_after:
                        return last
                obs, infos = envs.reset(seed=sync_seed(args.seed, dist.rank, it))
                teacher = infos["teacher_action"].astype(np.float32)
                state = model.initial_state(n_envs)
                starts = np.ones(n_envs, dtype=np.float32)
            beta = args.beta(it, iterations)
            chunk_obs, chunk_starts, chunk_teacher = [], [], []
            state0 = state.numpy().copy()
            model.eval()
            for _ in range(args.rollout):
                o = {k: np.asarray(obs[k], dtype=np.float32) for k in keys}
                chunk_obs.append(o)
                chunk_starts.append(starts.copy())
                chunk_teacher.append(teacher)
                with torch.no_grad():
                    mean, _, state, _ = model.forward_step(
                        obs_to_tensors(o, keys), state, torch.from_numpy(starts)
                    )
                student = mean.numpy().clip(-1.0, 1.0)
                use_teacher = rng.random(n_envs) < beta
                action = np.where(use_teacher[:, None], teacher, student)
                obs, _, term, trunc, infos = envs.step(action)
                teacher = infos["teacher_action"].astype(np.float32)
                starts = (term | trunc).astype(np.float32)
                for m in final_metrics(infos):
                    episodes.append({"S": float(m["S"]), "ES": float(m["ES"]), "steps": int(m["steps"])})
            env_steps += per_iter
            replay.append(
                {
                    "obs": {k: np.stack([c[k] for c in chunk_obs]) for k in keys},
                    "starts": np.stack(chunk_starts),
                    "teacher": np.stack(chunk_teacher),
                    "state0": state0,
                }
            )
            model.train()
            losses = []
            for _ in range(args.epochs):
                for j in rng.permutation(len(replay)):
                    loss = _loss(model, replay[j], args.loss)
                    if not torch.isfinite(loss):
                        raise TrainingDiverged(_diverged("loss", loss, it, last))
                    opt.zero_grad(set_to_none=True)
                    loss.backward()
                    dist.allreduce_grads(model)
                    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), args.max_grad_norm)
                    if not torch.isfinite(norm):
                        raise TrainingDiverged(_diverged("gradient norm", norm, it, last))
                    opt.step()
                    losses.append(float(loss.detach()))
            if log is not None:
                row = {
                    "update": it + 1,
                    "steps": env_steps,
                    "phase": "dagger",
                    "beta": beta,
                    "loss/imitation": float(np.mean(losses)),
                    "sps": (env_steps - steps0) / max(time.monotonic() - t0, 1e-9),
                    "episodes": len(episodes),
                }
                row.update(dist.allreduce_mean(_episode_means(episodes)) if episodes else {})
                log.log_update(row)
        return save(iterations, done=True)
    finally:
        envs.close()


def _episode_means(episodes) -> dict[str, float]:
    return {k: float(np.mean([e[k] for e in episodes])) for k in ("S", "ES")}


def _diverged(what: str, value, it: int, last: Path) -> str:
    keep = f"the last good checkpoint {last} is kept" if last.is_file() else "no checkpoint was written yet"
    return (
        f"DAgger {what} is {float(value)} at iteration {it}: training stopped ({keep}); lower --bc-lr "
        "or --max-grad-norm and resume with --resume"
    )


def _pack_replay(replay) -> list[dict]:
    """The replay buffer as tensors (checkpoints load with weights_only=True: no numpy pickles)."""
    return [
        {
            "obs": {k: torch.from_numpy(v) for k, v in c["obs"].items()},
            **{k: torch.from_numpy(c[k]) for k in ("starts", "teacher", "state0")},
        }
        for c in replay
    ]


def _unpack_replay(packed) -> list[dict]:
    return [
        {
            "obs": {k: v.numpy() for k, v in c["obs"].items()},
            **{k: c[k].numpy() for k in ("starts", "teacher", "state0")},
        }
        for c in packed
    ]
