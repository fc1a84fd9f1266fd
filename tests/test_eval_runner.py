"""run_evaluation against a deterministic fake env + fake policy (the env contract of docs/DESIGN.md).

The fakes live here at module level so spawned workers can import them (workers=2 test).
"""

import functools
import json
import math
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from commnav.eval.aggregate import aggregate
from commnav.eval.runner import EvalRunError, run_evaluation
from commnav.eval.spec import EvalConfigError, EvalSpec, episode_seed

MAX_STEPS = 12  # short episodes: the fake env truncates here, and the spec says so via task overrides


class FakeEnv(gym.Env):
    """Episode length and metrics follow from (reset seed, episode, the policy's actions): known, repeatable.

    `reset_log`: a file that gets one line per reset ("seed episode_id"), to count reruns across processes.
    `fail_on`: episode_id whose step raises (a crash mid-run); `die_on`: ... whose step kills the process.
    `endless`: never ends an episode.
    """

    def __init__(
        self, config, reset_log=None, fail_on=None, endless=False, no_metrics=False, pid_log=None, die_on=None
    ):
        self.config = config
        self.die_on = die_on
        self.pid_log = pid_log
        self.max_steps = config["task"]["max_episode_steps"]
        self.reset_log, self.fail_on, self.endless, self.no_metrics = reset_log, fail_on, endless, no_metrics
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode = options["episode"]
        self.seed_ = seed
        self.t = 0
        self.found = []
        self.length = int(self.np_random.integers(4, self.max_steps + 1))
        if self.reset_log:
            with open(self.reset_log, "a") as f:
                f.write(f"{seed} {self.episode['episode_id']}\n")
        if self.pid_log:  # which process runs this episode
            with open(self.pid_log, "a") as f:
                f.write(f"{os.getpid()}\n")
        return self._obs(), {"elapsed_steps": 0}

    def _obs(self):
        return np.array([self.t, len(self.found), self.episode.get("difficulty", 0.0)], dtype=np.float64)

    def step(self, action):
        if self.episode["episode_id"] == self.fail_on:
            raise RuntimeError("simulated crash")
        if self.episode["episode_id"] == self.die_on:
            os._exit(3)  # a hard crash (segfault, OOM kill): no traceback, no message
        self.t += 1
        if float(action[0]) > 0.2:
            self.found.append(self.t)
        ended = self.t >= (self.max_steps if self.endless else self.length)
        truncated = ended and not self.endless
        info = {"elapsed_steps": self.t}
        if truncated and not self.no_metrics:
            info["episode_metrics"] = self._metrics()
        return self._obs(), float(action[0]), False, truncated, info

    def _metrics(self):
        m = 2
        s = int(bool(self.found))
        s_steps = self.found[0] if self.found else self.max_steps
        messages = 0 if self.config["comm_mode"] == "none" else int(self.np_random.integers(0, 3))
        cr = int(self.np_random.random() < 0.3)
        return {
            "S": s,
            "S_steps": s_steps,
            "SPS": s * m / max(m, s_steps),
            "F": len(self.found) / (self.max_steps - m),
            "CR": cr,
            "CR_T": int(cr and self.np_random.random() < 0.5),
            "ES": int(len(self.found) >= 3),
            "oracle_min_steps": m,
            "messages": messages,
            "any_message": messages > 0,
            "identified": np.bool_(s),
            "comm_error_mean": float(self.np_random.random()) if messages else math.nan,
            "steps": self.t,
            "found_steps": len(self.found),
        }


class FakePolicy:
    """Seeded by reset(seed, map_view) (the one protocol): its actions (and so the metrics) depend on the
    seed. `requires` "map" asks the harness for a map view (the fake's is the env it came from)."""

    def __init__(self, bias, requires=frozenset()):
        self.bias = bias
        self.requires = requires

    def reset(self, seed, map_view):
        assert ("map" in self.requires) == (map_view is not None)
        self.map_view = map_view
        self.rng = np.random.default_rng(seed)

    def act(self, obs, info):
        return np.array([self.rng.random() - 0.5 + self.bias, 0.0], dtype=np.float32)


class FakeBatchPolicy(FakePolicy):
    """A FakePolicy with batched inference (eval/worker.py BatchedEpisodes): `batch(n)` acts for up to n
    episodes in one call, each slot as a FakePolicy of its own. `width_log`: a file that gets the number
    of episodes of every call, to see that several ran at once (also in a spawned worker)."""

    width_log = None

    def batch(self, slots):
        return FakeBatch([FakePolicy(self.bias, self.requires) for _ in range(slots)], self.width_log)


