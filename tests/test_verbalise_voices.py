"""The precise and colloquial voices, verbalise_split and the env plumbing (tasks/verbalise/)."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from commnav.tasks.comm import Message, apply_mask
from commnav.tasks.config import TaskConfig
from commnav.tasks.verbalise import (
    ENV_VERBALISERS,
    VERBALISERS,
    ColloquialVerbaliser,
    PreciseVerbaliser,
    check_env_verbaliser,
    make_verbaliser,
    message_rng,
    room_word,
    verbalise_split,
)
from commnav.tasks.verbalise.precise import BEARINGS, HEADINGS, PATH_BEARINGS, PATH_SHORT

CFG = TaskConfig()
P = CFG.path_length
DT = CFG.control_timestep
# Sector bounds written out here (not read from the tables) so a wrong table fails the parse test.
BEARING_BOUNDS = (15.0, 45.0, 75.0, 105.0, 135.0, 165.0, 180.0)
HEADING_BOUNDS = (22.5, 67.5, 112.5, 157.5, 180.0)


def polar(d, deg):
    a = math.radians(deg)
    return d * math.cos(a), d * math.sin(a)


def inst(x_h=1, x_t=53, loc=(3.8, -1.2), head=(0.0, 1.0), origin=(-3.0, 0.0), masked=None):
    """One instance in the contract's layout (float32 arrays, speaker frame)."""
    path = np.zeros((P, 3), np.float32)
    path[:, 0] = np.linspace(origin[0], 0.0, P)
    path[:, 1] = np.linspace(origin[1], 0.0, P)
    seen = bool(x_h)
    out = {
        "x_h": np.float32(x_h),
        "x_t": np.float32(x_t if seen else 0),
        "x_l": np.array([*(loc if seen else (0, 0)), 0.0], np.float32),
        "x_d": np.array([*(head if seen else (0, 0)), 0.0], np.float32),
        "x_p": path,
    }
    if masked:
        out["masked"] = masked
    return out


def random_inst(rng):
    x_h = int(rng.random() < 0.6)
    x_t = 0 if rng.random() < 0.15 else int(rng.integers(1, 2000))
    return inst(
        x_h=x_h,
        x_t=x_t,
        loc=polar(rng.uniform(0.0, 12.0), rng.uniform(-180, 180)),
        head=polar(1.0, rng.uniform(-180, 180)),
        origin=polar(rng.uniform(0.0, 15.0), rng.uniform(-180, 180)),
    )


def expanded(table):
    """{phrase with left/right filled in: (sector index, side or None)}; phrases must be unique."""
    out = {}
    for i, (_, phrases) in enumerate(table):
        for p in phrases:
            for s in ("left", "right") if "{s}" in p else (None,):
                text = p.format(s=s)
                assert text not in out, (
                    f"phrase {text!r} is in two sectors: a listener cannot tell them apart"
                )
                out[text] = (i, s)
    return out


def alternation(table) -> str:
    return "|".join(re.escape(p) for p in sorted(expanded(table), key=len, reverse=True))


def expected_sector(bounds, deg):
    i = next(k for k, b in enumerate(bounds) if abs(deg) <= b)
    has_side = 0 < i < len(bounds) - 1
    return i, ("left" if deg > 0 else "right") if has_side else None


UNIT = r"(?:m|metres?|meters?)"
PLACE_RE = re.compile(
    rf"(?:about|roughly|around) (\d+) {UNIT} ({alternation(BEARINGS)})(?=[,;.]| right now| at the moment)"
)
HEAD_RE = re.compile(rf"\b(?:heading|walking|going|moving) ({alternation(HEADINGS)})\.")
PATH_RE = re.compile(rf"from (?:about|roughly|around) (\d+) {UNIT} ({alternation(PATH_BEARINGS)})\.$")
SHORT_RE = re.compile(rf"I approached from ({alternation(PATH_SHORT)})\.$")
PATH_START = re.compile(
    r"(I came from|I walked here from|I came over from|I approached from|I haven't moved|I've )"
)


def near_bound(deg, bounds, slack=0.05):
    return any(abs(abs(deg) - b) < slack for b in bounds) or abs(deg) < slack


