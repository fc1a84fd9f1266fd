"""PPO and DD-PPO for CommNav's learned policies, readable top to bottom (CleanRL style, one file).

Algorithm: PPO (Schulman et al. 2017) with GAE, a clipped value loss and recurrent minibatches;
distributed as DD-PPO (Wijmans et al. 2020): K synchronous ranks (``torchrun --nproc-per-node K``),
each with its own envs and seeds, gradients averaged across ranks after every ``backward()``
(policies/distributed.py). Single-process it is the same code with a no-op ``Dist``.

One update:
1. Rollout: ``rollout`` steps of every env of this rank (tasks/vector.py, auto-reset), the policy acting
   on one torch thread (env workers hold the cores; two torch threads collapse 10-70x on this machine).
   A time-limit truncation is bootstrapped with the critic's value of the final observation.
2. Rewards divided by the running std of the discounted return (all ranks), GAE(gamma, lambda)
   advantages and returns; advantages normalised over the whole rollout of all ranks.
3. ``epochs`` passes over ``minibatches`` recurrent minibatches: the envs are split into groups and each
   group's whole sequences are replayed from their stored initial hidden states (``evaluate_actions``),
   resetting the state at episode starts. Clipped surrogate + clipped value loss - entropy bonus;
   gradients all-reduced, clipped to ``max_grad_norm``, Adam. Optional bf16 autocast here only.

Resume (docs/TRAINING_SETTINGS.md, "Resume"): every ``save_every`` updates is a sync point. There the
checkpoint is written (model, optimizer, update index, episode window, RNG), then every RNG is re-seeded
and every env re-seeded and reset from (seed, rank, update index) alone, truncating the episodes in
flight (the last rollout before it bootstraps them with the critic, as every rollout does). A run resumed
from that checkpoint therefore does exactly what the uninterrupted run did after it: bit-for-bit.

The loop is the skeleton policies/train_loop.py shares with DAgger (:class:`PPOStage` holds PPO's blocks:
sync point, rollout, advantages, losses, log row, checkpoint). Its divergence guard (policies/divergence.py)
stops every rank in one line when a loss, the gradient norm, the optimizer step, a weight, an optimizer
moment or the policy's action is not finite (:class:`NonFiniteLossError`), before the bad step is applied
or saved; ``last.pt`` stays the last good checkpoint.

Defaults are Habitat's DD-PPO settings (docs/TASK.md §11): lr 2.5e-4, clip 0.2, rollout 128, gamma 0.99,
GAE 0.95, value coef 0.5, entropy 1e-4, max grad norm 0.2; epochs 2 and minibatches 2 as Habitat's
ddppo_pointnav config. Choices beyond them (docs/TRAINING.md "PPO's choices"): rewards scaled by the
running std of the return (``norm_reward``: CommNav's returns are ~20x Habitat PointNav's, and with
max_grad_norm 0.2 the critic's gradient crowded out the actor's), advantages normalised over the
rollout (Habitat's ``use_normalized_advantage`` is off by default), and truncated episodes
bootstrapped (Habitat treats the time limit as terminal).

Options beyond plain PPO (off by default, docs/TRAINING_SETTINGS.md): ``critic="privileged"``, an
asymmetric actor-critic whose value head also reads the true state (policies/nets.py
``PrivilegedCritic``; the envs must give the privileged observations), and ``ttc_coef`` > 0, a
time-to-collision potential added to the rewards in the env workers (policies/shaping.py; the log's
``reward_mean`` and ``ep_return`` stay the env's own rewards, ``shaping_mean`` is the added term).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from commnav.policies.checkpoint import (
    CheckpointError,
    capture_rng,
    load_checkpoint,
    restore_rng,
    save_checkpoint,
)
from commnav.policies.distributed import Dist, seed_all, sync_seed
from commnav.policies.divergence import DivergenceGuard, TrainingDiverged
from commnav.policies.shaping import SHAPING_INFO_KEY, shaped_env_fns
from commnav.policies.train_log import TrainLog
from commnav.policies.train_loop import run_loop
from commnav.tasks.env_spec import PRIVILEGED_OBS_KEYS
from commnav.tasks.vector import FINAL_METRICS_KEY

__all__ = [
    "EPISODE_METRICS",
    "LAST_CHECKPOINT",
    "NonFiniteLossError",
    "PPOArgs",
    "PPOStage",
    "compute_gae",
    "run_ppo",
]

LAST_CHECKPOINT = "last.pt"
#: Episode metrics averaged over the last ``log_window`` episodes in the log (docs/TASK.md §9), plus the
#: episode's length and undiscounted return.
EPISODE_METRICS = ("S", "SPS", "F", "CR", "ES", "ep_steps", "ep_return")


#: The value heads `--ppo critic` chooses from (policies/nets.py).
CRITICS = ("shared", "privileged")

#: PPOArgs fields that are run-level flags; the others are given as `--ppo KEY=VALUE`.
PPO_RUN_FLAGS = {
    "total_steps": "--ppo-steps",
    "num_envs": "--num-envs",
    "workers": "--workers",
    "seed": "--seed",
}


def ppo_flag(name: str) -> str:
    """How a PPOArgs field is given on the command line (errors name that, not the field)."""
    return PPO_RUN_FLAGS.get(name, f"--ppo {name}")


@dataclass
class PPOArgs:
    """PPO / DD-PPO settings. On the command line each is ``--ppo FIELD=VALUE`` (typed by its annotation,
    commnav/typed.py) or a key of an experiment file's ``[ppo]`` table; ``total_steps``, ``num_envs``,
    ``workers`` and ``seed`` are the run's ``--ppo-steps``, ``--num-envs``, ``--workers`` and ``--seed``
    (policies/settings.py: set once). docs/TRAINING_SETTINGS.md lists them all."""

    total_steps: int = 10_000_000
    """Env steps to train for, over all ranks (the run stops at the first update reaching it)."""
    num_envs: int = 8
    """Envs per rank, stepped together (each update uses rollout * num_envs * world_size steps)."""
    workers: int = 2
    """Env worker processes per rank (vector mode "processes")."""
    vector_mode: str = "processes"
    """tasks.vector mode: processes (training default) | threads | sync (one process, tests)."""
    rollout: int = 128
    """Steps per env per update (Habitat num_steps 128)."""
    lr: float = 2.5e-4
    """Adam learning rate (Habitat 2.5e-4)."""
    adam_eps: float = 1e-5
    """Adam epsilon (Habitat 1e-5)."""
    anneal_lr: bool = False
    """Decay the learning rate linearly to 0 over total_steps (Habitat: off)."""
    gamma: float = 0.99
    """Discount (Habitat 0.99)."""
    gae_lambda: float = 0.95
    """GAE lambda (Habitat tau 0.95)."""
    clip: float = 0.2
    """PPO clip range for the ratio and the value (Habitat 0.2)."""
    clip_value: bool = True
    """Clipped value loss (Habitat use_clipped_value_loss)."""
    value_coef: float = 0.5
    """Value loss coefficient (Habitat 0.5)."""
    entropy_coef: float = 1e-4
    """Entropy bonus coefficient (the paper's 1e-4)."""
    max_grad_norm: float = 0.2
    """Gradient norm clip, after the all-reduce (Habitat 0.2)."""
    epochs: int = 2
    """PPO epochs per update (Habitat DD-PPO ppo_epoch 2)."""
    minibatches: int = 2
    """Recurrent minibatches per epoch: the envs are split into this many groups (Habitat 2)."""
    norm_adv: bool = True
    """Normalise advantages over the whole rollout of all ranks (a choice: Habitat's default is off)."""
    norm_reward: bool = True
    """Divide rewards by the running std of the discounted return, over all ranks (SB3 VecNormalize's
    reward scaling; a choice, not Habitat's). CommNav's rewards (+2 per step in the band, +10 success)
    give returns with a std of ~20: the critic's gradient was ~100x the actor's, and with
    max_grad_norm 0.2 clipping the sum the actor's share of each step was ~1% (measured at update 40
    of a pure-RL run)."""
    seed: int = 0
    """Run seed: every sync point re-seeds envs and RNGs from (seed, rank, update index)."""
    save_every: int = 100
    """Updates between checkpoints (= sync points, where episodes in flight are truncated)."""
    critic_warmup: int = 0
    """Updates at the start that train only the critic head (warm start from DAgger: fit the value
    first, so the first policy steps do not follow a random critic)."""
    anchor_coef: float = 0.0
    """Weight of a behaviour-cloning term that keeps the action mean near the starting policy's:
    anchor_coef * mean ||mu(s) - mu_start(s)||^2 over the rollout's states (warm start from DAgger:
    PPO alone drifted away from the student; 0 = off, plain PPO). Costs a second forward/backward."""
    log_std: float | None = None
    """Set the Gaussian head's log-std to this at the start (warm start: a narrower policy explores
    less far from the BC behaviour). None keeps the model's."""
    bf16: bool = False
    """bf16 autocast for the update only (faster on this CPU; slower for batch-16 inference)."""
    threads: int = 1
    """torch threads while envs step (1: two collapse 10-70x when env workers hold the cores)."""
    update_threads: int | None = None
    """torch threads during the update phase, when the env workers wait (None: = threads)."""
    log_window: int = 100
    """Episodes in the running means of S, ES ... that the log and the progress bar show."""
    info_keys: tuple[str, ...] = field(default=())
    """Extra per-step info keys to ask the vector env for (PPO itself needs none)."""
    critic: str = "shared"
    """shared: the value head on the core, as the actor's features | privileged: a separate head on the
    detached core output plus the true state (target pose and identification, each human's relative
    position; policies/nets.py PrivilegedCritic), training only: the envs must give the privileged
    observations (commnav train builds them so); the exported policy has no such head and needs none."""
    ttc_coef: float = 0.0
    """Weight C of the time-to-collision shaping potential phi = -C * sum_i max(0, 1 - ttc_i / T), added
    as gamma * phi(s') - phi(s) to the training rewards (policies/shaping.py; 0 = off)."""
    ttc_horizon: float = 2.0
    """T of the shaping potential, seconds: a person closer in time to collision than this counts."""

    def __post_init__(self) -> None:
        positive = ("total_steps", "num_envs", "workers", "rollout", "epochs", "minibatches", "save_every")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{ppo_flag(name)} must be >= 1 (got {getattr(self, name)})")
        for name in ("lr", "gamma", "gae_lambda", "clip", "max_grad_norm"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{ppo_flag(name)} must be > 0 (got {getattr(self, name)})")
        if not 0 < self.gamma <= 1 or not 0 < self.gae_lambda <= 1:
            raise ValueError(
                f"--ppo gamma and --ppo gae_lambda must be in (0, 1] (got {self.gamma}, {self.gae_lambda})"
            )
        if self.minibatches > self.num_envs:
            raise ValueError(
                f"--ppo minibatches={self.minibatches} > --num-envs {self.num_envs}: recurrent minibatches "
                "split the envs, so use at most one per env"
            )
        if self.vector_mode not in ("processes", "threads", "sync"):
            raise ValueError(f"--ppo vector_mode={self.vector_mode!r}: choose processes, threads or sync")
        if self.critic not in CRITICS:
            raise ValueError(f"--ppo critic={self.critic!r}: choose {' or '.join(CRITICS)}")
        if not (math.isfinite(self.ttc_coef) and self.ttc_coef >= 0):
            raise ValueError(f"--ppo ttc_coef must be >= 0 (got {self.ttc_coef}; 0 turns the shaping off)")
        if not (math.isfinite(self.ttc_horizon) and self.ttc_horizon > 0):
            raise ValueError(f"--ppo ttc_horizon must be > 0 seconds (got {self.ttc_horizon})")
        self.info_keys = tuple(self.info_keys)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["info_keys"] = list(self.info_keys)
        return d

    #: Fields that may differ between a run and its --resume (they do not change what is computed).
    RESUMABLE_CHANGES = ("total_steps", "save_every", "log_window", "threads", "update_threads", "workers")

    def identity(self) -> dict:
        return {k: v for k, v in self.to_dict().items() if k not in self.RESUMABLE_CHANGES}


#: The divergence error of every training loop (policies/divergence.py), under the name this module had.
NonFiniteLossError = TrainingDiverged


# --- GAE ---------------------------------------------------------------------------------------------------
def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    starts: torch.Tensor,
    next_value: torch.Tensor,
    next_start: torch.Tensor,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE(gamma, lambda) over a rollout (T, N). ``starts[t]`` is true where obs t began an episode
    (so the step before it ended one); ``next_*`` are those of the observation after the rollout.
    Returns (advantages, returns), both (T, N)."""
    T = rewards.shape[0]
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(T)):
        nv, ns = (next_value, next_start) if t == T - 1 else (values[t + 1], starts[t + 1])
        nonterminal = 1.0 - ns.float()
        delta = rewards[t] + gamma * nv * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv, adv + values


# --- vector env ----------------------------------------------------------------------------------------
def make_envs(env_fns: Sequence[Callable], args: PPOArgs, seed: int):
    """The rank's vector env (tasks.vector contract: dict-of-arrays infos, final_info with "metrics",
    final_obs, reset(seed=s) seeding env i with s + i)."""
    from commnav.tasks.vector import make_vector_env

    shaping = (SHAPING_INFO_KEY,) if args.ttc_coef > 0 and SHAPING_INFO_KEY not in args.info_keys else ()
    return make_vector_env(
        env_fns=list(env_fns),
        mode=args.vector_mode,
        workers=min(args.workers, len(env_fns)) if args.vector_mode == "processes" else None,
        info_keys=args.info_keys + shaping,
        seed=seed,
    )


def _shaping_terms(infos: dict, done: np.ndarray) -> np.ndarray:
    """The shaping term each env's reward of this step holds (an ended episode's is in its final_info:
    the step's own info is the next episode's first)."""
    n = len(done)
    if SHAPING_INFO_KEY in infos:
        out = np.where(infos["_" + SHAPING_INFO_KEY], infos[SHAPING_INFO_KEY], 0.0).astype(np.float64)
    else:
        out = np.zeros(n)
    for i in np.flatnonzero(done):
        out[i] = float((infos["final_info"][i] or {}).get(SHAPING_INFO_KEY, 0.0))
    return out


def _obs_tensors(model: nn.Module, obs: dict, device: torch.device) -> dict[str, torch.Tensor]:
    from commnav.policies.nets import obs_to_tensors

    return obs_to_tensors(obs, getattr(model, "keys", None), device)


# --- reward normalisation ----------------------------------------------------------------------------
class RunningMoments:
    """Running mean / variance of the discounted return over every rollout of every rank so far
    (Chan et al.'s parallel update, as SB3's RunningMeanStd); three floats, kept in checkpoints."""

    def __init__(self, mean: float = 0.0, var: float = 1.0, count: float = 1e-4):
        self.mean, self.var, self.count = float(mean), float(var), float(count)

    def update(self, batch: dict[str, float], n_local: int) -> None:
        """``batch``: the all-ranks mean ``m`` and mean square ``sq`` of ``n_local`` values per rank."""
        b_mean, b_var = batch["m"], max(batch["sq"] - batch["m"] ** 2, 0.0)
        n = float(n_local)  # ranks weigh alike; the count only sets how fast the estimate moves
        delta, total = b_mean - self.mean, self.count + n
        m2 = self.var * self.count + b_var * n + delta**2 * self.count * n / total
        self.mean, self.var, self.count = self.mean + delta * n / total, m2 / total, total

    def as_list(self) -> list[float]:
        return [self.mean, self.var, self.count]


# --- episode statistics --------------------------------------------------------------------------------
class EpisodeWindow:
    """Running means of the episode metrics over about the last ``size`` episodes of all ranks.

    Per update the ranks' sums and counts are all-reduced and kept as one entry; the oldest entries are
    dropped while the rest still hold ``size`` episodes (a list of plain floats: it goes in checkpoints)."""

    def __init__(self, size: int, entries: list | None = None):
        self.size = size
        self.entries: deque = deque(entries or [])

    def add(self, totals: dict[str, float]) -> None:
        if totals["n"] > 0:
            self.entries.append(totals)
        while len(self.entries) > 1 and sum(e["n"] for e in list(self.entries)[1:]) >= self.size:
            self.entries.popleft()

    def means(self) -> dict[str, float]:
        out = {}
        for k in EPISODE_METRICS:
            n = sum(e[f"n_{k}"] for e in self.entries)
            out[k] = sum(e[f"sum_{k}"] for e in self.entries) / n if n else math.nan
        return out


def _episode_totals(finished: list[dict]) -> dict[str, float]:
    """Sums and counts of this rank's episodes that ended in this update (NaN values not counted)."""
    totals = {"n": float(len(finished))}
    for k in EPISODE_METRICS:
        vals = [float(m[k]) for m in finished if k in m and m[k] is not None and math.isfinite(float(m[k]))]
        totals[f"sum_{k}"], totals[f"n_{k}"] = float(sum(vals)), float(len(vals))
    return totals


