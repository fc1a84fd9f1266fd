"""How metrics are printed (shared by summary.md and the report, so both read the same)."""

from __future__ import annotations

import math
from pathlib import Path

#: Column headers with the paper's arrows (up = higher is better).
HEADERS = {
    "S": "S ↑",
    "S_steps": "S_steps ↓",
    "SPS": "SPS ↑",
    "F": "F ↑",
    "CR": "CR ↓",
    "CR_T": "CR_T ↓",
    "ES": "ES ↑",
    "messages": "messages",
    "any_message": "any message",
    "identified": "identified",
    "comm_error_mean": "COMM error (m)",
}
#: Decimals of the mean; S_steps is a step count (the paper prints it as an integer).
_MEAN_DECIMALS = {"S_steps": 0, "messages": 2, "comm_error_mean": 2}
_DEFAULT_DECIMALS = 2


def fmt(metric: str, x: float | None, spread: bool = False) -> str:
    """One number: '-' when undefined. Spreads (std, CI half-widths) always get 2 decimals."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    d = _DEFAULT_DECIMALS if spread else _MEAN_DECIMALS.get(metric, _DEFAULT_DECIMALS)
    return f"{x:.{d}f}"


def fmt_pm(metric: str, mean: float | None, pm: float | None) -> str:
    """'mean ± pm', or just the mean when the spread is undefined."""
    if pm is None or (isinstance(pm, float) and math.isnan(pm)):
        return fmt(metric, mean)
    return f"{fmt(metric, mean)} ± {fmt(metric, pm, spread=True)}"


def fmt_ci(metric: str, ci: list | None) -> str:
    if not ci or any(c is None or (isinstance(c, float) and math.isnan(c)) for c in ci):
        return "-"
    return f"[{fmt(metric, ci[0], spread=True)}, {fmt(metric, ci[1], spread=True)}]"


def fmt_speed(scale: float) -> str:
    """Table III's Speed column: 1 and ½ as the paper prints them."""
    if scale == 0.5:
        return "½"
    return f"{scale:g}"


def run_names(labels: list[str], folders: list) -> list[str]:
    """How reports name runs: the label (the policy, by default) and, where it says something more, the
    run's folder: "comm (comm-ft)". The folder is left out when it is the label itself; runs whose names
    still coincide show more of their path ("comm (a/comm)") until they differ or the path runs out."""
    paths = [Path(f).resolve() for f in folders]  # "." names its folder too
    depth = [1] * len(labels)

    def name(i: int) -> str:
        shown = "/".join(paths[i].parts[-depth[i] :])
        return labels[i] if shown == labels[i] else f"{labels[i]} ({shown})"

    names = [name(i) for i in range(len(labels))]
    while True:
        clash = [i for i, n in enumerate(names) if names.count(n) > 1 and depth[i] < len(paths[i].parts)]
        if not clash:
            return names
        for i in clash:
            depth[i] += 1
        names = [name(i) for i in range(len(labels))]


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"