# --- precise -------------------------------------------------------------------------------------------
def test_precise_examples_from_the_paper():
    """The paper's Ex. 1 and Ex. 2 content, every component of S in the sentence."""
    v = PreciseVerbaliser()
    texts = {v(inst(), np.random.default_rng(s)) for s in range(40)}
    assert len(texts) >= 20  # many phrasings
    for t in texts:
        assert PLACE_RE.search(t).group(1) == "4"
        assert "left." in t  # heading 90 deg left
    ex1 = [
        t for t in texts if re.search(r"about 4 m in front of me and slightly to my right, 5 seconds ago;", t)
    ]
    assert ex1  # "I saw them about 4 m in front of me and slightly to my right, 5 seconds ago; they were ..."
    unseen = {v(inst(x_h=0, origin=(-4.5, 4.5)), np.random.default_rng(s)) for s in range(40)}
    assert any(t.startswith("No. I haven't seen them.") for t in unseen)
    assert any("6 m behind and from my left." in t for t in unseen)  # Ex. 2's "6 m behind and from my left"
    assert any(
        t.endswith(("I approached from behind on my left.", "I approached from the back left."))
        for t in unseen
    )


def test_precise_is_deterministic_given_the_rng():
    v = PreciseVerbaliser()
    rng = np.random.default_rng(3)
    items = [random_inst(rng) for _ in range(50)]
    a = [v(x, np.random.default_rng([7, i])) for i, x in enumerate(items)]
    b = [v(x, np.random.default_rng([7, i])) for i, x in enumerate(items)]
    c = [v(x, np.random.default_rng([8, i])) for i, x in enumerate(items)]
    assert a == b
    assert a != c


def test_precise_numbers_and_directions_parse_back_to_s():
    """Parse distance, bearing sector, seconds/minutes, heading sector and path start out of every
    sentence and compare them with S (within rounding; direction words in the right sector)."""
    v = PreciseVerbaliser()
    rng = np.random.default_rng(0)
    checked = {"place": 0, "head": 0, "path": 0, "short": 0, "minutes": 0, "seconds": 0, "now": 0}
    for i in range(1500):
        x = random_inst(rng)
        text = v(x, np.random.default_rng([1, i]))
        m = PATH_START.search(text)
        sight, path = (text[: m.start()], text[m.start() :]) if m else (text, "")
        d_o = float(np.hypot(*x["x_p"][0, :2]))
        assert path, text  # the path start is always spoken
        if d_o < 0.5:
            assert path.startswith(("I haven't moved", "I've ")), text
        else:
            o_deg = math.degrees(math.atan2(x["x_p"][0, 1], x["x_p"][0, 0]))
            if near_bound(o_deg, BEARING_BOUNDS):
                continue
            pm, sm = PATH_RE.search(path), SHORT_RE.search(path)
            assert pm or sm, text
            if pm:
                assert abs(int(pm.group(1)) - d_o) <= 0.5 + 1e-6 or (int(pm.group(1)) == 1 and d_o < 1.5), (
                    text
                )
                assert expanded(PATH_BEARINGS)[pm.group(2)] == expected_sector(BEARING_BOUNDS, o_deg), text
                checked["path"] += 1
            else:
                assert expanded(PATH_SHORT)[sm.group(1)] == expected_sector(BEARING_BOUNDS, o_deg), text
                checked["short"] += 1
        if not x["x_h"]:
            assert sight.startswith(("No", "Sorry", "I haven't")) and "saw" not in sight, text
            continue
        loc, head = x["x_l"][:2], x["x_d"][:2]
        d, deg = float(np.hypot(*loc)), math.degrees(math.atan2(loc[1], loc[0]))
        h_deg = math.degrees(math.atan2(head[1], head[0]))
        if near_bound(deg, BEARING_BOUNDS) or near_bound(h_deg, HEADING_BOUNDS):
            continue
        if d < 0.5:
            assert re.search(r"(right next to me|right beside me|just next to me)", sight), text
        else:
            pm = PLACE_RE.search(sight)
            assert pm, text
            assert abs(int(pm.group(1)) - d) <= 0.5 + 1e-6 or (int(pm.group(1)) == 1 and d < 1.5), text
            assert expanded(BEARINGS)[pm.group(2)] == expected_sector(BEARING_BOUNDS, deg), text
            checked["place"] += 1
        hm = HEAD_RE.search(sight)
        assert hm, text
        assert expanded(HEADINGS)[hm.group(1)] == expected_sector(HEADING_BOUNDS, h_deg), text
        checked["head"] += 1
        secs = float(x["x_t"]) * DT
        if x["x_t"] == 0:
            assert re.search(r"(right now|at the moment)", sight) and re.search(
                r"\b(can see|see them)\b", sight
            ), text
            checked["now"] += 1
        elif (mm := re.search(r"(\d+) minutes ago", sight)) is not None:
            assert secs >= 90 and abs(int(mm.group(1)) * 60 - secs) <= 30 + 1e-6, text
            checked["minutes"] += 1
        elif (sm := re.search(r"(\d+) seconds? ago", sight)) is not None:
            assert abs(int(sm.group(1)) - secs) <= 0.5 + 1e-6, text
            checked["seconds"] += 1
        else:
            assert secs < 1.0 and re.search(r"moment ago|less than a second ago", sight), text
    assert min(checked.values()) >= 10, checked  # every branch was exercised