# --- the training loop ---------------------------------------------------------------------------------
def run_ppo(
    args: PPOArgs,
    model: nn.Module,
    make_env_fns: Sequence[Callable],
    run_dir: Path | str,
    dist: Dist | None = None,
    log: TrainLog | None = None,
    start_checkpoint: Path | str | None = None,
    *,
    config: dict | None = None,
    after_update: Callable[[int, nn.Module], None] | None = None,
) -> Path:
    """Train ``model`` with PPO on the envs ``make_env_fns`` build (this rank's: ``args.num_envs``
    picklable factories); checkpoints in ``run_dir`` (rank 0 writes them). Returns the last checkpoint.

    ``start_checkpoint``: a ``last.pt`` of a PPO run (resume: model, optimizer, update index, episode
    window) or of another phase (DAgger: only its weights are loaded; the caller may equally load them
    into ``model`` itself). ``config``: what the checkpoint records beyond the PPO args (policy name,
    NetConfig, task config, recipe ...). ``after_update(update, model)``: a test hook, called after each
    update is done and (at a sync point) saved.
    """
    dist = dist or Dist()
    if len(make_env_fns) != args.num_envs:
        raise ValueError(
            f"{len(make_env_fns)} env factories for --num-envs {args.num_envs}: give one per env"
        )
    torch.set_num_threads(args.threads)
    stage = PPOStage(args, model, Path(run_dir), dist, config)
    stage.start(start_checkpoint, log)
    total_updates = math.ceil(args.total_steps / stage.steps_per_iteration)
    stage.total_updates = total_updates
    guard = DivergenceGuard(
        dist,
        "PPO",
        stage.last,
        "lower --ppo lr (or --ppo max_grad_norm) and start again (another --out, or --force)",
    )
    make_env_fns = shaped_env_fns(make_env_fns, args.ttc_coef, args.ttc_horizon, args.gamma)
    stage.envs = make_envs(make_env_fns, args, sync_seed(args.seed, dist.rank, stage.update_index))
    # One bar per run: a caller running several phases (train.py: DAgger, then PPO) opened it already.
    bar = log.progress(args.total_steps) if log is not None and not log.in_progress else _null()
    after = None if after_update is None else (lambda done: after_update(done, model))
    try:
        with bar:
            return run_loop(
                stage,
                start=stage.update_index,
                total=total_updates,
                save_every=args.save_every,
                guard=guard,
                log=log,
                where=stage.where,
                after=after,
            )
    finally:
        stage.envs.close()


