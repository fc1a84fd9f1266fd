"""``precise``: LLM-like sentences with distances, times and egocentric directions (paper Ex. 1-2).

"I saw them about 4 m in front of me and slightly to my right, 5 seconds ago; they were heading left.
I approached from behind." / "No. I haven't seen them. I came from about 6 m behind and from my left."

Every unmasked component of S is spoken (x_h, x_t in seconds via ``TaskConfig.control_timestep``,
x_l, x_d, x_p's start); the rng only picks among equivalent phrasings and word orders, so the
numbers always stay within rounding of S (whole metres, whole seconds below 90 s, whole minutes
above) and every direction stays in its sector. No room names, by design (paper Sec. III-B).
"""

from __future__ import annotations

import numpy as np

from commnav.tasks.config import TaskConfig
from commnav.tasks.verbalise.fields import NEAR, SFields, angle_deg, dist, half_up, read_fields, side

__all__ = ["BEARINGS", "HEADINGS", "PATH_BEARINGS", "PATH_SHORT", "PreciseVerbaliser", "sector"]

# Sectors: (upper bound on |angle| in degrees, phrasings); angle = atan2(y, x) in the speaker frame,
# positive to the left; "{s}" becomes left/right. The first sector whose bound >= |angle| wins.
BEARINGS: tuple[tuple[float, tuple[str, ...]], ...] = (
    (15.0, ("in front of me", "straight ahead of me", "right in front of me", "directly ahead of me")),
    (
        45.0,
        (
            "in front of me and slightly to my {s}",
            "ahead of me and a little to my {s}",
            "in front of me, a bit to my {s}",
            "slightly to my {s} in front of me",
        ),
    ),
    (75.0, ("in front of me and to my {s}", "ahead of me on my {s}", "diagonally ahead of me on my {s}")),
    (105.0, ("to my {s}", "on my {s}", "directly to my {s}", "off to my {s}")),
    (135.0, ("behind me and to my {s}", "behind me on my {s}", "diagonally behind me on my {s}")),
    (
        165.0,
        (
            "behind me and slightly to my {s}",
            "behind me, a little to my {s}",
            "behind me and a bit to my {s}",
        ),
    ),
    (180.0, ("behind me", "right behind me", "directly behind me")),
)
# Where the speaker came from: the same sectors, with the paper's "behind and from my left" forms.
PATH_BEARINGS: tuple[tuple[float, tuple[str, ...]], ...] = tuple(
    (b, p + extra)
    for (b, p), extra in zip(
        BEARINGS,
        ((), (), (), (), ("behind and from my {s}",), ("behind and slightly from my {s}",), ("behind",)),
        strict=True,
    )
)
# "I approached from ..." without a distance (paper Ex. 1: "I approached from behind").
PATH_SHORT: tuple[tuple[float, tuple[str, ...]], ...] = (
    (15.0, ("the front", "straight ahead")),
    (45.0, ("ahead, slightly from my {s}",)),
    (75.0, ("ahead on my {s}", "the front {s}")),
    (105.0, ("my {s}", "the {s}")),
    (135.0, ("behind on my {s}", "the back {s}")),
    (165.0, ("behind, slightly from my {s}",)),
    (180.0, ("behind", "directly behind")),
)
HEADINGS: tuple[tuple[float, tuple[str, ...]], ...] = (
    (22.5, ("forward", "straight ahead", "the same way I'm facing")),
    (67.5, ("forward and to the {s}", "ahead and to my {s}", "diagonally forward to my {s}")),
    (112.5, ("{s}", "to my {s}", "towards my {s}")),
    (157.5, ("backward and to the {s}", "back and to my {s}", "diagonally backward to my {s}")),
    (180.0, ("backward", "the opposite way to me", "away from the way I'm facing")),
)

_UNSEEN = (
    "No. I haven't seen them.",
    "No, I haven't seen them.",
    "No, I haven't seen them at all.",
    "Sorry, I haven't seen them.",
    "No, I have not seen them.",
    "I haven't seen them, sorry.",
)
_OPEN_PAST = ("I saw them", "Yes, I saw them", "Yes. I saw them", "I spotted them", "Yes, I last saw them")
_OPEN_TIME_FIRST = ("I saw them", "I spotted them")
_OPEN_NOW = ("I can see them", "Yes, I can see them", "I see them")
_HEAD_VERB_PAST = ("they were heading", "they were walking", "they were going", "they were moving")
_HEAD_VERB_NOW = ("they are heading", "they are walking", "they are going")
_HEAD_ING = ("heading", "walking", "going")
_ABOUT = ("about", "roughly", "around")
_NEAR_PLACE = ("right next to me", "right beside me", "just next to me")
_STILL = ("I haven't moved much.", "I've been standing about here.", "I've stayed around here.")
_NOTHING = ("I don't know.", "I can't tell you anything.")


