"""DAgger's `overlap` setting (docs/TRAINING_SETTINGS.md, "Overlap"): the next rollout is collected
during the update with the weights from before it. A different run from the default one, but still
deterministic and resumable bit for bit; off by default."""

from __future__ import annotations

import torch

from commnav.policies.checkpoint import load_checkpoint
from commnav.policies.dagger import DAggerArgs
from tests.test_dagger import RowLog, run


def _args(**kw) -> DAggerArgs:
    # beta 1 -> 0 over the first iteration: the student drives, so the weights it drives with matter.
    base = dict(steps=2 * 8 * 5, rollout=8, lr=1e-3, replay=3, epochs=1, beta_fraction=0.2, save_every=3)
    return DAggerArgs(**{**base, **kw})


def _equal(a, b) -> bool:
    return all(
        torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )


def test_overlap_is_off_by_default():
    assert DAggerArgs().overlap is False


def test_overlap_is_deterministic_and_differs_from_the_synchronous_run(built_scenes_root, tmp_path):
    log = RowLog()
    first = run(built_scenes_root, tmp_path / "a", _args(overlap=True), log)
    again = run(built_scenes_root, tmp_path / "b", _args(overlap=True))
    plain = run(built_scenes_root, tmp_path / "c", _args())
    assert _equal(first, again)
    assert not _equal(first, plain)  # the rollouts after the first were collected with older weights
    assert len(log.rows) == 5 and all(r["time/wait_s"] >= 0 for r in log.rows)
    # Iterations 1, 2 and 4 were collected during the update before them; 0 and 3 (sync points) not.
    assert [r["time/wait_s"] > 0 for r in log.rows] == [False, True, True, False, True]


def test_overlap_resume_is_bit_for_bit(built_scenes_root, tmp_path):
    full = run(built_scenes_root, tmp_path / "full", _args(overlap=True))
    run(built_scenes_root, tmp_path / "killed", _args(overlap=True), stop_after=3)
    ck = load_checkpoint(tmp_path / "killed" / "last.pt", kind="policy")
    assert ck["train"]["iteration"] == 3 and not ck["train"]["done"]
    resumed = run(built_scenes_root, tmp_path / "killed", _args(overlap=True), resume=True)
    assert _equal(full, resumed)