class FakeBatch:
    def __init__(self, policies, width_log):
        self.policies, self.width_log = policies, width_log

    def slot(self, i):
        return self.policies[i]

    def act(self, batch):
        if self.width_log:
            with open(self.width_log, "a") as f:
                f.write(f"{len(batch)}\n")
        return {s: self.policies[s].act(obs, info) for s, (obs, info) in batch.items()}


class FakeRecorder:
    """Writes "<episode_id> <steps logged>" to the path on close."""

    def __init__(self, env, path):
        self.env, self.path, self.steps = env, Path(path), []

    def log_step(self, step, obs, info, reward):
        self.steps.append(step)

    def close(self):
        self.path.write_text(f"{self.env.episode['episode_id']} {len(self.steps)}")


def make_env(config, policy=None, **kw):
    return FakeEnv(config, **kw)


def make_policy(name, env_config, width_log=None):
    assert isinstance(env_config, dict)  # built before the env, from the env config
    biases = {"good": 0.4, "bad": -0.2, "mapper": 0.4, "batched": 0.4, "batched-mapper": 0.4}
    if name not in biases:
        raise ValueError(f"unknown policy {name!r}: choose one of {sorted(biases)}")
    requires = frozenset({"map"}) if name.endswith("mapper") else frozenset()
    if name.startswith("batched"):
        policy = FakeBatchPolicy(biases[name], requires)
        policy.width_log = width_log
        return policy
    return FakePolicy(biases[name], requires)


def fake_map_view(env):
    return ("map of", env.episode["episode_id"])  # the episode just reset: the view is built after it


EPISODES = [{"episode_id": f"ep{i}", "scene": f"test_{i % 2:03d}", "difficulty": i / 10} for i in range(5)]
SCENES = ["test_000", "test_001"]


def spec(**kw):
    base = dict(
        policy="good",
        episodes=EPISODES,
        seeds=[0, 1],
        task={"max_episode_steps": MAX_STEPS, "episode_success_steps": MAX_STEPS},
        comm_mode="structured",
    )
    base.update(kw)
    return EvalSpec(**base)


def run(out, s=None, env_factory=make_env, policy_factory=make_policy, **kw):
    return run_evaluation(
        s or spec(), out, env_factory, policy_factory, progress=False, available_scenes=SCENES, **kw
    )


def comparable(results):
    return {k: v for k, v in results.items() if k != "timing"}


def resets(log):
    return Path(log).read_text().splitlines() if Path(log).exists() else []


