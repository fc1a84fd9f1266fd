"""Template verbaliser: S -> utterance (tasks/verbalise/template.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from commnav.tasks.comm import CommState, Message, apply_mask
from commnav.tasks.config import TaskConfig
from commnav.tasks.verbalise import (
    BEARING_TABLES,
    DISTANCE_TABLES,
    HEADING_TABLES,
    VERBALISERS,
    TemplateVerbaliser,
    make_verbaliser,
    table_phrases,
)

CFG = TaskConfig()


def make_msg(x_h=1, x_t=50, x_l=(3.5, -1.5, 0.0), x_d=(0.0, 1.0, 0.0), origin=(-3.0, 0.0)):
    path = np.zeros((CFG.path_length, 3))
    path[:, 0] = np.linspace(origin[0], 0.0, CFG.path_length)
    path[:, 1] = np.linspace(origin[1], 0.0, CFG.path_length)
    seen = bool(x_h)
    return Message(
        speaker=0,
        step=200,
        speaker_pose=(1.0, 2.0, 0.5),
        x_h=x_h,
        x_t=x_t if seen else 0,
        x_l=np.array(x_l if seen else (0.0, 0.0, 0.0)),
        x_d=np.array(x_d if seen else (0.0, 0.0, 0.0)),
        x_p=path,
    )


def test_seen_utterance_like_the_paper():
    text = TemplateVerbaliser()(make_msg())
    assert text == (
        "I saw them about 4 m in front of me and slightly to my right, 5 seconds ago; "
        "they were heading left. I came from about 3 m behind me."
    )


def test_unseen_utterance_like_the_paper():
    text = TemplateVerbaliser()(make_msg(x_h=0, origin=(-4.5, 4.5)))
    assert text == "No, I haven't seen them. I came from about 6 m behind me and to my left."


def test_present_tense_while_seeing_and_standing_still():
    text = TemplateVerbaliser()(make_msg(x_t=0, x_l=(0.0, 2.2, 0.0), x_d=(-1.0, 0.0, 0.0), origin=(0.2, 0.0)))
    assert (
        text
        == "I can see them about 2 m to my left right now; they are heading backward. I haven't moved much."
    )


@pytest.mark.parametrize(
    ("steps", "phrase"),
    [
        (1, "a moment ago"),
        (10, "1 second ago"),
        (25, "3 seconds ago"),  # 2.5 s rounds half up
        (594, "59 seconds ago"),
        (700, "about 1 minute ago"),
        (1200, "about 2 minutes ago"),
    ],
)
def test_time_phrases(steps, phrase):
    assert TemplateVerbaliser().elapsed(steps) == phrase
    assert f", {phrase};" in TemplateVerbaliser()(make_msg(x_t=steps))


def test_time_uses_control_timestep():
    slow = TemplateVerbaliser(cfg=TaskConfig(control_timestep=0.2, physics_timestep=0.02))
    assert slow.elapsed(50) == "10 seconds ago"


def test_distance_rounding():
    v = TemplateVerbaliser()
    assert v.place(0.3, 0.0) == "right next to me"
    assert v.place(1.49, 0.0) == "about 1 m in front of me"
    assert v.place(0.0, -2.5) == "about 3 m to my right"
    assert v.place(-7.6, 0.0) == "about 8 m behind me"


@pytest.mark.parametrize(
    ("deg", "bearing"),
    [
        (0.0, "in front of me"),
        (-14.0, "in front of me"),
        (30.0, "in front of me and slightly to my left"),
        (60.0, "in front of me and to my left"),
        (-104.0, "to my right"),
        (120.0, "behind me and to my left"),
        (-150.0, "behind me and slightly to my right"),
        (170.0, "behind me"),
    ],
)
def test_bearing_sectors(deg, bearing):
    a = math.radians(deg)
    assert TemplateVerbaliser().place(4.0 * math.cos(a), 4.0 * math.sin(a)) == f"about 4 m {bearing}"


@pytest.mark.parametrize(
    ("deg", "heading"),
    [
        (10.0, "forward"),
        (-45.0, "forward and to the right"),
        (80.0, "left"),
        (130.0, "backward and to the left"),
    ],
)
def test_heading_sectors(deg, heading):
    a = math.radians(deg)
    assert TemplateVerbaliser().heading(math.cos(a), math.sin(a)) == heading


@pytest.mark.parametrize("precision", sorted(BEARING_TABLES))
def test_every_direction_word_is_reachable(precision):
    v = TemplateVerbaliser(precision)
    angles = np.radians(np.arange(-180.0, 180.0, 0.5))
    # At 5 m the place is "about 5 m {bearing}" (precise) or "a few metres {bearing}" (coarse).
    bearings = {v.place(5.0 * math.cos(a), 5.0 * math.sin(a)).split(" ", 3)[-1] for a in angles}
    heads = {v.heading(math.cos(a), math.sin(a)) for a in angles}
    assert bearings == table_phrases(BEARING_TABLES[precision])
    assert heads == table_phrases(HEADING_TABLES[precision])


def test_every_coarse_distance_phrase_is_reachable():
    v = TemplateVerbaliser("coarse")
    got = {v.place(d, 0.0) for d in np.arange(0.0, 12.0, 0.1)}
    expected = {p.format(bearing="in front of me") for _, p in DISTANCE_TABLES["coarse"]}
    assert got == expected


def test_coarse_utterance():
    text = TemplateVerbaliser("coarse")(make_msg(x_t=80, x_l=(0.3, 2.0, 0.0)))
    assert text == (
        "I saw them just to my left, a few seconds ago; they were heading to my left. "
        "I came from a few metres behind me."
    )


def test_masked_fields_are_left_out():
    v = TemplateVerbaliser()
    m = make_msg()
    assert v(apply_mask(m, frozenset({"x_l"}))) == (
        "I saw them, 5 seconds ago; they were heading left. I came from about 3 m behind me."
    )
    assert v(apply_mask(m, frozenset({"x_t"}))).startswith("I saw them about 4 m in front of me and slightly")
    assert "seconds" not in v(apply_mask(m, frozenset({"x_t"})))
    assert "heading" not in v(apply_mask(m, frozenset({"x_d"})))
    assert "came from" not in v(apply_mask(m, frozenset({"x_p"})))
    # x_p20 keeps the newest 20 of 100 points: the path now starts 0.6 m behind the speaker.
    assert v(apply_mask(m, frozenset({"x_p20"}))).endswith("I came from about 1 m behind me.")
    # Masked x_h: the other fields still reveal a sighting; an unseen speaker just says where it came from.
    assert v(apply_mask(m, frozenset({"x_h"}))).startswith("I saw them about 4 m")
    assert v(apply_mask(make_msg(x_h=0), frozenset({"x_h"}))) == "I came from about 3 m behind me."
    assert v(apply_mask(make_msg(x_h=0), frozenset({"x_h", "x_p"}))) == "I don't know."


def test_deterministic_and_from_comm_state():
    s = CommState(2, 1, CFG)
    pos = np.array([[0.0, 0.0, 0.0], [3.0, 1.0, 0.0]])
    s.reset(pos, np.zeros(2))
    s.update(pos, np.zeros(2), np.array([0.0, -1.0, 0.0]), lambda _i: True)
    v = make_verbaliser("template")
    text = v(s.message(0))
    assert text == v(s.message(0))
    assert text == (
        "I can see them about 3 m in front of me and slightly to my left right now; "
        "they are heading right. I haven't moved much."
    )


def test_registry_errors():
    assert "template" in VERBALISERS
    with pytest.raises(ValueError, match="choose one of"):
        make_verbaliser("qwen")
    with pytest.raises(ValueError, match="precision"):
        TemplateVerbaliser("vague")


# --- the language observation (tasks/observations.py) ------------------------------------------------
def test_language_obs_never_shows_the_previous_episodes_utterance(built_scenes_root):
    """Regression: the utterance cache was keyed on the message's step and survived reset, so a new
    episode's message at the same step number showed the previous episode's sentence."""
    import gymnasium as gym

    import commnav.tasks  # noqa: F401  (registers the envs)

    env = gym.make(
        "CommNav-v0", scenes_root=str(built_scenes_root), split="all", obs_mode="state", comm_mode="language"
    ).unwrapped
    try:
        answers = [make_msg(x_h=1), make_msg(x_h=0)]  # episode 1: "I saw them", episode 2: "No, ..."
        texts = []
        for seed, msg in enumerate(answers):
            env.reset(seed=seed, options={"scene": "test_000"})  # one house: one observation builder
            w = env.world
            # A message received at step 0 of each episode, set as the world's query handler sets it.
            w.last_message, w.last_message_step = msg, w.step_count
            w.last_message_robot_pose = np.array(w.robot_pose)
            texts.append(env.task.obs_builder.build()["comm"])
        assert texts == [TemplateVerbaliser()(m) for m in answers]
        assert texts[1].startswith("No, I haven't seen them.")
    finally:
        env.close()


def test_language_obs_speaks_in_the_tasks_own_time_step():
    """The verbaliser counts seconds with the task's control_timestep, not the default config's."""
    from types import SimpleNamespace

    from commnav.tasks.observations import ObservationBuilder

    cfg = TaskConfig(control_timestep=0.2, physics_timestep=0.01)
    builder = ObservationBuilder(SimpleNamespace(cfg=cfg), obs_mode="state", comm_mode="language")
    assert "10 seconds ago" in builder.verbaliser(make_msg(x_t=50))
