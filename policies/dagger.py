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
averaged (DD-PPO style), so the replicas stay identical. The loop is the skeleton policies/train_loop.py
shares with PPO (:class:`DAggerStage` holds DAgger's blocks). Checkpoints (policies/checkpoint.py, kind
"policy") every `save_every` iterations are sync points (docs/TRAINING_SETTINGS.md, "Resume"): all envs are
re-seeded from (seed, rank, iteration) and reset there, in-flight episodes are dropped, and model,
optimiser, RNGs and the replay buffer are saved right there, so a killed run resumed with `--resume`
does exactly what the uninterrupted run does. A non-finite loss, gradient, step, weight or optimiser
moment stops every rank with one line (policies/divergence.py); the last good checkpoint stays.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from commnav.policies.base import reset_policy
from commnav.policies.checkpoint import capture_rng, load_checkpoint, restore_rng, save_checkpoint
from commnav.policies.distributed import sync_seed
from commnav.policies.divergence import DivergenceGuard, TrainingDiverged
from commnav.policies.nets import COMM_ESTIMATE_KEY, CommFeature, obs_to_tensors
from commnav.policies.train_loop import run_loop
from commnav.tasks.env_spec import EnvSpec

__all__ = [
    "TEACHERS",
    "MESSAGE_TEACHERS",
    "CONTENT_BLIND_TEACHERS",
    "TEACHER_CHOICES",
    "CommFeatureWrapper",
    "DAggerArgs",
    "DAggerStage",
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
#: Scripted policies that can teach (`commnav train --teacher`): they act from the env's observations
#: plus the privileged map, like the TEACHERS above.
TEACHER_CHOICES = ("oracle", "explorer", "explorer-comm", "asker", "asker-masked")
#: The teachers that read the bystanders' messages: they need a policy that trains with messages.
MESSAGE_TEACHERS = ("explorer-comm", "asker", "asker-masked")
#: Message teachers that zero every message before reading it: a student without messages (ddppo, sda)
#: may learn from them; its training envs then carry the structured channel for the teacher alone (the
#: messages change no one's motion: tasks/world.py, so the student's episodes are those of comm_mode "none").
CONTENT_BLIND_TEACHERS = ("asker-masked",)
CHECKPOINT_KIND = "policy"
LAST = "last.pt"
#: Episodes the running S / ES of the log average over.
EPISODE_WINDOW = 100
#: The seed-sequence tail of the driver's per-rollout draws with ``overlap`` (apart from every other stream).
OVERLAP_DRAW_STREAM = 0x0D


#: DAgger options with a flag of their own (`commnav train -h`); the others are `--dagger KEY=VALUE`.
DAGGER_FLAGS = {
    "steps": "--bc-steps",
    "seed": "--seed",
    "rollout": "--bc-rollout",
    "lr": "--bc-lr",
    "replay": "--bc-replay",
    "epochs": "--bc-epochs",
    "beta_fraction": "--bc-beta-fraction",
    "loss": "--bc-loss",
    "save_every": "--save-every",
    "keep_snapshots": "--keep-snapshots",
}


def dagger_flag(name: str) -> str:
    """How a DAggerArgs field is given on the command line (errors name that, not the field)."""
    return DAGGER_FLAGS.get(name, f"--dagger {name}")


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
    #: collect the next rollout while updating, with the weights before the update (docs/
    #: TRAINING_SETTINGS.md, "Overlap"): faster, a different (deterministic) run; off by default
    overlap: bool = False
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
                    f"{dagger_flag(name)} {getattr(self, name)!r} is out of range: see `commnav train -h`"
                )
        if self.loss not in ("mse", "nll"):
            raise ValueError(f"unknown {dagger_flag('loss')} {self.loss!r}: choose mse or nll")

    def beta(self, iteration: int, iterations: int) -> float:
        span = self.beta_fraction * iterations
        if span <= 0:
            return self.beta_final
        return max(self.beta_final, 1.0 - (1.0 - self.beta_final) * iteration / span)


