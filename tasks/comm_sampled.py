"""The crowd-only simulator: communication instances without a robot, sensors or physics.

`CrowdOnly` runs one house's crowd (`tasks.humans.HumanCrowd` on its nav grid and geodesic) and applies
the communication rules to every (speaker, target) pair at once: `tasks.comm.CommState.update` /
`message` (docs/TASK.md §5) and the line of sight (MuJoCo's `mj_ray` against the structure geoms at eye
height, `tasks.sensors.line_of_sight`), compiled here with the same arithmetic. An instance therefore
equals what the env's robot would have received in the same episode with the robot parked (every human
ignores it, so the crowd is the same): `tasks.comm_data.replay_sampled` checks it in the real env.
`commnav collect --mode sampled` (eval/collect.py) cuts the work into chunks and writes the shards; this
module is the simulation alone, beside the rules it transcribes, reading them through their public names
(`tasks.comm.FOV_EDGE_EPS`, `tasks.column_cast.ray_geom` / `ray_excluded`, `tasks.sensors.STRUCTURE_MASK`,
`HumanCrowd.state_rows` / `tasks.humans.POSE_COLUMNS`).
"""

from __future__ import annotations

import math

import mujoco
import numba
import numpy as np

from commnav.scenes import config as scene_cfg
from commnav.scenes.geodesic import GeodesicService
from commnav.tasks import comm_data as cd
from commnav.tasks.column_cast import ray_excluded, ray_geom  # mj_ray arithmetic, transcribed there
from commnav.tasks.comm import FOV_EDGE_EPS
from commnav.tasks.humans import POSE_COLUMNS, HumanCrowd
from commnav.tasks.sensors import STRUCTURE_MASK

__all__ = ["NO_ROBOT", "CrowdOnly", "line_of_sight_kernel", "sampled_episode", "structure_geometry"]

#: Where the crowd-only simulation "parks" the robot: every human ignores it, so it is never read.
NO_ROBOT = (1.0e6, 1.0e6)
#: The episode of a sampled instance (``episode`` = its seed): tasks.comm_data's, re-exported.
sampled_episode = cd.sampled_episode

# The crowd's own state rows are read in place (`HumanCrowd.state_rows`): its published copies
# (positions, yaws) cost 15% of a sampled step. Same float64 values.
_PX, _PY, _YAW = POSE_COLUMNS


#: Crowd state columns recorded per step (positions and yaw are the first of them) and steps per kernel call.
_REC = max(_PX, _PY, _YAW) + 1
_BLOCK = 100


@numba.njit(cache=True, nogil=True)
def line_of_sight_kernel(gtype, xpos, xmat, size, ax, ay, bx, by, z):
    """`tasks.sensors.line_of_sight` (mj_ray, structure geoms) for a level segment at height z."""
    w0, w1 = bx - ax, by - ay
    if w0 == 0.0 and w1 == 0.0:
        return True
    for g in range(gtype.shape[0]):
        x = ray_geom(gtype[g], xpos, xmat, size, g, ax, ay, z, w0, w1, 0.0)
        if 0.0 <= x < 1.0:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _comm_update(F, path, head, seen, x_t, loc, dirs, range2, cos_fov, edge_eps, geo, eye):
    """`CommState.update` for every (speaker i, target t) pair at once; returns the new ring head.

    F: the crowd's state rows (positions and yaws at columns _PX, _PY, _YAW of tasks.humans)."""
    gtype, xpos, xmat, size = geo
    n, plen = path.shape[0], path.shape[1]
    pos = F[:, _PX : _PY + 1]
    yaw = F[:, _YAW]
    head = (head + 1) % plen
    for i in range(n):
        path[i, head, 0] = pos[i, 0]
        path[i, head, 1] = pos[i, 1]
        path[i, head, 2] = 0.0
    for t in range(n):
        tx, ty = pos[t, 0], pos[t, 1]
        hx, hy = math.cos(yaw[t]), math.sin(yaw[t])
        for i in range(n):
            if i == t:
                continue
            dx, dy = tx - pos[i, 0], ty - pos[i, 1]
            d2 = dx * dx + dy * dy
            if d2 <= range2:
                yi = yaw[i]
                ahead = math.cos(yi) * dx + math.sin(yi) * dy
                if ahead >= math.sqrt(d2) * cos_fov - edge_eps and line_of_sight_kernel(
                    gtype, xpos, xmat, size, pos[i, 0], pos[i, 1], tx, ty, eye
                ):
                    seen[i, t] = 1
                    x_t[i, t] = 0
                    loc[i, t, 0], loc[i, t, 1], loc[i, t, 2] = tx, ty, 0.0
                    dirs[i, t, 0], dirs[i, t, 1], dirs[i, t, 2] = hx, hy, 0.0
                    continue
            if seen[i, t]:
                x_t[i, t] += 1
    return head


