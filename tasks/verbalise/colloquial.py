"""``colloquial``: how the paper's human-study participants spoke (Sec. IV-C).

"We were together 2 seconds ago, now he moved towards my right" / "I met him 10 seconds ago" /
"No, I haven't seen them" / "Yes, I saw them behind me. They were going left."

Approximate times ("a few seconds ago", "a minute ago"), four coarse directions, no metres, and
omissions: the rng drops the heading, the time, the place or the path now and then, answers a bare
"no"/"nope" to x_h = 0 about a third of the time, and adds hedges and fillers. Seeded like
``precise`` (same input and rng state -> same sentence). Masked components are never spoken.
"""

from __future__ import annotations

import numpy as np

from commnav.tasks.config import TaskConfig
from commnav.tasks.verbalise.fields import SFields, angle_deg, dist, read_fields, side

__all__ = ["ColloquialVerbaliser", "OMIT"]

#: Probability of leaving each part out of a sighting answer (the study's answers "omit precise spatial
#: or temporal details"); "path" is the probability of NOT saying where the speaker came from.
OMIT = {"time": 0.2, "place": 0.25, "heading": 0.35, "path": 0.7, "bare_no": 0.35}

_BARE_NO = ("No.", "Nope.", "No, sorry.", "Nah.", "No")
_NO = (
    "No, haven't seen them.",
    "Nope, I haven't seen them.",
    "Hmm, no, I don't think I've seen them.",
    "No, sorry, I haven't seen anyone like that.",
    "I haven't seen them, no.",
    "No, I haven't seen them",
)
_YES = ("Yes, I saw them", "Yeah, I saw them", "Yep, saw them", "I met them", "I met him", "I saw him")
_NOW = ("They're right there", "I can see them now", "Oh, they're just there", "Yeah, they're right there")
_HEDGE_START = ("Um, ", "Uh, ", "Hmm, ", "Oh, ", "Well, ")
_HEDGE_END = (", I think.", ", I'm not sure.", ", I guess.", ", more or less.")
# Four coarse sectors (|angle| <= 45 front, <= 135 side, else behind), each a few ways.
_PLACE = (
    ("in front of me", "ahead", "up ahead", "over there in front"),
    ("on my {s}", "to my {s}", "over on the {s}", "to the {s}"),
    ("behind me", "back there", "behind"),
)
_CLOSE = ("right here", "right next to me", "close by")
_FAR = ("a bit further away, {p}", "way over {p}", "far off, {p}")
_HEADING = (
    ("going forward", "walking ahead", "going the same way as me"),
    ("going {s}", "heading to my {s}", "going off to the {s}", "moving towards my {s}"),
    ("going the other way", "walking back", "coming back this way"),
)
_FROM = (
    ("up ahead", "the front"),
    ("the {s}", "my {s}", "over on the {s}"),
    ("behind", "back there"),
)


def _pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


def _coarse(table, xy, rng) -> str:
    deg = angle_deg(xy)
    idx = 0 if abs(deg) <= 45.0 else 1 if abs(deg) <= 135.0 else 2
    return _pick(rng, table[idx]).format(s=side(deg))


