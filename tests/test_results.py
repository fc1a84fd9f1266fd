"""`commnav results` (eval/results.py) on the committed subset tests/data/results/: the numbers against
numpy over the csv files, the paired column against `commnav compare`, the one-line errors (nothing
written), prose kept outside the markers, idempotence and `--check`."""

from __future__ import annotations

import csv
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from commnav.eval import results
from commnav.eval.compare import comparison_markdown, paired_comparison
from commnav.eval.results import ResultsError, build_results, check_results
from commnav.eval.results_io import FORMAT as EVAL_FORMAT
from commnav_cli.main import app

DATA = Path(__file__).resolve().parent / "data" / "results"
runner = CliRunner()


@pytest.fixture
def data(tmp_path) -> Path:
    """A writable copy of tests/data/results/."""
    copy = tmp_path / "data"
    shutil.copytree(DATA, copy)
    return copy


def _build(folder: Path) -> dict:
    build_results(folder / "results.toml", folder / "RESULTS.md")
    return json.loads((folder / "RESULTS.json").read_text())


def _rows(table: dict) -> dict:
    return {r["method"]: r for r in table["rows"]}


def _csv_column(run: Path, metric: str) -> dict[str, float]:
    """Episode id -> value (one eval seed per committed run); NaN where blank."""
    with (run / "episodes.csv").open(newline="") as f:
        return {r["episode_id"]: float(r[metric]) if r[metric] else math.nan for r in csv.DictReader(f)}


def _wilson(p: float, n: int) -> tuple[float, float]:
    z = 1.96
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(centre - half, 0.0), min(centre + half, 1.0)


def _expected(runs: list[Path], metric: str) -> dict:
    """The row's numbers from the csv files alone (numpy, no CommNav code)."""
    cols = [_csv_column(r, metric) for r in runs]
    episodes = sorted(cols[0])
    values = np.array([[c[e] for c in cols] for e in episodes])
    seed_means = np.nanmean(values, axis=0)
    per_episode = np.nanmean(values, axis=1)
    per_episode = per_episode[~np.isnan(per_episode)]
    n = per_episode.size
    mean = per_episode.mean()
    defined = values[~np.isnan(values)]
    if np.isin(defined, (0.0, 1.0)).all():
        ci = _wilson(mean, n)
    else:
        half = 1.96 * per_episode.std(ddof=1) / math.sqrt(n)
        ci = (mean - half, mean + half)
    sd = float(np.std(seed_means, ddof=1)) if len(runs) > 1 else None
    return {
        "seed_mean": float(seed_means.mean()),
        "seed_means": [float(x) for x in seed_means],
        "seed_std": sd,
        "mean": float(mean),
        "ci95": ci,
        "n": n,
    }


def test_numbers_match_numpy_over_the_csv_files(data):
    out = _build(data)
    checked = 0
    for table, spec in zip(out["tables"], results.load_manifest(data / "results.toml").tables, strict=True):
        for row_spec in spec.rows:
            got = _rows(table)[row_spec.method]
            assert got["n_seeds"] == len(row_spec.runs)
            for m in table["metrics"]:
                want = _expected([data / r for r in row_spec.runs], m)
                st = got["metrics"][m]
                assert st["seed_mean"] == pytest.approx(want["seed_mean"], abs=1e-12), (row_spec.method, m)
                assert st["mean"] == pytest.approx(want["mean"], abs=1e-12)
                assert st["ci95"] == pytest.approx(list(want["ci95"]), abs=1e-12), (row_spec.method, m)
                assert st["n"] == want["n"] == 12
                if want["seed_std"] is None:
                    assert st["seed_std"] is None
                else:
                    assert st["seed_std"] == pytest.approx(want["seed_std"], abs=1e-12)
                checked += 1
    assert checked == 3 * 7 + 2 * 2
    # The cell as printed: mean over seeds ± half the CI over episodes, then each seed's mean.
    md = (data / "RESULTS.md").read_text()
    es = _expected([data / "runs/student-msg", data / "runs/student-testmasked"], "ES")
    lo, hi = es["ci95"]
    seeds = " / ".join(f"{x:.2f}" for x in es["seed_means"])
    assert f"| {es['seed_mean']:.2f} ± {(hi - lo) / 2:.2f} | {seeds} |" in md
    ex = _expected([data / "runs/explorer-comm"], "ES")
    lo, hi = ex["ci95"]
    assert f"| {ex['seed_mean']:.2f} ± {(hi - lo) / 2:.2f} | {ex['seed_means'][0]:.2f} | reference |" in md


