"""PPO's privileged critic (`--ppo critic=privileged`, docs/TRAINING_SETTINGS.md): the value reads the true
state, the actor never does, the deployed policy needs none of it, warm starts and resumes as today."""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest
import torch

from commnav.policies.checkpoint import CheckpointError, load_checkpoint
from commnav.policies.nets import PRIVILEGED_CRITIC_PREFIX, NetConfig, build_actor_critic
from commnav.policies.ppo import PPOArgs, run_ppo
from commnav.policies.train_log import TrainLog, read_train_log
from tests.ppo_toy import ToyEnv, toy_env_fns, toy_model

HUMANS, HISTORY = 2, 4


class PrivilegedToyEnv(ToyEnv):
    """The toy env with the privileged observations (target_pose, humans_history) as CommNav gives them."""

    def __init__(self, **kw):
        super().__init__(**kw)
        f32 = np.float32
        spaces = dict(self.observation_space.spaces)
        spaces["target_pose"] = gym.spaces.Box(-np.inf, np.inf, (3,), f32)
        spaces["humans_history"] = gym.spaces.Box(-np.inf, np.inf, (HUMANS, HISTORY, 3), f32)
        self.observation_space = gym.spaces.Dict(spaces)

    def _obs(self, action):
        obs = super()._obs(action)
        obs["target_pose"] = np.array([*(4 * self._goal - 2), 0.3], np.float32)  # the state the reward reads
        obs["humans_history"] = self.np_random.normal(size=(HUMANS, HISTORY, 3)).astype(np.float32)
        return obs


def privileged_fns(n: int) -> list:
    return [functools.partial(PrivilegedToyEnv) for _ in range(n)]


def toy_args(**kw) -> PPOArgs:
    base = dict(num_envs=4, rollout=16, vector_mode="sync", save_every=2, total_steps=4 * 16 * 4)
    return PPOArgs(**{**base, "critic": "privileged", **kw})


def _obs(seed: int, n: int = 3) -> dict[str, torch.Tensor]:
    envs = [PrivilegedToyEnv() for _ in range(n)]
    obs = [e.reset(seed=seed + i)[0] for i, e in enumerate(envs)]
    return {k: torch.as_tensor(np.stack([o[k] for o in obs]), dtype=torch.float32) for k in obs[0]}


def test_the_actor_never_reads_the_privileged_state_and_the_value_does():
    model = toy_model()
    model.use_privileged_critic(seed=0)
    assert "target_pose" in model.keys and "humans_history" in model.keys
    obs = _obs(1)
    other = {**obs, "target_pose": obs["target_pose"] + 1.5, "humans_history": obs["humans_history"] * -2}
    state, start = model.initial_state(3), torch.ones(3, dtype=torch.bool)
    with torch.no_grad():
        mean_a, value_a, state_a, _ = model.forward_step(obs, state, start)
        mean_b, value_b, state_b, _ = model.forward_step(other, state, start)
        # the recurrent minibatch path too: (T, N) sequences
        seq = {k: v.unsqueeze(0) for k, v in obs.items()}
        seq_other = {k: v.unsqueeze(0) for k, v in other.items()}
        act = torch.zeros(1, 3, 2)
        logp_a, _, v_seq_a = model.evaluate_actions(seq, state, start.unsqueeze(0), act)
        logp_b, _, v_seq_b = model.evaluate_actions(seq_other, state, start.unsqueeze(0), act)
    assert torch.equal(mean_a, mean_b) and torch.equal(state_a, state_b) and torch.equal(logp_a, logp_b)
    assert (value_a - value_b).abs().min() > 0 and (v_seq_a - v_seq_b).abs().min() > 0
    # Each privileged input moves the value on its own.
    for key, change in (("target_pose", 1.5), ("humans_history", 3.0)):
        with torch.no_grad():
            v = model.forward_step({**obs, key: obs[key] + change}, state, start)[1]
        assert (v - value_a).abs().max() > 0, key


def test_the_value_loss_never_moves_the_actor():
    """The head reads the core detached: value gradients reach the head's weights only."""
    model = toy_model()
    model.use_privileged_critic(seed=0)
    obs = _obs(2)
    value = model.forward_step(obs, model.initial_state(3), torch.ones(3, dtype=torch.bool))[1]
    (value**2).sum().backward()
    for name, p in model.named_parameters():
        has_grad = p.grad is not None and bool(p.grad.abs().sum() > 0)
        assert has_grad == name.startswith(PRIVILEGED_CRITIC_PREFIX), name
    assert not any(p.requires_grad for p in model.critic.parameters())  # the shared head is idle