def sector(table: tuple[tuple[float, tuple[str, ...]], ...], deg: float) -> int:
    """Index of the sector of ``table`` that holds angle ``deg``."""
    for i, (bound, _) in enumerate(table):
        if abs(deg) <= bound:
            return i
    return len(table) - 1


def _pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


def _angle_phrase(table, xy, rng) -> str:
    deg = angle_deg(xy)
    return _pick(rng, table[sector(table, deg)][1]).format(s=side(deg))


class PreciseVerbaliser:
    """Seeded LLM-style verbaliser: ``v(fields, rng) -> str`` (fields: Message or dict of S arrays)."""

    name = "precise"
    online = True  # cheap and local: allowed inside env.step

    def __init__(self, cfg: TaskConfig | None = None):
        self.cfg = cfg or TaskConfig()

    # --- phrases ------------------------------------------------------------------------------------
    def metres(self, d: float, rng) -> str:
        n = max(1, half_up(d))
        unit = _pick(rng, ("m", "metre" if n == 1 else "metres", "meter" if n == 1 else "meters"))
        return f"{_pick(rng, _ABOUT)} {n} {unit}"

    def place(self, xy, rng, table=BEARINGS) -> str:
        """Distance and bearing: "about 4 m in front of me and slightly to my right"."""
        if dist(xy) < NEAR:
            return _pick(rng, _NEAR_PLACE)
        return f"{self.metres(dist(xy), rng)} {_angle_phrase(table, xy, rng)}"

    def elapsed(self, steps: int, rng) -> str:
        secs = steps * self.cfg.control_timestep
        if secs < 1.0:
            return _pick(rng, ("a moment ago", "just a moment ago", "less than a second ago"))
        n = half_up(secs)
        if secs < 90.0:
            if n == 1:
                return _pick(rng, ("1 second ago", "about 1 second ago"))
            return _pick(rng, ("{n} seconds ago", "about {n} seconds ago", "roughly {n} seconds ago")).format(
                n=n
            )
        m = half_up(secs / 60.0)
        return _pick(
            rng, ("about {m} minutes ago", "roughly {m} minutes ago", "around {m} minutes ago")
        ).format(m=m)

    def heading(self, xy, rng) -> str:
        return _angle_phrase(HEADINGS, xy, rng)

    # --- sentences ----------------------------------------------------------------------------------
    def sighting(self, f: SFields, rng) -> str:
        now = f.now
        opener = _pick(rng, _OPEN_NOW if now else _OPEN_PAST)
        place = self.place(f.loc, rng) if f.loc is not None else None
        when = None if now or f.x_t is None else self.elapsed(f.x_t, rng)
        head = self.heading(f.head, rng) if f.head is not None else None
        if when is not None and rng.random() < 0.3:  # "5 seconds ago, I saw them about 4 m ..."
            s = f"{when[0].upper()}{when[1:]}, {_pick(rng, _OPEN_TIME_FIRST)}" + (
                f" {place}" if place else ""
            )
        else:
            s = opener + (f" {place}" if place else "")
            if now:  # not "on my right right now"
                s += " at the moment" if s.endswith("right") else " right now"
            elif when is not None:
                s += f", {when}"
        if head is None:
            return s + "."
        style = int(rng.integers(3))
        if style == 0:
            return f"{s}; {_pick(rng, _HEAD_VERB_NOW if now else _HEAD_VERB_PAST)} {head}."
        if style == 1:
            return f"{s}, {_pick(rng, _HEAD_ING)} {head}."
        verb = _pick(rng, _HEAD_VERB_NOW if now else _HEAD_VERB_PAST)
        return f"{s}. {verb[0].upper()}{verb[1:]} {head}."

    def came_from(self, f: SFields, rng) -> str:
        if dist(f.origin) < NEAR:
            return _pick(rng, _STILL)
        if rng.random() < 0.2:
            return f"I approached from {_angle_phrase(PATH_SHORT, f.origin, rng)}."
        verb = _pick(rng, ("I came from", "I walked here from", "I came over from"))
        return f"{verb} {self.place(f.origin, rng, PATH_BEARINGS)}."

    def __call__(self, fields, rng: np.random.Generator | None = None) -> str:
        rng = np.random.default_rng(0) if rng is None else rng
        f = read_fields(fields)
        out = []
        if f.seen:
            out.append(self.sighting(f, rng))
        elif f.x_h is not None:
            out.append(_pick(rng, _UNSEEN))
        if f.origin is not None:
            out.append(self.came_from(f, rng))
        return " ".join(out) if out else _pick(rng, _NOTHING)
