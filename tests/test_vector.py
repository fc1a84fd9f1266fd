"""CommNav's vector envs (tasks.vector): one contract in every mode, checked against plain envs in lockstep.

The contract (tasks/vector.py): SAME_STEP auto-reset; `infos` = the `info_keys` columns (N, ...) + their
"_key" masks + final_info / final_obs / _final_info; `reset(seed=s)` seeds env i with s + i and the
constructor's seed serves the first seedless reset; env_fns are picklable factories (wrappers welcome).
"""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import commnav.tasks  # noqa: F401  (registers the ids)
from commnav.tasks.vector import (
    VECTOR_MODES,
    CommNavVectorEnv,
    env_factory,
    gymnasium_async_vector_env,
    make_single_env,
    make_vector_env,
)
from tests.conftest import assert_vector_matches_singles

#: A short horizon, so lockstep runs cross several auto-resets.
SHORT = {"max_episode_steps": 12, "episode_success_steps": 12}
KEYS = ("geodesic", "found", "elapsed_steps")


def kwargs(root, **kw):
    return {"obs_mode": "state", "scenes_root": str(root), "split": "all", "task_overrides": SHORT, **kw}


class TeacherInfo(gym.Wrapper):
    """A trainer-style wrapper (module level: spawned workers unpickle it): info["teacher_action"], (2,),
    at reset and every step, a function of the observation it goes with."""

    @staticmethod
    def _label(obs):
        return np.array([obs["gps_compass"][0], obs["gps_compass"][2]], dtype=np.float32)

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return obs, {**info, "teacher_action": self._label(obs)}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, "teacher_action": self._label(obs)}


class OddInfos(gym.Wrapper):
    """Info values of every kind a ProcessVectorEnv must carry exactly (module level: workers unpickle it):
    numbers, flags, numpy scalars, small and big arrays, strings, a key whose type changes from step to
    step, a sparse key, and a key that is a string in the first env and a number in the others."""

    first_seed = None

    def _extra(self, obs, info):
        t = int(info["elapsed_steps"])
        extra = {
            "f": float(obs["gps_compass"][0]),
            "i": t * 3 - 7,
            "b": t % 2 == 0,
            "f32": np.float32(t / 3),
            "arr": obs["gps_compass"][:2].copy(),
            "big": np.full(100, t, dtype=np.float64),  # over INFO_SLOT_BYTES: pickled
            "s": f"step{t}",
            "mix": t if t % 2 else t + 0.5,  # int or float
            "zero_d": np.array(t, dtype=np.int16),
            "huge": 2**70 + t,  # a Python int no int64 holds
            # env 0 (seeded 4 by the test) first: an object column holding the other envs' floats too
            "either": f"s{t}" if self.first_seed == 4 else float(t),
        }
        if t % 3 == 0:
            extra["sparse"] = np.int32(t)
        return extra

    def reset(self, **kw):
        if self.first_seed is None:
            self.first_seed = kw.get("seed")
        obs, info = self.env.reset(**kw)
        return obs, {**info, **self._extra(obs, info)}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, {**info, **self._extra(obs, info)}


ODD_KEYS = ("f", "i", "b", "f32", "arr", "big", "s", "mix", "zero_d", "huge", "either", "sparse")


def test_processes_carry_every_info_value_exactly(built_scenes_root):
    """ProcessVectorEnv passes numeric info values through shared-memory slots and pickles the rest: the
    columns, masks, dtypes, element types and final infos must equal the in-process (sync) ones."""
    fns = [env_factory("CommNav-v0", wrappers=(OddInfos,), **kwargs(built_scenes_root)) for _ in range(3)]
    traces = {}
    for mode in ("sync", "processes"):
        venv = make_vector_env(env_fns=fns, mode=mode, workers=2, info_keys=ODD_KEYS)
        try:
            traces[mode] = rollout(venv, seed=4, steps=26)
        finally:
            venv.close()
    kinds = set()
    for a, b in zip(traces["sync"], traces["processes"], strict=True):
        np.testing.assert_equal(a, b)
        assert list(a[-1]) == list(b[-1])  # same keys in the same order
        for k, x in a[-1].items():
            y = b[-1][k]
            if isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and x.shape == y.shape, k
                if x.dtype == object:
                    assert [type(e) for e in x] == [type(e) for e in y], k
                    kinds.update(type(e) for e in x)
    assert {str, float} <= kinds  # the "either" column mixed strings and slot-carried floats
    sparse = [t[-1]["_sparse"] for t in traces["sync"] if "_sparse" in t[-1]]
    assert sparse and len(sparse) < len(traces["sync"])  # the sparse key was absent in some steps
    assert any(f is not None for t in traces["sync"][1:] for f in t[-1]["final_info"])