def test_the_head_is_seeded_on_its_own_and_a_shared_model_is_untouched():
    a, b = toy_model(), toy_model()
    torch.manual_seed(5)
    a.use_privileged_critic(seed=3)
    after_a = torch.rand(1)
    torch.manual_seed(5)
    b.use_privileged_critic(seed=3)
    assert torch.equal(after_a, torch.rand(1))  # the caller's RNG is left as it was
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    plain = toy_model()
    assert not any(k.startswith(PRIVILEGED_CRITIC_PREFIX) for k in plain.state_dict())
    assert plain.keys == ("scan_depth", "scan_detector", "gps_compass", "prev_action", "target_identified")


def test_critic_warmup_fits_only_the_new_head(tmp_path):
    model = toy_model()
    start = {k: v.clone() for k, v in model.state_dict().items()}
    run_ppo(toy_args(total_steps=4 * 16, critic_warmup=1), model, privileged_fns(4), tmp_path)
    after = model.state_dict()
    heads = [k for k in after if k.startswith(PRIVILEGED_CRITIC_PREFIX)]
    assert heads and set(after) - set(start) == set(heads)
    assert all(torch.equal(start[k], after[k]) for k in start)  # actor, core, shared critic: as loaded
    fresh = toy_model()
    fresh.use_privileged_critic(seed=0)
    assert any(not torch.equal(after[k], fresh.state_dict()[k]) for k in heads)  # the head was fitted
    ckpt = load_checkpoint(tmp_path / "last.pt")
    assert ckpt["config"]["ppo"]["critic"] == "privileged" and set(heads) <= set(ckpt["model"])


class Stop(Exception):
    pass


def test_a_privileged_run_resumes_bit_for_bit(tmp_path):
    full_dir, cut_dir = tmp_path / "full", tmp_path / "cut"
    args = toy_args(total_steps=4 * 16 * 5, critic_warmup=1, lr=3e-3)
    log = TrainLog(full_dir, tensorboard=False)
    full = toy_model()
    run_ppo(args, full, privileged_fns(4), full_dir, log=log)
    log.close()

    def stop(update, model):
        if update == 3:
            raise Stop

    log = TrainLog(cut_dir, tensorboard=False)
    with pytest.raises(Stop):
        run_ppo(args, toy_model(), privileged_fns(4), cut_dir, log=log, after_update=stop)
    log.close()
    log = TrainLog(cut_dir, tensorboard=False, resume=True)
    resumed = toy_model(seed=9)
    run_ppo(args, resumed, privileged_fns(4), cut_dir, log=log, start_checkpoint=cut_dir / "last.pt")
    log.close()
    a, b = full.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    rows = [{k: v for k, v in r.items() if not k.startswith("time")} for r in read_train_log(full_dir)]
    again = [{k: v for k, v in r.items() if not k.startswith("time")} for r in read_train_log(cut_dir)]
    drop = ("steps_per_s",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in again] == [
        {k: v for k, v in r.items() if k not in drop} for r in rows
    ]


def test_a_resume_that_changes_the_critic_is_refused(tmp_path):
    run_ppo(toy_args(critic="shared", total_steps=4 * 16 * 2), toy_model(), privileged_fns(4), tmp_path)
    with pytest.raises(CheckpointError, match=r"other settings \(--ppo critic 'shared' -> 'privileged'\)"):
        run_ppo(
            toy_args(total_steps=4 * 16 * 3),
            toy_model(),
            privileged_fns(4),
            tmp_path,
            start_checkpoint=tmp_path / "last.pt",
        )


def test_bad_critic_settings_are_one_clear_error(tmp_path):
    with pytest.raises(ValueError, match=r"--ppo critic='value': choose shared or privileged"):
        PPOArgs(critic="value")
    # Envs without the privileged observations: named, with the fix.
    with pytest.raises(ValueError, match=r"critic=privileged reads humans_history, target_pose.*=True"):
        run_ppo(toy_args(total_steps=4 * 16), toy_model(), toy_env_fns(4), tmp_path)