def test_an_undefined_value_is_left_out_of_its_episode_and_seed_means(data):
    table = data / "runs/asker/episodes.csv"
    lines = table.read_text().splitlines(keepends=True)
    header = lines[1 - 1].rstrip("\r\n").split(",")
    cells = lines[3].split(",")
    cells[header.index("comm_error_mean")] = ""  # the episode had no message in this run
    lines[3] = ",".join(cells)
    table.write_text("".join(lines))
    got = _rows(_build(data)["tables"][1])["asker"]["metrics"]["comm_error_mean"]
    want = _expected([data / "runs/asker", data / "runs/asker-masked"], "comm_error_mean")
    assert got["n"] == 12  # the other run defines it for that episode
    assert got["mean"] == pytest.approx(want["mean"]) and got["seed_mean"] == pytest.approx(want["seed_mean"])
    assert got["seed_means"][0] == pytest.approx(
        np.nanmean(list(_csv_column(data / "runs/asker", "comm_error_mean").values()))
    )


def _compare_row(args: list[str], metric_header: str) -> str:
    """`commnav compare`'s cells 'A - B [CI] A:B' for one metric, as the results table prints them."""
    result = runner.invoke(app, ["compare", *args])
    assert result.exit_code == 0, result.output
    line = next(ln for ln in result.stdout.splitlines() if ln.startswith(f"| {metric_header} |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    return f"{cells[3]} {cells[4]} {cells[5].replace(' : ', ':')}"


def test_paired_column_is_commnav_compare_over_the_same_folders(data):
    out = _build(data)
    md = (data / "RESULTS.md").read_text()
    r = lambda name: str(data / "runs" / name)  # noqa: E731
    student = [r("student-msg"), r("student-testmasked")]
    asker = [r("asker"), r("asker-masked")]
    for metric, header in (("ES", "ES ↑"), ("S_steps", "S_steps ↓")):
        want = _compare_row([*student, "--vs", r("explorer-comm")], header)
        assert f"| {want} |" in md.split("<!-- /results:main -->")[0], (metric, want)
        want = _compare_row([*asker, "--vs", r("explorer-comm")], header)
        assert f"| {want} |" in md.split("<!-- /results:main -->")[0], (metric, want)
    # A metric the command line leaves out: the same library call with that metric.
    comm = comparison_markdown(paired_comparison(student, asker, metrics=("comm_error_mean",)))
    line = next(ln for ln in comm.splitlines() if ln.startswith("| COMM error (m) |"))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert f"| {cells[3]} {cells[4]} {cells[5].replace(' : ', ':')} |" in md.split("<!-- results:comm -->")[1]
    paired = _rows(out["tables"][0])["student"]["paired"]["ES"]
    assert paired["ci95"] == pytest.approx(
        [paired["diff"] - paired["ci95_half"], paired["diff"] + paired["ci95_half"]]
    )
    assert "paired" not in _rows(out["tables"][0])["explorer-comm"]  # the reference row


def _outside_blocks(text: str) -> str:
    return re.sub(r"(<!-- results:(\S+) -->).*?(<!-- /results:\2 -->)", r"\1\3", text, flags=re.S)


def test_prose_outside_the_markers_is_kept_and_a_rerun_changes_nothing(data):
    md = data / "RESULTS.md"
    md.write_text(md.read_text().replace("Prose after", "Prose, edited by hand, after"))
    before = md.read_text()
    _build(data)
    first = (md.read_bytes(), (data / "RESULTS.json").read_bytes())
    assert _outside_blocks(md.read_text()) == _outside_blocks(before)
    assert "Prose, edited by hand, after the last table." in md.read_text()
    _build(data)
    assert (md.read_bytes(), (data / "RESULTS.json").read_bytes()) == first


def test_the_committed_test_tables_are_what_the_files_give():
    assert check_results(DATA / "results.toml", DATA / "RESULTS.md") is None


def test_the_committed_result_pages_are_what_their_files_give():
    """docs/results/comm_pays.md's tables come from its committed per-episode files (a stale table,
    or a per-episode file changed without regenerating, fails here)."""
    docs = DATA.parents[2] / "docs" / "results"
    assert check_results(docs / "comm_pays" / "results.toml", docs / "comm_pays.md") is None


def test_check_is_red_on_a_stale_file_and_green_after_regenerating(data):
    args = ["results", "--manifest", str(data / "results.toml"), "--out", str(data / "RESULTS.md"), "--check"]
    assert runner.invoke(app, args).exit_code == 0
    md = data / "RESULTS.md"
    stale_text = md.read_text().replace("| 0.58 ± 0.24", "| 0.59 ± 0.24", 1)
    assert stale_text != md.read_text()
    md.write_text(stale_text)
    stale = runner.invoke(app, args)
    assert stale.exit_code == 1
    lines = stale.stderr.strip().splitlines()
    assert len(lines) == 1 and "RESULTS.md is out of date" in lines[0] and "commnav results" in lines[0]
    (data / "runs/asker/episodes.csv").write_text(
        (data / "runs/asker/episodes.csv").read_text().replace(",1500,", ",1500,", 1)
    )
    assert runner.invoke(app, args[:-1]).exit_code == 0
    assert runner.invoke(app, args).exit_code == 0
    (data / "RESULTS.json").unlink()
    missing = runner.invoke(app, args)
    assert missing.exit_code == 1 and "RESULTS.json is missing" in missing.stderr


def test_a_changed_run_makes_the_check_red(data):
    table = data / "runs/explorer-comm/episodes.csv"
    lines = table.read_text().splitlines(keepends=True)
    table.write_text("".join(lines[:1] + lines[1:][::-1]))  # same episodes, other order: same numbers
    assert check_results(data / "results.toml", data / "RESULTS.md") is None
    header = lines[0].rstrip("\r\n").split(",")
    cells = lines[1].split(",")
    cells[header.index("ES")] = "0" if cells[header.index("ES")] == "1" else "1"
    table.write_text("".join([lines[0], ",".join(cells), *lines[2:]]))
    assert "out of date" in check_results(data / "results.toml", data / "RESULTS.md")


def _cut(path: Path, keep: int) -> None:
    path.write_text(path.read_text()[:keep])


def _edit_csv(path: Path, line: int, column: str, value: str) -> None:
    lines = path.read_text().splitlines(keepends=True)
    header = lines[0].rstrip("\r\n").split(",")
    cells = lines[line].rstrip("\r\n").split(",")
    cells[header.index(column)] = value
    lines[line] = ",".join(cells) + "\n"
    path.write_text("".join(lines))


def _drop_line(path: Path, line: int) -> None:
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:line] + lines[line + 1 :]))