def test_process_steps_send_nothing_but_a_byte_when_no_episode_ends(built_scenes_root, monkeypatch):
    """Numeric info_keys travel in shared memory: a step in which no episode ends gets no pickled answer
    from any worker (the per-step pipe traffic is one byte each way)."""
    import commnav.tasks.vector as vector

    venv = make_vector_env(3, mode="processes", workers=2, info_keys=KEYS, **kwargs(built_scenes_root))
    answers = []
    receive = vector.ProcessVectorEnv._receive

    def spy(self, w):
        answers.append(out := receive(self, w))
        return out

    monkeypatch.setattr(vector.ProcessVectorEnv, "_receive", spy)
    try:
        trace = rollout(venv, seed=2, steps=13)
    finally:
        venv.close()
    steps = [answers[2 * s : 2 * s + 2] for s in range(1, 14)]  # answers[0:2]: the reset's
    for (*_, infos), answer in zip(trace[1:], steps, strict=True):
        if not infos["_final_info"].any():
            assert answer == [None, None]
        else:
            assert any(answer)


@pytest.mark.parametrize("mode", VECTOR_MODES)
def test_vector_env_matches_single_envs(built_scenes_root, mode):
    """Each mode against plain envs: obs, rewards, ends, info_keys columns, final_info (with the
    episode's metrics) and final_obs, across auto-resets."""
    kw = kwargs(built_scenes_root, obs_mode="depth+state" if mode == "processes" else "state")
    n = 3 if mode == "processes" else 2
    venv = make_vector_env(n, mode=mode, workers=2, info_keys=KEYS, **kw)
    singles = [make_single_env("CommNav-v0", kw) for _ in range(n)]
    try:
        ended = assert_vector_matches_singles(venv, singles, seeds=[7, 8, 9][:n], steps=26, check_infos=True)
    finally:
        venv.close()
    assert ended >= 2 * n  # every env went through the auto-reset path at least twice


def test_gymnasium_async_baseline_matches_single_envs(built_scenes_root):
    """The bench's baseline (gymnasium's AsyncVectorEnv, its own info layout): obs, rewards and ends."""
    kw = kwargs(built_scenes_root)
    venv = gymnasium_async_vector_env(2, **kw)
    singles = [make_single_env("CommNav-v0", kw) for _ in range(2)]
    try:
        assert_vector_matches_singles(venv, singles, seeds=[7, 8], steps=15)
    finally:
        venv.close()


def rollout(venv, seed=None, steps=14):
    """Observations, rewards, info columns and final infos of a short run (comparable across modes)."""
    obs, info = venv.reset() if seed is None else venv.reset(seed=seed)
    rng = np.random.default_rng(1)
    trace = [(obs, info)]
    for _ in range(steps):
        trace.append(venv.step(rng.uniform(-1, 1, (venv.num_envs, 2))))
    return trace


def test_every_mode_returns_the_same_layout_and_values(built_scenes_root):
    """sync, threads and processes give identical results, key for key, dtype for dtype: a consumer
    written against one mode works with every other."""
    kw = kwargs(built_scenes_root)
    traces = {}
    for mode in VECTOR_MODES:
        venv = make_vector_env(2, mode=mode, workers=2, info_keys=KEYS, **kw)
        try:
            traces[mode] = rollout(venv, seed=5)
        finally:
            venv.close()
    ref = traces["sync"]
    assert set(ref[0][1]) == {*KEYS, *("_" + k for k in KEYS)}
    step_infos = ref[-1][-1]
    assert set(step_infos) == {*KEYS, *("_" + k for k in KEYS), "final_info", "final_obs", "_final_info"}
    assert step_infos["geodesic"].shape == (2,) and step_infos["found"].dtype == bool
    assert any(any(f is not None for f in t[-1]["final_info"]) for t in ref[1:])  # an episode ended
    for mode in ("threads", "processes"):
        for a, b in zip(ref, traces[mode], strict=True):
            np.testing.assert_equal(a, b)
            for x, y in zip(a[-1].values(), b[-1].values(), strict=True):  # same dtypes, not just values
                assert np.asarray(x).dtype == np.asarray(y).dtype


