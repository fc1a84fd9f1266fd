"""torch.distributed for DD-PPO and DAgger: one object, one code path from 1 to K ranks.

Launch with ``torchrun --nproc-per-node K [--nnodes N --node-rank R --master-addr HOST --master-port P]
-m commnav_cli train ...``: torchrun sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and
``MASTER_PORT``, and :meth:`Dist.from_env` joins the process group (gloo on CPU, nccl on CUDA). Run as a
plain process (``WORLD_SIZE`` unset) it is a no-op object, so the training loops never branch on it.

DD-PPO (Wijmans et al. 2020) is synchronous data parallelism: every rank collects its own rollouts
with its own envs and seeds, computes gradients on them, and the gradients are averaged across ranks
before each optimiser step. Starting from the same weights (:meth:`Dist.broadcast_module`) and applying
the same averaged gradient with the same optimiser keeps the replicas identical without ever sending
weights again. The gradients travel as one flat buffer (CleanRL ``ppo_atari_multigpu``): one
all-reduce per optimiser step instead of one per parameter.
"""

from __future__ import annotations

import datetime
import os
import random
import time

import numpy as np
import torch
import torch.distributed as tdist

__all__ = ["RANK_SEED_STRIDE", "Dist", "DistError", "seed_all", "sync_seed"]

# Seeds of rank r are seed + r * RANK_SEED_STRIDE; each rank seeds its N envs with consecutive seeds
# (tasks/vector.py: env i gets s + i), so ranks never share an env seed while N < the stride.
RANK_SEED_STRIDE = 100_003
# How long a rank waits for the others (a crashed peer otherwise hangs the rest forever).
DEFAULT_TIMEOUT_S = 600.0
#: How long a leaving rank waits after the last barrier for gloo's threads to release their works.
EXIT_GRACE_S = 0.2


def sync_seed(seed: int, rank: int, index: int) -> int:
    """The seed of a sync point (docs/DESIGN.md "Sync points"): a function of (run seed, rank, update index)
    only, so an uninterrupted run and one resumed from the checkpoint at ``index`` re-seed alike.

    A 31-bit value less a margin, so ``seed + i`` for every env i of a vector env stays a valid seed."""
    state = np.random.SeedSequence([int(seed), int(rank), int(index)]).generate_state(1, dtype=np.uint32)
    return int(state[0]) % (2**31 - 2**20)