@numba.njit(cache=True, nogil=True)
def _emit(F, path, head, seen, x_t, loc, dirs, step, out, at, limit, quota):
    """`CommState.message` + the true target, every (speaker, target) pair, into rows at.. of out; a pair
    whose class (x_h) has no ``quota`` left is skipped."""
    pos = F[:, _PX : _PY + 1]
    yaw = F[:, _YAW]
    o_h, o_t, o_l, o_d, o_p, o_tg, o_step, o_spk, o_tid, o_sp, o_tp = out
    n, plen = path.shape[0], path.shape[1]
    for t in range(n):
        for i in range(n):
            if i == t:
                continue
            if at >= limit:
                return at
            if quota[seen[i, t]] <= 0:
                continue
            quota[seen[i, t]] -= 1
            ox, oy, yi = path[i, head, 0], path[i, head, 1], yaw[i]
            c, s = math.cos(yi), math.sin(yi)
            o_h[at] = seen[i, t]
            o_t[at] = x_t[i, t]
            if seen[i, t]:
                dx, dy = loc[i, t, 0] - ox, loc[i, t, 1] - oy
                o_l[at, 0], o_l[at, 1], o_l[at, 2] = c * dx + s * dy, c * dy - s * dx, loc[i, t, 2]
                dx, dy = dirs[i, t, 0] - 0.0, dirs[i, t, 1] - 0.0
                o_d[at, 0], o_d[at, 1], o_d[at, 2] = c * dx + s * dy, c * dy - s * dx, dirs[i, t, 2]
            else:
                for k in range(3):
                    o_l[at, k] = 0.0
                    o_d[at, k] = 0.0
            for j in range(plen):
                q = (head + 1 + j) % plen
                dx, dy = path[i, q, 0] - ox, path[i, q, 1] - oy
                o_p[at, j, 0], o_p[at, j, 1], o_p[at, j, 2] = c * dx + s * dy, c * dy - s * dx, path[i, q, 2]
            dx, dy = pos[t, 0] - ox, pos[t, 1] - oy
            o_tg[at, 0], o_tg[at, 1], o_tg[at, 2] = c * dx + s * dy, c * dy - s * dx, 0.0
            o_step[at] = step
            o_spk[at] = i
            o_tid[at] = t
            o_sp[at, 0], o_sp[at, 1], o_sp[at, 2] = ox, oy, yi
            o_tp[at, 0], o_tp[at, 1], o_tp[at, 2] = pos[t, 0], pos[t, 1], yaw[t]
            at += 1
    return at


@numba.njit(cache=True, nogil=True)
def _comm_block(
    rec, block, t0, every, path, head, seen, x_t, loc, dirs, range2, cos_fov, edge_eps, geo, eye, out, at,
    limit, quota,
):  # fmt: skip
    """Steps t0 + 1 .. t0 + block of an episode: rec[b] holds the crowd's state rows (the first _REC
    columns) after step t0 + 1 + b; the comm rules of each step, and the instances of every sample step.
    ``head`` (1-element array) is the path ring's head, carried between blocks."""
    h = head[0]
    for b in range(block):
        t = t0 + 1 + b
        h = _comm_update(rec[b], path, h, seen, x_t, loc, dirs, range2, cos_fov, edge_eps, geo, eye)
        if t % every == 0:
            at = _emit(rec[b], path, h, seen, x_t, loc, dirs, t, out, at, limit, quota)
    head[0] = h
    return at


@numba.njit(cache=True, nogil=True)
def _all_seen(seen) -> bool:
    n = seen.shape[0]
    for i in range(n):
        for t in range(n):
            if i != t and seen[i, t] == 0:
                return False
    return True