@pytest.mark.parametrize("mode", VECTOR_MODES)
def test_seed_is_honoured_in_every_mode(built_scenes_root, mode):
    """The same seed repeats the episodes, another seed changes them, env i gets seed + i, and the
    constructor's seed serves a seedless first reset (it used to be ignored: ranks built with different
    seeds ran the same episodes)."""
    kw = kwargs(built_scenes_root)

    def starts(seed_ctor, seed_reset):
        venv = make_vector_env(2, mode=mode, workers=2, seed=seed_ctor, info_keys=("geodesic",), **kw)
        try:
            trace = rollout(venv, seed=seed_reset, steps=14)
        finally:
            venv.close()
        # The robot-target geodesic over the run (auto-resets included) tells episodes apart.
        return np.stack([t[-1]["geodesic"] for t in trace]), trace[0][1]["geodesic"]

    a, geo_a = starts(0, 11)
    c, geo_c = starts(0, 12)
    d, geo_d = starts(11, None)  # the constructor's seed, no reset seed: the same episodes as a's
    np.testing.assert_array_equal(a, d)
    np.testing.assert_array_equal(geo_a, geo_d)
    assert not np.array_equal(a, c)
    assert geo_a[1] == geo_c[0]  # env 1 under seed 11 = env 0 under seed 12: env i gets seed + i
    assert geo_a[0] != geo_a[1]


def test_info_keys_are_all_that_travels(built_scenes_root):
    """With no info_keys the step infos hold only the final entries: a finished episode's metrics, not
    its info dict (reward terms, comm instances...)."""
    venv = make_vector_env(1, mode="processes", workers=1, **kwargs(built_scenes_root))
    try:
        trace = rollout(venv, seed=0, steps=13)
    finally:
        venv.close()
    assert trace[0][1] == {}
    finals = [t[-1]["final_info"][0] for t in trace[1:] if t[-1]["final_info"][0] is not None]
    assert len(finals) == 1 and set(finals[0]) == {"metrics"} and finals[0]["metrics"]["steps"] == 12
    assert all(set(t[-1]) == {"final_info", "final_obs", "_final_info"} for t in trace[1:])


def test_sparse_info_key_has_a_mask(built_scenes_root):
    """A key only some infos have (comm_instance: only when a message arrives) gets a column and an
    "_key" mask on the steps where some env had it, and is absent otherwise."""
    venv = make_vector_env(
        1,
        mode="processes",
        workers=1,
        info_keys=("message_received", "comm_instance"),
        scenes_root=str(built_scenes_root),
        scene_names=["train_000"],
        obs_mode="state",
        privileged="comm_instance",  # privileged (the target's true position): asked for by name
        num_humans=4,
        query_range=4.0,
        reencounter_range=5.0,
    )  # fmt: skip  (a wide query range: messages in a few random steps)
    try:
        venv.reset(seed=0)
        rng = np.random.default_rng(0)
        got = None
        for _ in range(600):
            _, _, _, _, infos = venv.step(rng.uniform(-1, 1, (1, 2)))
            assert ("comm_instance" in infos) == bool(infos["message_received"][0])
            if infos["message_received"][0]:
                assert infos["_comm_instance"][0] and infos["comm_instance"].dtype == object
                got = infos["comm_instance"][0]
                break
        assert got is not None and got["x_p"].shape == (100, 3)
    finally:
        venv.close()


