"""S -> utterance (spec 6, language mode): a pluggable :class:`Verbaliser` and a template one.

The paper uses an instruction-following LLM; :class:`TemplateVerbaliser` is its deterministic
stand-in: same content (distance, egocentric bearing, time, heading, where the speaker came from),
no room names. ``precision="precise"`` gives numbers like the paper's LLM ("about 4 m in front of me
and slightly to my right, 5 seconds ago"); ``"coarse"`` speaks like the paper's human-study
participants ("just to my right, a few seconds ago").

Masked components (``Message.masked``, see ``tasks.comm.apply_mask``) are left out of the utterance
instead of being verbalised as zeros.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from tasks.comm import Message, kept_path
from tasks.config import TaskConfig

__all__ = [
    "BEARING_TABLES",
    "DISTANCE_TABLES",
    "HEADING_TABLES",
    "VERBALISERS",
    "TIME_TABLES",
    "TemplateVerbaliser",
    "Verbaliser",
    "make_verbaliser",
    "table_phrases",
]


class Verbaliser(Protocol):
    def __call__(self, msg: Message) -> str: ...


# Angle tables: (upper bound on |angle| in degrees, phrase); angle = atan2(y, x) in the speaker frame,
# positive to the left. "{side}" becomes "left" or "right". First entry whose bound >= |angle| wins.
BEARING_TABLES: dict[str, tuple[tuple[float, str], ...]] = {
    "precise": (
        (15.0, "in front of me"),
        (45.0, "in front of me and slightly to my {side}"),
        (75.0, "in front of me and to my {side}"),
        (105.0, "to my {side}"),
        (135.0, "behind me and to my {side}"),
        (165.0, "behind me and slightly to my {side}"),
        (180.0, "behind me"),
    ),
    "coarse": (
        (45.0, "in front of me"),
        (135.0, "to my {side}"),
        (180.0, "behind me"),
    ),
}
HEADING_TABLES: dict[str, tuple[tuple[float, str], ...]] = {
    "precise": (
        (22.5, "forward"),
        (67.5, "forward and to the {side}"),
        (112.5, "{side}"),
        (157.5, "backward and to the {side}"),
        (180.0, "backward"),
    ),
    "coarse": (
        (45.0, "forward"),
        (135.0, "to my {side}"),
        (180.0, "backward"),
    ),
}
# Distance tables: (upper bound in metres, phrase); "{m}" = whole metres, "{bearing}" = bearing phrase.
DISTANCE_TABLES: dict[str, tuple[tuple[float, str], ...]] = {
    "precise": (
        (0.5, "right next to me"),
        (math.inf, "about {m} m {bearing}"),
    ),
    "coarse": (
        (0.5, "right next to me"),
        (3.0, "just {bearing}"),
        (8.0, "a few metres {bearing}"),
        (math.inf, "far {bearing}"),
    ),
}
# Time tables: (upper bound in seconds, phrase); "{s}" = whole seconds, "{min}" = whole minutes.
TIME_TABLES: dict[str, tuple[tuple[float, str], ...]] = {
    "precise": (
        (1.0, "a moment ago"),
        (1.5, "1 second ago"),
        (59.5, "{s} seconds ago"),
        (90.0, "about 1 minute ago"),
        (math.inf, "about {min} minutes ago"),
    ),
    "coarse": (
        (3.0, "just now"),
        (15.0, "a few seconds ago"),
        (60.0, "a little while ago"),
        (math.inf, "a long time ago"),
    ),
}
# Below this many metres an xy vector has no meaningful direction (also: a masked, zeroed field).
_MIN_VECTOR = 1e-6


def table_phrases(table: tuple[tuple[float, str], ...]) -> set[str]:
    """Every phrase an angle table can produce (``{side}`` expanded), for reachability checks."""
    out = set()
    for _, phrase in table:
        out.update(
            {phrase.format(side="left"), phrase.format(side="right")} if "{side}" in phrase else {phrase}
        )
    return out


def _lookup(table: tuple[tuple[float, str], ...], value: float) -> str:
    for bound, phrase in table:
        if value < bound:
            return phrase
    return table[-1][1]


def _angle_phrase(table: tuple[tuple[float, str], ...], x: float, y: float) -> str:
    deg = math.degrees(math.atan2(y, x))
    for bound, phrase in table:
        if abs(deg) <= bound:
            return phrase.format(side="left" if deg > 0 else "right") if "{side}" in phrase else phrase
    return table[-1][1]


def _half_up(v: float) -> int:
    # round() is banker's rounding (2.5 -> 2); people round half up.
    return int(math.floor(v + 0.5))


class TemplateVerbaliser:
    """Deterministic template verbaliser. ``precision``: "precise" (numbers) or "coarse" (colloquial)."""

    def __init__(self, precision: str = "precise", cfg: TaskConfig | None = None):
        if precision not in BEARING_TABLES:
            raise ValueError(f"unknown precision {precision!r}: use one of {sorted(BEARING_TABLES)}")
        self.precision = precision
        self.cfg = cfg or TaskConfig()
        self._bearing = BEARING_TABLES[precision]
        self._heading = HEADING_TABLES[precision]
        self._distance = DISTANCE_TABLES[precision]
        self._time = TIME_TABLES[precision]

    # --- phrases ---------------------------------------------------------------------------------
    def place(self, x: float, y: float) -> str:
        """Where a speaker-frame point is: "about 4 m in front of me and slightly to my right"."""
        d = math.hypot(x, y)
        phrase = _lookup(self._distance, d)
        bearing = _angle_phrase(self._bearing, x, y) if "{bearing}" in phrase else ""
        return phrase.format(m=_half_up(d), bearing=bearing)

    def heading(self, x: float, y: float) -> str:
        return _angle_phrase(self._heading, x, y)

    def elapsed(self, steps: int) -> str:
        secs = steps * self.cfg.control_timestep
        return _lookup(self._time, secs).format(s=_half_up(secs), min=_half_up(secs / 60.0))

    # --- the utterance -----------------------------------------------------------------------------
    def __call__(self, msg: Message) -> str:
        masked = msg.masked
        loc = None if "x_l" in masked else _xy(msg.x_l)
        head = None if "x_d" in masked else _xy(msg.x_d)
        t_known = "x_t" not in masked
        # A masked x_h is inferred from the other fields exactly as a structured reader could.
        seen = bool(msg.x_h) or loc is not None or head is not None or (t_known and msg.x_t > 0)
        sentences = []
        if seen:
            now = t_known and msg.x_t == 0
            s = "I can see them" if now else "I saw them"
            if loc is not None:
                s += " " + self.place(*loc)
            if now:
                s += " right now"
            elif t_known:
                s += ", " + self.elapsed(msg.x_t)
            if head is not None:
                s += f"; they {'are' if now else 'were'} heading {self.heading(*head)}"
            sentences.append(s + ".")
        elif "x_h" not in masked:
            sentences.append("No, I haven't seen them.")
        path = kept_path(msg)
        if len(path):
            x, y = float(path[0, 0]), float(path[0, 1])
            near = math.hypot(x, y) < self._distance[0][0]
            sentences.append("I haven't moved much." if near else f"I came from {self.place(x, y)}.")
        return " ".join(sentences) if sentences else "I don't know."


def _xy(v: np.ndarray) -> tuple[float, float] | None:
    x, y = float(v[0]), float(v[1])
    return (x, y) if math.hypot(x, y) > _MIN_VECTOR else None


#: Registry of verbalisers by CLI name.
VERBALISERS: dict[str, type] = {"template": TemplateVerbaliser}


def make_verbaliser(name: str, **kwargs) -> Verbaliser:
    """Build a registered verbaliser by name (kwargs go to its constructor)."""
    try:
        cls = VERBALISERS[name]
    except KeyError:
        raise ValueError(f"unknown verbaliser {name!r}: choose one of {sorted(VERBALISERS)}") from None
    return cls(**kwargs)
