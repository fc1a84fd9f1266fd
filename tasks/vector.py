"""Batched stepping: many houses in one process, or in several, behind one contract.

`make_vector_env(num_envs, mode=..., info_keys=..., seed=..., env_fns=...)` builds one of:
- `mode="sync"`: `SyncVectorEnv`, the envs stepped in turn in this process (no threads: the simplest
  to debug, and what a learner on one core wants);
- `mode="threads"`: `ThreadedVectorEnv`, one thread per env. MuJoCo's `mj_step` and `mj_multiRay`
  release the GIL, so the physics and ray casting of different houses overlap; the Python parts do not;
- `mode="processes"`: `ProcessVectorEnv`, W spawned workers each stepping N / W envs in turn,
  observations and step results in shared memory, one pipe round trip per worker and step. The main
  process does little per step, so the workers keep the cores. With `main_block=True` the main process
  steps the first block itself (W - 1 workers): on a machine with W cores nothing then waits for a
  woken process between the command and the first env step, and one process fewer shares the cores
  (a trainer whose main process also runs the policy steps its block between inferences). The workers
  are spawned, so they re-import the main script: a script must build a processes-mode env under
  `if __name__ == "__main__":` (else each worker would run the script again; `ProcessVectorEnv` then
  raises `MainGuardError` naming the guard, instead of a bare EOFError).
gymnasium's own AsyncVectorEnv (one env per process; its main process merges every info dict key by key
and deep-copies the observations each step, which on 2 cores costs about a CommNav step) is not a mode:
`gymnasium_async_vector_env` builds it for `commnav bench env`'s comparison only.

The contract, the same in every mode (docs/ENV.md "Vector envs"; the trainers stand on it):
- Auto-reset is gymnasium's SAME_STEP mode: an env whose episode ended in a step is reset inside that
  step; the observation (and the `info_keys` values) returned for it are the new episode's first ones.
- `infos` holds only the keys named in `info_keys`, gymnasium style: `infos[k]` stacked over envs, shape
  (N, ...), with `infos["_" + k]` (N,) bool saying which envs' info had the key (a key no env had this
  step is absent; envs without it get zeros / None). Nothing else of the info dicts crosses a process
  boundary per step: a CommNav info dict (reward terms, comm instances...) pickled for every env and step
  would cost more than the step of a fast env.
- Step infos also hold `final_info` (a list of N: for an env whose episode ended in this step, its last
  info restricted to `info_keys`, plus "metrics", the episode's metrics (info["episode_metrics"],
  docs/TASK.md §9); else None), `final_obs` (a list of N: that env's last observation, else None) and
  `_final_info` (N,) bool.
- `reset(seed=s)` seeds env i with `s + i` (a list seeds each env), in every mode. The `seed` given to
  `make_vector_env` is used by the first `reset()` that gets no seed, so a vector env built with a seed
  is reproducible without one (and two ranks built with different seeds differ).
- `env_fns` are picklable zero-argument factories (`env_factory(...)`, a functools.partial of a
  module-level function), so a trainer can wrap each env, e.g. a teacher wrapper adding
  info["teacher_action"] and asking for `info_keys=("teacher_action",)`.
"""

from __future__ import annotations

import functools
import multiprocessing as mp
import os
import pickle
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

#: The modes of `make_vector_env`.
VECTOR_MODES = ("sync", "threads", "processes")
#: The key of the episode's metrics in `final_info` entries.
FINAL_METRICS_KEY = "metrics"
#: Why a processes-mode worker dies before it answers, nearly always, and the fix.
MAIN_GUARD_HINT = (
    'mode="processes" spawns workers that re-import the main script: build the vector env under '
    '`if __name__ == "__main__":` in your script'
)


class MainGuardError(RuntimeError):
    """A processes-mode worker died while starting: most often a script without the main guard."""


def _stack(values: list):
    first = values[0]
    if isinstance(first, dict):
        return {k: _stack([v[k] for v in values]) for k in first}
    if isinstance(first, str):
        return np.array(values, dtype=object)
    return np.stack(values)


# --- the info layout (used on both sides of a process boundary) ---------------------------------------
def _pick(info: dict, keys: tuple[str, ...]) -> dict:
    """The part of one env's info that travels: the `info_keys` it has."""
    return {k: info[k] for k in keys if k in info}


