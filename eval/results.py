"""`commnav results`: the paper-style tables of a markdown file regenerated from committed per-episode files.

A manifest (TOML, docs/RESULTS_TOOL.md) lists tables; a table lists rows; a row is a method evaluated
once per training seed (one `commnav eval` output folder each: results.json, or just its episodes.csv).
For each table the markdown file holds a block between `<!-- results:ID -->` and `<!-- /results:ID -->`;
`build_results` fills every block from the files and leaves all other text as it is, and writes every
number beside it as JSON (`RESULTS.md` -> `RESULTS.json`).

Statistics (one place each, reused, never re-derived here):
- an episode's value in one run is its mean over that run's evaluation seeds (`compare._per_episode`);
- a row's episode value is the mean over its runs (training seeds) of those; `aggregate.metric_stats`
  over the [episodes, runs] matrix gives the mean over seeds and their sd (the seed spread) and the 95%
  CI over episodes of the seed-averaged values (Wilson for rates, normal otherwise: eval/aggregate.py);
- the paired column is `compare.paired_comparison(row's runs, reference row's runs)`.

Every input is checked before anything is written: a missing run folder, an episodes.csv cut short or
corrupt, runs of one table on different episodes, a marker missing from the markdown, an unknown metric
or key: each a one-line `ResultsError` naming the problem and the fix.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import shlex
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from commnav.fileio import atomic_write_bytes

# The per-episode reading and pairing of `commnav compare`, so both commands agree to the last digit.
from .aggregate import METRICS, TABLE_METRICS, metric_stats
from .compare import _diff, _identity, _per_episode, paired_comparison
from .formatting import HEADERS, fmt, markdown_table
from .results_io import EPISODES_CSV, RESULTS_JSON, jsonable, load_results
from .spec import PAPER_MASKS

DEFAULT_MANIFEST = Path("docs/results/results.toml")
DEFAULT_OUT = Path("docs/results/RESULTS.md")
FORMAT = "commnav-results/1"
#: Columns every per-episode table has before its metrics (eval/results_io.py writes them).
_ID_COLUMNS = ("seed", "episode_id", "scene", "reset_seed")
_TOP_KEYS = {"root", "commands", "table"}
_TABLE_KEYS = {"id", "title", "episodes", "reference", "metrics", "paired", "row"}
_ROW_KEYS = {"method", "recipe", "runs", "mask", "notes", "paper", "commands"}
_ID_PATTERN = re.compile(r"^[A-Za-z0-9_.-]+$")
REGENERATE = "commnav results"


class ResultsError(ValueError):
    """A bad manifest, run folder or markdown file. The message names the problem and the fix."""


def begin_marker(table_id: str) -> str:
    return f"<!-- results:{table_id} -->"


def end_marker(table_id: str) -> str:
    return f"<!-- /results:{table_id} -->"


_ANY_MARKER = re.compile(r"<!-- /?results:([^ >]*) -->")


# --- the manifest --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Row:
    method: str
    recipe: str
    runs: tuple[str, ...]  # as written in the manifest (relative to its root)
    mask: tuple[str, ...] = ()
    notes: str = ""
    paper: dict = field(default_factory=dict)  # metric -> (value, pm or None)
    commands: tuple[str, ...] = ()


@dataclass(frozen=True)
class Table:
    id: str
    title: str
    episodes: str
    rows: tuple[Row, ...]
    metrics: tuple[str, ...] = TABLE_METRICS
    paired: tuple[str, ...] = ("ES",)
    reference: str = ""  # a row's method label; "" = no paired column


@dataclass(frozen=True)
class Manifest:
    path: Path
    root: Path  # run folders and commands are relative to it
    tables: tuple[Table, ...]
    commands: tuple[str, ...] = ()


def _unknown_keys(where: str, given: dict, allowed: set[str]) -> None:
    extra = sorted(set(given) - allowed)
    if extra:
        raise ResultsError(
            f"{where}: unknown key {extra[0]!r}: the keys are {', '.join(sorted(allowed))} "
            "(docs/RESULTS_TOOL.md)"
        )


def _strings(where: str, value, key: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise ResultsError(f'{where}: {key} must be a list of non-empty strings, e.g. {key} = ["..."]')
    return tuple(value)


def _text(where: str, spec: dict, key: str, required: bool = True) -> str:
    value = spec.get(key, "")
    if not isinstance(value, str) or (required and not value):
        raise ResultsError(f'{where}: give {key} as a non-empty string ({key} = "...")')
    return value


def _metrics(where: str, names: tuple[str, ...], key: str) -> tuple[str, ...]:
    for m in names:
        if m not in METRICS:
            raise ResultsError(
                f"{where}: unknown metric {m!r} in {key}: the metrics are {', '.join(METRICS)}"
            )
    return names


def _paper(where: str, spec, metrics: tuple[str, ...]) -> dict:
    if not isinstance(spec, dict):
        raise ResultsError(f"{where}: paper must be a table of metric = value or [value, pm]")
    out = {}
    for m, v in spec.items():
        if m not in metrics:
            _metrics(where, (m,), "paper")
            raise ResultsError(
                f"{where}: paper gives {m!r}, which is not a column of the table: add it to metrics"
            )
        pair = v if isinstance(v, list) else [v]
        if not (
            1 <= len(pair) <= 2 and all(isinstance(x, int | float) and not isinstance(x, bool) for x in pair)
        ):
            raise ResultsError(f"{where}: paper {m} = {v!r}: give a number or [value, pm]")
        out[m] = (float(pair[0]), float(pair[1]) if len(pair) == 2 else None)
    return out


def _row(where: str, spec: dict, metrics: tuple[str, ...]) -> Row:
    _unknown_keys(where, spec, _ROW_KEYS)
    method = _text(where, spec, "method")
    where = f"{where} ({method})"
    runs = _strings(where, spec.get("runs"), "runs")
    if len(set(runs)) < len(runs):
        raise ResultsError(f"{where}: runs names a folder twice: give each training seed's run once")
    mask = _strings(where, spec["mask"], "mask") if spec.get("mask") else ()
    for m in mask:
        if m not in PAPER_MASKS:
            raise ResultsError(f"{where}: unknown mask {m!r}: the components are {', '.join(PAPER_MASKS)}")
    commands = _strings(where, spec["commands"], "commands") if "commands" in spec else ()
    return Row(
        method=method,
        recipe=_text(where, spec, "recipe", required=False),
        runs=runs,
        mask=mask,
        notes=_text(where, spec, "notes", required=False),
        paper=_paper(where, spec.get("paper", {}), metrics),
        commands=commands,
    )


def _table(path: Path, i: int, spec: dict) -> Table:
    where = f"{path}: table {i + 1}"
    if not isinstance(spec, dict):
        raise ResultsError(f"{where} is not a table: write it as [[table]]")
    _unknown_keys(where, spec, _TABLE_KEYS)
    table_id = _text(where, spec, "id")
    if not _ID_PATTERN.match(table_id):
        raise ResultsError(f"{where}: id {table_id!r} may hold only letters, digits, '_', '-' and '.'")
    where = f"{path}: table {table_id!r}"
    metrics = _metrics(where, _strings(where, spec.get("metrics", list(TABLE_METRICS)), "metrics"), "metrics")
    paired = _metrics(where, _strings(where, spec.get("paired", ["ES"]), "paired"), "paired")
    row_specs = spec.get("row")
    if not isinstance(row_specs, list) or not row_specs:
        raise ResultsError(f"{where} has no rows: add at least one [[table.row]] with method and runs")
    rows = tuple(_row(f"{where} row {j + 1}", r, metrics) for j, r in enumerate(row_specs))
    methods = [r.method for r in rows]
    dup = next((m for m in methods if methods.count(m) > 1), None)
    if dup:
        raise ResultsError(f"{where}: two rows have the method label {dup!r}: give each row its own label")
    reference = _text(where, spec, "reference", required=False)
    if reference and reference not in methods:
        raise ResultsError(
            f"{where}: reference {reference!r} is no row's method label: use one of {', '.join(methods)}"
        )
    return Table(
        id=table_id,
        title=_text(where, spec, "title"),
        episodes=_text(where, spec, "episodes"),
        rows=rows,
        metrics=metrics,
        paired=paired,
        reference=reference,
    )


def load_manifest(path: Path | str) -> Manifest:
    """Read and check a manifest (the format: docs/RESULTS_TOOL.md)."""
    path = Path(path)
    if not path.is_file():
        raise ResultsError(
            f"manifest {path} not found: pass --manifest FILE (the format: docs/RESULTS_TOOL.md)"
        )
    try:
        spec = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise ResultsError(f"manifest {path} is not valid TOML ({str(e).splitlines()[0]}): fix it") from None
    _unknown_keys(str(path), spec, _TOP_KEYS)
    tables = spec.get("table")
    if not isinstance(tables, list) or not tables:
        raise ResultsError(f"manifest {path} has no table: add a [[table]] (docs/RESULTS_TOOL.md)")
    parsed = tuple(_table(path, i, t) for i, t in enumerate(tables))
    ids = [t.id for t in parsed]
    dup = next((t for t in ids if ids.count(t) > 1), None)
    if dup:
        raise ResultsError(f"manifest {path}: two tables have the id {dup!r}: give each table its own id")
    root = spec.get("root", ".")
    if not isinstance(root, str):
        raise ResultsError(f"manifest {path}: root must be a folder path relative to the manifest")
    commands = _strings(str(path), spec["commands"], "commands") if "commands" in spec else ()
    # normpath: errors name "docs/results/x", not "docs/results/../../docs/results/x".
    root = Path(os.path.normpath(path.parent / root))
    return Manifest(path=path, root=root, tables=parsed, commands=commands)


# --- reading a run ---------------------------------------------------------------------------------------
def _read_episodes_csv(table: Path, needed: tuple[str, ...]) -> list[dict]:
    """The rows of an episodes.csv, each checked whole: a file cut short or corrupt is an error, never a
    run with fewer episodes or undefined values."""
    fix = "restore it from git or rerun its evaluation"
    try:
        text = table.read_text()
        records = list(csv.reader(io.StringIO(text)))
    except (UnicodeDecodeError, csv.Error) as e:
        raise ResultsError(f"{table} is not a readable csv file ({e}): {fix}") from None
    if not text.endswith("\n"):
        raise ResultsError(f"{table} does not end with a newline (cut short): {fix}")
    if not records or not records[0]:
        raise ResultsError(f"{table} is empty: {fix}")
    header = records[0]
    missing = [c for c in (*_ID_COLUMNS, *needed) if c not in header]
    if missing:
        raise ResultsError(f"{table} has no column {missing[0]!r}: {fix}")
    if len(records) < 2:
        raise ResultsError(f"{table} holds no episode: {fix}")
    rows = []
    for line, rec in enumerate(records[1:], start=2):
        if len(rec) != len(header):
            raise ResultsError(f"{table} line {line} has {len(rec)} fields, the header {len(header)}: {fix}")
        row = {k: (None if v == "" else v) for k, v in zip(header, rec, strict=True)}
        for c in (*_ID_COLUMNS, *needed):
            value = row[c]
            if c in needed and value is not None:
                try:
                    float(value)
                except ValueError:
                    raise ResultsError(
                        f"{table} line {line}: {c} = {value!r} is not a number: {fix}"
                    ) from None
            elif c in _ID_COLUMNS and value is None:
                raise ResultsError(f"{table} line {line} has no {c}: {fix}")
        rows.append(row)
    keys = [(r["seed"], r["episode_id"]) for r in rows]
    if len(set(keys)) < len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise ResultsError(f"{table} holds episode {dup[1]!r} seed {dup[0]} twice: {fix}")
    return rows


@dataclass(frozen=True)
class Run:
    name: str  # as written in the manifest
    path: Path
    rows: list
    identity: dict  # episode id -> (house, reset seed), as `commnav compare` pairs them


def load_run(name: str, root: Path, needed: tuple[str, ...], mask: tuple[str, ...]) -> Run:
    path = root / name
    if not path.is_dir():
        raise ResultsError(
            f"run folder {path} not found: evaluate into it (`commnav eval ... --out {path}`) or fix the "
            "path in the manifest (relative to its root)"
        )
    if (path / RESULTS_JSON).is_file():
        res = load_results(path)
        rows = res["episodes"]
        absent = [m for m in needed if any(m not in r for r in rows)]
        if absent or not rows:
            raise ResultsError(f"{path / RESULTS_JSON} has no {absent[0] if absent else 'episode'}: rerun it")
        run_mask = sorted(res["config"].get("mask", []))
        if run_mask != sorted(mask):
            raise ResultsError(
                f"{path} was evaluated with mask {run_mask or 'none'}, its row says "
                f"{sorted(mask) or 'none'}: "
                "fix the row's mask in the manifest"
            )
    elif (path / EPISODES_CSV).is_file():
        rows = _read_episodes_csv(path / EPISODES_CSV, needed)
    else:
        raise ResultsError(
            f"{path} holds neither {RESULTS_JSON} nor {EPISODES_CSV}: give a `commnav eval` folder"
        )
    return Run(name, path, rows, _identity(rows))


def _check_same_episodes(table: Table, runs: list[Run]) -> None:
    first = runs[0]
    for run in runs[1:]:
        if run.identity == first.identity:
            continue
        only = sorted(set(first.identity) ^ set(run.identity))
        if only:
            ep = only[0]
            where = f"{ep!r} is in {first.path if ep in first.identity else run.path} only"
        else:
            ep = next(e for e in sorted(first.identity) if first.identity[e] != run.identity[e])
            where = (
                f"{ep!r} is {first.identity[ep]} (house, reset seed) in {first.path}, "
                f"{run.identity[ep]} in {run.path}"
            )
        raise ResultsError(
            f"table {table.id!r} ({table.episodes}): runs on different episodes ({len(first.identity)} in "
            f"{first.path}, {len(run.identity)} in {run.path}; {where}): evaluate every run of the table "
            "on the same episode set and seeds, or move it to another table"
        )


# --- numbers ---------------------------------------------------------------------------------------------
def row_stats(runs: list[Run], metrics: tuple[str, ...]) -> dict:
    """Metric -> aggregate.metric_stats over [episodes, runs]: each run's per-episode value (mean over its
    eval seeds) in its column, so the seed means are the training seeds' and the CI is over episodes."""
    episodes = sorted(runs[0].identity)
    out = {}
    for m in metrics:
        per_run = [_per_episode(run.rows, m) for run in runs]
        values = np.array([[p[e] for p in per_run] for e in episodes], dtype=float)
        out[m] = metric_stats(values)
    return out


