"""policies.distributed.Dist: 2-rank gloo runs on localhost (torchrun in a subprocess) and the
single-process no-op."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from commnav.policies.distributed import RANK_SEED_STRIDE, Dist, DistError

ROOT = Path(__file__).resolve().parents[1]


def torchrun(script_args: list[str], nproc: int = 2, timeout: float = 600) -> subprocess.CompletedProcess:
    """``torchrun --standalone`` (a free local port) in a subprocess with this checkout on the path.

    `timeout` guards against a hang only: on a loaded 2-core machine two ranks take minutes."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    for var in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(var, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}"]
    proc = subprocess.run(
        [*cmd, *script_args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def load_ranks(out: Path, n: int = 2) -> list[dict]:
    return [torch.load(out / f"rank{r}.pt", weights_only=True) for r in range(n)]


def test_two_ranks_end_with_identical_weights_and_averaged_gradients(tmp_path):
    torchrun([str(ROOT / "tests" / "dist_worker.py"), str(tmp_path)])
    r0, r1 = load_ranks(tmp_path)
    assert r0["world_size"] == r1["world_size"] == 2
    for k in r0["state"]:
        assert torch.equal(r0["state"][k], r1["state"][k]), k
    # The all-reduced gradient is the mean of both ranks' gradients (not this rank's own).
    for got, want in zip(r0["first_grad"], r0["expected"], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    assert r0["metrics"] == r1["metrics"] == {"one": 1.0, "rank": 0.5}
    assert r0["any"] and r1["any"]


def test_without_allreduce_the_ranks_drift_apart(tmp_path):
    """The check above can fail: skip the all-reduce and the ranks' weights and gradients differ."""
    torchrun([str(ROOT / "tests" / "dist_worker.py"), str(tmp_path), "--no-allreduce"])
    r0, r1 = load_ranks(tmp_path)
    assert not all(torch.equal(r0["state"][k], r1["state"][k]) for k in r0["state"])
    assert not all(
        torch.allclose(g, e, rtol=1e-5, atol=1e-6)
        for g, e in zip(r0["first_grad"], r0["expected"], strict=True)
    )


def test_single_process_is_a_no_op(monkeypatch):
    for var in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(var, raising=False)
    dist = Dist.from_env("cpu")
    assert (dist.rank, dist.world_size, dist.is_main, dist.active) == (0, 1, True, False)
    assert dist.rank_seed(7) == 7
    model = torch.nn.Linear(3, 2)
    model(torch.ones(1, 3)).sum().backward()
    before = [p.grad.clone() for p in model.parameters()]
    dist.broadcast_module(model)
    dist.allreduce_grads(model)
    assert all(torch.equal(a, p.grad) for a, p in zip(before, model.parameters(), strict=True))
    assert dist.allreduce_mean({"a": 2}) == {"a": 2.0}
    assert dist.any(False) is False
    dist.barrier()
    dist.close()


def test_rank_seeds_differ_per_rank():
    assert Dist(rank=1, world_size=2).rank_seed(3) == 3 + RANK_SEED_STRIDE


@pytest.mark.parametrize(
    ("env", "device", "match"),
    [
        ({"WORLD_SIZE": "two", "RANK": "0"}, "cpu", "WORLD_SIZE='two' is not an integer"),
        ({"WORLD_SIZE": "2", "RANK": "2"}, "cpu", "RANK=2 is outside"),
        ({"WORLD_SIZE": "2", "RANK": "0"}, "cpu", "MASTER_ADDR is unset"),
        ({}, "tpu", "--device 'tpu' is not supported"),
    ],
)
def test_bad_launch_is_one_clear_error(monkeypatch, env, device, match):
    for var in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(var, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(DistError, match=match):
        Dist.from_env(device)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on a machine without CUDA")
def test_cuda_without_a_gpu_is_one_clear_error(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    with pytest.raises(DistError, match="no CUDA device"):
        Dist.from_env("cuda")
