"""S -> utterance (docs/TASK.md §6, language mode): the bystander's voices.

A verbaliser is a callable ``v(fields, rng) -> str``: ``fields`` is a ``tasks.comm.Message`` (the env)
or a dict of one instance's S arrays (a dataset row, docs/COMM.md); ``rng`` a numpy
Generator that picks the phrasing (same fields and rng state -> same sentence). Masked components are
left out instead of verbalised as zeros. None of them names a room, by design (paper Sec. III-B).

- ``template``: one fixed phrasing (``precision="precise"|"coarse"``), the env's default.
- ``precise``: LLM-like, many seeded phrasings, distances/times within rounding of S (paper Ex. 1-2).
- ``colloquial``: the human study's style: vague, approximate, omissions, "nope".
- ``llm``: an OpenAI-compatible chat-completions server, cached on disk; offline only
  (``commnav collect --verbalise llm``), refused by the env.

In the env (``comm_mode="language", verbaliser=...``) each message's rng is seeded from the message's
content (:func:`message_rng`), so an episode's utterances depend only on the episode.
"""

from __future__ import annotations

import hashlib
from typing import Protocol

import numpy as np

from commnav.tasks.verbalise.colloquial import ColloquialVerbaliser
from commnav.tasks.verbalise.fields import ROOM_WORDS, SFields, read_fields, room_word
from commnav.tasks.verbalise.llm import LLMError, LLMVerbaliser
from commnav.tasks.verbalise.precise import PreciseVerbaliser
from commnav.tasks.verbalise.split import verbalise_split
from commnav.tasks.verbalise.template import (
    BEARING_TABLES,
    DISTANCE_TABLES,
    HEADING_TABLES,
    TIME_TABLES,
    TemplateVerbaliser,
    table_phrases,
)

__all__ = [
    "BEARING_TABLES",
    "DISTANCE_TABLES",
    "ENV_VERBALISERS",
    "HEADING_TABLES",
    "ROOM_WORDS",
    "TIME_TABLES",
    "VERBALISERS",
    "ColloquialVerbaliser",
    "LLMError",
    "LLMVerbaliser",
    "PreciseVerbaliser",
    "SFields",
    "TemplateVerbaliser",
    "Verbaliser",
    "check_env_verbaliser",
    "make_verbaliser",
    "message_rng",
    "read_fields",
    "room_word",
    "table_phrases",
    "verbalise_split",
]


class Verbaliser(Protocol):
    def __call__(self, fields, rng: np.random.Generator | None = None) -> str: ...


#: Registry of verbalisers by CLI name.
VERBALISERS: dict[str, type] = {
    "template": TemplateVerbaliser,
    "precise": PreciseVerbaliser,
    "colloquial": ColloquialVerbaliser,
    "llm": LLMVerbaliser,
}
#: The ones cheap and local enough to run inside env.step.
ENV_VERBALISERS: tuple[str, ...] = tuple(k for k, v in VERBALISERS.items() if getattr(v, "online", True))


def make_verbaliser(name: str, **kwargs) -> Verbaliser:
    """Build a registered verbaliser by name (kwargs go to its constructor)."""
    try:
        cls = VERBALISERS[name]
    except KeyError:
        raise ValueError(f"unknown verbaliser {name!r}: choose one of {sorted(VERBALISERS)}") from None
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ValueError(f"verbaliser {name!r}: {exc}") from None


def check_env_verbaliser(name: str) -> None:
    """Raise a one-line ValueError unless ``name`` may run inside env.step."""
    if name == "llm":
        raise ValueError(
            "verbaliser 'llm' calls a server and runs offline only (`commnav collect --verbalise llm`), "
            f"never inside env.step: use one of {', '.join(ENV_VERBALISERS)} in the env"
        )
    if name not in ENV_VERBALISERS:
        raise ValueError(f"unknown verbaliser {name!r}: choose one of {', '.join(ENV_VERBALISERS)}")


def message_rng(msg, seed: int = 0) -> np.random.Generator:
    """A Generator seeded from a message's content (and ``seed``): the env's per-message phrasing."""
    f = read_fields(msg)
    h = hashlib.sha256(repr((f, getattr(msg, "speaker", None), getattr(msg, "step", None))).encode())
    return np.random.default_rng([seed, int.from_bytes(h.digest()[:8], "little")])