def seed_all(seed: int) -> None:
    """Seed python, numpy's legacy global and torch (CPU and CUDA) from one integer."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


class DistError(ValueError):
    """A distributed launch that cannot work (bad env vars, no CUDA for nccl): one line with the fix."""


def _env_int(name: str) -> int:
    raw = os.environ.get(name)
    try:
        return int(raw)
    except (TypeError, ValueError):
        raise DistError(
            f"environment variable {name}={raw!r} is not an integer: launch with torchrun "
            "(it sets RANK, WORLD_SIZE, LOCAL_RANK), or unset WORLD_SIZE for a single process"
        ) from None


class Dist:
    """The process group of one training run (or a single process).

    Attributes: ``rank``, ``world_size``, ``local_rank``, ``is_main`` (rank 0: it writes logs and
    checkpoints), ``device`` (``torch.device``: ``cuda:LOCAL_RANK`` with ``device="cuda"``),
    ``backend`` ("gloo", "nccl" or None when single-process).
    """

    def __init__(
        self,
        rank: int = 0,
        world_size: int = 1,
        local_rank: int = 0,
        device: str | torch.device = "cpu",
        backend: str | None = None,
    ):
        self.rank = rank
        self.world_size = world_size
        self.local_rank = local_rank
        self.device = torch.device(device)
        self.backend = backend
        self._initialised_here = False

    # --- construction --------------------------------------------------------------------------------
    @classmethod
    def from_env(cls, device: str = "cpu", timeout_s: float = DEFAULT_TIMEOUT_S) -> Dist:
        """Join torchrun's process group, or a no-op single process when ``WORLD_SIZE`` is unset.

        ``device``: "cpu" (gloo) or "cuda" (nccl, one GPU per local rank: ``cuda:LOCAL_RANK``).
        """
        if device not in ("cpu", "cuda"):
            raise DistError(f"--device {device!r} is not supported: choose cpu or cuda")
        if device == "cuda" and not torch.cuda.is_available():
            raise DistError("--device cuda but torch sees no CUDA device: use --device cpu (or a CUDA build)")
        if "WORLD_SIZE" not in os.environ:
            return cls(device="cuda:0" if device == "cuda" else "cpu")
        world_size, rank = _env_int("WORLD_SIZE"), _env_int("RANK")
        local_rank = _env_int("LOCAL_RANK") if "LOCAL_RANK" in os.environ else rank
        if not 0 <= rank < world_size:
            raise DistError(f"RANK={rank} is outside 0..WORLD_SIZE-1={world_size - 1}: check the launcher")
        if device == "cuda":
            if local_rank >= torch.cuda.device_count():
                raise DistError(
                    f"LOCAL_RANK={local_rank} but only {torch.cuda.device_count()} CUDA devices: "
                    "use --nproc-per-node <= the GPUs per node"
                )
            torch.cuda.set_device(local_rank)
        dev = torch.device(f"cuda:{local_rank}") if device == "cuda" else torch.device("cpu")
        backend = "nccl" if device == "cuda" else "gloo"
        dist = cls(rank, world_size, local_rank, dev, backend)
        if world_size > 1 and not tdist.is_initialized():
            for var in ("MASTER_ADDR", "MASTER_PORT"):
                if var not in os.environ:
                    raise DistError(f"WORLD_SIZE={world_size} but {var} is unset: launch with torchrun")
            kwargs = {"device_id": dev} if backend == "nccl" else {}
            tdist.init_process_group(
                backend,
                init_method="env://",
                rank=rank,
                world_size=world_size,
                timeout=datetime.timedelta(seconds=timeout_s),
                **kwargs,
            )
            dist._initialised_here = True
        return dist

    # --- queries -------------------------------------------------------------------------------------
    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        """True when there are other ranks to talk to (otherwise every collective is a no-op)."""
        return self.world_size > 1 and tdist.is_initialized()

    def rank_seed(self, seed: int) -> int:
        """This rank's base seed: different per rank (its envs, its sampling), same for every run."""
        return int(seed) + self.rank * RANK_SEED_STRIDE

    def __repr__(self) -> str:
        return (
            f"Dist(rank={self.rank}, world_size={self.world_size}, device={self.device}, "
            f"backend={self.backend})"
        )

    # --- collectives ---------------------------------------------------------------------------------
    @torch.no_grad()
    def broadcast_module(self, model: torch.nn.Module) -> None:
        """Rank 0's parameters and buffers to every rank (call once, before the first update)."""
        if not self.active:
            return
        tensors = [p.data for p in model.parameters()] + list(model.buffers())
        if not tensors:
            return
        flat = torch.cat([t.reshape(-1).to(self.device, torch.float64) for t in tensors])
        tdist.broadcast(flat, src=0)
        offset = 0
        for t in tensors:
            n = t.numel()
            t.copy_(flat[offset : offset + n].view_as(t).to(t.dtype))
            offset += n

    @torch.no_grad()
    def allreduce_grads(self, model: torch.nn.Module) -> None:
        """Average the gradients over ranks, in place (after ``backward()``, before clipping/stepping).

        A parameter without a gradient on this rank (unused in its forward) counts as zero, so every
        rank sends a buffer of the same layout and the collectives stay matched.
        """
        if not self.active:
            return
        params = [p for p in model.parameters() if p.requires_grad]
        if not params:
            return
        flat = torch.cat(
            [(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params]
        )
        tdist.all_reduce(flat, op=tdist.ReduceOp.SUM)
        flat /= self.world_size
        offset = 0
        for p in params:
            n = p.numel()
            chunk = flat[offset : offset + n].view_as(p)
            if p.grad is None:
                p.grad = chunk.clone()
            else:
                p.grad.copy_(chunk)
            offset += n

    def allreduce_mean(self, values: dict[str, float]) -> dict[str, float]:
        """The mean over ranks of each float (same keys on every rank, in any order)."""
        return self._allreduce_dict(values, mean=True)

    def allreduce_sum(self, values: dict[str, float]) -> dict[str, float]:
        """The sum over ranks of each float (counts, sums of episode metrics)."""
        return self._allreduce_dict(values, mean=False)

    def _allreduce_dict(self, values: dict[str, float], mean: bool) -> dict[str, float]:
        if not self.active:
            return {k: float(v) for k, v in values.items()}
        keys = sorted(values)  # same order on every rank whatever the insertion order
        buf = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=self.device)
        tdist.all_reduce(buf, op=tdist.ReduceOp.SUM)
        if mean:
            buf /= self.world_size
        return dict(zip(keys, buf.tolist(), strict=True))

    def any(self, flag: bool) -> bool:
        """True on every rank when ``flag`` is true on any (e.g. a NaN seen by one rank stops all)."""
        if not self.active:
            return bool(flag)
        buf = torch.tensor([1.0 if flag else 0.0], dtype=torch.float64, device=self.device)
        tdist.all_reduce(buf, op=tdist.ReduceOp.MAX)
        return bool(buf.item() > 0)

    def barrier(self) -> None:
        if self.active:
            if self.backend == "nccl":
                tdist.barrier(device_ids=[self.local_rank])
            else:
                tdist.barrier()

    def close(self) -> None:
        """Leave the process group (only if this object joined it)."""
        if self._initialised_here and tdist.is_initialized():
            # Leave together, then give gloo's worker threads a moment to drop the last works: a work
            # they release after Python has begun to shut down decrefs its tensors without the GIL
            # and aborts the process ("terminate called without an active exception" in
            # ProcessGroupGloo::runLoop, seen in about one 2-rank run in ten on 2 loaded cores, after
            # every result was written; pytorch/pytorch#179291 describes the same teardown race).
            self.barrier()
            time.sleep(EXIT_GRACE_S)
            tdist.destroy_process_group()
            self._initialised_here = False
