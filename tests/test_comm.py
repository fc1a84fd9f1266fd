"""Communication state S, query trigger, masks, encoding and the geometric estimate (tasks/comm.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from commnav.tasks.comm import (
    MASK_NAMES,
    CommState,
    MessageLayout,
    QueryTrigger,
    apply_mask,
    comm_error,
    encode_message,
    facing_cos,
    geometric_estimate,
    kept_path,
    message_layout,
    parse_mask,
    to_egocentric,
    to_world,
)
from commnav.tasks.config import TaskConfig

CFG = TaskConfig()
LAYOUT = message_layout(CFG)
SPEAKER, TARGET = 0, 1
EAST = np.array([1.0, 0.0, 0.0])


def always(_i):
    return True


def never(_i):
    return False


def poses(speaker_xy, target_xy, speaker_yaw=0.0, target_yaw=0.0):
    pos = np.array([[speaker_xy[0], speaker_xy[1], 0.0], [target_xy[0], target_xy[1], 0.0]])
    return pos, np.array([speaker_yaw, target_yaw])


def fresh(speaker_xy=(0.0, 0.0), target_xy=(20.0, 0.0), speaker_yaw=0.0):
    s = CommState(2, TARGET, CFG)
    s.reset(*poses(speaker_xy, target_xy, speaker_yaw))
    return s


# --- frames -------------------------------------------------------------------------------------------
def test_egocentric_frame_axes_and_inverse():
    # Agent at (1, 2) facing +y (yaw 90 deg): world +y is its forward (+x), world -x its left (+y).
    ego = to_egocentric([[1.0, 5.0, 0.3], [0.0, 2.0, 0.0]], (1.0, 2.0), math.pi / 2)
    np.testing.assert_allclose(ego, [[3.0, 0.0, 0.3], [0.0, 1.0, 0.0]], atol=1e-12)
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(7, 3))
    np.testing.assert_allclose(
        to_world(to_egocentric(pts, (0.4, -1.0), 2.3), (0.4, -1.0), 2.3), pts, atol=1e-12
    )


def test_angle_wrapping_and_pose_transforms_have_one_home():
    """tasks/frames.py is the only place that wraps angles (docs/TASK.md §6): no inline copies."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    pattern = re.compile(r"%\s*\(\s*2(\.0)?\s*\*\s*(math|np)\.pi\s*\)|def _?wrap(_angle)?\(")
    copies = [
        f"{path.relative_to(root)}:{n}"
        for package in ("tasks", "policies", "eval", "scenes", "commnav_cli")
        for path in sorted((root / package).rglob("*.py"))
        if path.name != "frames.py" or path.parent.name != "tasks"
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if pattern.search(line)
    ]
    assert not copies, f"angle wrapping outside tasks/frames.py: {copies}"


def test_frame_helpers_keep_the_replaced_arithmetic_bit_for_bit():
    from commnav.tasks import frames

    rng = np.random.default_rng(1)
    for _ in range(200):
        x, y, yaw = rng.normal(size=3) * 5
        fx, fy, fyaw = rng.normal(size=3) * 5
        c, s = math.cos(fyaw), math.sin(fyaw)
        dx, dy = x - fx, y - fy
        assert frames.relative_pose_floats((x, y, yaw), (fx, fy, fyaw)) == (
            c * dx + s * dy,
            -s * dx + c * dy,
            (yaw - fyaw + math.pi) % (2 * math.pi) - math.pi,
        )
        ex, ey = np.float32(x), np.float32(y)  # float32 observations stay float32 in the products
        frame = np.array([fx, fy, fyaw])
        c, s = math.cos(frame[2]), math.sin(frame[2])
        want = np.array([frame[0] + c * ex - s * ey, frame[1] + s * ex + c * ey])
        assert frames.to_world_xy(ex, ey, frame).tobytes() == want.tobytes()
        assert frames.rotate_from_frame(ex, ey, fyaw) == (c * ex - s * ey, s * ex + c * ey)
    poses = rng.normal(size=(4, 20, 3))
    frame = rng.normal(size=3)
    np.testing.assert_array_equal(
        frames.relative_pose(poses, frame)[..., :2], frames.to_egocentric(poses, frame[:2], frame[2])[..., :2]
    )


def test_facing_cos():
    assert facing_cos((0, 0), 0.0, (2, 0)) == pytest.approx(1.0)
    assert facing_cos((0, 0), 0.0, (0, 2)) == pytest.approx(0.0, abs=1e-12)
    assert facing_cos((0, 0), math.pi, (2, 0)) == pytest.approx(-1.0)


# --- S update rules -------------------------------------------------------------------------------------
def test_reset_pads_path_with_start_and_nothing_seen():
    s = fresh(speaker_xy=(3.0, 4.0))
    m = s.message(SPEAKER)
    assert (m.x_h, m.x_t, m.step) == (0, 0, 0)
    assert m.x_p.shape == (CFG.path_length, 3)
    np.testing.assert_allclose(m.x_p, 0.0, atol=1e-12)  # start position = current = origin
    np.testing.assert_array_equal(m.x_l, 0.0)
    np.testing.assert_array_equal(m.x_d, 0.0)


def test_unseen_only_path_moves_and_is_oldest_first():
    s = fresh()
    for k in range(1, 6):  # walk east 1 m per step, target far away: never seen
        s.update(*poses((float(k), 0.0), (20.0, 0.0)), EAST, always)
    m = s.message(SPEAKER)
    assert (m.x_h, m.x_t) == (0, 0)
    np.testing.assert_array_equal(m.x_l, 0.0)
    # Speaker now at x=5: newest point is the origin, older points behind (negative x), padding at -5.
    np.testing.assert_allclose(m.x_p[-6:, 0], [-5, -4, -3, -2, -1, 0], atol=1e-12)
    np.testing.assert_allclose(m.x_p[: CFG.path_length - 6, 0], -5.0, atol=1e-12)


def test_ring_buffer_keeps_last_path_length_positions():
    s = fresh()
    n = CFG.path_length + 37
    for k in range(1, n + 1):
        s.update(*poses((float(k), 0.0), (-50.0, 0.0)), EAST, always)
    m = s.message(SPEAKER)
    world_x = m.x_p[:, 0] + n
    np.testing.assert_allclose(world_x, np.arange(n - CFG.path_length + 1, n + 1), atol=1e-9)


def test_sighting_overwrites_then_x_t_counts_then_resighting_overwrites():
    s = fresh()
    s.update(*poses((0.0, 0.0), (3.0, 1.0)), EAST, always)  # in sight
    m = s.message(SPEAKER)
    assert (m.x_h, m.x_t) == (1, 0)
    np.testing.assert_allclose(m.x_l, [3.0, 1.0, 0.0])
    np.testing.assert_allclose(m.x_d, EAST)
    for k in range(1, 4):  # target leaves sight (behind the speaker)
        s.update(*poses((0.0, 0.0), (-3.0, 0.0)), EAST, always)
        assert s.message(SPEAKER).x_t == k
    m = s.message(SPEAKER)
    np.testing.assert_allclose(m.x_l, [3.0, 1.0, 0.0])  # last sighting kept
    north = np.array([0.0, 1.0, 0.0])
    s.update(*poses((0.0, 0.0), (2.0, -2.0)), north, always)  # seen again
    m = s.message(SPEAKER)
    assert (m.x_h, m.x_t) == (1, 0)
    np.testing.assert_allclose(m.x_l, [2.0, -2.0, 0.0])
    np.testing.assert_allclose(m.x_d, north)


def test_fields_reexpressed_as_speaker_turns_and_moves():
    s = fresh()
    s.update(*poses((0.0, 0.0), (4.0, 0.0)), EAST, always)
    # Speaker moves to (0, 1) and turns to face world -y; target gone (behind it now, out of FOV).
    s.update(*poses((0.0, 1.0), (4.0, 6.0), speaker_yaw=-math.pi / 2), EAST, always)
    m = s.message(SPEAKER)
    assert (m.x_h, m.x_t) == (1, 1)
    # World (4, 0) from (0, 1) facing -y: forward 1, to its left 4 (world +x is its left).
    np.testing.assert_allclose(m.x_l, [1.0, 4.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(m.x_d, [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(m.x_p[-1], 0.0, atol=1e-12)
    np.testing.assert_allclose(m.x_p[-2], [1.0, 0.0, 0.0], atol=1e-12)  # came from 1 m "ahead"
    np.testing.assert_allclose(m.to_world(m.x_l)[:2], [4.0, 0.0], atol=1e-12)
    assert m.speaker_pose == pytest.approx((0.0, 1.0, -math.pi / 2))


def test_wall_blocks_sighting_and_los_only_asked_after_cheap_tests():
    asked = []

    def blocked(i):
        asked.append(i)
        return False

    s = fresh()
    s.update(*poses((0.0, 0.0), (3.0, 0.0)), EAST, blocked)  # in range and FOV, but a wall
    assert asked == [SPEAKER]
    assert s.message(SPEAKER).x_h == 0
    s.update(*poses((0.0, 0.0), (-3.0, 0.0)), EAST, blocked)  # out of FOV: LOS not asked
    s.update(*poses((0.0, 0.0), (9.0, 0.0)), EAST, blocked)  # out of range: LOS not asked
    assert asked == [SPEAKER]


@pytest.mark.parametrize(
    ("deg", "seen"), [(0.0, True), (89.0, True), (90.0, True), (91.0, False), (-89.0, True), (-91.0, False)]
)
def test_fov_edge(deg, seen):
    s = fresh()
    a = math.radians(deg)
    s.update(*poses((0.0, 0.0), (3.0 * math.cos(a), 3.0 * math.sin(a))), EAST, always)
    assert s.message(SPEAKER).x_h == int(seen)


@pytest.mark.parametrize(("dist", "seen"), [(4.99, True), (5.0, True), (5.01, False)])
def test_range_edge(dist, seen):
    s = fresh()
    s.update(*poses((0.0, 0.0), (dist, 0.0)), EAST, always)
    assert s.message(SPEAKER).x_h == int(seen)


def test_fov_follows_speaker_heading():
    s = fresh(speaker_yaw=math.pi)
    s.update(*poses((0.0, 0.0), (3.0, 0.0), speaker_yaw=math.pi), EAST, always)  # target behind
    assert s.message(SPEAKER).x_h == 0
    s.update(*poses((0.0, 0.0), (-3.0, 0.0), speaker_yaw=math.pi), EAST, always)  # in front
    assert s.message(SPEAKER).x_h == 1


def test_target_has_no_message_and_bad_inputs_raise():
    s = fresh()
    with pytest.raises(ValueError, match="target"):
        s.message(TARGET)
    with pytest.raises(ValueError, match="one row per human"):
        s.update(np.zeros((3, 3)), np.zeros(3), EAST, always)
    with pytest.raises(RuntimeError, match="reset"):
        CommState(2, TARGET, CFG).update(*poses((0, 0), (1, 0)), EAST, always)


def test_three_humans_each_keep_their_own_state():
    s = CommState(3, 2, CFG)
    pos = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    yaw = np.array([0.0, 0.0, 0.0])  # human 1 faces away from the target at x=3
    s.reset(pos, yaw)
    s.update(pos, yaw, EAST, always)
    assert s.message(0).x_h == 1 and s.message(1).x_h == 0


def test_message_is_immutable():
    m = fresh().message(SPEAKER)
    with pytest.raises(ValueError):
        m.x_p[0, 0] = 1.0
    with pytest.raises(AttributeError):
        m.x_h = 1


# --- query trigger ------------------------------------------------------------------------------------
def test_query_range_facing_and_los():
    q = QueryTrigger(1, CFG)
    assert q.check((0, 0), 0.0, [[2.01, 0.0]], always) == []
    assert q.check((0, 0), 0.0, [[2.0, 0.0]], never) == []
    a = math.radians(61.0)  # cos 61 deg < 0.5: not facing
    assert q.check((0, 0), 0.0, [[1.5 * math.cos(a), 1.5 * math.sin(a)]], always) == []
    a = math.radians(59.0)
    assert q.check((0, 0), 0.0, [[1.5 * math.cos(a), 1.5 * math.sin(a)]], always) == [0]


def test_query_once_per_encounter_and_rearm_after_reencounter_range():
    q = QueryTrigger(2, CFG)
    humans = np.array([[1.5, 0.0, 0.0], [0.5, 0.3, 0.0]])
    assert q.check((0, 0), 0.0, humans, always) == [0, 1]
    assert q.check((0, 0), 0.0, humans, always) == []  # same encounter
    assert q.check((-1.4, 0), 0.0, humans, always) == []  # 2.9 m away: still the same encounter
    assert q.check((0, 0), 0.0, humans, always) == []
    assert q.check((-1.6, 0), 0.0, humans, always) == []  # 3.1 m from human 0: re-armed, too far to ask
    assert q.check((0, 0), 0.0, humans, always) == [0]  # human 1 was never farther than 3 m
    q.reset()
    assert q.check((0, 0), 0.0, humans, always) == [0, 1]


def test_query_los_only_for_candidates():
    asked = []
    q = QueryTrigger(2, CFG)
    q.check((0, 0), 0.0, [[1.0, 0.0], [-1.0, 0.0]], lambda i: asked.append(i) or True)
    assert asked == [0]


# --- masks ----------------------------------------------------------------------------------------------
def seen_message():
    s = fresh()
    for k in range(1, 121):
        target = (k + 3.0, 0.5) if k < 110 else (k - 10.0, 0.0)  # seen until step 109, then behind
        s.update(*poses((float(k), 0.0), target), EAST, always)
    return s.message(SPEAKER)


def test_parse_mask():
    assert parse_mask("x_h, x_p20") == frozenset({"x_h", "x_p20"})
    assert parse_mask("") == frozenset() == parse_mask(None)
    with pytest.raises(ValueError, match="valid names are"):
        parse_mask("x_h,x_q")


@pytest.mark.parametrize("name", sorted(MASK_NAMES))
def test_each_mask_zeroes_exactly_its_slice(name):
    m = seen_message()
    assert m.x_h == 1 and m.x_t > 0
    pose = (0.3, -0.2, 0.1)
    full = encode_message(m, pose, 7, layout=LAYOUT)
    masked = encode_message(m, pose, 7, frozenset({name}), layout=LAYOUT)
    sl = LAYOUT[name if not name.startswith("x_p") else "x_p"]
    changed = np.flatnonzero(full != masked)
    assert len(changed) > 0
    assert changed.min() >= sl.start and changed.max() < sl.stop
    assert np.all(masked[changed] == 0.0)
    if name.startswith("x_p") and name != "x_p":
        keep = int(name[3:])
        path = masked[LAYOUT["x_p"]].reshape(-1, 3)
        np.testing.assert_array_equal(path[-keep:], full[LAYOUT["x_p"]].reshape(-1, 3)[-keep:])
        np.testing.assert_array_equal(path[:-keep], 0.0)


def test_apply_mask_records_names_and_kept_path():
    m = seen_message()
    assert len(kept_path(m)) == CFG.path_length
    mm = apply_mask(m, frozenset({"x_l", "x_p20"}))
    assert mm.masked == {"x_l", "x_p20"}
    np.testing.assert_array_equal(mm.x_l, 0.0)
    np.testing.assert_array_equal(kept_path(mm), m.x_p[-20:])
    assert len(kept_path(apply_mask(m, frozenset({"x_p", "x_p50"})))) == 0
    assert apply_mask(m, frozenset()) is m


# --- encoding -------------------------------------------------------------------------------------------
def test_encoding_layout():
    assert LAYOUT.dim == 4 + 3 + 3 + 3 * CFG.path_length + 3
    m = seen_message()
    robot = (
        m.speaker_pose[0] - 1.0,
        m.speaker_pose[1],
        math.pi / 2,
    )  # speaker 1 m east of a north-facing robot
    v = encode_message(m, robot, 12, layout=LAYOUT)
    assert v.dtype == np.float32 and v.shape == (LAYOUT.dim,)
    L = LAYOUT
    assert v[L["valid"]][0] == 1.0 and v[L["age"]][0] == 12.0
    assert v[L["x_h"]][0] == m.x_h and v[L["x_t"]][0] == m.x_t
    np.testing.assert_allclose(v[L["x_l"]], m.x_l, rtol=1e-6)
    np.testing.assert_allclose(v[L["x_d"]], m.x_d, rtol=1e-6)
    np.testing.assert_allclose(v[L["x_p"]].reshape(-1, 3), m.x_p, rtol=1e-6, atol=1e-5)
    # Speaker is on the robot's right (-y), yawed -90 deg relative to it.
    np.testing.assert_allclose(v[L["speaker_pose"]], [0.0, -1.0, -math.pi / 2], atol=1e-6)


def test_placeholder_and_layout_mismatch():
    z = encode_message(None, (0, 0, 0), 0, layout=LAYOUT)
    assert z.shape == (LAYOUT.dim,) and not z.any()
    with pytest.raises(ValueError, match="layout"):
        encode_message(seen_message(), (0, 0, 0), 0, layout=MessageLayout(20))


def test_layout_follows_the_configs_path_length():
    """Regression: the layout was frozen from the default config at import (path_length 100), so any
    other path_length crashed at the first message."""
    cfg = TaskConfig(path_length=50)
    layout = message_layout(cfg)
    assert layout.path_length == 50 and layout.dim == 13 + 3 * 50
    assert message_layout(cfg) is layout and message_layout(50) is layout
    s = CommState(2, TARGET, cfg)
    s.reset(*poses((0.0, 0.0), (3.0, 0.0)))
    for k in range(1, 61):
        s.update(*poses((0.1 * k, 0.0), (3.0 + 0.1 * k, 0.0)), EAST, always)
    m = s.message(SPEAKER)
    v = encode_message(m, (0.0, 0.0, 0.0), 1, layout=layout)
    assert v.shape == (layout.dim,)
    np.testing.assert_allclose(v[layout["x_p"]].reshape(-1, 3), m.x_p, atol=1e-5)
    assert v[layout["speaker_pose"]][0] == pytest.approx(6.0, abs=1e-5)
    layout.check(v)
    with pytest.raises(ValueError, match="encoded with path_length 50: build the policy with the env's"):
        LAYOUT.check(v)
    with pytest.raises(ValueError, match="path_length must be a whole number >= 1"):
        MessageLayout(0)


# --- geometric estimate ----------------------------------------------------------------------------------
def test_geometric_estimate_straight_walk():
    speed = CFG.walking_speed * CFG.control_timestep
    s = fresh()
    # Target walks north at walking speed from (3, 0); the stationary speaker (facing east) sees it
    # for 20 steps, then a wall hides it; the estimate dead-reckons it.
    ty, last_seen = 0.0, None
    for k in range(60):
        visible = k < 20
        s.update(*poses((0.0, 0.0), (3.0, ty)), np.array([0.0, 1.0, 0.0]), lambda _i, v=visible: v)
        if visible:
            last_seen = ty
        ty += speed
    m = s.message(SPEAKER)
    assert m.x_t == 40
    est = geometric_estimate(m, speed)
    true_xy = (3.0, ty - speed)
    np.testing.assert_allclose(est[:2], [3.0, last_seen + 40 * speed], atol=1e-9)
    assert comm_error(m.to_world(est), true_xy) == pytest.approx(0.0, abs=1e-9)
    assert comm_error((0.0, 0.0), (3.0, 4.0)) == pytest.approx(5.0)


def test_geometric_estimate_unseen_and_masked_direction():
    assert geometric_estimate(fresh().message(SPEAKER), 0.1) is None
    m = apply_mask(seen_message(), frozenset({"x_d"}))
    np.testing.assert_allclose(geometric_estimate(m, 0.1), m.x_l)