def _paired(row_runs: list[Run], ref_runs: list[Run], metrics: tuple[str, ...]) -> dict:
    result = paired_comparison([r.path for r in row_runs], [r.path for r in ref_runs], metrics)
    out = {}
    for m, s in result["metrics"].items():
        half = s["ci95_half"]
        out[m] = {**s, "ci95": [s["diff"] - half, s["diff"] + half]}
    return out


def table_numbers(table: Table, root: Path) -> dict:
    """Every number of one table (the JSON's entry), after its checks."""
    needed = tuple(dict.fromkeys((*table.metrics, *table.paired)))
    loaded = {row.method: [load_run(name, root, needed, row.mask) for name in row.runs] for row in table.rows}
    _check_same_episodes(table, [run for runs in loaded.values() for run in runs])
    rows = []
    for row in table.rows:
        runs = loaded[row.method]
        entry = {
            "method": row.method,
            "recipe": row.recipe,
            "runs": list(row.runs),
            "mask": list(row.mask),
            "notes": row.notes,
            "n_seeds": len(runs),
            "metrics": row_stats(runs, table.metrics),
            "paper": {m: {"value": v, "pm": pm} for m, (v, pm) in row.paper.items()},
        }
        if table.reference and row.method != table.reference:
            entry["paired"] = _paired(runs, loaded[table.reference], table.paired)
        rows.append(entry)
    return {
        "id": table.id,
        "title": table.title,
        "episodes": table.episodes,
        "n_episodes": len(next(iter(loaded.values()))[0].identity),
        "reference": table.reference,
        "metrics": list(table.metrics),
        "paired": list(table.paired) if table.reference else [],
        "rows": rows,
    }


