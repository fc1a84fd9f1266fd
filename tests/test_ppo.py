"""commnav.policies.ppo: GAE, learning a toy task, critic warm-up, the NaN guard, 2-rank DD-PPO."""

from __future__ import annotations

import io
import math

import pytest
import torch

from commnav.policies.checkpoint import load_checkpoint
from commnav.policies.ppo import NonFiniteLossError, PPOArgs, compute_gae, run_ppo
from commnav.policies.train_log import TrainLog, read_train_log
from tests.ppo_toy import toy_env_fns, toy_model
from tests.test_distributed import ROOT, torchrun


def toy_args(**kw) -> PPOArgs:
    base = dict(num_envs=4, rollout=16, vector_mode="sync", save_every=2, total_steps=4 * 16 * 4)
    return PPOArgs(**{**base, **kw})


def test_gae_matches_the_recurrence_by_hand():
    r = torch.tensor([[1.0], [2.0], [3.0]])
    v = torch.tensor([[0.5], [0.4], [0.3]])
    starts = torch.tensor([[False], [False], [True]])  # obs 2 began a new episode
    adv, ret = compute_gae(r, v, starts, torch.tensor([0.2]), torch.tensor([False]), 0.9, 0.8)
    a2 = 3.0 + 0.9 * 0.2 - 0.3
    a1 = 2.0 - 0.4  # the episode ended after step 1: no bootstrap, no carry
    a0 = (1.0 + 0.9 * 0.4 - 0.5) + 0.9 * 0.8 * a1
    torch.testing.assert_close(adv[:, 0], torch.tensor([a0, a1, a2]))
    torch.testing.assert_close(ret, adv + v)


def test_ppo_learns_the_toy_task(tmp_path):
    log = TrainLog(tmp_path, tensorboard=False)
    args = toy_args(total_steps=4 * 16 * 40, lr=3e-3, save_every=50, gamma=0.5)
    run_ppo(args, toy_model(), toy_env_fns(4), tmp_path, log=log)
    log.close()
    rows = read_train_log(tmp_path)
    assert len(rows) == 40 and rows[-1]["steps"] == 4 * 16 * 40
    first = sum(r["reward_mean"] for r in rows[:5]) / 5
    last = sum(r["reward_mean"] for r in rows[-5:]) / 5
    assert last > first + 0.25, (first, last)  # from about -0.9 (random) towards -0.27 (the std's floor)
    assert rows[-1]["S"] is not None and rows[-1]["episodes"] >= 0
    ckpt = load_checkpoint(tmp_path / "last.pt", kind="policy")
    assert ckpt["train"]["update"] == 40 and "optimizer" in ckpt and ckpt["config"]["recipe"] == "ppo"


def _learning_gain(tmp_path, scale: float, **kw) -> float:
    log = TrainLog(tmp_path, tensorboard=False)
    args = toy_args(total_steps=4 * 16 * 40, lr=3e-3, save_every=50, gamma=0.5, **kw)
    run_ppo(args, toy_model(), toy_env_fns(4, reward_scale=scale), tmp_path, log=log)
    log.close()
    rows = read_train_log(tmp_path)
    return (sum(r["reward_mean"] for r in rows[-5:]) - sum(r["reward_mean"] for r in rows[:5])) / 5 / scale


def test_reward_normalisation_lets_the_actor_learn_at_commnavs_reward_scale(tmp_path):
    """Rewards 30x larger: without reward normalisation the critic's gradient fills max_grad_norm and
    the actor barely moves; with it the policy learns as at scale 1 (the defect seen on CommNav)."""
    assert _learning_gain(tmp_path / "norm", 30.0) > 0.25
    assert _learning_gain(tmp_path / "raw", 30.0, norm_reward=False) < 0.1


def test_running_moments_match_the_pooled_variance():
    from commnav.policies.ppo import RunningMoments

    rng = torch.Generator().manual_seed(0)
    chunks = [torch.randn(50, generator=rng, dtype=torch.float64) * 3 + 1 for _ in range(4)]
    m = RunningMoments(0.0, 1.0, 1e-12)
    for c in chunks:
        m.update({"m": c.mean().item(), "sq": (c**2).mean().item()}, c.numel())
    pooled = torch.cat(chunks)
    assert m.mean == pytest.approx(pooled.mean().item()) and m.var == pytest.approx(
        pooled.var(unbiased=False).item()
    )


def test_critic_warmup_trains_only_the_critic_and_log_std_is_set(tmp_path):
    model = toy_model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    run_ppo(toy_args(total_steps=4 * 16 * 2, critic_warmup=2, log_std=-1.6), model, toy_env_fns(4), tmp_path)
    after = model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"critic.weight", "critic.bias", "log_std"}
    assert torch.equal(after["log_std"], torch.full((2,), -1.6))