def _final_entry(info: dict, keys: tuple[str, ...]) -> dict:
    entry = _pick(info, keys)
    entry[FINAL_METRICS_KEY] = info.get("episode_metrics")
    return entry


def _empty_column(sample, n: int) -> np.ndarray:
    """A zero column for `n` envs shaped like one env's value (gymnasium's rule: numbers and arrays get
    a numeric column, anything else an object column of None)."""
    if isinstance(sample, bool | np.bool_):
        return np.zeros(n, dtype=bool)
    if isinstance(sample, int | float | np.number):
        return np.zeros(n, dtype=np.asarray(sample).dtype)
    if isinstance(sample, np.ndarray):
        return np.zeros((n, *sample.shape), dtype=sample.dtype)
    return np.full(n, None, dtype=object)


def merge_infos(picked: list[dict], keys: tuple[str, ...]) -> dict:
    """Per-env picked infos -> {k: (N, ...) column, "_k": (N,) bool mask} for each key some env has."""
    n = len(picked)
    out: dict = {}
    for k in keys:
        present = np.array([k in p for p in picked], dtype=bool)
        if not present.any():
            continue
        col = _empty_column(picked[int(np.argmax(present))][k], n)
        for i in np.flatnonzero(present):
            col[i] = picked[i][k]
        out[k], out["_" + k] = col, present
    return out


def _step_env(env: gym.Env, action, keys: tuple[str, ...]):
    """One env's step with SAME_STEP auto-reset: (obs, reward, terminated, truncated, picked info, final)
    where final is None or (last obs, final_info entry)."""
    obs, reward, terminated, truncated, info = env.step(action)
    final = None
    if terminated or truncated:
        final = (obs, _final_entry(info, keys))
        obs, info = env.reset()
    return obs, float(reward), bool(terminated), bool(truncated), _pick(info, keys), final


def _check_info_keys(info_keys) -> tuple[str, ...]:
    if isinstance(info_keys, str):
        raise ValueError(
            f"info_keys={info_keys!r} is a string: pass a tuple of key names, e.g. ({info_keys!r},)"
        )
    keys = tuple(info_keys)
    bad = [k for k in keys if not isinstance(k, str) or not k or k.startswith("_") or k == "final_info"]
    if bad:
        raise ValueError(
            f"info_keys {bad} cannot be info keys: name keys of the env's info dict (no leading '_', "
            "not final_info)"
        )
    return keys