@pytest.mark.parametrize(
    "deg", [0.0, 30.0, 60.0, 90.0, 120.0, 150.0, 175.0, -30.0, -60.0, -90.0, -120.0, -150.0]
)
def test_precise_every_quadrant(deg):
    """Sighting, heading and path all in the same direction: the sector's words, on the right side."""
    v = PreciseVerbaliser()
    xy = polar(5.0, deg)
    want_side = None if abs(deg) < 15 or abs(deg) > 165 else ("left" if deg > 0 else "right")
    for s in range(15):
        text = v(inst(loc=xy, head=polar(1.0, deg), origin=xy), np.random.default_rng(s))
        sight = text[: PATH_START.search(text).start()]
        pm = PLACE_RE.search(sight)
        assert pm and pm.group(1) == "5", text
        assert expanded(BEARINGS)[pm.group(2)] == expected_sector(BEARING_BOUNDS, deg), text
        other = {"left": "right", "right": "left"}
        if want_side:
            assert other[want_side] not in text, text
        else:
            assert "left" not in text and "right" not in text.replace("right behind", "").replace(
                "right in", ""
            ), text


def test_precise_time_uses_control_timestep():
    slow = PreciseVerbaliser(cfg=TaskConfig(control_timestep=0.2, physics_timestep=0.02))
    for s in range(10):
        assert "10 seconds ago" in slow(inst(x_t=50), np.random.default_rng(s))


def test_precise_masked_components_are_left_out():
    v = PreciseVerbaliser()
    for s in range(20):
        rng = np.random.default_rng(s)
        assert " m " not in v(inst(masked="x_l,x_p"), rng).replace("I'm", "")
        t = v(inst(masked="x_t"), np.random.default_rng(s))
        assert "ago" not in t and "now" not in t
        assert not HEAD_RE.search(v(inst(masked="x_d"), np.random.default_rng(s)))
        t = v(inst(masked="x_p"), np.random.default_rng(s))
        assert not PATH_START.search(t)
        # masked x_h with x_h = 0 and no path: nothing to say
        assert v(inst(x_h=0, masked="x_h,x_p"), np.random.default_rng(s)) in (
            "I don't know.",
            "I can't tell you anything.",
        )
        # masked x_h, seen: the other fields still reveal the sighting
        assert PLACE_RE.search(v(inst(masked="x_h"), np.random.default_rng(s)))


def test_message_and_dict_give_the_same_sentence():
    x = inst()
    msg = Message(
        speaker=1,
        step=10,
        speaker_pose=(0.0, 0.0, 0.0),
        x_h=1,
        x_t=53,
        x_l=x["x_l"],
        x_d=x["x_d"],
        x_p=x["x_p"],
    )
    for name in ("template", "precise", "colloquial"):
        v = make_verbaliser(name)
        assert v(msg, np.random.default_rng(4)) == v(x, np.random.default_rng(4))
        masked = apply_mask(msg, frozenset({"x_d", "x_p20"}))
        assert v(masked, np.random.default_rng(4)) == v(inst(masked="x_d,x_p20"), np.random.default_rng(4))