# --- markdown --------------------------------------------------------------------------------------------
def _spread(metric: str, x: float) -> str:
    """A ± or a seed value in the mean's own decimals where those are coarser (S_steps: whole steps)."""
    return fmt(metric, x) if metric == "S_steps" else fmt(metric, x, spread=True)


def _cell(metric: str, st: dict) -> str:
    """'mean over seeds ± half the 95% CI over episodes' (the paper's style of ±)."""
    half = st["ci95_half"]
    if half is None or math.isnan(half):
        return fmt(metric, st["seed_mean"])
    return f"{fmt(metric, st['seed_mean'])} ± {_spread(metric, half)}"


def _seeds_cell(metric: str, st: dict) -> str:
    """Each training seed's mean, 'a / b / c' (the seed spread, shown rather than summarised)."""
    return " / ".join(_spread(metric, x) for x in st["seed_means"])


def _paired_cell(metric: str, p: dict) -> str:
    half = p["ci95_half"]
    ci = (
        "-" if math.isnan(half) else f"[{_diff(metric, p['diff'] - half)}, {_diff(metric, p['diff'] + half)}]"
    )
    return f"{_diff(metric, p['diff'], sign=True)} {ci} {p['a_higher']}:{p['b_higher']}"


def _paper_cell(metric: str, paper: dict) -> str:
    if metric not in paper:
        return ""
    v = paper[metric]
    return fmt(metric, v["value"]) + ("" if v["pm"] is None else f" ± {_spread(metric, v['pm'])}")