def test_wrapped_env_fns_pass_the_teacher_action(built_scenes_root):
    """A trainer wraps each env through a picklable factory and gets info["teacher_action"] as an
    (N, 2) column, consistent with the observation it is returned with (also right after an auto-reset)."""
    fns = [env_factory("CommNav-v0", wrappers=(TeacherInfo,), **kwargs(built_scenes_root)) for _ in range(3)]
    venv = make_vector_env(env_fns=fns, mode="processes", workers=2, info_keys=("teacher_action",))
    try:
        for obs, *rest in rollout(venv, seed=3, steps=13):
            infos = rest[-1]
            assert infos["teacher_action"].shape == (3, 2) and infos["teacher_action"].dtype == np.float32
            np.testing.assert_array_equal(infos["teacher_action"][:, 0], obs["gps_compass"][:, 0])
    finally:
        venv.close()


def test_make_vec_builds_the_commnav_vector_env(built_scenes_root):
    """gymnasium.make_vec through the registered vector_entry_point; its max_episode_steps is the task
    horizon (episodes end there, with metrics for that horizon)."""
    venv = gym.make_vec(
        "CommNavVec-v0",
        num_envs=2,
        vectorization_mode="vector_entry_point",
        mode="sync",
        info_keys=("elapsed_steps",),
        max_episode_steps=9,
        episode_success_steps=9,
        obs_mode="state",
        scenes_root=str(built_scenes_root),
        split="all",
    )
    try:
        assert isinstance(venv, CommNavVectorEnv) and venv.num_envs == 2
        trace = rollout(venv, seed=0, steps=9)
    finally:
        venv.close()
    last = trace[-1][-1]
    assert last["_final_info"].all() and [f["metrics"]["steps"] for f in last["final_info"]] == [9, 9]


def test_bad_arguments_are_one_line_errors(built_scenes_root):
    kw = kwargs(built_scenes_root)
    with pytest.raises(ValueError, match="unknown vector mode 'async'.*sync, threads, processes"):
        make_vector_env(1, mode="async", **kw)
    with pytest.raises(ValueError, match=r"info_keys='geodesic' is a string.*\('geodesic',\)"):
        make_vector_env(1, mode="sync", info_keys="geodesic", **kw)
    with pytest.raises(ValueError, match="env_fns cannot be pickled.*env_factory"):
        make_vector_env(env_fns=[lambda: make_single_env("CommNav-v0", kw)], mode="processes")
    with pytest.raises(ValueError, match="given with env_fns"):
        make_vector_env(env_fns=[env_factory(**kw)], mode="sync", obs_mode="state")
    venv = make_vector_env(2, mode="sync", **kw)
    try:
        with pytest.raises(ValueError, match="3 seeds for 2 envs"):
            venv.reset(seed=[1, 2, 3])
    finally:
        venv.close()


#: A user's script that builds a processes-mode env at top level, without the main guard.
UNGUARDED_SCRIPT = """
import sys
import gymnasium as gym
import commnav  # noqa: F401

venv = gym.make_vec("CommNavVec-v0", num_envs=1, mode="processes", workers=1, obs_mode="state",
                    scenes_root=sys.argv[1], split="all")
venv.close()
"""