# --- colloquial ----------------------------------------------------------------------------------------
def test_colloquial_is_shorter_vaguer_and_omits():
    pv, cv = PreciseVerbaliser(), ColloquialVerbaliser()
    rng = np.random.default_rng(5)
    items = [random_inst(rng) for _ in range(600)]
    pt = [pv(x, np.random.default_rng([2, i])) for i, x in enumerate(items)]
    ct = [cv(x, np.random.default_rng([2, i])) for i, x in enumerate(items)]
    assert np.mean([len(t) for t in ct]) < 0.7 * np.mean([len(t) for t in pt])
    assert not any(re.search(rf"\d+ ?{UNIT}\b", t) for t in ct)  # never metres
    assert not any(
        re.search(r"\b\d+ (seconds|minutes)\b", t) and not re.search(r"\b(5|10|30) seconds", t) for t in ct
    )
    unseen = [t for x, t in zip(items, ct, strict=True) if not x["x_h"]]
    assert 0.2 < np.mean([t in ("No.", "Nope.", "No, sorry.", "Nah.", "No") for t in unseen]) < 0.5
    assert all(re.match(r"(No|Nope|Nah|Hmm, no|I haven't)", t) for t in unseen)
    seen = [t for x, t in zip(items, ct, strict=True) if x["x_h"] and x["x_t"] > 0]
    with_heading = np.mean([bool(re.search(r"\b(going|heading|walking|moving|coming)\b", t)) for t in seen])
    assert 0.4 < with_heading < 0.85  # the heading is dropped sometimes
    assert any(re.match(r"(Um|Uh|Hmm|Oh|Well), ", t) for t in ct)  # hedges / fillers
    assert any(t.endswith((", I think.", ", I guess.", ", I'm not sure.", ", more or less.")) for t in ct)
    assert any(re.search(r"a few seconds ago|a minute ago", t) for t in ct)


def test_colloquial_deterministic_and_coarse_directions_right():
    cv = ColloquialVerbaliser()
    x = inst(x_t=40, loc=polar(4.0, -90.0), head=polar(1.0, -80.0), origin=polar(5.0, -100.0))
    a = [cv(x, np.random.default_rng(s)) for s in range(60)]
    assert a == [cv(x, np.random.default_rng(s)) for s in range(60)]
    assert len(set(a)) >= 15
    for t in a:  # everything is on the right: "left" never appears
        assert "left" not in t, t
    behind = inst(x_t=400, loc=polar(4.0, 170.0), head=polar(1.0, 175.0), origin=polar(5.0, 180.0))
    for s in range(40):
        t = cv(behind, np.random.default_rng(s))
        assert "left" not in t and "in front" not in t and "ahead" not in t.replace("walking ahead", ""), t


def test_colloquial_times_are_approximate():
    cv = ColloquialVerbaliser()
    assert cv.when(10, None if False else np.random.default_rng(0)) in (
        "just now",
        "a second ago",
        "a moment ago",
    )
    assert "minute" in cv.when(600, np.random.default_rng(0))
    assert cv.when(5000, np.random.default_rng(0)) in (
        "a couple of minutes ago",
        "a while ago",
        "a few minutes ago",
        "ages ago",
    )
    with pytest.raises(ValueError, match="unknown colloquial omission"):
        ColloquialVerbaliser(omit={"colour": 0.5})


def test_no_room_names_in_any_voice():
    assert room_word("I saw them in the Kitchen.") == "Kitchen"  # the check itself can fail
    assert room_word("They went to the hallways") == "hallways"
    assert room_word("about 4 m in front of me") is None
    rng = np.random.default_rng(11)
    items = [random_inst(rng) for _ in range(800)]
    for name in ("template", "precise", "colloquial"):
        v = make_verbaliser(name)
        for i, x in enumerate(items):
            t = v(x, np.random.default_rng(i))
            assert room_word(t) is None, (name, t)
            assert all(c.isascii() and c.isprintable() for c in t), t  # the language channel's charset