def table_markdown(numbers: dict) -> str:
    metrics, paired, ref = numbers["metrics"], numbers["paired"], numbers["reference"]
    with_notes = any(r["mask"] or r["notes"] for r in numbers["rows"])
    seeds_of = numbers.get("seeds_metric", "ES") if "ES" in metrics else metrics[-1]
    header = ["Method", "Recipe", "seeds", *(HEADERS.get(m, m) for m in metrics), f"{seeds_of} per seed"]
    header += [f"{HEADERS.get(m, m)} vs {ref}" for m in paired] + (["notes"] if with_notes else [])
    body = []
    for r in numbers["rows"]:
        notes = "; ".join(x for x in (("mask " + ", ".join(r["mask"])) if r["mask"] else "", r["notes"]) if x)
        pair = [_paired_cell(m, r["paired"][m]) if "paired" in r else "reference" for m in paired]
        body.append(
            [
                r["method"],
                r["recipe"],
                str(r["n_seeds"]),
                *(_cell(m, r["metrics"][m]) for m in metrics),
                _seeds_cell(seeds_of, r["metrics"][seeds_of]),
                *pair,
            ]
            + ([notes] if with_notes else [])
        )
        if r["paper"]:
            body.append(
                ["↳ paper", "", "", *(_paper_cell(m, r["paper"]) for m in metrics), "", *([""] * len(paired))]
                + ([""] if with_notes else [])
            )
    legend = (
        f"{numbers['n_episodes']} episodes ({numbers['episodes']}), the same for every run. Cells: mean over "
        "training seeds ± half the 95% CI over episodes of the seed-averaged episode values (Wilson for "
        f"rates, normal otherwise); '{seeds_of} per seed': each training seed's mean."
    )
    if paired:
        legend += (
            f" vs {ref}: mean paired difference per episode (each averaged over a row's seeds) [95% CI, "
            f"1.96 sd / sqrt(n)] and the episodes where the row is higher : lower (`commnav compare`)."
        )
    if any(r["paper"] for r in numbers["rows"]):
        legend += " ↳ paper: the paper's number for that row (its ± where it gives one)."
    runs = "; ".join(f"{r['method']}: " + ", ".join(f"`{p}`" for p in r["runs"]) for r in numbers["rows"])
    return f"**{numbers['title']}**\n\n{markdown_table(header, body)}\n{legend}\n\nRuns: {runs}.\n"