def test_nan_in_a_loss_stops_with_one_line_and_keeps_the_last_good_checkpoint(tmp_path):
    # 4 envs x 16 steps per update; save at 2 updates; env 0 returns a NaN reward in update 3.
    fns = toy_env_fns(1, nan_reward_at=16 * 2 + 5) + toy_env_fns(3)
    log = TrainLog(tmp_path, tensorboard=False)
    with pytest.raises(NonFiniteLossError) as err:
        run_ppo(toy_args(total_steps=4 * 16 * 6), toy_model(), fns, tmp_path, log=log)
    log.close()
    msg = str(err.value)
    assert "\n" not in msg and "in update 3" in msg and "last good checkpoint) is kept" in msg, msg
    ckpt = load_checkpoint(tmp_path / "last.pt", kind="policy")
    assert ckpt["train"]["update"] == 2
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values())
    assert [r["update"] for r in read_train_log(tmp_path)] == [1, 2]


def test_bad_args_are_one_clear_error():
    with pytest.raises(ValueError, match="--ppo minibatches=3 > --num-envs 2"):
        PPOArgs(num_envs=2, minibatches=3)
    with pytest.raises(ValueError, match="--ppo rollout must be >= 1"):
        PPOArgs(rollout=0)
    with pytest.raises(ValueError, match="1 env factories for --num-envs 4"):
        run_ppo(toy_args(), toy_model(), toy_env_fns(1), "unused")


def test_two_ranks_train_identical_weights(tmp_path):
    """DD-PPO on 2 gloo ranks (torchrun): both end with the same weights, which differ from what one
    rank alone learns (the second rank's rollouts count)."""
    torchrun([str(ROOT / "tests" / "ppo_dist_worker.py"), str(tmp_path)])
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(2))
    assert all(torch.equal(r0[k], r1[k]) for k in r0)
    single = toy_model()
    run_ppo(toy_args(total_steps=4 * 16 * 4 * 2), single, toy_env_fns(4), tmp_path / "single")
    assert not all(torch.equal(r0[k], single.state_dict()[k]) for k in r0)
    rows = read_train_log(tmp_path / "run")
    assert [r["steps"] for r in rows] == [2 * 64 * u for u in range(1, 5)]  # steps count both ranks
    assert not math.isnan(rows[-1]["loss/value"])


def test_bf16_update_runs_and_stays_finite(tmp_path):
    log = TrainLog(tmp_path, tensorboard=False)
    run_ppo(
        toy_args(total_steps=4 * 16 * 2, bf16=True, update_threads=1),
        toy_model(),
        toy_env_fns(4),
        tmp_path,
        log=log,
    )
    log.close()
    rows = read_train_log(tmp_path)
    assert len(rows) == 2 and all(
        math.isfinite(r["loss/value"]) and math.isfinite(r["loss/policy"]) for r in rows
    )


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_run_ppo_inside_a_callers_progress_bar_uses_that_bar(tmp_path):
    """train.py opens one bar over DAgger + PPO; run_ppo must not open a second live display."""
    stream = _Tty()
    log = TrainLog(tmp_path, tensorboard=False, stream=stream)
    with log.progress(10_000):
        run_ppo(toy_args(total_steps=4 * 16 * 2), toy_model(), toy_env_fns(4), tmp_path, log=log)
    log.close()
    out = stream.getvalue()
    assert "128/10000" in out and "128/128" not in out and "steps/s" in out  # one bar: the caller's
    assert len(read_train_log(tmp_path)) == 2


def test_anchor_keeps_the_action_means_near_the_start_and_resumes(tmp_path):
    """anchor_coef: a BC term towards the starting policy. A large one keeps the actor's means far closer
    to the start's than plain PPO at a high lr; its frozen start survives a resume (checkpoint)."""
    import copy

    from tests.ppo_toy import ToyEnv

    def mean_shift(model, start) -> float:
        env = ToyEnv()
        obs, _ = env.reset(seed=5)
        x = {k: torch.as_tensor(v[None], dtype=torch.float32) for k, v in obs.items()}
        with torch.no_grad():
            a = model.act(x, model.initial_state(1), torch.ones(1, dtype=torch.bool), deterministic=True)[0]
            b = start.act(x, start.initial_state(1), torch.ones(1, dtype=torch.bool), deterministic=True)[0]
        return float((a - b).abs().max())

    shifts = {}
    for coef in (0.0, 100.0):
        model = toy_model()
        start = copy.deepcopy(model)
        log = TrainLog(tmp_path / str(coef), tensorboard=False)
        run_ppo(
            toy_args(total_steps=4 * 16 * 8, lr=3e-3, gamma=0.5, anchor_coef=coef),
            model,
            toy_env_fns(4),
            tmp_path / str(coef),
            log=log,
        )
        log.close()
        shifts[coef] = mean_shift(model, start)
    assert shifts[100.0] < 0.25 * shifts[0.0], shifts
    ckpt = load_checkpoint(tmp_path / "100.0" / "last.pt")
    assert all(torch.equal(ckpt["anchor_model"][k], v) for k, v in toy_model().state_dict().items())
    assert "loss/anchor" in read_train_log(tmp_path / "100.0")[-1]
    # resume (longer run): the anchor is read back, not replaced by the resumed weights
    run_ppo(
        toy_args(total_steps=4 * 16 * 10, lr=3e-3, gamma=0.5, anchor_coef=100.0),
        toy_model(seed=9),
        toy_env_fns(4),
        tmp_path / "100.0",
        start_checkpoint=tmp_path / "100.0" / "last.pt",
    )
    ckpt = load_checkpoint(tmp_path / "100.0" / "last.pt")
    assert all(torch.equal(ckpt["anchor_model"][k], v) for k, v in toy_model().state_dict().items())