# --- registry and env plumbing -------------------------------------------------------------------------
def test_registry():
    assert set(VERBALISERS) == {"template", "precise", "colloquial", "llm"}
    assert set(ENV_VERBALISERS) == {"template", "precise", "colloquial"}
    with pytest.raises(ValueError, match="offline only"):
        check_env_verbaliser("llm")
    with pytest.raises(ValueError, match="unknown verbaliser 'qwen'"):
        check_env_verbaliser("qwen")
    with pytest.raises(ValueError, match="verbaliser 'precise': .*unexpected keyword"):
        make_verbaliser("precise", precision="coarse")


def test_env_refuses_llm_and_a_verbaliser_without_language():
    import gymnasium as gym

    import commnav.tasks  # noqa: F401

    with pytest.raises(ValueError, match="offline only"):
        gym.make("CommNav-v0", comm_mode="language", verbaliser="llm")
    with pytest.raises(ValueError, match="comm_mode='language'"):
        gym.make("CommNav-v0", comm_mode="structured", verbaliser="precise")


def test_env_speaks_with_the_chosen_voice(built_scenes_root):
    import gymnasium as gym

    import commnav.tasks  # noqa: F401
    from tests.test_verbalise import make_msg

    env = gym.make(
        "CommNav-v0",
        scenes_root=str(built_scenes_root),
        split="all",
        obs_mode="state",
        comm_mode="language",
        verbaliser="colloquial",
    ).unwrapped
    try:
        env.reset(seed=0, options={"scene": "test_000"})
        w = env.world
        msg = make_msg(x_h=1)
        w.last_message, w.last_message_step = msg, w.step_count
        w.last_message_robot_pose = np.array(w.robot_pose)
        text = env.task.obs_builder.build()["comm"]
        assert text == ColloquialVerbaliser()(msg, message_rng(msg))
        assert env.task.obs_builder.build()["comm"] == text  # once per message
    finally:
        env.close()


def test_message_rng_depends_on_content():
    a = inst()
    b = inst(x_t=54)
    ra, rb = message_rng(a).integers(2**62), message_rng(b).integers(2**62)
    assert ra == message_rng(inst()).integers(2**62)
    assert ra != rb


# --- verbalise_split -----------------------------------------------------------------------------------
def dataset(n=40, seed=0):
    rng = np.random.default_rng(seed)
    rows = [random_inst(rng) for _ in range(n)]
    arrays = {
        k: np.stack([r[k] for r in rows]).astype(np.float32) for k in ("x_h", "x_t", "x_l", "x_d", "x_p")
    }
    arrays["target"] = rng.normal(size=(n, 3)).astype(np.float32)
    arrays["house"] = (np.arange(n) % 2).astype(np.int32)
    manifest = {
        "houses": [{"name": "train_000", "split": "train"}, {"name": "train_001", "split": "train"}],
        "config": {"task": CFG.to_dict()},
    }
    return {"manifest": manifest, "train": arrays, "val": arrays}


def test_verbalise_split_rows(tmp_path):
    ds = dataset()
    out = tmp_path / "language" / "precise.jsonl"
    summary = verbalise_split(ds, "train", PreciseVerbaliser(), 25, 3, out)
    assert summary == {"path": str(out), "rows": 25, "written": 25, "resumed": 0}
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    idx = [r["index"] for r in rows]
    assert idx == sorted(set(idx)) and len(idx) == 25 and max(idx) < 40
    for r in rows:
        i = r["index"]
        assert set(r) == {"index", "split", "house", "verbaliser", "seed", "utterance", "x_h", "target"}
        assert r["split"] == "train" and r["verbaliser"] == "precise" and r["seed"] == 3
        assert r["house"] == f"train_00{i % 2}"
        assert r["x_h"] == int(ds["train"]["x_h"][i])
        assert np.allclose(r["target"], ds["train"]["target"][i])
        fields = {k: ds["train"][k][i] for k in ("x_h", "x_t", "x_l", "x_d", "x_p")}
        assert r["utterance"] == PreciseVerbaliser()(fields, np.random.default_rng([3, i]))
    assert not (tmp_path / "language" / "precise.jsonl.partial").exists()
    # deterministic; a finished file is left alone; another sample in its place is refused
    again = tmp_path / "again.jsonl"
    verbalise_split(ds, "train", PreciseVerbaliser(), 25, 3, again)
    assert again.read_bytes() == out.read_bytes()
    assert verbalise_split(ds, "train", PreciseVerbaliser(), 25, 3, out)["written"] == 0
    with pytest.raises(ValueError, match="different language subset"):
        verbalise_split(ds, "train", PreciseVerbaliser(), 25, 4, out)
    # n above the split's size takes every instance once
    assert verbalise_split(ds, "val", ColloquialVerbaliser(), 1000, 0, tmp_path / "all.jsonl")["rows"] == 40


