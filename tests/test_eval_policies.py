"""Evaluating any policy: `policies.load_policy` (scripted names, a learned name + checkpoint, a .pt path),
per-instance requirements (the env is built from the instance), the one reset protocol, checkpoint
provenance in results.json, and one-line errors for bad specs and bad checkpoints (CLI: exit 2).

The learned policy class is the trainer's (policies.learned); these tests use a test-only checkpoint kind,
"test-policy", whose loader (`FakeLearned.from_checkpoint`, module level so workers import it) is
registered in `policies.POLICY_LOADERS` for the test.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from commnav import policies
from commnav.eval.api import evaluate, harness_env, make_eval_policy
from commnav.eval.runner import run_evaluation
from commnav.eval.spec import EvalSpec
from commnav.policies import POLICY_LOADERS, PolicySpecError, file_sha256, load_policy
from commnav.policies.base import Policy
from commnav.policies.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from commnav.tasks.config import TaskConfig
from commnav.tasks.env_spec import EnvSpec
from commnav.tasks.episodes import build_episode_set_file, load_episode_set
from commnav_cli.main import app

FAKE_LOADER = "tests.test_eval_policies:FakeLearned.from_checkpoint"
SHORT = ["--set", "max_episode_steps=20", "--set", "episode_success_steps=20"]


class FakeLearned(Policy):
    """A 'learned' policy whose requirements come from its checkpoint (as LearnedPolicy's do), and which
    checks that the env it is given matches them."""

    def __init__(self, config: dict, weights: torch.Tensor):
        self.obs_mode = config["obs_mode"]
        self.comm_mode = config["comm_mode"]
        self.requires = frozenset(config["requires"])
        self.privileged = config["privileged"]
        self.weights = weights.numpy()
        self.resets: list[int] = []

    @classmethod
    def from_checkpoint(cls, path):
        ckpt = load_checkpoint(path, kind="test-policy")
        return cls(ckpt["config"], ckpt["model"]["w"])

    def reset(self, seed, map_view):
        super().reset(seed, map_view)
        self.resets.append(seed)

    def act(self, obs, info):
        assert ("depth" in obs) == ("depth" in self.obs_mode)  # the env was built from this instance
        assert ("target_pose" in obs) == self.privileged
        assert ("comm" in obs) == (self.comm_mode != "none")
        return self.weights.astype(np.float32)


def write_fake(path, policy="fake", **config):
    cfg = {
        "policy": policy,
        "obs_mode": "depth+state",
        "comm_mode": "none",
        "requires": [],
        "privileged": True,
        "recipe": "dagger+ppo",
        "net": {"core": "gru", "hidden": 8},
        **config,
    }
    save_checkpoint(path, {"kind": "test-policy", "config": cfg, "model": {"w": torch.tensor([0.6, 0.3])}})
    return path


@pytest.fixture(autouse=True)
def fake_loader(monkeypatch):
    monkeypatch.setitem(POLICY_LOADERS, "test-policy", FAKE_LOADER)


@pytest.fixture(scope="module")
def episode_set(built_scenes_root, tmp_path_factory):
    path = tmp_path_factory.mktemp("episodes") / "test_h2.json"
    build_episode_set_file(split="test", count=2, scenes_root=built_scenes_root, out=path)
    return path


def short_eval(policy, out, built_scenes_root, episode_set, **kw):
    return evaluate(
        policy,
        out,
        episodes=2,
        scenes_root=built_scenes_root,
        episode_set=episode_set,
        set_items=("max_episode_steps=20", "episode_success_steps=20"),
        progress=False,
        **kw,
    )


# --- load_policy ---------------------------------------------------------------------------------------
def test_scripted_policies_load_by_name_with_their_requirements():
    cfg = TaskConfig(path_length=50)
    explorer = load_policy("explorer-comm", cfg=cfg)
    assert explorer.cfg is cfg and explorer.comm_mode == "structured" and not explorer.privileged
    oracle = load_policy("oracle")
    assert oracle.privileged and {"map", "target_pose"} == set(oracle.requires)
    assert load_policy("still").requires == frozenset()


def test_a_checkpoint_loads_by_path_or_by_name_and_records_its_provenance(tmp_path):
    path = write_fake(tmp_path / "fake.pt")
    by_path = load_policy(str(path))
    by_name = load_policy("fake", checkpoint=path)
    for p in (by_path, by_name):
        assert isinstance(p, FakeLearned) and p.obs_mode == "depth+state" and p.privileged
        assert p.provenance["sha256"] == file_sha256(path) and p.provenance["recipe"] == "dagger+ppo"
        assert p.provenance["policy"] == "fake"
        assert p.provenance["config"]["net"] == {"core": "gru", "hidden": 8}


def test_bad_specs_and_checkpoints_are_one_line_errors_naming_the_fix(tmp_path):
    good = write_fake(tmp_path / "fake.pt")
    cases = {
        ("teleport", None): "unknown policy 'teleport': choose one of oracle",
        ("explorer", good): "scripted policy and takes no checkpoint: drop --checkpoint",
        (str(good), good): "give the file once",
        ("comm", good): "holds policy 'fake', not 'comm': pass --policy fake",
    }
    for (spec, ckpt), fragment in cases.items():
        with pytest.raises(PolicySpecError, match=fragment):
            load_policy(spec, checkpoint=ckpt)
    missing = tmp_path / "nope.pt"
    with pytest.raises(CheckpointError, match=r"nope.pt does not exist: train one with `commnav train`"):
        load_policy(str(missing))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(good.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="corrupt or truncated.*commnav train"):
        load_policy("fake", checkpoint=corrupt)
    comm = save_checkpoint(tmp_path / "comm.pt", {"kind": "comm", "config": {}, "model": {}})
    with pytest.raises(PolicySpecError, match="holds a 'comm' model, not a policy"):
        load_policy(str(comm))


def test_learned_kind_dispatches_lazily_to_policies_learned(tmp_path, monkeypatch):
    """kind "policy" (what `commnav train` writes) goes to policies.learned.LearnedPolicy.from_checkpoint,
    imported only when such a checkpoint is loaded; where that module is absent, a one-line error."""
    import importlib.util

    path = save_checkpoint(tmp_path / "p.pt", {"kind": "policy", "config": {"policy": "ddppo"}, "model": {}})
    if importlib.util.find_spec("commnav.policies.learned") is None:
        with pytest.raises(PolicySpecError, match="policies.learned is missing"):
            load_policy(str(path))
    calls = []
    monkeypatch.setitem(POLICY_LOADERS, "policy", "tests.test_eval_policies:record_load")
    monkeypatch.setattr(
        "tests.test_eval_policies.record_load", lambda p: calls.append(p) or policies.StillPolicy()
    )
    policy = load_policy("ddppo", checkpoint=path)
    assert calls == [path] and policy.provenance["policy"] == "ddppo"


def record_load(path):  # replaced by the test above
    raise AssertionError


def test_reset_protocol_is_checked():
    from commnav.policies.base import MapView

    policy = load_policy("explorer")
    view = MapView(None, None, np.zeros(3))
    with pytest.raises(TypeError, match="map_view"):
        policy.reset(view)  # the old reset(map_view)
    with pytest.raises(TypeError, match=r"reset\(seed, map_view\) got seed=MapView"):
        policy.reset(view, view)
    with pytest.raises(ValueError, match="requires 'map'"):
        policy.reset(0, None)
    rnd = load_policy("random")
    rnd.reset(7, None)
    a = rnd.act({}, {})
    rnd.reset(7, None)
    np.testing.assert_array_equal(a, rnd.act({}, {}))  # each episode's draws follow from its seed
    rnd.reset(None, None)  # a seedless auto-reset: the stream carries on
    assert not np.array_equal(a, rnd.act({}, {}))


# --- evaluation ----------------------------------------------------------------------------------------
def test_eval_of_a_checkpoint_builds_the_env_from_the_instance_and_records_the_file(
    built_scenes_root, episode_set, tmp_path
):
    path = write_fake(tmp_path / "fake.pt")
    a = short_eval(str(path), tmp_path / "a", built_scenes_root, episode_set, workers=1)
    b = short_eval("fake", tmp_path / "b", built_scenes_root, episode_set, workers=1, checkpoint=path)
    for res in (a, b):
        config = res["config"]
        assert config["policy"] == "fake" and config["comm_mode"] == "none"  # the checkpoint's comm mode
        ck = config["checkpoint"]
        assert ck["path"] == str(path) and ck["sha256"] == file_sha256(path) and ck["recipe"] == "dagger+ppo"
        assert [r["env_steps"] for r in res["episodes"]] == [20, 20]
    assert a["config"]["config_hash"] == b["config"]["config_hash"]  # two spellings, one run
    assert a["aggregates"] == b["aggregates"]
    on_disk = json.loads((tmp_path / "a" / "results.json").read_text())
    assert on_disk["config"]["checkpoint"]["sha256"] == file_sha256(path)
    write_fake(path, recipe="ppo")  # a retrained file is another run: it does not resume into a's rows
    with pytest.raises(ValueError, match="different"):
        short_eval(str(path), tmp_path / "a", built_scenes_root, episode_set, workers=1)


def test_workers_load_the_checkpoint_and_match_one_process(built_scenes_root, episode_set, tmp_path):
    """Spawned workers load the checkpoint with the loader this process registered at run time."""
    import functools

    path = write_fake(tmp_path / "fake.pt", comm_mode="structured", privileged=False, obs_mode="state")
    eps = load_episode_set(episode_set)["episodes"][:2]
    rows = {}
    for workers in (1, 2):
        spec = EvalSpec(
            policy="fake",
            checkpoint=str(path),
            episodes=eps,
            task={"max_episode_steps": 15, "episode_success_steps": 15},
            workers=workers,
        )
        res = run_evaluation(
            spec,
            tmp_path / f"w{workers}",
            env_factory=functools.partial(harness_env, scenes_root=str(built_scenes_root)),
            policy_factory=functools.partial(make_eval_policy, checkpoint=str(path)),
            progress=False,
        )
        assert res["config"]["checkpoint"]["sha256"] == file_sha256(path)
        rows[workers] = [{k: v for k, v in r.items() if k != "wall_s"} for r in res["episodes"]]
    assert rows[1] == rows[2]


# --- the CLI -------------------------------------------------------------------------------------------
runner = CliRunner()


def test_cli_eval_takes_a_checkpoint_path_or_a_name_and_checkpoint(built_scenes_root, episode_set, tmp_path):
    path = write_fake(tmp_path / "fake.pt")
    common = ["--scenes", str(built_scenes_root), "--episode-set", str(episode_set), "--episodes", "1"]
    common += ["--workers", "1", *SHORT]
    for i, spec in enumerate((["--policy", str(path)], ["--policy", "fake", "--checkpoint", str(path)])):
        out = tmp_path / f"r{i}"
        result = runner.invoke(app, ["eval", *spec, *common, "--out", str(out)])
        assert result.exit_code == 0, (result.output, result.exception)
        results = json.loads((out / "results.json").read_text())
        assert results["config"]["checkpoint"]["sha256"] == file_sha256(path)


def test_cli_bad_policy_or_checkpoint_is_one_line_exit_2(built_scenes_root, episode_set, tmp_path):
    good = write_fake(tmp_path / "fake.pt")
    corrupt = tmp_path / "bad.pt"
    corrupt.write_bytes(b"not a checkpoint")
    ev = ["eval", "--scenes", str(built_scenes_root), "--episode-set", str(episode_set), "--episodes", "1"]
    ev += ["--out", str(tmp_path / "r")]
    cases = [
        (["--policy", str(tmp_path / "missing.pt")], "does not exist: train one with `commnav train`"),
        (["--policy", str(corrupt)], "corrupt or truncated"),
        (["--policy", "explorer", "--checkpoint", str(good)], "drop --checkpoint"),
        (["--policy", "comm", "--checkpoint", str(good)], "pass --policy fake"),
        (["--policy", "teleport"], "unknown policy 'teleport'"),
    ]
    for args, fragment in cases:
        result = runner.invoke(app, [*ev, *args])
        lines = result.stderr.strip().splitlines()
        assert result.exit_code == 2, (args, result.output, result.exception)
        assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], lines


def test_cli_evaluates_a_trained_checkpoint(built_scenes_root, episode_set, tmp_path):
    """The real thing: a tiny `commnav train` checkpoint (policies.learned.LearnedPolicy) evaluated as
    `--policy PATH.pt` in this process and as `--policy ddppo --checkpoint PATH` on 2 workers: the same
    rows, and results.json names the file and its recipe."""
    from commnav.policies.dagger import DAggerArgs
    from commnav.policies.nets import NetConfig
    from commnav.policies.train import train

    tiny = DAggerArgs(rollout=8, replay=1, epochs=1, save_every=2)
    path = train(
        "ddppo",
        tmp_path / "ddppo",
        bc_steps=16,
        dagger=tiny,
        num_envs=2,
        workers=1,
        scenes_root=built_scenes_root,
        net_cfg=NetConfig(hidden=16, embed=16),
        log_progress=False,
    )
    common = ["--scenes", str(built_scenes_root), "--episode-set", str(episode_set), "--episodes", "2"]
    common += SHORT
    runs = {}
    for name, args in {
        "path": ["--policy", str(path), "--workers", "1"],
        "name": ["--policy", "ddppo", "--checkpoint", str(path), "--workers", "2"],
    }.items():
        out = tmp_path / name
        result = runner.invoke(app, ["eval", *args, *common, "--out", str(out)])
        assert result.exit_code == 0, (result.output, result.exception)
        runs[name] = json.loads((out / "results.json").read_text())
    for res in runs.values():
        ck = res["config"]["checkpoint"]
        assert res["config"]["policy"] == "ddppo" and ck["sha256"] == file_sha256(path)
        assert ck["recipe"] == load_checkpoint(path)["config"]["recipe"] and ck["kind"] == "policy"
    assert runs["path"]["episodes"] == runs["name"]["episodes"]


class InfoSpy(Policy):
    """Drives at random (seeded) and records the obs and info keys it is handed."""

    env_spec = EnvSpec.parse("state", "structured")

    def __init__(self):
        self.seen_obs: set[str] = set()
        self.seen_info: set[str] = set()
        self.messages = 0

    def reset(self, seed, map_view):
        super().reset(seed, map_view)
        self.rng = np.random.default_rng(seed)

    def act(self, obs, info):
        self.seen_obs |= set(obs)
        self.seen_info |= set(info)
        self.messages += bool(info.get("message_received"))
        return self.rng.uniform(-1, 1, 2).astype(np.float32)


def test_a_policy_that_does_not_ask_sees_no_privileged_data(built_scenes_root):
    """Regression: the harness's env put the target's true position (info["comm_instance"]) in the info
    handed to every policy's act(). A policy without grants gets neither it nor the privileged
    observations, messages included; the oracle, which asks for target_pose, gets its observations."""
    from commnav.eval.worker import Job, run_episode
    from commnav.tasks.env_spec import COMM_INSTANCE, PRIVILEGED_OBS_KEYS

    task = {**TaskConfig(num_humans=4, query_range=4.0, reencounter_range=5.0).to_dict()}
    config = {"task": task, "comm_mode": "structured", "mask": []}
    spy = InfoSpy()
    env = harness_env(config, spy, scenes_root=str(built_scenes_root))
    for seed in range(4):
        env.reset(seed=seed)
        episode = env.unwrapped.world.episode.to_dict()
        run_episode(env, spy, Job(seed=0, episode=episode, reset_seed=seed), max_steps=10_000)
        if spy.messages:
            break
    env.close()
    assert spy.messages > 0 and "comm" in spy.seen_obs  # it got messages, as its own observation
    assert COMM_INSTANCE not in spy.seen_info and not set(PRIVILEGED_OBS_KEYS) & spy.seen_obs
    oracle = make_eval_policy("oracle", config)
    assert oracle.env_spec.privileged == {"target_pose", "map"}
    env = harness_env(config, oracle, scenes_root=str(built_scenes_root))
    obs, info = env.reset(seed=0)
    assert set(PRIVILEGED_OBS_KEYS) <= set(obs) and COMM_INSTANCE not in info
    env.close()


def test_policy_attributes_are_its_env_spec():
    """A subclass declaring obs_mode / comm_mode / requires as class attributes (the older way) gets them
    folded into its env_spec; setting them on an instance sets the instance's spec."""

    class Declared(Policy):
        obs_mode = "depth"
        comm_mode = "none"
        requires = frozenset({"map"})

    p = Declared()
    assert p.env_spec == EnvSpec.parse("depth", "none", privileged=("map",))
    assert (p.obs_mode, p.comm_mode, p.requires, p.privileged) == ("depth", "none", {"map"}, False)
    p.privileged = True
    assert p.env_spec.privileged == {"map", "target_pose"} and Declared.env_spec.privileged == {"map"}
    with pytest.raises(ValueError, match="unknown obs_mode"):
        p.obs_mode = "sonar"