# --- a whole run ---------------------------------------------------------------------------------------
def test_run_writes_rows_in_canonical_order_with_derived_seeds(tmp_path):
    res = run(tmp_path / "r")
    rows = res["episodes"]
    assert [(r["seed"], r["episode_id"]) for r in rows] == [
        (s, e["episode_id"]) for s in (0, 1) for e in EPISODES
    ]
    assert all(r["reset_seed"] == episode_seed(r["seed"], r["episode_id"]) for r in rows)
    assert len({r["reset_seed"] for r in rows}) == len(rows)
    assert all(r["identified"] in (0, 1) and r["any_message"] in (0, 1) for r in rows)
    assert all(r["comm_error_mean"] is None for r in rows if r["messages"] == 0)
    assert all("wall_s" not in r for r in rows)
    # Aggregates are those of the rows, and the seeds make a difference (the policy is seeded).
    assert res["aggregates"] == json.loads(json.dumps(aggregate(rows), allow_nan=True).replace("NaN", "null"))
    assert rows[0]["S_steps"] != rows[5]["S_steps"] or rows[0]["return"] != rows[5]["return"]
    assert res["task_config"]["max_episode_steps"] == MAX_STEPS and res["task_config"]["num_humans"] == 2
    assert set(res["versions"]) == {"commnav", "mujoco", "python", "numpy", "torch"}
    lines = (tmp_path / "r" / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 10 and all("wall_s" in json.loads(x) for x in lines)
    for name in ("results.json", "episodes.csv", "summary.md", "run_config.json"):
        assert (tmp_path / "r" / name).is_file()
    json.loads((tmp_path / "r" / "results.json").read_text(), parse_constant=pytest.fail)  # strict JSON


def test_two_runs_are_identical_apart_from_timing(tmp_path):
    a, b = run(tmp_path / "a"), run(tmp_path / "b")
    assert comparable(a) == comparable(b)
    fa = json.loads((tmp_path / "a" / "results.json").read_text())
    fb = json.loads((tmp_path / "b" / "results.json").read_text())
    assert comparable(fa) == comparable(fb) == comparable(a)
    assert (tmp_path / "a" / "episodes.csv").read_bytes() == (tmp_path / "b" / "episodes.csv").read_bytes()


def test_resume_after_a_crash_redoes_nothing_and_matches(tmp_path):
    log = tmp_path / "resets.txt"
    crashing = functools.partial(make_env, reset_log=str(log), fail_on="ep3")
    with pytest.raises(
        EvalRunError, match=r"episode 'ep3' \(scene 'test_001', seed 0\) failed.*simulated crash"
    ):
        run(tmp_path / "r", env_factory=crashing)
    assert len((tmp_path / "r" / "episodes.jsonl").read_text().splitlines()) == 3
    assert not (tmp_path / "r" / "results.json").exists()
    res = run(tmp_path / "r", env_factory=functools.partial(make_env, reset_log=str(log)))
    counts = {}
    for line in resets(log):
        counts[line] = counts.get(line, 0) + 1
    assert len(counts) == 10
    crashed = f"{episode_seed(0, 'ep3')} ep3"
    assert counts.pop(crashed) == 2 and set(counts.values()) == {1}  # only the crashed episode ran twice
    assert res["timing"]["episodes_resumed"] == 3 and res["timing"]["episodes_run"] == 7
    assert comparable(res) == comparable(run(tmp_path / "fresh"))


def test_completed_run_rerun_runs_nothing(tmp_path):
    log = tmp_path / "resets.txt"
    factory = functools.partial(make_env, reset_log=str(log))
    first = run(tmp_path / "r", env_factory=factory)
    second = run(tmp_path / "r", env_factory=factory)
    assert len(resets(log)) == 10 and second["timing"]["episodes_run"] == 0
    assert comparable(first) == comparable(second)


def test_truncated_last_line_is_dropped_with_warning_and_rerun(tmp_path):
    log = tmp_path / "resets.txt"
    factory = functools.partial(make_env, reset_log=str(log))
    full = run(tmp_path / "r", env_factory=factory)
    path = tmp_path / "r" / "episodes.jsonl"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 20])  # cut into the last row
    with pytest.warns(UserWarning, match="truncated last line"):
        again = run(tmp_path / "r", env_factory=factory)
    assert len(resets(log)) == 11 and resets(log)[-1].endswith(" ep4")
    assert comparable(again) == comparable(full)
    assert all(json.loads(x) for x in path.read_text().splitlines())


def test_damaged_middle_line_is_an_error(tmp_path):
    run(tmp_path / "r")
    path = tmp_path / "r" / "episodes.jsonl"
    lines = path.read_text().splitlines(keepends=True)
    lines[2] = "{not json\n"
    path.write_text("".join(lines))
    with pytest.raises(EvalConfigError, match="line 3 is damaged"):
        run(tmp_path / "r")


def test_config_mismatch_is_an_error_and_force_replaces(tmp_path):
    run(tmp_path / "r")
    other = spec(policy="bad")
    with pytest.raises(
        EvalConfigError, match=r"holds a run with a different config: use a new --out or --force"
    ):
        run(tmp_path / "r", other)
    res = run(tmp_path / "r", other, force=True)
    assert res["config"]["policy"] == "bad"
    assert len((tmp_path / "r" / "episodes.jsonl").read_text().splitlines()) == 10


def test_workers_do_not_change_the_hash(tmp_path):
    run(tmp_path / "r", spec(seeds=[0]))
    res = run(tmp_path / "r", spec(seeds=[0], record=0, workers=1, label="renamed"))
    assert res["timing"]["episodes_run"] == 0


# --- bad input, refused before any work ------------------------------------------------------------------
def _never(config):
    raise AssertionError("the env must not be built for a bad spec")


@pytest.mark.parametrize(
    ("kw", "msg"),
    [
        ({"mask": ["x_q"]}, r"unknown mask name\(s\) \['x_q'\]: valid names are"),
        ({"mask": ["x_h"], "comm_mode": "none"}, "masks apply to messages"),
        ({"comm_mode": "telepathy"}, "unknown comm_mode 'telepathy'"),
        (
            {"episodes": EPISODES + [{"episode_id": "x", "scene": "test_099"}]},
            "scene.* test_099 that the scene root lacks",
        ),
        ({"episodes": EPISODES + [dict(EPISODES[0])]}, "episode_id 'ep0' appears twice"),
        ({"episodes": [{"scene": "test_000"}]}, "episode #0 has no string 'episode_id'"),
        ({"episodes": []}, "episode set is empty"),
        ({"seeds": []}, "no evaluation seeds"),
        ({"seeds": [1, 1]}, "repeat a value"),
        ({"task": {"max_episode_steps": 5, "bogus": 1}}, r"unknown task config key\(s\) \['bogus'\]"),
        ({"task": {"num_humans": 3}}, "contradicts the run's num_humans=2"),
        ({"workers": 0}, "workers must be an integer >= 1"),
    ],
)
def test_bad_spec_errors_before_work(tmp_path, kw, msg):
    with pytest.raises(EvalConfigError, match=msg):
        run(tmp_path / "r", spec(**kw), env_factory=_never)
    assert not (tmp_path / "r").exists()