def _set(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


ERRORS = {
    "missing run folder": (
        lambda d: shutil.rmtree(d / "runs/asker-masked"),
        r"run folder .*runs/asker-masked not found: evaluate into it",
    ),
    "csv cut mid-line": (
        lambda d: _cut(d / "runs/asker/episodes.csv", 2000),
        r"asker/episodes.csv does not end with a newline \(cut short\): restore it",
    ),
    "csv cut at a field": (
        lambda d: _set(d / "runs/asker/episodes.csv", ",1500,", "\n"),
        r"asker/episodes.csv line \d+ has \d+ fields, the header 36",
    ),
    "not text": (
        lambda d: (d / "runs/asker/episodes.csv").write_bytes(b"seed,\xff\xfe\n"),
        r"asker/episodes.csv is not a readable csv file \(.*codec.*\): restore it from git",
    ),
    "corrupt value": (
        lambda d: _edit_csv(d / "runs/student-msg/episodes.csv", 4, "ES", "yes"),
        r"student-msg/episodes.csv line 5: ES = 'yes' is not a number",
    ),
    "no episodes": (
        lambda d: _cut(
            d / "runs/explorer-comm/episodes.csv",
            (d / "runs/explorer-comm/episodes.csv").read_text().index("\n") + 1,
        ),
        r"explorer-comm/episodes.csv holds no episode",
    ),
    "an episode fewer": (
        lambda d: _drop_line(d / "runs/student-testmasked/episodes.csv", 12),
        r"table 'main' \(the first 12 .*\): runs on different episodes "
        r"\(12 in .*, 11 in .*student-testmasked; "
        r"'test-h2-0011' is in .* only\): evaluate every run",
    ),
    "another reset seed": (
        lambda d: _edit_csv(d / "runs/explorer-comm/episodes.csv", 2, "reset_seed", "7"),
        r"runs on different episodes .*'test-h2-0001' is \('test_001', '\d+'\) \(house, reset seed\) in",
    ),
    "marker missing": (
        lambda d: _set(d / "RESULTS.md", "<!-- /results:comm -->", ""),
        r"RESULTS.md has 1 <!-- results:comm --> and 0 <!-- /results:comm -->: put exactly one of each",
    ),
    "marker of no table": (
        lambda d: _set(
            d / "RESULTS.md", "Prose after", "<!-- results:gone -->\n<!-- /results:gone -->\nProse after"
        ),
        r"marker for table 'gone', which the manifest has no table of",
    ),
    "unknown metric": (
        lambda d: _set(d / "results.toml", 'metrics = ["ES", "comm_error_mean"]', 'metrics = ["ES", "EPS"]'),
        r"table 'comm': unknown metric 'EPS' in metrics: the metrics are S, S_steps",
    ),
    "unknown paired metric": (
        lambda d: _set(d / "results.toml", 'paired = ["ES", "S_steps"]', 'paired = ["ES", "Steps"]'),
        r"table 'main': unknown metric 'Steps' in paired",
    ),
    "unknown paper metric": (
        lambda d: _set(d / "results.toml", "S = 0.78,", "SR = 0.78,"),
        r"row 2 \(asker\): unknown metric 'SR' in paper",
    ),
    "unknown key": (
        lambda d: _set(d / "results.toml", 'notes = "two', 'note = "two'),
        r"table 'main' row 2: unknown key 'note': the keys are",
    ),
    "unknown reference": (
        lambda d: _set(d / "results.toml", 'reference = "asker"', 'reference = "askr"'),
        r"reference 'askr' is no row's method label",
    ),
    "unknown mask": (
        lambda d: _set(d / "results.toml", 'notes = "two', 'mask = ["x_z"]\nnotes = "two'),
        r"unknown mask 'x_z'",
    ),
}


@pytest.mark.parametrize("case", list(ERRORS))
def test_bad_input_is_one_line_naming_the_fix_and_writes_nothing(data, case):
    _build(data)
    written = {p: p.read_bytes() for p in (data / "RESULTS.md", data / "RESULTS.json")}
    break_it, message = ERRORS[case]
    break_it(data)
    written[data / "RESULTS.md"] = (data / "RESULTS.md").read_bytes()  # a broken marker is the input itself
    with pytest.raises(ResultsError, match=message) as err:
        build_results(data / "results.toml", data / "RESULTS.md")
    assert "\n" not in str(err.value) and ": " in str(err.value)
    assert {p: p.read_bytes() for p in written} == written
    result = runner.invoke(
        app, ["results", "--manifest", str(data / "results.toml"), "--out", str(data / "RESULTS.md")]
    )
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("error: "), result.output


def test_a_results_json_run_is_read_and_its_mask_checked(data):
    rows = list(csv.DictReader((data / "runs/explorer-comm/episodes.csv").open(newline="")))
    rows = [{k: (None if v == "" else v) for k, v in r.items()} for r in rows]
    run = data / "runs/explorer-comm-json"
    run.mkdir()
    config = {"label": "explorer-comm", "mask": ["x_h"]}
    (run / "results.json").write_text(json.dumps({"format": EVAL_FORMAT, "config": config, "episodes": rows}))
    _set(data / "results.toml", 'runs = ["runs/explorer-comm"]', 'runs = ["runs/explorer-comm-json"]')
    with pytest.raises(
        ResultsError, match=r"evaluated with mask \['x_h'\], its row says none: fix the row's mask"
    ):
        build_results(data / "results.toml", data / "RESULTS.md")
    _set(
        data / "results.toml",
        'runs = ["runs/explorer-comm-json"]',
        'runs = ["runs/explorer-comm-json"]\nmask = ["x_h"]',
    )
    out = _build(data)
    from_csv = json.loads((DATA / "RESULTS.json").read_text())
    got = _rows(out["tables"][0])["explorer-comm"]
    assert got["metrics"] == _rows(from_csv["tables"][0])["explorer-comm"]["metrics"]


def test_a_missing_markdown_file_starts_from_each_tables_empty_block(data):
    out = data / "new" / "RESULTS.md"
    done = build_results(data / "results.toml", out)
    assert done["created"] and done["tables"] == 2
    text = out.read_text()
    assert text.startswith("# Results\n") and text.index("<!-- results:main -->") < text.index(
        "<!-- results:comm -->"
    )
    assert _outside_blocks(text) == _outside_blocks(
        results.skeleton(results.load_manifest(data / "results.toml"))
    )
    assert check_results(data / "results.toml", out) is None


def test_print_commands_lists_each_command_once_in_order_from_the_manifest_root(data, tmp_path):
    result = runner.invoke(app, ["results", "--manifest", str(data / "results.toml"), "--print-commands"])
    assert result.exit_code == 0
    lines = result.stdout.splitlines()
    assert lines[0].startswith("cd ") and Path(lines[0][3:]).resolve() == data.resolve()
    assert lines[1:] == [
        "commnav scenes build",
        "commnav eval --policy student.pt --episodes 12 --out runs/student-msg",
        "commnav eval --policy asker --episodes 12 --out runs/asker",
        "commnav eval --policy asker-masked --episodes 12 --out runs/asker-masked",
        "commnav eval --policy explorer-comm --episodes 12 --out runs/explorer-comm",
    ]
    assert results.commands(data / "results.toml", cwd=data)[0] == "commnav scenes build"  # no cd needed


def test_the_demo_manifest_reads_and_its_runs_exist():
    root = Path(__file__).resolve().parent.parent
    manifest = results.load_manifest(root / results.DEFAULT_MANIFEST)
    for table in manifest.tables:
        for row in table.rows:
            for run in row.runs:
                assert (manifest.root / run / "episodes.csv").is_file(), run