class PPOStage:
    """PPO's blocks of the shared loop (policies/train_loop.py): sync point, rollout, advantages and
    losses, the log row, the checkpoint. Holds the learner's state: model, optimisers, the frozen
    anchor, the episode window and the reward moments."""

    phase = "ppo"

    def __init__(self, args: PPOArgs, model: nn.Module, run_dir: Path, dist: Dist, config: dict | None):
        self.args, self.model, self.dist = args, model, dist
        self.device = dist.device
        if args.critic == "privileged":
            if not hasattr(model, "use_privileged_critic"):
                raise ValueError(
                    f"--ppo critic=privileged needs a policies.nets.ActorCritic, not {type(model).__name__}"
                )
            model.use_privileged_critic(args.seed)  # before the optimiser: it trains the new head too
        model.to(self.device)
        self.steps_per_iteration = args.rollout * args.num_envs * dist.world_size
        self.optimizer = torch.optim.Adam(model.parameters(), lr=args.lr, eps=args.adam_eps)
        self.window = EpisodeWindow(args.log_window)
        self.reward_moments = RunningMoments()
        self.update_index = 0
        self.anchor = None
        self.last = run_dir / LAST_CHECKPOINT
        self.ckpt_config = {**(config or {}), "ppo": args.to_dict(), "world_size": dist.world_size}
        self.ckpt_config.setdefault("recipe", "ppo")
        self.envs = None
        self.total_updates = 1

    def where(self, update: int) -> str:
        """Update ``update`` (0-based) in a divergence message."""
        return f"in update {update + 1} (env step {update * self.steps_per_iteration:,})"

    @property
    def optimizers(self) -> tuple:
        return (self.optimizer, self.critic_opt)

    # --- start: fresh, resumed, or warm-started ---
    def start(self, start_checkpoint: Path | str | None, log: TrainLog | None) -> None:
        args, model, dist = self.args, self.model, self.dist
        resumed = False
        ckpt = None
        if start_checkpoint is not None:
            ckpt = load_checkpoint(
                start_checkpoint, kind="policy", fix="pass a training checkpoint (last.pt)"
            )
            train_state = ckpt.get("train", {})
            if train_state.get("phase") == "ppo":
                _check_resumable(ckpt, args, dist, start_checkpoint)
                model.load_state_dict(ckpt["model"])
                self.optimizer.load_state_dict(ckpt["optimizer"])
                self.update_index = int(train_state["update"])
                self.window = EpisodeWindow(args.log_window, train_state["episode_window"])
                self.reward_moments = RunningMoments(*train_state["reward_moments"])
                restore_rng(ckpt["rng"])  # re-seeded at the sync point anyway (module doc)
                resumed = True
                if log is not None:
                    log.rewind(self.update_index, self.update_index * self.steps_per_iteration, phase="ppo")
            else:
                model.load_state_dict(ckpt["model"])
        if args.anchor_coef > 0:
            # The starting policy, frozen (a resumed run's is in its checkpoint: the start, not the resume).
            self.anchor = copy.deepcopy(model).eval().requires_grad_(False)
            if resumed:
                self.anchor.load_state_dict(ckpt["anchor_model"])
        if not resumed:
            if args.log_std is not None:
                with torch.no_grad():
                    model.log_std.fill_(float(args.log_std))
            dist.broadcast_module(model)
            if self.anchor is not None:
                self.anchor.load_state_dict(model.state_dict())
        self.critic_params = list(model.value_head().parameters())
        self.critic_opt = torch.optim.Adam(self.critic_params, lr=args.lr, eps=args.adam_eps)

    # --- sync point: re-seed and reset everything (module doc) ---
    def sync_point(self, update: int) -> None:
        seed = sync_seed(self.args.seed, self.dist.rank, update)
        seed_all(seed)
        self.next_obs, _ = self.envs.reset(seed=seed)
        missing = [k for k in PRIVILEGED_OBS_KEYS if k not in self.next_obs]
        if self.args.critic == "privileged" and missing:
            raise ValueError(
                f"--ppo critic=privileged reads {', '.join(missing)}, which the training envs do not give: "
                "build them with privileged=True (commnav train / finetune do)"
            )
        N = self.args.num_envs
        self.state = self.model.initial_state(N)
        self.next_start = torch.ones(N, dtype=torch.bool, device=self.device)
        self.returns_run = np.zeros(N)  # undiscounted, for the log
        self.ret_acc = np.zeros(N)  # discounted, for the reward scale

    # --- 1. rollout ---
    def rollout(self, update: int) -> _Rollout:
        args, model, device = self.args, self.model, self.device
        if args.anneal_lr:
            for g in self.optimizer.param_groups:
                g["lr"] = args.lr * (1.0 - update / self.total_updates)
        T, N = args.rollout, args.num_envs
        ro = _Rollout(state0=self.state.detach().clone())
        model.eval()
        for t in range(T):
            t0 = time.perf_counter()
            obs_t = _obs_tensors(model, self.next_obs, device)
            with torch.inference_mode():  # cheaper than no_grad; nothing here needs autograd
                action, logp, value, self.state = model.act(obs_t, self.state, self.next_start)
            if ro.buf is None:
                ro.buf = _Buffer(obs_t, T, N, device)
            ro.buf.store(t, obs_t, self.next_start, action, logp, value)
            if not bool(torch.isfinite(action).all()):
                # The guard stops the run after this rollout (agreed across ranks); the envs get a
                # still action meanwhile instead of NaN.
                ro.bad = "policy action is non-finite"
                action = torch.zeros_like(action)
            actions_np = action.clamp(-1.0, 1.0).cpu().numpy()
            t1 = time.perf_counter()
            self.next_obs, reward, terminated, truncated, infos = self.envs.step(actions_np)
            t2 = time.perf_counter()
            self._record_step(ro, t, reward, terminated, truncated, infos)
            ro.t_inf += (t1 - t0) + (time.perf_counter() - t2)
            ro.t_env += t2 - t1
        return ro

    def _record_step(self, ro: _Rollout, t: int, reward, terminated, truncated, infos) -> None:
        """Rewards, time-limit bootstraps and finished episodes of one step into the rollout."""
        args, model, device, buf = self.args, self.model, self.device, ro.buf
        reward_np = np.asarray(reward, dtype=np.float32)
        done = np.asarray(terminated) | np.asarray(truncated)
        env_reward = reward_np
        if args.ttc_coef > 0:  # the log shows the env's own rewards; PPO learns from the shaped ones
            shaping = _shaping_terms(infos, done)
            ro.shaping_sum += float(shaping.sum())
            env_reward = reward_np - shaping
        self.returns_run += env_reward
        ro.reward_sum += float(env_reward.sum())
        bootstrap = np.flatnonzero(np.asarray(truncated) & ~np.asarray(terminated))
        if bootstrap.size:
            # A time limit is not a terminal state: add gamma * V(final obs) (SB3's fix).
            keys = getattr(model, "keys", None) or list(self.next_obs)
            final = {k: np.stack([infos["final_obs"][i][k] for i in bootstrap]) for k in keys}
            with torch.inference_mode():
                idx = torch.as_tensor(bootstrap, device=device)
                v_final = model.act(
                    _obs_tensors(model, final, device),
                    self.state[idx],
                    torch.zeros(len(bootstrap), dtype=torch.bool, device=device),
                    deterministic=True,
                )[2]
            buf.bootstrap[t, idx] = args.gamma * v_final
        else:
            buf.bootstrap[t] = 0.0
        buf.rewards[t] = torch.as_tensor(reward_np, device=device)
        self.ret_acc = self.ret_acc * args.gamma + reward_np
        buf.returns_seen[t] = self.ret_acc
        for i in np.flatnonzero(done):
            fin = infos["final_info"][i] or {}
            metrics = dict(fin.get(FINAL_METRICS_KEY) or {})
            metrics["ep_steps"] = metrics.get("steps")
            metrics["ep_return"] = float(self.returns_run[i])
            self.returns_run[i] = 0.0
            ro.finished.append(metrics)
        self.ret_acc[done] = 0.0
        self.next_start = torch.as_tensor(done, device=device)

    def rollout_bad(self, ro: _Rollout) -> str | None:
        return ro.bad

    # --- 2. advantages ---
    def advantages(self, ro: _Rollout) -> None:
        args, model, buf, dist = self.args, self.model, ro.buf, self.dist
        with torch.inference_mode():
            next_value = model.act(
                _obs_tensors(model, self.next_obs, self.device),
                self.state,
                self.next_start,
                deterministic=True,
            )[2]
        if args.norm_reward:
            g = buf.returns_seen
            self.reward_moments.update(dist.allreduce_mean({"m": g.mean(), "sq": (g**2).mean()}), g.size)
            ro.reward_scale = 1.0 / math.sqrt(self.reward_moments.var + 1e-8)
        rewards = buf.rewards * ro.reward_scale + buf.bootstrap  # V is in the scaled units already
        if self.anchor is not None:
            with torch.no_grad():  # the start's action means on this rollout, once
                ro.anchor_mean = self.anchor.action_mean_sequence(buf.obs, ro.state0, buf.starts)
        adv, ro.returns = compute_gae(
            rewards, buf.values, buf.starts, next_value, self.next_start, args.gamma, args.gae_lambda
        )
        if args.norm_adv:
            moments = dist.allreduce_mean({"m": adv.mean().item(), "sq": (adv**2).mean().item()})
            std = math.sqrt(max(moments["sq"] - moments["m"] ** 2, 0.0))
            adv = (adv - moments["m"]) / (std + 1e-8)
        ro.adv = adv

    # --- 3. PPO epochs over recurrent minibatches ---
    def update(self, update: int, ro: _Rollout, guard: DivergenceGuard) -> dict[str, list[float]]:
        args, model = self.args, self.model
        t3 = time.perf_counter()
        self.advantages(ro)
        if args.update_threads:
            torch.set_num_threads(args.update_threads)
        model.train()
        ro.warmup = warmup = update < args.critic_warmup
        opt = self.critic_opt if warmup else self.optimizer
        params = self.critic_params if warmup else list(model.parameters())
        where = self.where(update)
        stats: dict[str, list[float]] = {}
        for _epoch in range(args.epochs):
            for idx in torch.randperm(args.num_envs).chunk(args.minibatches):
                idx = idx.to(self.device)
                loss, terms = self.losses(ro, idx, warmup)
                guard.check(
                    {"loss": loss, "policy loss": terms["loss/policy"], "value loss": terms["loss/value"]},
                    where,
                )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                self.dist.allreduce_grads(model)
                grad_norm = nn.utils.clip_grad_norm_(params, args.max_grad_norm)
                guard.check({"gradient norm": grad_norm}, where)
                guard.step(opt, where)
                terms["grad_norm"] = grad_norm
                for k, v in terms.items():
                    stats.setdefault(k, []).append(float(v.detach()))
        if args.update_threads:
            torch.set_num_threads(args.threads)
        ro.t_update = time.perf_counter() - t3
        return stats

    def losses(self, ro: _Rollout, idx: torch.Tensor, warmup: bool) -> tuple[torch.Tensor, dict]:
        """The minibatch ``idx`` (env columns) of the rollout: the loss to minimise and its terms."""
        args, model, buf, device = self.args, self.model, ro.buf, self.device
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16):
            logp, entropy, value = model.evaluate_actions(
                {k: v[:, idx] for k, v in buf.obs.items()},
                ro.state0[idx],
                buf.starts[:, idx],
                buf.actions[:, idx],
            )
        logp, entropy, value = logp.float(), entropy.float(), value.float()
        log_ratio = logp - buf.logp[:, idx]
        ratio = log_ratio.exp()
        mb_adv = ro.adv[:, idx]
        pg_loss = torch.max(-mb_adv * ratio, -mb_adv * ratio.clamp(1 - args.clip, 1 + args.clip)).mean()
        old_v, mb_ret = buf.values[:, idx], ro.returns[:, idx]
        if args.clip_value:
            v_clipped = old_v + (value - old_v).clamp(-args.clip, args.clip)
            v_loss = 0.5 * torch.max((value - mb_ret) ** 2, (v_clipped - mb_ret) ** 2).mean()
        else:
            v_loss = 0.5 * ((value - mb_ret) ** 2).mean()
        ent = entropy.mean()
        anchor_loss = torch.zeros(())
        if self.anchor is not None and not warmup:
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16):
                mean = model.action_mean_sequence(
                    {k: v[:, idx] for k, v in buf.obs.items()}, ro.state0[idx], buf.starts[:, idx]
                )
            anchor_loss = ((mean.float() - ro.anchor_mean[:, idx]) ** 2).sum(-1).mean()
        if warmup:
            loss = args.value_coef * v_loss
        else:
            loss = pg_loss - args.entropy_coef * ent + args.value_coef * v_loss
            loss = loss + args.anchor_coef * anchor_loss
        with torch.no_grad():
            approx_kl = ((ratio - 1) - log_ratio).mean()
            clip_frac = ((ratio - 1).abs() > args.clip).float().mean()
        terms = {
            "loss/policy": pg_loss,
            "loss/value": v_loss,
            "loss/entropy": ent,
            "approx_kl": approx_kl,
            "clip_frac": clip_frac,
        }
        if self.anchor is not None:
            terms["loss/anchor"] = anchor_loss
        return loss, terms

    # --- log (means over ranks) ---
    def log_row(self, done: int, ro: _Rollout, stats: dict) -> dict:
        args, dist, buf = self.args, self.dist, ro.buf
        totals = dist.allreduce_sum(_episode_totals(ro.finished))
        self.window.add(totals)
        row = dist.allreduce_mean({k: float(np.mean(v)) for k, v in stats.items()})
        with torch.no_grad():
            ev = _explained_variance(buf.values, ro.returns)
        opt = self.critic_opt if ro.warmup else self.optimizer
        row.update(
            {
                "lr": opt.param_groups[0]["lr"],
                "critic_only": ro.warmup,
                "log_std": float(self.model.log_std.detach().mean()),
                "value_mean": float(buf.values.mean()),
                "reward_mean": ro.reward_sum / (args.rollout * args.num_envs),
                "reward_scale": ro.reward_scale,
                "explained_variance": ev,
                "episodes": int(totals["n"]),
                "time/env_s": ro.t_env,
                "time/inference_s": ro.t_inf,
                "time/update_s": ro.t_update,
                **self.window.means(),
            }
        )
        if args.ttc_coef > 0:
            mean = ro.shaping_sum / (args.rollout * args.num_envs)
            row["shaping_mean"] = dist.allreduce_mean({"s": mean})["s"]
        return row

    # --- checkpoint (rank 0 writes; every rank waits for it) ---
    def save(self, done: int, final: bool = False) -> Path:
        if self.dist.is_main:
            save_checkpoint(
                self.last,
                {
                    "kind": "policy",
                    "config": self.ckpt_config,
                    "model": self.model.state_dict(),
                    "optimizer": self.optimizer.state_dict(),
                    "rng": capture_rng(),
                    **({"anchor_model": self.anchor.state_dict()} if self.anchor is not None else {}),
                    "train": {
                        "phase": "ppo",
                        "update": done,
                        "env_steps": done * self.steps_per_iteration,
                        "episode_window": list(self.window.entries),
                        "reward_moments": self.reward_moments.as_list(),
                    },
                },
            )
        self.dist.barrier()  # no rank runs ahead of a checkpoint another might resume from
        return self.last