class CommNavVectorEnv(VectorEnv):
    """What every CommNav vector env shares: the seeding rule and the info layout (module doc)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def _init_contract(self, num_envs: int, info_keys, seed: int | None) -> None:
        self.num_envs = num_envs
        self.info_keys = _check_info_keys(info_keys)
        self._first_seed = seed

    def _seeds(self, seed) -> list:
        if seed is None and self._first_seed is not None:
            seed = self._first_seed
        self._first_seed = None  # later seedless resets continue each env's own RNG (gymnasium's rule)
        if isinstance(seed, list | tuple):
            if len(seed) != self.num_envs:
                raise ValueError(f"reset got {len(seed)} seeds for {self.num_envs} envs: give one per env")
            return list(seed)
        if seed is None:
            return [None] * self.num_envs
        return [int(seed) + i for i in range(self.num_envs)]

    def _options(self, options) -> list:
        if isinstance(options, list):
            if len(options) != self.num_envs:
                raise ValueError(
                    f"reset got {len(options)} options for {self.num_envs} envs: give one per env"
                )
            return options
        return [options] * self.num_envs

    def _step_infos(self, picked: list[dict], finals: list) -> dict:
        infos = merge_infos(picked, self.info_keys)
        infos["final_obs"] = [f[0] if f is not None else None for f in finals]
        infos["final_info"] = [f[1] if f is not None else None for f in finals]
        infos["_final_info"] = np.array([f is not None for f in finals], dtype=bool)
        return infos


class SyncVectorEnv(CommNavVectorEnv):
    """N envs in this process, stepped in turn (mode="sync"); `ThreadedVectorEnv` adds one thread each."""

    def __init__(self, env_fns: Sequence[Callable], info_keys=(), seed: int | None = None):
        self._init_contract(len(env_fns), info_keys, seed)
        if self.num_envs < 1:
            raise ValueError("a vector env needs at least one env")
        self.envs = self._run([(fn, {}) for fn in env_fns])
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)

    def _run(self, calls: list) -> list:
        return [fn(**kwargs) for fn, kwargs in calls]

    def reset(self, *, seed: int | list[int] | None = None, options: dict | list[dict] | None = None):
        calls = [
            (env.reset, {"seed": s, "options": o})
            for env, s, o in zip(self.envs, self._seeds(seed), self._options(options), strict=True)
        ]
        results = self._run(calls)
        return _stack([r[0] for r in results]), merge_infos(
            [_pick(r[1], self.info_keys) for r in results], self.info_keys
        )

    def step(self, actions: np.ndarray):
        calls = [
            (functools.partial(_step_env, env, keys=self.info_keys), {"action": a})
            for env, a in zip(self.envs, actions, strict=True)
        ]
        results = self._run(calls)
        obs = _stack([r[0] for r in results])
        rewards = np.array([r[1] for r in results], dtype=np.float64)
        terminated = np.array([r[2] for r in results], dtype=bool)
        truncated = np.array([r[3] for r in results], dtype=bool)
        infos = self._step_infos([r[4] for r in results], [r[5] for r in results])
        return obs, rewards, terminated, truncated, infos

    def close_extras(self, **kwargs):
        self._run([(env.close, {}) for env in self.envs])


class ThreadedVectorEnv(SyncVectorEnv):
    """N envs in this process, each on its own thread (mode="threads")."""

    def __init__(self, env_fns: Sequence[Callable], info_keys=(), seed: int | None = None):
        # One thread per env, always the same one: an OpenGL context (depth_backend="gl") may only be
        # current on one thread, and MuJoCo's ray casts and steps release the GIL on any thread.
        self._threads = [ThreadPoolExecutor(max_workers=1) for _ in env_fns]
        super().__init__(env_fns, info_keys, seed)

    def _run(self, calls: list) -> list:
        futures = [pool.submit(fn, **kwargs) for pool, (fn, kwargs) in zip(self._threads, calls, strict=True)]
        return [f.result() for f in futures]

    def close_extras(self, **kwargs):
        super().close_extras(**kwargs)
        for pool in self._threads:
            pool.shutdown(wait=True)


# --- env factories ---------------------------------------------------------------------------------------
def make_single_env(env_id: str, env_kwargs: dict, wrappers: Sequence[Callable] = ()):
    """Picklable env constructor (spawned workers import `tasks` here, which registers the ids).

    `wrappers`: picklable callables applied in order to the bare env (e.g. a wrapper class)."""
    import commnav.tasks  # noqa: F401

    env = gym.make(env_id, **env_kwargs).unwrapped
    for wrap in wrappers:
        env = wrap(env)
    return env


def env_factory(env_id: str = "CommNav-v0", wrappers: Sequence[Callable] = (), **env_kwargs) -> Callable:
    """A picklable zero-argument factory of one env (what `make_vector_env(env_fns=...)` takes)."""
    return functools.partial(make_single_env, env_id, env_kwargs, tuple(wrappers))


def make_vector_env(
    num_envs: int | None = None,
    env_id: str = "CommNav-v0",
    mode: str = "threads",
    seed: int | None = 0,
    workers: int | None = None,
    info_keys: Sequence[str] = (),
    env_fns: Sequence[Callable] | None = None,
    main_block: bool = False,
    **env_kwargs,
) -> CommNavVectorEnv:
    """A CommNav vector env (module doc): `num_envs` copies of `env_id` built with `env_kwargs`, or the
    envs `env_fns` build. `workers`: blocks of envs of mode="processes" (default min(num_envs, cpu
    count)), each stepped by a worker process, or with `main_block` the first one by this process."""
    if main_block and mode != "processes":
        raise ValueError(f'main_block=True is an option of mode="processes" (got mode={mode!r}): drop it')
    if env_fns is None:
        if num_envs is None or num_envs < 1:
            raise ValueError(f"num_envs must be >= 1 (got {num_envs}): how many envs to step together")
        env_fns = [env_factory(env_id, **env_kwargs) for _ in range(num_envs)]
    else:
        if env_kwargs:
            raise ValueError(
                f"env kwargs {sorted(env_kwargs)} given with env_fns: the factories build the envs, "
                "so put the kwargs into them (tasks.vector.env_factory(env_id, **kwargs))"
            )
        env_fns = list(env_fns)
        if num_envs is not None and num_envs != len(env_fns):
            raise ValueError(f"num_envs={num_envs} but {len(env_fns)} env_fns: give one or make them agree")
    if mode == "threads":
        return ThreadedVectorEnv(env_fns, info_keys, seed)
    if mode == "sync":
        return SyncVectorEnv(env_fns, info_keys, seed)
    if mode == "processes":
        return ProcessVectorEnv(env_fns, workers, info_keys, seed, main_block=main_block)
    raise ValueError(f"unknown vector mode {mode!r}: choose one of {', '.join(VECTOR_MODES)}")


def make_vec_entry(num_envs: int = 1, env_id: str = "CommNav-v0", **kwargs) -> CommNavVectorEnv:
    """The registered `vector_entry_point` (`gym.make_vec(id, num_envs=N, mode=..., info_keys=..., ...)`):
    every kwarg goes to `make_vector_env`; gymnasium's `max_episode_steps` is the task horizon."""
    return make_vector_env(num_envs, env_id, **kwargs)