def skeleton(manifest: Manifest) -> str:
    """A new markdown file: a heading and each table's empty block, for the prose to go around."""
    blocks = [f"{begin_marker(t.id)}\n{end_marker(t.id)}\n" for t in manifest.tables]
    return "# Results\n\n" + "\n".join(blocks)


def fill_markdown(text: str, path: Path, blocks: dict[str, str]) -> str:
    """`text` with each table's block replaced; every other character kept."""
    for table_id in dict.fromkeys(m.group(1) for m in _ANY_MARKER.finditer(text)):
        if table_id not in blocks:
            raise ResultsError(
                f"{path} has a marker for table {table_id!r}, which the manifest has no table of: add the "
                "table to the manifest or remove its markers"
            )
    for table_id, block in blocks.items():
        begin, end = begin_marker(table_id), end_marker(table_id)
        counts = (text.count(begin), text.count(end))
        if counts != (1, 1):
            raise ResultsError(
                f"{path} has {counts[0]} {begin} and {counts[1]} {end}: put exactly one of each where table "
                f"{table_id!r} goes"
            )
        head, rest = text.split(begin, 1)
        if end not in rest:
            raise ResultsError(
                f"{path}: {end} comes before {begin}: put the closing marker after the opening"
            )
        _, tail = rest.split(end, 1)
        text = f"{head}{begin}\n{block}{end}{tail}"
    return text