def test_processes_mode_without_main_guard_names_the_guard(built_scenes_root, tmp_path):
    """Spawned workers re-import the main script; an unguarded script got a bare EOFError."""
    script = tmp_path / "unguarded.py"
    script.write_text(UNGUARDED_SCRIPT)
    proc = subprocess.run(
        [sys.executable, str(script), str(built_scenes_root)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert "MainGuardError" in last and 'if __name__ == "__main__":' in last, proc.stderr[-2000:]


# --- ProcessVectorEnv(main_block=True): the main process steps the first block itself ---------------------
@pytest.mark.parametrize("workers", [1, 2])
def test_main_block_matches_single_envs(built_scenes_root, workers):
    """The main process's own block (all envs with one block, the first of two otherwise) gives what plain
    envs give: observations (depth images included), rewards, ends, info columns, final infos and final
    observations across auto-resets."""
    kw = kwargs(built_scenes_root, obs_mode="depth+state")
    venv = make_vector_env(3, mode="processes", workers=workers, main_block=True, info_keys=KEYS, **kw)
    singles = [make_single_env("CommNav-v0", kw) for _ in range(3)]
    try:
        assert len(venv._procs) == workers - 1
        ended = assert_vector_matches_singles(venv, singles, seeds=[7, 8, 9], steps=26, check_infos=True)
    finally:
        venv.close()
    assert ended >= 6


def test_main_block_carries_every_info_value_as_sync_does(built_scenes_root):
    """Info values of every kind (slots, pickles, a type that changes, a sparse key) from the main
    process's block and a worker's: equal to the sync env's, dtype for dtype, element type for element
    type; and the same run twice gives the same trace (deterministic)."""
    fns = [env_factory("CommNav-v0", wrappers=(OddInfos,), **kwargs(built_scenes_root)) for _ in range(3)]
    traces = []
    for mode, main_block in (("sync", False), ("processes", True), ("processes", True)):
        venv = make_vector_env(env_fns=fns, mode=mode, workers=2, main_block=main_block, info_keys=ODD_KEYS)
        try:
            traces.append(rollout(venv, seed=4, steps=26))
        finally:
            venv.close()
    for a, b, c in zip(*traces, strict=True):
        np.testing.assert_equal(a, b)
        np.testing.assert_equal(b, c)
        for k, x in a[-1].items():
            y = b[-1][k]
            if isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and x.shape == y.shape, k
                if x.dtype == object:
                    assert [type(e) for e in x] == [type(e) for e in y], k
    assert any(f is not None for t in traces[1][1:] for f in t[-1]["final_info"])


class ReusedBuffers(gym.Wrapper):
    """An env that returns the same observation arrays every step, refilled in place (gymnasium allows
    it; module level: workers unpickle it)."""

    def _fill(self, obs):
        if not hasattr(self, "_buffers"):
            self._buffers = {k: np.array(v) for k, v in obs.items()}
        for k, v in obs.items():
            self._buffers[k][...] = v
        return dict(self._buffers)

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        return self._fill(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._fill(obs), reward, terminated, truncated, info


def test_main_block_final_observations_are_copies(built_scenes_root):
    """A finished episode's final observation from the main process's block is the vector env's own copy,
    as a worker's (which comes through a pickle) is: an env refilling its arrays in place on later steps
    does not change it."""
    fns = [env_factory("CommNav-v0", wrappers=(ReusedBuffers,), **kwargs(built_scenes_root))]
    venv = make_vector_env(env_fns=fns, mode="processes", workers=1, main_block=True)
    try:
        trace = rollout(venv, seed=0, steps=13)
        finals = [t[-1]["final_obs"][0] for t in trace[1:] if t[-1]["final_obs"][0] is not None]
        kept = {k: v.copy() for k, v in finals[0].items()}
        rollout(venv, steps=5)
    finally:
        venv.close()
    np.testing.assert_equal(finals[0], kept)


def test_main_block_is_an_option_of_processes_mode(built_scenes_root):
    with pytest.raises(ValueError, match='main_block=True is an option of mode="processes"'):
        make_vector_env(1, mode="sync", main_block=True, **kwargs(built_scenes_root))


def test_gymnasium_async_baseline_steps_envs_at_different_points_of_their_episodes(built_scenes_root):
    """Two envs whose episode-log infos differ in type (None before a first message, an int after) made
    gymnasium's info stacking raise in step_wait, and the bench's close() then waited forever. The
    baseline now moves no infos (DropInfo); without it this step raises TypeError."""
    from commnav.tasks.vector import DropInfo

    kw = kwargs(built_scenes_root)
    single = make_single_env("CommNav-v0", kw)
    _, info = single.reset(seed=0)
    single.close()
    assert any(v is None for v in info.values())  # the kind of value gymnasium cannot stack with an int
    env = DropInfo(make_single_env("CommNav-v0", kw))
    assert env.reset(seed=0)[1] == {} and env.step(np.zeros(2))[4] == {}
    env.close()
    venv = gymnasium_async_vector_env(2, **kw)
    try:
        venv.reset(seed=[0, 1])
        rng = np.random.default_rng(0)
        for _ in range(40):
            _, _, _, _, infos = venv.step(rng.uniform(-1, 1, (2, 2)))
            assert set(infos) <= {"final_info", "_final_info", "final_obs", "_final_obs"}  # auto-resets
    finally:
        venv.close(terminate=True)