@dataclass
class _Rollout:
    """One rollout of this rank and what the update derives from it."""

    state0: torch.Tensor
    buf: _Buffer | None = None
    finished: list = field(default_factory=list)
    reward_sum: float = 0.0  # the env's rewards, for the log
    shaping_sum: float = 0.0  # the shaping terms added to them (ttc_coef > 0)
    reward_scale: float = 1.0
    t_env: float = 0.0
    t_inf: float = 0.0
    t_update: float = 0.0
    bad: str | None = None
    warmup: bool = False
    adv: torch.Tensor | None = None
    returns: torch.Tensor | None = None
    anchor_mean: torch.Tensor | None = None


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class _Buffer:
    """One rollout of this rank: (T, N, ...) tensors."""

    def __init__(self, obs_t: dict[str, torch.Tensor], T: int, N: int, device: torch.device):
        self.obs = {k: torch.zeros((T, *v.shape), dtype=v.dtype, device=device) for k, v in obs_t.items()}
        self.starts = torch.zeros((T, N), dtype=torch.bool, device=device)
        self.actions = torch.zeros((T, N, 2), device=device)
        self.logp = torch.zeros((T, N), device=device)
        self.values = torch.zeros((T, N), device=device)
        self.rewards = torch.zeros((T, N), device=device)  # the env's rewards
        self.bootstrap = torch.zeros((T, N), device=device)  # gamma * V(final obs) at truncations
        self.returns_seen = np.zeros((T, N))  # the running discounted return (reward normalisation)

    def store(self, t, obs_t, start, action, logp, value) -> None:
        for k, v in obs_t.items():
            self.obs[k][t].copy_(v)  # a copy: process envs' obs are views of shared memory
        self.starts[t], self.actions[t], self.logp[t], self.values[t] = start, action, logp, value


def _explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    var = returns.var().item()
    return math.nan if var == 0 else 1.0 - (returns - values).var().item() / var


def _check_resumable(ckpt: dict, args: PPOArgs, dist: Dist, path) -> None:
    saved = ckpt["config"]
    if saved.get("world_size") != dist.world_size:
        raise CheckpointError(
            f"{path} was trained on {saved.get('world_size')} ranks, this launch has {dist.world_size}: "
            "resume with the same --nproc-per-node x --nnodes (a bit-for-bit resume needs the same ranks)"
        )
    old = PPOArgs(**{**saved["ppo"], "info_keys": tuple(saved["ppo"].get("info_keys", ()))}).identity()
    diff = sorted(k for k, v in args.identity().items() if old.get(k) != v)
    if diff:
        changes = ", ".join(f"{ppo_flag(k)} {old.get(k)!r} -> {args.identity()[k]!r}" for k in diff)
        raise CheckpointError(
            f"{path} was trained with other settings ({changes}): resume with the run's settings, "
            "or start a new run (another --out)"
        )