def test_unknown_policy_errors_before_any_episode(tmp_path):
    log = tmp_path / "resets.txt"
    with pytest.raises(
        EvalConfigError, match=r"cannot make policy 'nope': unknown policy 'nope': choose one of"
    ):
        run(tmp_path / "r", spec(policy="nope"), env_factory=functools.partial(make_env, reset_log=str(log)))
    assert not log.exists() and not (tmp_path / "r").exists()


def test_unpicklable_factory_with_workers_is_refused(tmp_path):
    with pytest.raises(EvalConfigError, match="env_factory cannot be pickled"):
        run(tmp_path / "r", spec(workers=2), env_factory=lambda c: FakeEnv(c))


def test_env_that_never_ends_or_lacks_metrics_is_an_error(tmp_path):
    with pytest.raises(EvalRunError, match="did not end the episode after 12 steps"):
        run(tmp_path / "a", env_factory=functools.partial(make_env, endless=True))
    with pytest.raises(EvalRunError, match=r"episode 'ep0'.*without info\['episode_metrics'\]"):
        run(tmp_path / "b", env_factory=functools.partial(make_env, no_metrics=True))


@pytest.mark.parametrize("workers", [1, 2])
def test_record_first_k_episodes_without_changing_rows(tmp_path, workers):
    res = run(tmp_path / "r", spec(record=3, workers=workers), recorder_factory=FakeRecorder)
    recs = sorted((tmp_path / "r" / "recordings").iterdir())
    assert [p.name for p in recs] == ["seed0_ep0.rrd", "seed0_ep1.rrd", "seed0_ep2.rrd"]
    for p, r in zip(recs, res["episodes"], strict=False):
        assert p.read_text() == f"{r['episode_id']} {r['env_steps'] + 1}"  # the reset + every step
    assert res["episodes"] == run(tmp_path / "plain")["episodes"]


def test_record_needs_a_recorder(tmp_path):
    with pytest.raises(EvalConfigError, match="record=2 but no recorder_factory"):
        run(tmp_path / "r", spec(record=2), env_factory=_never, recorder_factory=None)


# --- parallel workers ------------------------------------------------------------------------------------
def test_two_workers_give_the_same_rows_as_one(tmp_path):
    one = run(tmp_path / "one")
    pids = tmp_path / "pids.txt"
    two = run(tmp_path / "two", spec(workers=2), env_factory=functools.partial(make_env, pid_log=str(pids)))
    # Every episode ran in a spawned worker, none in this process.
    ran_in = pids.read_text().split()
    assert len(ran_in) == 10 and str(os.getpid()) not in ran_in
    assert two["episodes"] == one["episodes"]
    assert two["aggregates"] == one["aggregates"]


def test_worker_error_names_the_episode(tmp_path):
    crashing = functools.partial(make_env, fail_on="ep1")
    with pytest.raises(
        EvalRunError, match=r"episode 'ep1' \(scene 'test_001', seed \d\) failed in worker \d"
    ):
        run(tmp_path / "r", spec(workers=2), env_factory=crashing)
    rows = [json.loads(x) for x in (tmp_path / "r" / "episodes.jsonl").read_text().splitlines()]
    assert all(r["episode_id"] != "ep1" for r in rows)
    assert os.path.exists(tmp_path / "r" / "run_config.json")


def test_progress_prints_throughput(tmp_path, capsys):
    run_evaluation(
        spec(seeds=[0]), tmp_path / "r", make_env, make_policy, progress=True, available_scenes=SCENES
    )
    out = capsys.readouterr().out
    assert "5 episodes in" in out and "episodes/s" in out and "env steps/s" in out
    assert "results: " in out


def test_dead_worker_names_its_episode(tmp_path):
    dying = functools.partial(make_env, die_on="ep2")
    with pytest.raises(
        EvalRunError, match=r"episode 'ep2' .*failed in worker \d: the worker process died \(exit code 3\)"
    ):
        run(tmp_path / "r", spec(workers=2, seeds=[0]), env_factory=dying)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_map_policy_gets_the_map_view_of_each_episode(tmp_path, workers):
    """The one reset protocol: policy.reset(reset_seed, map_view), the view from map_view_factory(env) after
    the env's reset, only for a policy requiring "map" (FakePolicy asserts it); same rows as no map."""
    res = run(tmp_path / "m", spec(policy="mapper", workers=workers), map_view_factory=fake_map_view)
    plain = run(tmp_path / "g", spec(policy="good"))
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in res["episodes"]]
    assert strip == [{k: v for k, v in r.items() if k != "wall_s"} for r in plain["episodes"]]