# --- env side: runs in each env worker -------------------------------------------------------------------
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
        reset_policy(self.teacher, seed if seed is not None else self._episodes, self._map_view)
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
    message_mask: str = ""  #: message components zeroed (a masked-message twin: "x_h,x_t,x_l,x_d,x_p")

    @property
    def env_spec(self) -> EnvSpec:
        """The student's env spec, plus the teacher's person rows (the student never reads them)."""
        spec = EnvSpec.parse(
            self.obs_mode, self.comm_mode, self.privileged, mask=self.message_mask, verbaliser=self.verbaliser
        )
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
    after_update: Callable[[int, torch.nn.Module], None] | None = None,
) -> Path:
    """Train ``model`` (policies.nets.ActorCritic) by DAgger; returns the last checkpoint's path.

    ``env_fns``: this rank's picklable env factories (TrainEnvSpec with a teacher). ``meta``: what
    the checkpoint's config records beside the DAgger args (policy, net, task, recipe ...).
    ``resume``: continue from ``run_dir/last.pt`` bit for bit. ``stop_after``: stop once iteration
    ``stop_after`` is checkpointed, as if killed right after that save (tests). ``after_update(done,
    model)``: called after each iteration is done and (at a sync point) saved (tests, `bench train`).
    """
    dist = dist or default_dist()
    torch.set_num_threads(1)  # the envs hold the cores: 2 torch threads collapse 10-70x here
    stage = DAggerStage(args, model, len(env_fns), Path(run_dir), dist, meta)
    iterations = max(1, math.ceil(args.steps / stage.steps_per_iteration))
    stage.iterations = iterations
    if resume:
        if stage.resume(log):
            return stage.last
    else:
        dist.broadcast_module(model)
    guard = DivergenceGuard(
        dist, "DAgger", stage.last, "lower --bc-lr and start again (another --out, or --force)"
    )

    def after(done: int) -> bool:
        if after_update is not None:
            after_update(done, model)
        return stop_after is not None and done % args.save_every == 0 and done >= stop_after

    stage.envs = make_vector(env_fns, workers)
    try:
        return run_loop(
            stage,
            start=stage.iteration,
            total=iterations,
            save_every=args.save_every,
            guard=guard,
            log=log,
            where=lambda it: f"at iteration {it}",
            after=after,
        )
    finally:
        stage.close()
        stage.envs.close()


@dataclass
class _Chunk:
    """One DAgger rollout: what the student saw, the teacher's labels, the state it started from."""

    obs: list = field(default_factory=list)
    starts: list = field(default_factory=list)
    teacher: list = field(default_factory=list)
    state0: np.ndarray | None = None
    beta: float = 1.0
    bad: str | None = None
    t_env: float = 0.0  # wall s waiting for the env workers (their step and the teacher's label)
    t_inf: float = 0.0  # wall s of the student's forward passes and the driver's bookkeeping
    t_update: float = 0.0
    t_wait: float = 0.0  # overlap: wall s the learner waited for this rollout after its update
    finished: list = field(default_factory=list)  # the metrics of the episodes that ended in it
    entry: dict | None = None  # its replay-buffer entry (stacked arrays)


