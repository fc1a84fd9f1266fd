"""One instance's S, read once for every verbaliser: from a live ``Message`` or a dataset row.

A dataset row is a mapping of the contract's fields (docs in /tasks/comm_data.py): ``x_h`` 0/1,
``x_t`` steps, ``x_l`` (3,), ``x_d`` (3,), ``x_p`` (P, 3) oldest first, all in the speaker's frame
(+x ahead, +y left). A mapping may also carry ``masked`` (names as in ``tasks.comm.MASK_NAMES``).
Masked components become ``None`` so verbalisers leave them out instead of speaking zeros.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from commnav.tasks.comm import Message, kept_path, parse_mask, path_keep

# Below this many metres an xy vector has no meaningful direction (also: a masked, zeroed field).
MIN_VECTOR = 1e-6
# Closer than this (m), a place is "right next to me" and a path start "I haven't moved much".
NEAR = 0.5

# Place names a bystander must not use (paper Sec. III-B: egocentric directions only, no semantic
# look-ups). Tests and the LLM client's reply check use this one list.
ROOM_WORDS = (
    "kitchen",
    "bedroom",
    "bathroom",
    "living room",
    "livingroom",
    "dining",
    "hallway",
    "hall",
    "corridor",
    "office",
    "garage",
    "lounge",
    "toilet",
    "closet",
    "storeroom",
    "pantry",
    "laundry",
    "study",
    "balcony",
    "yard",
    "garden",
    "staircase",
    "stairs",
    "lobby",
    "foyer",
    "entrance",
    "room",
)
_ROOM_RE = re.compile(r"\b(" + "|".join(re.escape(w) for w in ROOM_WORDS) + r")s?\b", re.IGNORECASE)


def room_word(text: str) -> str | None:
    """The first place name in ``text`` (case-insensitive, whole words), else None."""
    m = _ROOM_RE.search(text)
    return m.group(0) if m else None


@dataclass(frozen=True)
class SFields:
    """S as a verbaliser reads it; ``None`` = masked (or, for vectors, absent)."""

    x_h: int | None  # 0/1; None when masked
    x_t: int | None  # steps since the last sighting; None when masked
    loc: tuple[float, float] | None  # last-seen target position (x, y), speaker frame
    head: tuple[float, float] | None  # last-seen target heading (x, y), speaker frame
    origin: tuple[float, float] | None  # oldest kept path point (x, y): where the speaker came from
    path_len: float  # length (m) of the kept path polyline

    @property
    def seen(self) -> bool:
        """Whether the speaker has seen the target; a masked x_h is inferred from the other fields
        exactly as a structured reader could."""
        return bool(self.x_h) or self.loc is not None or self.head is not None or bool(self.x_t)

    @property
    def now(self) -> bool:
        """Seeing the target at this very step (x_t known and 0)."""
        return self.seen and self.x_t == 0


def _xy(v) -> tuple[float, float] | None:
    x, y = float(v[0]), float(v[1])
    return (x, y) if math.hypot(x, y) > MIN_VECTOR else None


def _path_parts(path: np.ndarray) -> tuple[tuple[float, float] | None, float]:
    if len(path) == 0:
        return None, 0.0
    p = np.asarray(path, dtype=np.float64)
    length = float(np.hypot(*np.diff(p[:, :2], axis=0).T).sum()) if len(p) > 1 else 0.0
    return (float(p[0, 0]), float(p[0, 1])), length


def read_fields(obj) -> SFields:
    """``Message`` or mapping of S arrays -> :class:`SFields` (raises a one-line ValueError if a field
    is missing)."""
    if isinstance(obj, Message):
        masked, x_h, x_t, x_l, x_d, path = obj.masked, obj.x_h, obj.x_t, obj.x_l, obj.x_d, kept_path(obj)
    elif isinstance(obj, Mapping):
        missing = [k for k in ("x_h", "x_t", "x_l", "x_d", "x_p") if k not in obj]
        if missing:
            raise ValueError(
                f"instance lacks S field(s) {missing}: pass a dict with x_h, x_t, x_l, x_d, x_p "
                "(tasks/verbalise, docs/COMM.md)"
            )
        masked = parse_mask(obj.get("masked", ()))
        x_h, x_t, x_l, x_d = obj["x_h"], obj["x_t"], obj["x_l"], obj["x_d"]
        full = np.asarray(obj["x_p"])
        path = full[len(full) - path_keep(masked, len(full)) :]
    else:
        raise ValueError(f"cannot verbalise a {type(obj).__name__}: pass a tasks.comm.Message or a dict of S")
    origin, length = _path_parts(path)
    return SFields(
        x_h=None if "x_h" in masked else int(round(float(x_h))),
        x_t=None if "x_t" in masked else int(round(float(x_t))),
        loc=None if "x_l" in masked else _xy(x_l),
        head=None if "x_d" in masked else _xy(x_d),
        origin=origin,
        path_len=length,
    )


def angle_deg(xy: tuple[float, float]) -> float:
    """Bearing of a speaker-frame vector in degrees, (-180, 180], positive to the left."""
    return math.degrees(math.atan2(xy[1], xy[0]))


def dist(xy: tuple[float, float]) -> float:
    return math.hypot(xy[0], xy[1])


def half_up(v: float) -> int:
    # round() is banker's rounding (2.5 -> 2); people round half up.
    return int(math.floor(v + 0.5))


def side(deg: float) -> str:
    return "left" if deg > 0 else "right"