# --- divergence: every kind of non-finite value is a one-line stop that keeps the last good checkpoint ---
def _diverge(tmp_path, args, model=None, fns=None) -> str:
    with pytest.raises(NonFiniteLossError) as err:
        run_ppo(args, model or toy_model(), fns or toy_env_fns(4), tmp_path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith("PPO "), msg
    return msg


def _finite_checkpoint(path, update):
    ckpt = load_checkpoint(path / "last.pt", kind="policy")
    assert ckpt["train"]["update"] == update
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values())
    for state in ckpt["optimizer"]["state"].values():
        assert all(torch.isfinite(t).all() for t in state.values() if isinstance(t, torch.Tensor))


def test_a_huge_learning_rate_is_a_one_line_stop(tmp_path):
    # lr 1e30: the first step throws the weights to ~1e30, the next forward pass overflows.
    msg = _diverge(tmp_path, toy_args(lr=1e30, save_every=1, epochs=1, minibatches=1, total_steps=4 * 16 * 6))
    assert "lower --ppo lr" in msg and "last good checkpoint) is kept" in msg
    _finite_checkpoint(tmp_path, 1)


def test_an_overflowing_optimizer_step_is_a_one_line_stop(tmp_path):
    msg = _diverge(tmp_path, toy_args(lr=1e38))  # Adam's first step lr / 0.1 overflows float32 in torch
    assert "optimizer step overflows" in msg and "no checkpoint was written yet" in msg


def test_a_non_finite_gradient_stops_before_the_step(tmp_path):
    model = toy_model()
    calls = {"n": 0}

    def poison(grad):
        calls["n"] += 1
        return grad * float("nan") if calls["n"] > 8 else grad  # updates 1-2 fine (2 x 2 steps each)

    model.critic.weight.register_hook(poison)
    msg = _diverge(tmp_path, toy_args(total_steps=4 * 16 * 6), model)
    assert "gradient norm is nan in update 3" in msg
    _finite_checkpoint(tmp_path, 2)


@pytest.mark.parametrize("where", ["weight", "optimizer state"])
def test_non_finite_weights_or_optimizer_state_are_never_checkpointed(tmp_path, monkeypatch, where):
    from commnav.policies.ppo import PPOStage

    real = PPOStage.update

    def poisoned(self, update, ro, guard):
        stats = real(self, update, ro, guard)
        if update == 2:  # the third update's step went bad without a bad loss or gradient
            with torch.no_grad():
                if where == "weight":
                    self.model.critic.bias.fill_(float("inf"))
                else:
                    next(iter(self.optimizer.state.values()))["exp_avg_sq"].fill_(float("nan"))
        return stats

    monkeypatch.setattr(PPOStage, "update", poisoned)
    msg = _diverge(tmp_path, toy_args(total_steps=4 * 16 * 6))
    assert f"{where} " in msg and "is non-finite in update 3" in msg, msg
    _finite_checkpoint(tmp_path, 2)


def test_two_ranks_stop_together_when_one_diverges(tmp_path):
    """Only rank 1's env gives a NaN reward (no cross-rank reward or advantage normalisation, so the NaN
    stays on rank 1): both ranks stop at the same update in one line (a rank-local check left rank 0
    waiting in the next all-reduce until the timeout)."""
    torchrun([str(ROOT / "tests" / "ppo_dist_worker.py"), str(tmp_path), "--diverge"], timeout=300)
    msgs = [(tmp_path / f"rank{r}.txt").read_text() for r in range(2)]
    assert all("\n" not in m and "in update 3" in m for m in msgs), msgs
    assert msgs[0].startswith("PPO a non-finite value on another rank in update 3"), msgs[0]
    assert msgs[1].startswith("PPO loss is nan"), msgs[1]
    assert "(the last good checkpoint) is kept" in msgs[0]
    # DAgger's check was rank-local: rank 1 stopped, rank 0 hung in the next gradient all-reduce.
    msgs = [(tmp_path / f"dagger_rank{r}.txt").read_text() for r in range(2)]
    assert all("\n" not in m and "at iteration 3" in m for m in msgs), msgs
    assert msgs[0].startswith("DAgger a non-finite value on another rank"), msgs[0]
    assert msgs[1].startswith("DAgger loss is nan"), msgs[1]