class DAggerStage:
    """DAgger's blocks of the shared loop (policies/train_loop.py): sync point, the mixed
    teacher/student rollout, the imitation update over the replay buffer, the log row, the checkpoint."""

    phase = "dagger"

    def __init__(self, args: DAggerArgs, model, n_envs: int, run_dir: Path, dist, meta: dict | None):
        self.args, self.model, self.dist, self.meta = args, model, dist, meta or {}
        self.n_envs = n_envs
        self.run_dir = run_dir
        self.last = run_dir / LAST
        self.steps_per_iteration = n_envs * args.rollout * dist.world_size
        self.opt = torch.optim.Adam(model.parameters(), lr=args.lr, eps=1e-5)
        self.optimizers = (self.opt,)
        self.replay: deque = deque(maxlen=args.replay)
        self.rng = np.random.default_rng([args.seed, dist.rank])  # the driver's teacher/student draws
        self.iteration = 0
        self.episodes: deque = deque(maxlen=EPISODE_WINDOW)
        self.iterations = 1
        self.envs = None
        self._collector = None  # overlap: the weights the next rollout is collected with
        self._executor: ThreadPoolExecutor | None = None
        self._pending: Future | None = None

    def resume(self, log) -> bool:
        """Load ``last.pt``; True when that run had finished."""
        ck = load_checkpoint(self.last, kind=CHECKPOINT_KIND, fix="start without --resume")
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        restore_rng(ck["rng"])
        st = ck["train"]
        self.iteration = st["iteration"]
        self.rng.bit_generator.state = st["driver_rng"]
        self.episodes.extend(st["episodes"])
        self.replay.extend(_unpack_replay(st["replay"]))
        if log is not None:
            log.rewind(self.iteration, st["env_steps"], phase="dagger")
        return bool(st.get("done"))

    # --- sync point: every env re-seeded from (seed, rank, iteration) and reset ---
    def sync_point(self, it: int) -> None:
        self.obs, infos = self.envs.reset(seed=sync_seed(self.args.seed, self.dist.rank, it))
        self.teacher = infos["teacher_action"].astype(np.float32)
        self.state = self.model.initial_state(self.n_envs)
        self.starts = np.ones(self.n_envs, dtype=np.float32)

    # --- 1. rollout: each env executes the teacher's action with probability beta, else the student's ---
    def rollout(self, it: int) -> _Chunk:
        if self._pending is not None:  # overlap: collected during the previous update
            t0 = time.perf_counter()
            chunk, self._pending = self._pending.result(), None
            chunk.t_wait = time.perf_counter() - t0
        else:
            chunk = self._collect(it, self.model, self._draws(it))
        self.replay.append(chunk.entry)
        self.episodes.extend(chunk.finished)
        return chunk

    def _draws(self, it: int) -> np.random.Generator:
        """The driver's teacher/student draws of rollout ``it``: the stage's one RNG (it also shuffles
        the replay), or with ``overlap`` a stream of (seed, rank, it) alone, since the rollout then
        runs beside the update that shuffles."""
        if not self.args.overlap:
            return self.rng
        return np.random.default_rng([self.args.seed, self.dist.rank, it, OVERLAP_DRAW_STREAM])

    def _collect(self, it: int, model, draws: np.random.Generator) -> _Chunk:
        """Rollout ``it`` of every env driven by ``model``'s student and the teacher; returns it with its
        replay entry and finished episodes (the caller adds them: this may run in the overlap thread)."""
        keys = model.keys
        chunk = _Chunk(state0=self.state.numpy().copy(), beta=self.args.beta(it, self.iterations))
        model.eval()
        for _ in range(self.args.rollout):
            t0 = time.perf_counter()
            o = {k: np.asarray(self.obs[k], dtype=np.float32) for k in keys}
            chunk.obs.append(o)
            chunk.starts.append(self.starts.copy())
            chunk.teacher.append(self.teacher)
            with torch.no_grad():
                mean, _, self.state, _ = model.forward_step(
                    obs_to_tensors(o, keys), self.state, torch.from_numpy(self.starts)
                )
            student = mean.numpy().clip(-1.0, 1.0)
            if not np.isfinite(student).all():
                chunk.bad = "student action is non-finite"  # the guard stops after this rollout
                student = np.zeros_like(student)
            use_teacher = draws.random(self.n_envs) < chunk.beta
            action = np.where(use_teacher[:, None], self.teacher, student)
            t1 = time.perf_counter()
            self.obs, _, term, trunc, infos = self.envs.step(action)
            t2 = time.perf_counter()
            self.teacher = infos["teacher_action"].astype(np.float32)
            self.starts = (term | trunc).astype(np.float32)
            for m in final_metrics(infos):
                chunk.finished.append({"S": float(m["S"]), "ES": float(m["ES"]), "steps": int(m["steps"])})
            chunk.t_inf += (t1 - t0) + (time.perf_counter() - t2)
            chunk.t_env += t2 - t1
        chunk.entry = {
            "obs": {k: np.stack([c[k] for c in chunk.obs]) for k in keys},
            "starts": np.stack(chunk.starts),
            "teacher": np.stack(chunk.teacher),
            "state0": chunk.state0,
        }
        return chunk

    def _prefetch(self, it: int) -> None:
        """Overlap: start collecting rollout ``it`` now, with a copy of the weights before this update,
        unless ``it`` is past the end or a sync point (where the envs are reset and the run checkpointed:
        nothing may be in flight there, so a resumed run does what the uninterrupted one did)."""
        if not self.args.overlap or it >= self.iterations or it % self.args.save_every == 0:
            return
        if self._collector is None:
            self._collector = copy.deepcopy(self.model).requires_grad_(False)
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dagger-collect")
        self._collector.load_state_dict(self.model.state_dict())
        self._pending = self._executor.submit(self._collect, it, self._collector, self._draws(it))

    def close(self) -> None:
        """Wait for a rollout still in flight (an update that raised leaves one) before the envs close."""
        if self._pending is not None:
            with contextlib.suppress(Exception):
                self._pending.result()
            self._pending = None
        if self._executor is not None:
            self._executor.shutdown()
            self._executor = None

    def rollout_bad(self, chunk: _Chunk) -> str | None:
        return chunk.bad

    # --- 2. update: `epochs` passes over the replay buffer, truncated BPTT per chunk ---
    def update(self, it: int, chunk: _Chunk, guard: DivergenceGuard) -> dict:
        model, args = self.model, self.args
        t0 = time.perf_counter()
        self._prefetch(it + 1)
        model.train()
        losses = []
        for _ in range(args.epochs):
            for j in self.rng.permutation(len(self.replay)):
                loss = _loss(model, self.replay[j], args.loss)
                guard.check({"loss": loss}, f"at iteration {it}")
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.dist.allreduce_grads(model)
                norm = torch.nn.utils.clip_grad_norm_(model.parameters(), args.max_grad_norm)
                guard.check({"gradient norm": norm}, f"at iteration {it}")
                guard.step(self.opt, f"at iteration {it}")
                losses.append(float(loss.detach()))
        chunk.t_update = time.perf_counter() - t0
        return {"loss/imitation": float(np.mean(losses))}

    # --- log ---
    def log_row(self, done: int, chunk: _Chunk, stats: dict) -> dict:
        row = {"beta": chunk.beta, **stats, "episodes": len(self.episodes)}
        row.update(
            {"time/env_s": chunk.t_env, "time/inference_s": chunk.t_inf, "time/update_s": chunk.t_update}
        )
        if self.args.overlap:
            row["time/wait_s"] = chunk.t_wait
        row.update(self.dist.allreduce_mean(_episode_means(self.episodes)) if self.episodes else {})
        return row

    # --- checkpoint: model, optimiser, RNGs and the replay buffer, so --resume is bit for bit ---
    def save(self, done: int, final: bool = False) -> Path:
        if self.dist.is_main:
            config = {**self.meta, "dagger": asdict(self.args), "recipe_stage": "dagger"}
            save_checkpoint(
                self.last,
                {
                    "kind": CHECKPOINT_KIND,
                    "config": config,
                    "model": self.model.state_dict(),
                    "optimizer": self.opt.state_dict(),
                    "rng": capture_rng(),
                    "train": {
                        "iteration": done,
                        "env_steps": done * self.steps_per_iteration,
                        "driver_rng": _np_rng_state(self.rng),
                        "episodes": list(self.episodes),
                        "replay": _pack_replay(self.replay),
                        "done": final,
                    },
                },
            )
            if self.args.keep_snapshots:  # the weights only (policy.pt format): evaluate with commnav eval
                save_checkpoint(
                    self.run_dir / "snapshots" / f"it{done:05d}.pt",
                    {
                        "kind": CHECKPOINT_KIND,
                        "config": config,
                        "model": self.model.state_dict(),
                        "train_summary": {
                            "env_steps": int(done * self.steps_per_iteration),
                            "iteration": done,
                        },
                    },
                )
        self.dist.barrier()
        return self.last


def _episode_means(episodes) -> dict[str, float]:
    return {k: float(np.mean([e[k] for e in episodes])) for k in ("S", "ES")}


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
