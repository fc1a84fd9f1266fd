"""A CommNav checkout whose commands a benchmark times: this one, or another one given as `--baseline
CHECKOUT` (`commnav bench eval | train | scenes | env`), run alternately so a load change hits both."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

__all__ = ["Checkout"]


@dataclass(frozen=True)
class Checkout:
    """A checkout to time: its python (with commnav installed from that checkout) and folder. A bench's
    subclass sets `error`, the ValueError subclass a bad `--baseline` raises."""

    label: str
    python: str
    root: Path

    error: ClassVar[type[ValueError]] = ValueError

    @classmethod
    def this(cls) -> Checkout:
        return cls("this", sys.executable, Path(__file__).resolve().parent.parent)

    @classmethod
    def baseline(cls, path: Path | str) -> Checkout:
        root = Path(path).expanduser().resolve()
        python = root / ".venv" / "bin" / "python"
        if not (root / "commnav_cli").is_dir():
            raise cls.error(f"--baseline {path} is not a CommNav checkout (no commnav_cli/): pass one")
        if not python.is_file():
            raise cls.error(
                f"--baseline {path} has no .venv/bin/python: create one there with commnav installed "
                "editable from that checkout (python -m venv .venv && .venv/bin/pip install -e .)"
            )
        return cls("baseline", str(python), root)