class DropInfo(gym.Wrapper):
    """Returns empty infos. gymnasium's AsyncVectorEnv stacks every info key into one typed array, and
    CommNav's episode-log values are None until they happen (a first message step) and ints after: two
    envs at different points of their episodes cannot be stacked (TypeError in step_wait). The baseline
    moves no infos, like a CommNav vector env without `info_keys`."""

    def reset(self, **kwargs):
        obs, _ = self.env.reset(**kwargs)
        return obs, {}

    def step(self, action):
        obs, reward, terminated, truncated, _ = self.env.step(action)
        return obs, reward, terminated, truncated, {}


def gymnasium_async_vector_env(num_envs: int, env_id: str = "CommNav-v0", **env_kwargs) -> VectorEnv:
    """gymnasium's AsyncVectorEnv over CommNav (shared-memory observations, spawn): a benchmark baseline,
    not a CommNav vector env; its envs return no infos (`DropInfo`)."""
    fns = [env_factory(env_id, wrappers=(DropInfo,), **env_kwargs) for _ in range(num_envs)]
    return gym.vector.AsyncVectorEnv(
        fns, autoreset_mode=AutoresetMode.SAME_STEP, context="spawn", shared_memory=True
    )


# --- processes ---------------------------------------------------------------------------------------
#: Shared-memory bytes per env and info key: an `info_keys` value that a numeric column holds and that
#: fits (a number, a flag, a small array such as a teacher action) travels there; anything else (an
#: object, a bigger array, a value whose type changed) is pickled through the pipe for that env and step.
INFO_SLOT_BYTES = 64
# Where an env's info_keys value went this step (one byte per env and key, in shared memory).
_ABSENT, _IN_SLOT, _PICKLED = 0, 1, 2
# Worker -> main message heads: nothing rare this step / a pickled (layouts, rare entries) / a traceback.
_OK, _PAYLOAD, _ERROR = b"0", b"1", b"E"


def _shared_keys(space: gym.spaces.Dict) -> list[str]:
    """Observation keys that travel through shared memory (fixed-shape arrays); others are pickled."""
    return [k for k, sub in space.spaces.items() if isinstance(sub, gym.spaces.Box)]


def _views(buffers: dict, space: gym.spaces.Dict, num_envs: int) -> dict[str, np.ndarray]:
    """numpy views (num_envs, ...) onto the shared buffers."""
    return {
        k: np.frombuffer(buf, dtype=space[k].dtype).reshape((num_envs, *space[k].shape))
        for k, buf in buffers.items()
    }


def _slot_layout(value) -> tuple | None:
    """(type, dtype, shape) of an info value that gets a numeric column (gymnasium's rule, `_empty_column`)
    and fits a slot, else None (pickled)."""
    if isinstance(value, bool | np.bool_ | int | float | np.number):
        arr = np.asarray(value)
    elif isinstance(value, np.ndarray):
        arr = value
    else:
        return None
    if arr.dtype.hasobject or arr.nbytes > INFO_SLOT_BYTES:
        return None
    return type(value), arr.dtype, arr.shape


def _fits(value, layout: tuple) -> bool:
    """Whether `value` is stored exactly by a slot of `layout` (same type, and dtype/shape for arrays)."""
    kind, dtype, shape = layout
    if type(value) is not kind:
        return False
    if kind is np.ndarray:
        return value.dtype == dtype and value.shape == shape
    if kind is int:  # a Python int's dtype depends on its size
        return -(2**63) <= value < 2**63
    return True