# --- the command -----------------------------------------------------------------------------------------
def json_path(out: Path) -> Path:
    return Path(out).with_suffix(".json")


def _json_bytes(tables: list[dict]) -> bytes:
    return (
        json.dumps(jsonable({"format": FORMAT, "tables": tables}), indent=1, sort_keys=True) + "\n"
    ).encode()


def render(manifest_path: Path | str, out: Path | str) -> tuple[bytes, bytes, bool]:
    """The markdown file and its JSON as `build_results` would write them, and whether the markdown is new
    (`out` missing: a skeleton from the manifest). Checks everything; writes nothing."""
    manifest, out = load_manifest(manifest_path), Path(out)
    tables = [table_numbers(t, manifest.root) for t in manifest.tables]
    if out.is_dir():
        raise ResultsError(f"--out {out} is a folder: give the markdown file to fill")
    new = not out.exists()
    text = skeleton(manifest) if new else out.read_text()
    blocks = {t["id"]: table_markdown(t) for t in tables}
    return fill_markdown(text, out, blocks).encode(), _json_bytes(tables), new


def build_results(manifest_path: Path | str = DEFAULT_MANIFEST, out: Path | str = DEFAULT_OUT) -> dict:
    """Fill `out`'s table blocks and write `out` with .json beside it (both atomic, after every check).
    Returns {"markdown": path, "json": path, "created": bool, "tables": n}."""
    md, js, new = render(manifest_path, out)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(json_path(out), js)
    atomic_write_bytes(out, md)
    return {"markdown": out, "json": json_path(out), "created": new, "tables": md.count(b"<!-- /results:")}


def check_results(manifest_path: Path | str = DEFAULT_MANIFEST, out: Path | str = DEFAULT_OUT) -> str | None:
    """None when `out` and its JSON are what `build_results` would write; else one line saying which is
    stale and how to regenerate it."""
    out = Path(out)
    md, js, _ = render(manifest_path, out)
    for path, expected in ((out, md), (json_path(out), js)):
        if not path.is_file() or path.read_bytes() != expected:
            state = "missing" if not path.is_file() else "out of date with the run folders and manifest"
            return (
                f"{path} is {state}: regenerate it with `{REGENERATE} --manifest {manifest_path} --out {out}`"
            )
    return None


def commands(manifest_path: Path | str = DEFAULT_MANIFEST, cwd: Path | None = None) -> list[str]:
    """The manifest's commands in order (its own, then each row's, each once), preceded by a `cd` to the
    manifest's root when it is not `cwd`: a script that reproduces every run from scratch."""
    manifest = load_manifest(manifest_path)
    lines = list(manifest.commands)
    for table in manifest.tables:
        lines += [c for row in table.rows for c in row.commands]
    lines = list(dict.fromkeys(lines))
    here = Path(cwd or Path.cwd()).resolve()
    if lines and manifest.root.resolve() != here:
        lines.insert(0, f"cd {shlex.quote(os.path.relpath(manifest.root.resolve(), here))}")
    return lines