# --- through commnav train / finetune on the real env ----------------------------------------------------
def test_a_privileged_finetune_deploys_a_plain_policy(tmp_path, built_scenes_root):
    """A DAgger student fine-tuned with the privileged critic: the training envs carried the grant, the
    exported policy does not need it (no head, a plain env spec) and acts on a plain env exactly as the
    trained actor acts on the privileged one; the warm start loaded everything but the fresh head."""
    from commnav.policies.dagger import DAggerArgs, TrainEnvSpec
    from commnav.policies.learned import LearnedPolicy
    from commnav.policies.train import finetune, train

    scenes = str(built_scenes_root)
    src = train(
        "ddppo", tmp_path / "src", bc_steps=32, num_envs=2, workers=1, net_cfg=NetConfig(hidden=32, embed=32),
        dagger=DAggerArgs(rollout=8, save_every=1), scenes_root=scenes, log_progress=False,
    )  # fmt: skip
    ppo = PPOArgs(
        total_steps=16, num_envs=2, workers=1, rollout=8, minibatches=1, vector_mode="sync", save_every=1,
        critic="privileged", critic_warmup=1,
    )  # fmt: skip
    out = finetune(
        src, tmp_path / "ft", policy="ddppo", bc_steps=0, ppo_steps=16, num_envs=2, workers=1,
        ppo_args=ppo, scenes_root=scenes, log_progress=False,
    )  # fmt: skip
    assert 'critic = "privileged"' in (tmp_path / "ft" / "settings.toml").read_text()
    deployed, source = load_checkpoint(out), load_checkpoint(src)
    assert deployed["config"]["env"]["privileged"] is False
    assert deployed["config"]["ppo"]["critic"] == "privileged"
    assert deployed["model"].keys() == source["model"].keys()  # no privileged head
    # The one update was critic warm-up: the deployed network is the student, bit for bit.
    assert all(torch.equal(deployed["model"][k], source["model"][k]) for k in source["model"])
    last = load_checkpoint(tmp_path / "ft" / "ppo" / "last.pt")
    assert any(k.startswith(PRIVILEGED_CRITIC_PREFIX) for k in last["model"])

    policy = LearnedPolicy.from_checkpoint(out)
    assert not policy.env_spec.privileged and policy.keys == source_keys(source)
    # The trained model (privileged head included) on a privileged env vs the deployed one on a plain env.
    trained = build_actor_critic("ddppo", _spaces(last), NetConfig.from_dict(last["config"]["net"]))
    trained.use_privileged_critic(seed=0)
    trained.load_state_dict(last["model"])
    assert LearnedPolicy.from_checkpoint(tmp_path / "ft" / "ppo" / "last.pt").keys == policy.keys
    spec = dict(obs_mode="scan", comm_mode="none", scenes_root=scenes, split="train")
    plain_env, priv_env = TrainEnvSpec(privileged=False, **spec)(), TrainEnvSpec(privileged=True, **spec)()
    try:
        obs_plain, _ = plain_env.reset(seed=3)
        obs_priv, _ = priv_env.reset(seed=3)
        assert "target_pose" not in obs_plain and "target_pose" in obs_priv
        policy.reset(seed=3)
        state = trained.initial_state(1)
        for _ in range(12):
            action = policy.act(obs_plain)
            x = {k: torch.as_tensor(np.asarray(obs_priv[k], np.float32)[None]) for k in trained.keys}
            with torch.no_grad():
                mean, _, state, _ = trained.forward_step(x, state, torch.zeros(1))
            assert np.array_equal(action, mean[0].numpy().clip(-1, 1).astype(np.float32))
            obs_plain, *_ = plain_env.step(action)
            obs_priv, *_ = priv_env.step(action)
    finally:
        plain_env.close()
        priv_env.close()


def source_keys(ck) -> tuple:
    from commnav.policies.nets import obs_keys

    return obs_keys(ck["config"]["policy"], NetConfig.from_dict(ck["config"]["net"]))


def _spaces(ck) -> dict:
    from commnav.policies.train import spaces_from_shapes

    return spaces_from_shapes(ck["config"]["obs_shapes"])


def test_a_train_resume_that_changes_the_critic_is_refused_by_name():
    from commnav.policies.settings import TrainSettings, resume_differences

    saved = TrainSettings(bc_steps=0, ppo_steps=64)
    ppo = PPOArgs(total_steps=64, num_envs=4, critic="privileged")
    new = TrainSettings(bc_steps=0, ppo_steps=64, ppo=ppo)
    assert resume_differences(saved, new) == ["--ppo critic 'shared' -> 'privileged'"]