class Dies:
    """A verbaliser killed after `after` rows (stands in for a killed collect run)."""

    name = "precise"

    def __init__(self, after):
        self.inner, self.after, self.cfg = PreciseVerbaliser(), after, CFG

    def __call__(self, fields, rng):
        if self.after == 0:
            raise KeyboardInterrupt
        self.after -= 1
        return self.inner(fields, rng)


def test_verbalise_split_resumes_after_a_kill(tmp_path):
    ds = dataset(n=200)
    ref = tmp_path / "ref.jsonl"
    verbalise_split(ds, "train", PreciseVerbaliser(), 150, 9, ref)
    out = tmp_path / "run.jsonl"
    with pytest.raises(KeyboardInterrupt):
        verbalise_split(ds, "train", Dies(after=70), 150, 9, out)
    partial = tmp_path / "run.jsonl.partial"
    assert not out.exists() and len(partial.read_text().splitlines()) == 70
    with open(partial, "a") as fh:
        fh.write('{"index": 12, "spl')  # torn last line
    summary = verbalise_split(ds, "train", PreciseVerbaliser(), 150, 9, out)
    assert summary["resumed"] == 70 and summary["written"] == 80
    assert out.read_bytes() == ref.read_bytes()  # nothing duplicated, nothing lost


def test_verbalise_split_bad_input(tmp_path):
    ds = dataset()
    with pytest.raises(ValueError, match="no split 'test'"):
        verbalise_split(ds, "test", PreciseVerbaliser(), 5, 0, tmp_path / "a.jsonl")
    with pytest.raises(ValueError, match="n must be"):
        verbalise_split(ds, "train", PreciseVerbaliser(), 0, 0, tmp_path / "a.jsonl")
    bad = {"train": {k: v for k, v in ds["train"].items() if k != "target"}}
    with pytest.raises(ValueError, match=r"lacks field\(s\) \['target'\]"):
        verbalise_split(bad, "train", PreciseVerbaliser(), 5, 0, tmp_path / "a.jsonl")
    slow = PreciseVerbaliser(cfg=TaskConfig(control_timestep=0.2, physics_timestep=0.02))
    with pytest.raises(ValueError, match="dataset steps are 0.1 s"):
        verbalise_split(ds, "train", slow, 5, 0, tmp_path / "a.jsonl")
    # a partial file from another seed is not silently mixed in
    with pytest.raises(KeyboardInterrupt):
        verbalise_split(ds, "train", Dies(after=3), 10, 0, tmp_path / "b.jsonl")
    with pytest.raises(ValueError, match="was started with .*seed=0"):
        verbalise_split(ds, "train", PreciseVerbaliser(), 10, 1, tmp_path / "b.jsonl")


# --- CLI and eval plumbing -----------------------------------------------------------------------------
def test_eval_cli_verbaliser_errors(built_scenes_root, tmp_path):
    from commnav.tasks.episodes import build_episode_set_file
    from tests.test_cli import one_line_error

    eps = build_episode_set_file(
        split="test", count=1, scenes_root=built_scenes_root, out=tmp_path / "e.json"
    )
    common = ["--scenes", str(built_scenes_root), "--episode-set", str(eps), "--out", str(tmp_path / "r")]
    common += ["--episodes", "1"]
    ev = ["eval", "--policy", "explorer", "--workers", "1", *common]
    one_line_error([*ev, "--comm-mode", "language", "--verbaliser", "llm"], "offline only")
    one_line_error([*ev, "--comm-mode", "language", "--verbaliser", "shouty"], "unknown verbaliser 'shouty'")
    one_line_error([*ev, "--comm-mode", "structured", "--verbaliser", "precise"], "--comm-mode language")