def _typed_slots(slots: np.ndarray, layout: tuple) -> np.ndarray:
    """(rows, *shape) view of `layout`'s dtype onto (rows, INFO_SLOT_BYTES) uint8 slots."""
    _, dtype, shape = layout
    return slots[:, : dtype.itemsize * int(np.prod(shape))].view(dtype).reshape((len(slots), *shape))


class _Block:
    """A contiguous block of envs (global indices first .. first + len(envs) - 1) stepped in turn by one
    process, their results written into the shared memory: what a worker process runs, and what the
    main process runs for its own block (`ProcessVectorEnv(main_block=True)`). `step()` and `reset()`
    return None, or the rare part of the answer: (new slot layouts, rare entries)."""

    def __init__(
        self,
        envs: list,
        first: int,
        buffers: dict,
        results,
        info_buffers: dict,
        num_envs: int,
        info_keys: tuple[str, ...],
    ):
        self.envs, self.first, self.info_keys = envs, first, info_keys
        n = len(envs)
        space = envs[0].observation_space
        obs_views = _views(buffers, space, num_envs)
        # Per env, its rows of every shared observation array: the step loop only copies into them.
        self._obs_rows = [[(k, view[first + i]) for k, view in obs_views.items()] for i in range(n)]
        self._pickled_obs = [k for k in space.spaces if k not in obs_views]
        self._rewards = np.frombuffer(results["reward"], dtype=np.float64)
        self._terms = np.frombuffer(results["terminated"], dtype=np.bool_)
        self._truncs = np.frombuffer(results["truncated"], dtype=np.bool_)
        actions = np.frombuffer(results["action"], dtype=np.float64).reshape(num_envs, -1)
        self._act_rows = [actions[first + i] for i in range(n)]
        self._codes = {k: np.frombuffer(info_buffers[k][0], dtype=np.uint8) for k in info_keys}
        self._slots = {
            k: np.frombuffer(info_buffers[k][1], dtype=np.uint8).reshape(num_envs, INFO_SLOT_BYTES)[
                first : first + n
            ]
            for k in info_keys
        }
        self._layouts: dict = {}
        self._typed: dict = {}
        self._new_layouts: dict = {}
        self._rare: list = []

    def step(self) -> tuple | None:
        """Step every env with its action row (SAME_STEP auto-reset, as `_step_env`)."""
        first, keys = self.first, self.info_keys
        rewards, terms, truncs, publish = self._rewards, self._terms, self._truncs, self._publish
        for i, (env, action) in enumerate(zip(self.envs, self._act_rows, strict=True)):
            obs, reward, terminated, truncated, info = env.step(action)
            final = None
            if terminated or truncated:
                final = (obs, _final_entry(info, keys))
                obs, info = env.reset()
            rewards[first + i] = float(reward)
            terms[first + i] = bool(terminated)
            truncs[first + i] = bool(truncated)
            publish(i, obs, info, final)
        return self._answer()

    def reset(self, calls: list[dict]) -> tuple | None:
        for i, env in enumerate(self.envs):
            obs, info = env.reset(**calls[i])
            self._publish(i, obs, info, None)
        return self._answer()

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def _publish(self, i: int, obs: dict, info: dict, final) -> None:
        """Env i's observation and info_keys values into shared memory; rare parts into `_rare`."""
        for k, row in self._obs_rows[i]:
            row[...] = obs[k]
        row_i = self.first + i
        picked = None
        for k in self.info_keys:
            code = self._codes[k]
            if k not in info:
                code[row_i] = _ABSENT
                continue
            value = info[k]
            layout = self._layouts.get(k)
            if layout is None:
                layout = _slot_layout(value)
                if layout is not None:  # the first slot-able value fixes this block's layout
                    self._layouts[k] = self._new_layouts[k] = layout
                    self._typed[k] = _typed_slots(self._slots[k], layout)
            if layout is not None and _fits(value, layout):
                self._typed[k][i] = value
                code[row_i] = _IN_SLOT
            else:
                code[row_i] = _PICKLED
                if picked is None:
                    picked = {}
                picked[k] = value
        extra = {k: obs[k] for k in self._pickled_obs} if self._pickled_obs else None
        if picked is not None or extra is not None or final is not None:
            self._rare.append((i, extra, picked, final))

    def _answer(self) -> tuple | None:
        if not (self._rare or self._new_layouts):
            return None
        out = (dict(self._new_layouts), list(self._rare))
        self._new_layouts.clear()
        self._rare.clear()
        return out