class ColloquialVerbaliser:
    """Seeded human-study-style verbaliser: ``v(fields, rng) -> str``."""

    name = "colloquial"
    online = True

    def __init__(self, cfg: TaskConfig | None = None, omit: dict | None = None):
        self.cfg = cfg or TaskConfig()
        self.omit = {**OMIT, **(omit or {})}
        unknown = sorted(set(self.omit) - set(OMIT))
        if unknown:
            raise ValueError(f"unknown colloquial omission(s) {unknown}: use {sorted(OMIT)}")

    def _skip(self, part: str, rng) -> bool:
        return rng.random() < self.omit[part]

    def when(self, steps: int, rng) -> str:
        secs = steps * self.cfg.control_timestep
        if secs < 3.0:
            return _pick(rng, ("just now", "a second ago", "a moment ago"))
        if secs < 8.0:
            return _pick(rng, ("a few seconds ago", "a couple of seconds ago", "like 5 seconds ago"))
        if secs < 20.0:
            return _pick(rng, ("a few seconds ago", "10 seconds ago", "like ten seconds ago"))
        if secs < 45.0:
            return _pick(rng, ("half a minute ago", "a little while ago", "maybe 30 seconds ago"))
        if secs < 100.0:
            return _pick(rng, ("a minute ago", "about a minute ago", "a minute or so ago"))
        return _pick(rng, ("a couple of minutes ago", "a while ago", "a few minutes ago", "ages ago"))

    def place(self, xy, rng) -> str:
        d = dist(xy)
        if d < 1.5:
            return _pick(rng, _CLOSE)
        p = _coarse(_PLACE, xy, rng)
        return _pick(rng, _FAR).format(p=p) if d > 6.0 else p

    def sighting(self, f: SFields, rng) -> str:
        now = f.now
        place = None if f.loc is None or self._skip("place", rng) else self.place(f.loc, rng)
        when = None if now or f.x_t is None or self._skip("time", rng) else self.when(f.x_t, rng)
        head = None if f.head is None or self._skip("heading", rng) else _coarse(_HEADING, f.head, rng)
        he = False  # "I met him ... he was going left": one pronoun per answer
        if now:
            s = _pick(rng, _NOW) + (f", {place}" if place else "")
        elif when and f.loc is not None and dist(f.loc) < 1.5 and f.x_t * self.cfg.control_timestep < 3.0:
            s = f"We were together {when}"  # the study's "We were together 2 seconds ago"
            place = None
        else:
            s = _pick(rng, _YES)
            he = s.endswith("him")
            if rng.random() < 0.2:
                s = s.replace("I ", "I think I ", 1) if "I " in s else s
            parts = [p for p in (place, when) if p]
            if len(parts) == 2 and rng.random() < 0.5:
                parts.reverse()  # "I met him a minute ago, on my left"
            if parts:
                s += " " + ", ".join(parts)
        if head:
            # "now he's going right" only for a recent sighting (the study's "... 2 seconds ago, now he
            # moved towards my right"); an old one is told in the past.
            recent = now or (f.x_t is not None and f.x_t * self.cfg.control_timestep < 15.0)
            style = int(rng.integers(3 if recent else 2))
            if style == 0:
                verb = ("is" if he else "are") if now else ("was" if he else "were")
                s += f". {'He' if he else 'They'} {verb} {head}"
            elif style == 1:
                s += f", {head}"  # "behind me, going left"
            else:
                s += f", now {'he is' if he else 'they are'} {head}"
        if rng.random() < 0.25 and not s.startswith("Oh"):
            hedge = _pick(rng, _HEDGE_START)
            s = hedge + (s if s.startswith("I ") else s[0].lower() + s[1:])
        if rng.random() < 0.12:
            return s + _pick(rng, _HEDGE_END)
        return s + "."

    def came_from(self, f: SFields, rng) -> str:
        if dist(f.origin) < 1.0:
            return _pick(rng, ("I've been here a while.", "I haven't really moved."))
        verb = _pick(rng, ("I came from", "I just came from", "I was coming from"))
        return f"{verb} {_coarse(_FROM, f.origin, rng)}."

    def __call__(self, fields, rng: np.random.Generator | None = None) -> str:
        rng = np.random.default_rng(0) if rng is None else rng
        f = read_fields(fields)
        if f.seen:
            out = [self.sighting(f, rng)]
        elif f.x_h is not None:
            if self._skip("bare_no", rng):
                return _pick(rng, _BARE_NO)
            out = [_pick(rng, _NO)]
            out[0] += "" if out[0].endswith(".") else "."
        else:
            out = []
        if f.origin is not None and not self._skip("path", rng):
            out.append(self.came_from(f, rng))
        return " ".join(out) if out else _pick(rng, ("Not sure.", "I don't know, sorry."))