def test_eval_spec_records_the_verbaliser_only_when_chosen(built_scenes_root):
    from commnav.eval.api import make_eval_env
    from commnav.eval.spec import EvalSpec

    eps = [{"episode_id": "e0", "scene": "test_000"}]
    plain = EvalSpec(policy="explorer", episodes=eps, comm_mode="language")
    spoken = EvalSpec(policy="explorer", episodes=eps, comm_mode="language", verbaliser="colloquial")
    assert "verbaliser" not in plain.to_dict()  # runs without one keep their config hash
    assert spoken.to_dict()["verbaliser"] == "colloquial"
    assert plain.config_hash({}) != spoken.config_hash({})
    env = make_eval_env(spoken.env_config(), str(built_scenes_root), "explorer")
    try:
        assert isinstance(env.unwrapped.task.obs_builder.verbaliser, ColloquialVerbaliser)
    finally:
        env.close()


def test_no_doubled_words_and_one_pronoun():
    """Regressions seen in samples: "on my right right now"; "I met him ... They were going left"."""
    pv, cv = PreciseVerbaliser(), ColloquialVerbaliser()
    rng = np.random.default_rng(21)
    items = [random_inst(rng) for _ in range(600)]
    him = 0
    for i, x in enumerate(items):
        p = pv(x, np.random.default_rng(i))
        assert not re.search(r"\b(\w+) \1\b", p), p
        c = cv(x, np.random.default_rng(i))
        if "him" in c:
            him += 1
            assert not re.search(r"\b(they|They)\b", c), c
    now_right = inst(x_t=0, loc=polar(3.0, -90.0))
    assert any("to my right at the moment" in pv(now_right, np.random.default_rng(s)) for s in range(30))
    assert him > 10


class FakeCommDataset:
    """The contract's reader interface (.manifest, .load(split, fields=...)), recording each load."""

    def __init__(self, ds):
        self.ds, self.manifest, self.loads = ds, ds["manifest"], []

    def load(self, split, fields=None, max_instances=None, verify=True):
        self.loads.append(tuple(fields))
        return {k: self.ds[split][k] for k in fields}


class ShardedDataset:
    """Plus commdata's .count and .iter_shards (memory-mapped shard by shard)."""

    def __init__(self, ds, sizes):
        self.ds, self.manifest, self.sizes, self.loads = ds, ds["manifest"], sizes, []

    def load(self, split, fields=None, max_instances=None, verify=True):
        self.loads.append(tuple(fields))
        return {k: self.ds[split][k] for k in fields}

    def count(self, split):
        return len(self.ds[split]["x_h"])

    def iter_shards(self, split, fields=None, verify=True):
        at = 0
        for size in self.sizes:
            yield {"count": size}, {k: self.ds[split][k][at : at + size] for k in fields}
            at += size


def test_verbalise_split_reads_a_dataset_without_loading_the_whole_split(tmp_path):
    ds = dataset(n=60)
    ref = tmp_path / "ref.jsonl"
    verbalise_split(ds, "val", PreciseVerbaliser(), 12, 5, ref)
    plain = FakeCommDataset(ds)
    verbalise_split(plain, "val", PreciseVerbaliser(), 12, 5, tmp_path / "a.jsonl")
    assert (tmp_path / "a.jsonl").read_bytes() == ref.read_bytes()
    assert all(len(f) == 1 for f in plain.loads)  # one field at a time
    assert {f[0] for f in plain.loads} == {"x_h", "x_t", "x_l", "x_d", "x_p", "target", "house"}
    sharded = ShardedDataset(ds, [25, 0, 30, 5])
    verbalise_split(sharded, "val", PreciseVerbaliser(), 12, 5, tmp_path / "b.jsonl")
    assert (tmp_path / "b.jsonl").read_bytes() == ref.read_bytes()
    assert sharded.loads == []  # shard by shard, never a whole-split load