def structure_geometry(scene) -> tuple[np.ndarray, ...]:
    """(type, xpos, xmat, size) of the geoms `line_of_sight` tests (structure group, mj_ray's rules),
    from the house's arena alone (house.xml: the robot and humans are never structure)."""
    model = mujoco.MjModel.from_xml_path(str(scene.house_xml_path))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    keep = [g for g in range(model.ngeom) if not ray_excluded(model, g, STRUCTURE_MASK, -1)]
    return (
        np.ascontiguousarray(model.geom_type[keep], dtype=np.int32),
        np.ascontiguousarray(data.geom_xpos[keep], dtype=np.float64),
        np.ascontiguousarray(data.geom_xmat[keep], dtype=np.float64),
        np.ascontiguousarray(model.geom_size[keep], dtype=np.float64),
    )


class CrowdOnly:
    """Sampled mode in one house: the crowd, the compiled comm rules, no robot."""

    def __init__(self, scene, cfg):
        self.scene, self.cfg = scene, cfg
        self.geodesic = GeodesicService(scene.navgrid)
        self.crowd = HumanCrowd(scene.navgrid, self.geodesic, scene.boxes, cfg)
        self.geo = structure_geometry(scene)
        n, plen = cfg.num_humans, cfg.path_length
        self.path = np.zeros((n, plen, 3))
        self.seen = np.zeros((n, n), dtype=np.uint8)
        self.x_t = np.zeros((n, n), dtype=np.int64)
        self.loc = np.zeros((n, n, 3))
        self.dirs = np.zeros((n, n, 3))
        self.rec = np.zeros((_BLOCK, n, _REC))  # the crowd's recorded state rows, one block of steps
        self.range2 = cfg.sight_range**2  # as CommState computes them
        self.cos_fov = math.cos(math.radians(cfg.sight_half_fov_deg))
        self.eye, self.edge_eps = float(scene_cfg.HUMAN_EYE_HEIGHT), float(FOV_EDGE_EPS)

    def run(self, seed: int, every: int, arrays: dict, at: int, limit: int, house: int, quota=None) -> int:
        """Simulate episode ``seed`` and write its instances into arrays[at:limit]; returns the new at.

        ``quota`` (int64 [x_h = 0 slots, x_h = 1 slots] left in the chunk, decremented) keeps only the
        instances of a class with slots left (``--xh0-share``); None: every instance, in order.
        """
        cfg = self.cfg
        n = cfg.num_humans
        ep = sampled_episode(self.scene, self.geodesic, cfg, seed)
        starts = np.array(ep.human_starts, dtype=np.float64)
        self.crowd.reset(
            starts[:, :2],
            starts[:, 2],
            np.random.default_rng(ep.human_seed),
            np.ones(len(starts), dtype=bool),
        )
        self.path[:] = 0.0
        self.path[:, :, :2] = starts[:, None, :2]
        head = np.array([cfg.path_length - 1], dtype=np.int64)
        self.seen[:] = 0
        self.x_t[:] = 0
        self.loc[:] = 0.0
        self.dirs[:] = 0.0
        out = tuple(
            arrays[k]
            for k in ("x_h", "x_t", "x_l", "x_d", "x_p", "target", "step", "speaker", "target_id")
            + ("speaker_pose", "target_pose")
        )
        unlimited = quota is None
        if unlimited:
            quota = np.array([limit, limit], dtype=np.int64)
            # Every sample gives all n (n - 1) pairs: the steps this chunk still needs are known.
            last = min(cfg.max_episode_steps, every * -(-(limit - at) // (n * (n - 1))))
        else:
            last = cfg.max_episode_steps
        first = at
        crowd = self.crowd
        F = crowd.state_rows  # read in place (see _PX above)
        rec = self.rec
        step = crowd.step
        t = 0
        # The crowd steps in Python (RVO2); its poses are recorded and the comm rules run compiled over a
        # block of steps at once (a kernel call per step cost more than the rules themselves).
        while t < last and at < limit:
            block = min(_BLOCK, last - t)
            for b in range(block):
                step(NO_ROBOT, (0.0, 0.0))
                rec[b] = F[:, :_REC]
            at = _comm_block(
                rec, block, t, every, self.path, head, self.seen, self.x_t, self.loc, self.dirs,
                self.range2, self.cos_fov, self.edge_eps, self.geo, self.eye, out, at, limit, quota,
            )  # fmt: skip
            t += block
            if not unlimited and quota[1] <= 0 and _all_seen(self.seen):
                break  # every pair has met: this episode has no x_h = 0 instance left
        arrays["house"][first:at] = house
        arrays["episode"][first:at] = seed
        return at
