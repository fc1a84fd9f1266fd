"""policies/learned.py (a trained checkpoint behind the Policy protocol) and the train / finetune CLI."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from commnav.policies.checkpoint import CheckpointError, load_checkpoint
from commnav.policies.dagger import DAggerArgs
from commnav.policies.learned import LearnedPolicy
from commnav.policies.nets import NetConfig

SMALL = NetConfig(hidden=32, embed=32)
TINY = DAggerArgs(rollout=8, replay=2, epochs=1, save_every=2)


@pytest.fixture(scope="module")
def trained(built_scenes_root, tmp_path_factory):
    from commnav.policies.train import finetune, train

    root = tmp_path_factory.mktemp("learned")
    common = dict(
        dagger=TINY, num_envs=2, workers=1, scenes_root=built_scenes_root, net_cfg=SMALL, log_progress=False
    )
    ddppo = train("ddppo", root / "ddppo", bc_steps=16, **common)
    sda = train("sda", root / "sda", bc_steps=16, **common)
    comm = finetune(ddppo, root / "comm", policy="comm", bc_steps=16, **common)
    return {"ddppo": ddppo, "sda": sda, "comm": comm}


def run_episode(policy, env, seed, steps=60):
    obs, info = env.reset(seed=seed)
    policy.reset(seed, None)
    actions = []
    for _ in range(steps):
        a = policy.act(obs, info)
        assert a.shape == (2,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1)
        actions.append(a)
        obs, _, te, tr, info = env.step(a)
        if te or tr:
            break
    return np.array(actions)


@pytest.mark.parametrize("name", ["ddppo", "sda", "comm"])
def test_learned_policy_reads_its_requirements_and_is_deterministic(trained, built_scenes_root, name):
    from commnav.tasks.env import CommNavEnv

    policy = LearnedPolicy.from_checkpoint(trained[name])
    expect = {
        "ddppo": ("scan", "none", False),
        "sda": ("scan", "none", True),
        "comm": ("scan", "structured", False),
    }[name]
    assert (policy.obs_mode, policy.comm_mode, policy.privileged) == expect
    assert ("target_pose" in policy.requires) == (name == "sda")
    env = CommNavEnv(
        obs_mode=policy.obs_mode,
        comm_mode=policy.comm_mode,
        privileged=policy.privileged,
        scenes_root=built_scenes_root,
        split="all",
    )
    first = run_episode(policy, env, seed=5)
    again = run_episode(policy, env, seed=5)  # reset() clears the recurrent state (and held estimate)
    np.testing.assert_array_equal(first, again)
    env.close()


def test_learned_policy_matches_the_trained_network(trained):
    """The shipped (optimizer-stripped) policy.pt holds the trained weights exactly."""
    ck = load_checkpoint(trained["ddppo"], kind="policy")
    last = load_checkpoint(trained["ddppo"].parent / "dagger" / "last.pt", kind="policy")
    assert "optimizer" not in ck and "rng" not in ck and "optimizer" in last
    for k, v in last["model"].items():
        assert torch.equal(v, ck["model"][k])
    assert ck["config"]["recipe"] == "dagger" and ck["config"]["teacher"] == "explorer"
    policy = LearnedPolicy.from_checkpoint(trained["ddppo"])
    for k, v in policy.model.state_dict().items():
        assert torch.equal(v, last["model"][k])


def test_learned_policy_errors(trained, tmp_path):
    policy = LearnedPolicy.from_checkpoint(trained["ddppo"])
    policy.reset(0, None)
    with pytest.raises(KeyError, match="obs_mode='scan'"):
        policy.act({"gps_compass": np.zeros(3)}, {})
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        LearnedPolicy.from_checkpoint(bad)
    with pytest.raises(CheckpointError, match="holds a 'comm' model"):
        LearnedPolicy.from_checkpoint("policies/checkpoints/comm_st_mlp.pt")


def test_cli_train_and_finetune(built_scenes_root, tmp_path):
    from typer.testing import CliRunner

    from commnav_cli.main import app

    runner = CliRunner()
    out = tmp_path / "run"
    base = [
        "--scenes", str(built_scenes_root), "--num-envs", "2", "--workers", "1", "--bc-rollout", "8",
        "--save-every", "2", "--bc-replay", "1", "--bc-epochs", "1",
    ]  # fmt: skip
    r = runner.invoke(
        app,
        ["train", "--policy", "ddppo", "--out", str(out), "--bc-steps", "16", "--hidden", "16",
         "--keep-snapshots", *base],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert (out / "policy.pt").is_file() and (out / "train_log.jsonl").is_file()
    # --keep-snapshots: the weights at every checkpoint, each a usable policy
    snaps = sorted((out / "dagger" / "snapshots").glob("it*.pt"))
    assert [p.name for p in snaps] == ["it00001.pt"]  # 16 steps = 1 iteration, saved at the end
    assert LearnedPolicy.from_checkpoint(snaps[-1]).name == "ddppo"
    r = runner.invoke(app, ["train", "--policy", "ddppo", "--out", str(out), "--bc-steps", "16", *base])
    assert r.exit_code == 2 and "--resume" in r.output
    r = runner.invoke(
        app,
        ["finetune", "--from", str(out / "policy.pt"), "--policy", "comm", "--comm",
         "policies/checkpoints/comm_l_precise.pt", "--out", str(tmp_path / "ft"), "--bc-steps", "16", *base],
    )  # fmt: skip
    assert r.exit_code == 2 and "language COMM" in r.output
    r = runner.invoke(
        app,
        ["finetune", "--from", str(out / "policy.pt"), "--policy", "ddppo-int", "--out",
         str(tmp_path / "ft"), "--bc-steps", "16", *base],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    assert load_checkpoint(tmp_path / "ft" / "policy.pt", kind="policy")["config"]["policy"] == "ddppo-int"


def test_learned_policy_runs_torch_on_one_thread(trained):
    """Eval workers step their env beside the policy: two torch threads for a batch-1 network ran an
    eval ~30x slower on this machine (found in the first 400-episode eval of ddppo)."""
    torch.set_num_threads(2)
    try:
        LearnedPolicy.from_checkpoint(trained["ddppo"])
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(1)


def test_eval_of_a_language_checkpoint_uses_its_training_voice(built_scenes_root, tmp_path):
    """A comm-l checkpoint records the verbaliser it learned from; eval defaults to it (a given
    --verbaliser still wins)."""
    import json

    from commnav.eval.api import evaluate
    from commnav.tasks.episodes import build_episode_set_file

    episode_set = build_episode_set_file(
        split="test", count=1, scenes_root=built_scenes_root, out=tmp_path / "test_h2.json"
    )
    run = dict(
        episodes=1,
        scenes_root=built_scenes_root,
        episode_set=episode_set,
        set_items=("max_episode_steps=10", "episode_success_steps=10"),
        progress=False,
    )
    ckpt = "policies/checkpoints/comm-l.pt"

    def voice(out):
        return json.loads((out / "results.json").read_text())["config"]["verbaliser"]

    evaluate(ckpt, tmp_path / "default", **run)
    assert voice(tmp_path / "default") == "precise"
    evaluate(ckpt, tmp_path / "given", verbaliser="colloquial", **run)
    assert voice(tmp_path / "given") == "colloquial"


def test_view_episode_of_a_scan_checkpoint_replays_its_eval_episode(built_scenes_root, tmp_path):
    """`commnav view episode --policy PATH.pt`: the recording adds the images to the scan the policy
    reads, and plays the same episode as `commnav eval` (same metrics)."""
    import json

    from commnav.eval.api import evaluate
    from commnav.eval.recordings import record_set_episode
    from commnav.tasks.episodes import build_episode_set_file

    episode_set = build_episode_set_file(
        split="test", count=1, scenes_root=built_scenes_root, out=tmp_path / "test_h2.json"
    )
    ckpt = "policies/checkpoints/ddppo.pt"
    common = dict(scenes_root=built_scenes_root, episode_set=episode_set)
    evaluate(ckpt, tmp_path / "eval", episodes=1, progress=False, **common)
    row = json.loads((tmp_path / "eval" / "episodes.jsonl").read_text().splitlines()[0])
    shown = record_set_episode(ckpt, out=tmp_path / "e.rrd", split="test", progress=False, **common)
    assert (tmp_path / "e.rrd").stat().st_size > 0
    for key in ("S", "S_steps", "F", "CR", "ES", "steps"):
        assert shown[key] == pytest.approx(row[key]), key


# --- batched inference (eval runs one forward pass over a worker's episodes) ---------------------------
@pytest.mark.parametrize("name", ["ddppo", "sda", "comm", "ddppo-int"])
def test_batched_inference_gives_each_episode_its_one_at_a_time_actions(built_scenes_root, name):
    """LearnedPolicy.batch(n): n episodes in lockstep (ending at different steps, so the batch shrinks),
    each slot's action bit for bit what a policy of its own gives that episode (a shipped checkpoint:
    its real widths decide which BLAS kernels run)."""
    from commnav.eval.api import eval_env_spec
    from commnav.policies import load_policy
    from commnav.tasks.env import make_env

    path = f"policies/checkpoints/{name}.pt"
    policy = load_policy(path)
    config = {"comm_mode": policy.comm_mode, "mask": [], "verbaliser": policy.verbaliser}
    n = 3
    tasks = [{"max_episode_steps": 40 + 15 * i, "episode_success_steps": 40} for i in range(n)]
    envs = [make_env(eval_env_spec(config, policy), t, scenes_root=built_scenes_root) for t in tasks]
    singles = [load_policy(path) for _ in range(n)]
    batch = policy.batch(n)
    running = {}
    for i, env in enumerate(envs):
        running[i] = env.reset(seed=10 + i)
        singles[i].reset(10 + i, None)
        batch.slot(i).reset(10 + i, None)
    lengths = dict.fromkeys(running, 0)
    while running:
        actions = batch.act(running)
        assert sorted(actions) == sorted(running)
        for i in list(running):
            alone = singles[i].act(*running[i])
            np.testing.assert_array_equal(actions[i], alone)
            assert actions[i].dtype == np.float32 and actions[i].shape == (2,)
            obs, _, te, tr, info = envs[i].step(alone)
            lengths[i] += 1
            running[i] = (obs, info)
            if te or tr:
                del running[i]
    assert len(set(lengths.values())) > 1  # the batch shrank as episodes ended
    for env in envs:
        env.close()


def test_batch_slot_reset_starts_a_fresh_recurrent_state():
    from commnav.policies import load_policy

    batch = load_policy("policies/checkpoints/ddppo.pt").batch(2)
    batch.state[:] = 1.0
    batch.slot(1).reset(0, None)
    assert torch.all(batch.state[0] == 1.0) and torch.all(batch.state[1] == 0.0)
    with pytest.raises(ValueError, match="slots must be >= 1"):
        load_policy("policies/checkpoints/ddppo.pt").batch(0)


def test_row_exact_linear_matches_one_row_where_a_plain_batch_does_not():
    """The reason for row_exact_model: a batched nn.Linear rounds rows differently from one-row calls
    on this BLAS; the row-exact copy does not, for every layer width the policies use."""
    from commnav.policies.learned import _RowLinear

    torch.manual_seed(0)
    for n_in, n_out in [(96, 128), (128, 128), (135, 128), (128, 384), (128, 2), (128, 1), (80, 128)]:
        lin = torch.nn.Linear(n_in, n_out)
        x = torch.randn(6, 2, n_in)
        with torch.no_grad():
            alone = torch.cat([lin(x[i : i + 1]) for i in range(6)])
            assert torch.equal(_RowLinear(lin)(x), alone)
            assert torch.equal(_RowLinear(lin)(x[:, 0]), torch.cat([lin(x[i : i + 1, 0]) for i in range(6)]))


@pytest.mark.parametrize("hidden, core", [(16, "gru"), (40, "gru"), (100, "gru"), (128, "gru"), (40, "lstm")])
def test_row_exact_model_matches_one_row_forwards_at_any_width(hidden, core):
    """Batch vs one-at-a-time forward steps of an untrained sda net (every branch) over 20 recurrent
    steps: actions and states equal bit for bit. Widths that are not multiples of 32 split torch's
    vectorised sigmoid/tanh loops differently over a batch (the reason for learned._per_row)."""
    from commnav.policies.learned import row_exact_model
    from commnav.policies.nets import build_actor_critic
    from commnav.policies.train import spaces_from_shapes

    shapes = load_checkpoint("policies/checkpoints/sda.pt", kind="policy")["config"]["obs_shapes"]
    torch.manual_seed(hidden)
    model = build_actor_critic(
        "sda", spaces_from_shapes(shapes), NetConfig(hidden=hidden, embed=hidden)
    ).eval()
    rows = row_exact_model(model).eval()
    n, rng = 5, np.random.default_rng(0)
    batch_state, states = model.initial_state(n), [model.initial_state(1) for _ in range(n)]
    with torch.no_grad():
        for _ in range(20):
            obs = {}
            for k in model.keys:
                shape = shapes[k]["shape"] if isinstance(shapes[k], dict) else shapes[k]
                obs[k] = torch.as_tensor(rng.uniform(-2, 3, size=(n, *shape)).astype(np.float32))
            mean, _, batch_state, _ = rows.forward_step(obs, batch_state, torch.zeros(n))
            for i in range(n):
                one = {k: v[i : i + 1] for k, v in obs.items()}
                alone, _, states[i], _ = model.forward_step(one, states[i], torch.zeros(1))
                assert torch.equal(alone[0], mean[i]) and torch.equal(states[i][0], batch_state[i])