def _process_worker(
    pipe,
    env_fns: list,
    first: int,
    buffers: dict,
    results,
    info_buffers: dict,
    num_envs: int,
    info_keys: tuple[str, ...],
) -> None:
    """Owns envs first .. first + len(env_fns) - 1 (a `_Block`); answers b"s" (step), b"r" + pickled
    kwargs (reset), b"c" (close). Step results go to shared memory; the answer is b"0" unless something
    rare (a finished episode, a pickled info value or observation entry, a new info slot layout) must
    travel."""
    block = None
    try:
        block = _Block([fn() for fn in env_fns], first, buffers, results, info_buffers, num_envs, info_keys)
        pipe.send_bytes(_OK)  # ready
        dumps, highest = pickle.dumps, pickle.HIGHEST_PROTOCOL
        while True:
            message = pipe.recv_bytes()
            command = message[:1]
            if command == b"s":
                answer = block.step()
            elif command == b"r":
                answer = block.reset(pickle.loads(message[1:]))
            elif command == b"c":
                break
            else:
                continue
            pipe.send_bytes(_OK if answer is None else _PAYLOAD + dumps(answer, protocol=highest))
    except (KeyboardInterrupt, EOFError):
        pass
    except Exception:  # noqa: BLE001 - sent to the main process, which raises it there
        pipe.send_bytes(_ERROR + traceback.format_exc().encode())
    finally:
        if block is not None:
            block.close()


def _check_picklable(env_fns: list) -> None:
    try:
        pickle.dumps(env_fns)
    except Exception as exc:
        raise ValueError(
            f"env_fns cannot be pickled ({type(exc).__name__}: {exc}): mode='processes' sends them to "
            "spawned workers; build them with tasks.vector.env_factory (or a functools.partial of a "
            "module-level function), not a lambda or a local function"
        ) from None


