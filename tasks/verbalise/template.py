"""The template verbaliser (the first one CommNav shipped; kept as the env's default).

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

from commnav.tasks.config import TaskConfig
from commnav.tasks.verbalise.fields import half_up as _half_up
from commnav.tasks.verbalise.fields import read_fields

__all__ = [
    "BEARING_TABLES",
    "DISTANCE_TABLES",
    "HEADING_TABLES",
    "TIME_TABLES",
    "TemplateVerbaliser",
    "table_phrases",
]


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
    def __call__(self, msg, rng=None) -> str:
        """``msg``: a ``Message`` or a dict of one instance's S arrays; ``rng`` is unused (one phrasing)."""
        f = read_fields(msg)
        sentences = []
        if f.seen:
            s = "I can see them" if f.now else "I saw them"
            if f.loc is not None:
                s += " " + self.place(*f.loc)
            if f.now:
                s += " right now"
            elif f.x_t is not None:
                s += ", " + self.elapsed(f.x_t)
            if f.head is not None:
                s += f"; they {'are' if f.now else 'were'} heading {self.heading(*f.head)}"
            sentences.append(s + ".")
        elif f.x_h is not None:
            sentences.append("No, I haven't seen them.")
        if f.origin is not None:
            near = math.hypot(*f.origin) < self._distance[0][0]
            sentences.append("I haven't moved much." if near else f"I came from {self.place(*f.origin)}.")
        return " ".join(sentences) if sentences else "I don't know."
