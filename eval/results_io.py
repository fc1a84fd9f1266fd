"""Writing and reading a run's results: `results.json`, `episodes.csv`, `summary.md` (all atomic).

`results.json` holds everything needed to rebuild tables: the run config and hash, library versions,
the resolved task config, per-episode rows, aggregates and, under "timing" only, wall-clock numbers.
Every other part is deterministic, so two runs of one config give byte-identical files but "timing".
"""

from __future__ import annotations

import csv
import importlib.metadata
import io
import json
import math
import platform
import tomllib
from pathlib import Path

from commnav.fileio import atomic_write_bytes
from commnav.tasks.metrics import EPISODE_LOG_KEYS

from .aggregate import METRICS
from .formatting import HEADERS, fmt, fmt_ci, fmt_pm, fmt_speed, markdown_table
from .worker import TIMING_FIELDS

RESULTS_JSON = "results.json"
EPISODES_CSV = "episodes.csv"
SUMMARY_MD = "summary.md"
FORMAT = "commnav-eval-results/1"
_ROW_LEAD = ("seed", "episode_id", "scene", "reset_seed")
_ROW_TAIL = ("oracle_min_steps", "steps", "env_steps", "return")
_REPO_ROOT = Path(__file__).resolve().parent.parent


def _dist_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def _commnav_version() -> str:
    """The installed distribution's version, else the source tree's pyproject (an uninstalled checkout)."""
    v = _dist_version("commnav")
    if v != "not installed":
        return v
    try:
        return tomllib.loads((_REPO_ROOT / "pyproject.toml").read_text())["project"]["version"] + " (source)"
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return "unknown"


def collect_versions() -> dict:
    """Versions that can change the numbers. Read from package metadata: importing torch takes seconds."""
    return {
        "commnav": _commnav_version(),
        "mujoco": _dist_version("mujoco"),
        "python": platform.python_version(),
        "numpy": _dist_version("numpy"),
        "torch": _dist_version("torch"),
    }


def jsonable(obj):
    """Recursively: NaN/inf -> None, numpy scalars -> Python, tuples -> lists (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, str):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def strip_timing(row: dict) -> dict:
    return {k: v for k, v in row.items() if k not in TIMING_FIELDS}


def row_columns(rows: list[dict]) -> list[str]:
    """CSV column order: identity, paper metrics, episode extras, anything else (sorted), then the
    episode log (docs/TASK.md §9) in its order: the columns of files written before the log came first
    stay a prefix."""
    keys = set().union(*(r.keys() for r in rows)) if rows else set()
    fixed = [k for k in (*_ROW_LEAD, *METRICS, *_ROW_TAIL) if k in keys]
    log = [k for k in EPISODE_LOG_KEYS if k in keys]
    return fixed + sorted(keys - set(fixed) - set(log)) + log


def build_results(
    config: dict, task_config: dict, versions: dict, rows: list[dict], aggregates: dict, timing: dict
) -> dict:
    return jsonable(
        {
            "format": FORMAT,
            "config": config,
            "versions": versions,
            "task_config": task_config,
            "aggregates": aggregates,
            "episodes": [strip_timing(r) for r in rows],
            "timing": timing,
        }
    )


def _dumps(obj) -> bytes:
    return (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False) + "\n").encode()


def episodes_csv(rows: list[dict]) -> str:
    cols = row_columns(rows)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
    return buf.getvalue()


def summary_markdown(results: dict) -> str:
    cfg = results["config"]
    agg = results["aggregates"]
    mask = ", ".join(cfg["mask"]) if cfg["mask"] else "none"
    lines = [
        f"# Evaluation: {cfg['label']}",
        "",
        f"- policy: `{cfg['policy']}`",
        f"- episodes: {agg['n_episodes']} ({cfg['episode_set'] or 'unnamed set'}), seeds: {cfg['seeds']}",
        f"- humans: {cfg['num_humans']}, speed: x{fmt_speed(cfg['human_speed_scale'])}, "
        f"comm: {cfg['comm_mode']}, mask: {mask}",
        *(
            [f"- task overrides: {', '.join(f'{k}={v}' for k, v in sorted(cfg['task_overrides'].items()))}"]
            if cfg.get("task_overrides")
            else []
        ),
        *(
            [
                "- houses left out (cannot host an episode): "
                + "; ".join(f"{name}: {why}" for name, why in sorted(cfg["skipped_houses"].items()))
            ]
            if cfg.get("skipped_houses")
            else []
        ),
        f"- config hash: `{cfg['config_hash'][:16]}`",
        "- versions: " + ", ".join(f"{k} {v}" for k, v in results["versions"].items()),
        "",
    ]
    rows = []
    for m, st in agg["metrics"].items():
        rows.append(
            [
                HEADERS.get(m, m),
                fmt(m, st["mean"]),
                fmt_ci(m, st["ci95"]),
                fmt_pm(m, st["seed_mean"], st["seed_std"]),
                str(st["n"]),
            ]
        )
    lines.append(markdown_table(["metric", "mean", "95% CI", "seed mean ± std", "n"], rows))
    lines.append(
        "95% CI over episodes (each averaged over seeds): Wilson score interval for rates (every value "
        "0 or 1), normal approximation otherwise; "
        "± : sample std of the per-seed means (blank with one seed)."
    )
    return "\n".join(lines) + "\n"


def write_results(out_dir: Path, results: dict) -> dict[str, Path]:
    """Write results.json, episodes.csv and summary.md into out_dir; return their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {
        "results": out_dir / RESULTS_JSON,
        "csv": out_dir / EPISODES_CSV,
        "summary": out_dir / SUMMARY_MD,
    }
    atomic_write_bytes(paths["csv"], episodes_csv(results["episodes"]).encode())
    atomic_write_bytes(paths["summary"], summary_markdown(results).encode())
    # results.json last: its presence means the other two are complete.
    atomic_write_bytes(paths["results"], _dumps(results))
    return paths


def load_results(run_dir: Path) -> dict:
    path = Path(run_dir) / RESULTS_JSON
    if not path.is_file():
        raise FileNotFoundError(
            f"{path} not found: {run_dir} is not a finished evaluation run (run `commnav eval` into it first)"
        )
    try:
        data = json.loads(path.read_text())
    except ValueError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}): rerun the evaluation") from None
    if data.get("format") != FORMAT:
        raise ValueError(
            f"{path} has format {data.get('format')!r}, expected {FORMAT!r}: rerun the evaluation"
        )
    return data
