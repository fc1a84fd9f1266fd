"""A torchrun worker for tests/test_distributed.py: a few data-parallel updates of a tiny model.

Each rank starts from different random weights (so the broadcast matters) and trains on its own
data (so the all-reduce matters). Rank r writes ``OUT/rank{r}.pt``: final weights, the gradient
after the first all-reduce and the mean gradient every rank should have received.
Run: ``torchrun --standalone --nproc-per-node 2 tests/dist_worker.py OUT [--no-allreduce]``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from commnav.policies.distributed import Dist


def make_model() -> torch.nn.Module:
    return torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))


def batch(rank: int, step: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(1000 * rank + step)
    x = torch.randn(16, 4, generator=g)
    return x, x.sum(1, keepdim=True) * (rank + 1)


def grads_of(model: torch.nn.Module, x: torch.Tensor, y: torch.Tensor) -> list[torch.Tensor]:
    model.zero_grad()
    torch.nn.functional.mse_loss(model(x), y).backward()
    return [p.grad.clone() for p in model.parameters()]


def main() -> None:
    out, allreduce = Path(sys.argv[1]), "--no-allreduce" not in sys.argv
    dist = Dist.from_env("cpu")
    torch.manual_seed(dist.rank_seed(0))  # different initial weights per rank
    model = make_model()
    dist.broadcast_module(model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first_grad = expected = None
    for step in range(4):
        if step == 0:
            # What every rank must receive: the mean of all ranks' gradients at the shared weights.
            per_rank = [grads_of(model, *batch(r, 0)) for r in range(dist.world_size)]
            expected = [torch.stack(g).mean(0) for g in zip(*per_rank, strict=True)]
        grads_of(model, *batch(dist.rank, step))
        if allreduce:
            dist.allreduce_grads(model)
        if step == 0:
            first_grad = [p.grad.clone() for p in model.parameters()]
        opt.step()
    metrics = dist.allreduce_mean({"rank": float(dist.rank), "one": 1.0})
    dist.barrier()
    torch.save(
        {
            "state": model.state_dict(),
            "first_grad": first_grad,
            "expected": expected,
            "metrics": metrics,
            "any": dist.any(dist.rank == 1),
            "world_size": dist.world_size,
        },
        out / f"rank{dist.rank}.pt",
    )
    dist.close()


if __name__ == "__main__":
    main()