# --- extending a run to more episodes ------------------------------------------------------------------
def test_more_episodes_extend_a_run_reusing_its_rows(tmp_path):
    """`commnav eval --episodes 5` after `--episodes 3` into one --out: the 3 x 2 finished rows are kept
    byte for byte and not rerun; the result equals a fresh 5-episode run."""
    log = tmp_path / "resets.txt"
    factory = functools.partial(make_env, reset_log=str(log))
    run(tmp_path / "r", spec(episodes=EPISODES[:3]), env_factory=factory)
    first_lines = (tmp_path / "r" / "episodes.jsonl").read_text().splitlines()
    assert len(first_lines) == 6 and len(resets(log)) == 6
    res = run(tmp_path / "r", spec(), env_factory=factory)
    assert res["timing"]["episodes_resumed"] == 6 and res["timing"]["episodes_run"] == 4
    assert [line.split()[1] for line in resets(log)[6:]] == ["ep3", "ep4", "ep3", "ep4"]
    assert (tmp_path / "r" / "episodes.jsonl").read_text().splitlines()[:6] == first_lines
    assert comparable(res) == comparable(run(tmp_path / "fresh"))
    assert res["config"]["num_episodes"] == 5


@pytest.mark.parametrize(
    "other",
    [
        {"episodes": [EPISODES[0], EPISODES[2], EPISODES[1], *EPISODES[3:]]},  # not the same first episodes
        {"policy": "bad"},
        {"seeds": [0, 1, 2]},
    ],
)
def test_only_the_same_run_on_more_episodes_extends(tmp_path, other):
    run(tmp_path / "r", spec(episodes=EPISODES[:3]))
    with pytest.raises(EvalConfigError, match=r"different config.*only --episodes may grow"):
        run(tmp_path / "r", spec(**other))


# --- batched inference: a worker runs several episodes at once -------------------------------------------
def rows_without_timing(results):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in results["episodes"]]


@pytest.mark.parametrize("workers", [1, 2])
def test_a_batched_policy_runs_episodes_at_once_with_the_same_rows(tmp_path, workers):
    """A policy with `batch` acts for several episodes per call (one forward pass in a learned policy),
    in this process and in spawned workers; every row is the one-at-a-time row, in canonical order, and
    the map view still comes per episode."""
    widths = tmp_path / "widths.txt"
    factory = functools.partial(make_policy, width_log=str(widths))
    one = run(tmp_path / "one", spec(policy="mapper"), map_view_factory=fake_map_view)
    batched = run(
        tmp_path / "b",
        spec(policy="batched-mapper", workers=workers),
        policy_factory=factory,
        map_view_factory=fake_map_view,
    )
    assert rows_without_timing(batched) == rows_without_timing(one)
    assert batched["aggregates"] == one["aggregates"]
    assert max(int(w) for w in widths.read_text().split()) > 1
    csv_one = (tmp_path / "one" / "episodes.csv").read_text()
    assert (tmp_path / "b" / "episodes.csv").read_text() == csv_one


@pytest.mark.parametrize("workers", [1, 2])
def test_a_batched_run_names_the_failed_episode_and_resumes(tmp_path, workers):
    crashing = functools.partial(make_env, fail_on="ep1")
    with pytest.raises(
        EvalRunError, match=r"episode 'ep1' \(scene 'test_001', seed \d\) failed.*simulated crash"
    ):
        run(tmp_path / "r", spec(policy="batched", workers=workers), env_factory=crashing)
    rows = [json.loads(x) for x in (tmp_path / "r" / "episodes.jsonl").read_text().splitlines()]
    assert all(r["episode_id"] != "ep1" for r in rows)
    res = run(tmp_path / "r", spec(policy="batched", workers=workers))
    assert res["timing"]["episodes_resumed"] == len(rows)
    assert rows_without_timing(res) == rows_without_timing(run(tmp_path / "fresh", spec(policy="good")))


def test_a_dead_batched_worker_names_its_episodes(tmp_path):
    dying = functools.partial(make_env, die_on="ep2")
    with pytest.raises(EvalRunError, match=r"failed in worker \d: the worker process died \(exit code 3\)"):
        run(tmp_path / "r", spec(policy="batched", workers=2, seeds=[0]), env_factory=dying)