class ProcessVectorEnv(CommNavVectorEnv):
    """N envs in W blocks (N / W each, stepped in turn), each block in a spawned worker process, SAME_STEP
    auto-reset. With `main_block=True` the main process steps the first block itself while the W - 1
    workers step theirs, instead of idling until they answer: one process fewer for the cores, and the
    main process's wake-up no longer sits between the workers' steps (module doc).

    Observations (their Box entries), rewards, flags and the `info_keys` values that fit a numeric slot
    (`INFO_SLOT_BYTES`) come back through shared memory; per step each worker gets one 1-byte command and
    answers 1 byte, plus a pickle only for rare parts: final observations/infos of finished episodes,
    info values that are not numbers/small arrays, non-array observation entries (language-mode
    utterances).
    """

    def __init__(
        self,
        env_fns: list,
        workers: int | None = None,
        info_keys: Sequence[str] = (),
        seed: int | None = None,
        main_block: bool = False,
    ):
        self._closed = True  # until the workers exist (close() is safe on a half-built env)
        self._pipes, self._procs = [], []
        self._remote: list[int] = []  # the block each pipe's worker steps
        self._main: _Block | None = None  # main_block: the block this process steps
        if getattr(mp.current_process(), "_inheriting", False):
            # A spawned worker importing an unguarded main script: fail here, before building a probe env.
            raise MainGuardError(f"a worker process tried to build a vector env: {MAIN_GUARD_HINT}")
        self._init_contract(len(env_fns), info_keys, seed)
        if self.num_envs < 1:
            raise ValueError("a vector env needs at least one env")
        _check_picklable(env_fns)
        n = self.num_envs
        workers = min(n, workers or os.cpu_count() or 1)
        ctx = mp.get_context("spawn")
        # Contiguous blocks of envs per worker.
        bounds = [round(w * n / workers) for w in range(workers + 1)]
        self._closed = False
        self._results = {
            "reward": ctx.RawArray("b", 8 * n),
            "terminated": ctx.RawArray("b", n),
            "truncated": ctx.RawArray("b", n),
        }
        # Per info key: one "where did it go" byte per env and a slot of INFO_SLOT_BYTES per env.
        self._info_buffers = {
            k: (ctx.RawArray("b", n), ctx.RawArray("b", n * INFO_SLOT_BYTES)) for k in self.info_keys
        }
        # The spaces size the shared memory, so one env is built here first (as AsyncVectorEnv does).
        probe = env_fns[0]()
        space, action_space = probe.observation_space, probe.action_space
        if not main_block:
            probe.close()
        adim = int(np.prod(action_space.shape))
        self._results["action"] = ctx.RawArray("b", 8 * n * adim)
        self._buffers = {
            k: ctx.RawArray("b", n * int(np.prod(space[k].shape)) * space[k].dtype.itemsize)
            for k in _shared_keys(space)
        }
        try:
            for w in range(1 if main_block else 0, workers):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_process_worker,
                    daemon=True,
                    args=(
                        child,
                        env_fns[bounds[w] : bounds[w + 1]],
                        bounds[w],
                        self._buffers,
                        self._results,
                        self._info_buffers,
                        n,
                        self.info_keys,
                    ),
                )
                proc.start()
                child.close()
                self._pipes.append(parent)
                self._procs.append(proc)
                self._remote.append(w)
            self._bounds = bounds
            if main_block:  # the probe is its first env (built by the same factory)
                envs = [probe, *(fn() for fn in env_fns[1 : bounds[1]])]
                args = (self._buffers, self._results, self._info_buffers, n, self.info_keys)
                self._main = _Block(envs, 0, *args)
            for j in range(len(self._pipes)):
                self._receive_first(j)
        except BaseException:
            if main_block and self._main is None:
                probe.close()
            self.close()
            raise
        self.single_observation_space = space
        self.single_action_space = action_space
        self.observation_space = batch_space(space, n)
        self.action_space = batch_space(action_space, n)
        self._obs = _views(self._buffers, space, n)
        self._obs_order = list(space.spaces)
        self._rewards = np.frombuffer(self._results["reward"], dtype=np.float64)
        self._terms = np.frombuffer(self._results["terminated"], dtype=np.bool_)
        self._truncs = np.frombuffer(self._results["truncated"], dtype=np.bool_)
        self._actions = np.frombuffer(self._results["action"], dtype=np.float64).reshape(n, adim)
        self._pickled = [k for k in space.spaces if k not in self._obs]
        self._codes = {k: np.frombuffer(c, dtype=np.uint8) for k, (c, _) in self._info_buffers.items()}
        self._slots = {
            k: np.frombuffer(s, dtype=np.uint8).reshape(n, INFO_SLOT_BYTES)
            for k, (_, s) in self._info_buffers.items()
        }
        # Per worker, per info key: the slot layout it announced, and a typed view of its block's slots.
        self._layouts: list[dict] = [{} for _ in range(workers)]
        self._typed: list[dict] = [{} for _ in range(workers)]
        self._full: dict = {}  # info key -> typed view of all slots, once every worker has one layout

    def _receive_first(self, j: int) -> None:
        """Worker j's ready message; a worker that died before it (no error sent) raises MainGuardError."""
        try:
            self._receive(j)
        except (EOFError, ConnectionError):
            self._procs[j].join(timeout=10)
            raise MainGuardError(
                f"vector env worker {j} exited while starting (exit code {self._procs[j].exitcode}): "
                f"{MAIN_GUARD_HINT}"
            ) from None

    def _receive(self, j: int) -> list | None:
        """Worker j's answer: None, or its rare entries (local index, obs extra, pickled infos, final)."""
        message = self._pipes[j].recv_bytes()
        head = message[:1]
        if head == _OK:
            return None
        if head == _ERROR:
            self.close()
            raise RuntimeError(f"a ProcessVectorEnv worker failed:\n{message[1:].decode()}")
        return self._absorb(self._remote[j], pickle.loads(message[1:]))

    def _absorb(self, w: int, answer: tuple) -> list:
        """Block w's (new slot layouts, rare entries): the layouts are recorded, the entries returned."""
        new_layouts, rare = answer
        if new_layouts:
            a, b = self._bounds[w], self._bounds[w + 1]
            for k, layout in new_layouts.items():
                self._layouts[w][k] = layout
                self._typed[w][k] = _typed_slots(self._slots[k][a:b], layout)
                if all(lay.get(k) == layout for lay in self._layouts):  # one view over all envs' slots
                    self._full[k] = _typed_slots(self._slots[k], layout)
        return rare

    def _run_main_block(self, command: str, *args) -> list | None:
        """The main process's own block (main_block): step or reset it; its rare entries."""
        if self._main is None:
            return None
        try:
            answer = getattr(self._main, command)(*args)
        except BaseException:
            self.close()
            raise
        if answer is None:
            return None
        # Through pickle as a worker's answer comes: final observations and info values are copies,
        # whatever the env keeps doing with its own objects.
        return self._absorb(0, pickle.loads(pickle.dumps(answer, protocol=pickle.HIGHEST_PROTOCOL)))

    def _collect(self, own: list | None = None) -> tuple[dict, dict, list]:
        """After a command: (observations, info_keys columns + masks, rare entries by global env index);
        `own`: the main block's rare entries."""
        rare: dict = {}
        answers = [(0, own)] if own else []
        answers += [(self._remote[j], self._receive(j)) for j in range(len(self._pipes))]
        for w, entries in answers:
            if entries:
                a = self._bounds[w]
                for i, *entry in entries:
                    rare[a + i] = entry
        obs = {}
        for k in self._obs_order:
            if k in self._obs:
                obs[k] = self._obs[k].copy()  # a copy: the buffers change next step
            else:
                obs[k] = _stack([rare[i][0][k] for i in range(self.num_envs)])
        return obs, self._columns(rare), rare

    def _columns(self, rare: dict) -> dict:
        """The info_keys columns (gymnasium's rule, as `merge_infos`) from the slots and pickled values."""
        n = self.num_envs
        out: dict = {}
        for k in self.info_keys:
            full = self._full.get(k)
            if full is not None and (self._codes[k] == _IN_SLOT).all():  # the common case: one copy
                out[k], out["_" + k] = full.copy(), np.ones(n, dtype=bool)
                continue
            codes = self._codes[k].copy()
            present = codes != _ABSENT
            if not present.any():
                continue
            first = int(np.argmax(present))
            if codes[first] == _IN_SLOT:
                _, dtype, shape = self._layouts[self._worker_of(first)][k]
                col = np.zeros((n, *shape), dtype=dtype)
            else:
                col = _empty_column(rare[first][1][k], n)
            for w, typed in enumerate(self._typed):
                if k not in typed:
                    continue
                a, b = self._bounds[w], self._bounds[w + 1]
                sel = np.flatnonzero(codes[a:b] == _IN_SLOT)
                if not len(sel):
                    continue
                if col.dtype == object:  # a column of objects: each value as the env returned it
                    kind = self._layouts[w][k][0]
                    for j in sel:
                        col[a + j] = np.array(typed[k][j]) if kind is np.ndarray else kind(typed[k][j])
                else:
                    col[a + sel] = typed[k][sel]
            for i in np.flatnonzero(codes == _PICKLED):
                col[i] = rare[i][1][k]
            out[k], out["_" + k] = col, present
        return out

    def _worker_of(self, i: int) -> int:
        """The block env i belongs to."""
        return next(w for w in range(len(self._bounds) - 1) if i < self._bounds[w + 1])

    def reset(self, *, seed: int | list[int] | None = None, options: dict | list[dict] | None = None):
        calls = [
            {"seed": s, "options": o} for s, o in zip(self._seeds(seed), self._options(options), strict=True)
        ]
        for w, pipe in zip(self._remote, self._pipes, strict=True):
            pipe.send_bytes(b"r" + pickle.dumps(calls[self._bounds[w] : self._bounds[w + 1]]))
        own = self._run_main_block("reset", calls[: self._bounds[1]])
        obs, infos, _ = self._collect(own)
        return obs, infos

    def step(self, actions: np.ndarray):
        self._actions[:] = np.asarray(actions, dtype=np.float64).reshape(self._actions.shape)
        for pipe in self._pipes:
            pipe.send_bytes(b"s")
        own = self._run_main_block("step")  # while the workers step theirs
        obs, infos, rare = self._collect(own)
        n = self.num_envs
        final_obs, final_info = [None] * n, [None] * n
        ended = np.zeros(n, dtype=bool)
        for i, (_, _, final) in rare.items():
            if final is not None:
                final_obs[i], final_info[i] = final
                ended[i] = True
        infos["final_obs"], infos["final_info"], infos["_final_info"] = final_obs, final_info, ended
        return obs, self._rewards.copy(), self._terms.copy(), self._truncs.copy(), infos

    def close_extras(self, **kwargs):
        if self._closed:
            return
        self._closed = True
        if self._main is not None:
            self._main.close()
        for pipe in self._pipes:
            try:
                pipe.send_bytes(b"c")
            except (BrokenPipeError, OSError):
                pass
        for proc in self._procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
        for pipe in self._pipes:
            pipe.close()
