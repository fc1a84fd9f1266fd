"""results.json / episodes.csv / summary.md content, and the combined report's tables and plots."""

import csv
import io
import json
import shutil
from pathlib import Path

import pytest

from commnav.eval.aggregate import METRICS, aggregate, es_loss_decomposition
from commnav.eval.report import build_report
from commnav.eval.results_io import build_results, collect_versions, load_results, write_results
from commnav.eval.spec import EvalSpec
from commnav.tasks.metrics import COLLISION_KINDS, EPISODE_LOG_KEYS

EPISODES = [{"episode_id": f"e{i}", "scene": "test_000"} for i in range(4)]
ROOT = Path(__file__).resolve().parent.parent
VERSIONS = {"commnav": "0.1.0", "mujoco": "4.0.1", "python": "3.11.7", "numpy": "2.4.6", "torch": "2.13.0"}


def rows_for(seeds, s_rate, comm=True):
    """Rows whose S mean is s_rate per seed (4 episodes), other metrics fixed and known."""
    out = []
    for seed in seeds:
        for i, ep in enumerate(EPISODES):
            s = 1 if i < round(s_rate * 4) else 0
            out.append(
                {
                    "seed": seed,
                    "episode_id": ep["episode_id"],
                    "scene": ep["scene"],
                    "reset_seed": 7,
                    "S": s,
                    "S_steps": 300 if s else 1500,
                    "SPS": 0.5 * s,
                    "F": 0.1,
                    "CR": i % 2,
                    "CR_T": 0,
                    "ES": s,
                    "messages": 2 if comm else 0,
                    "any_message": int(comm),
                    "identified": s,
                    "comm_error_mean": 1.5 if comm else None,
                    "oracle_min_steps": 100,
                    "steps": 1500,
                    "env_steps": 1500,
                    "return": -3.0,
                    "wall_s": 0.25,
                }
            )
    return out


def make_run(path, label, seeds=(0,), s_rate=0.5, **kw):
    spec = EvalSpec(
        policy=kw.pop("policy", label.lower()), episodes=EPISODES, seeds=list(seeds), label=label, **kw
    )
    rows = rows_for(seeds, s_rate, comm=spec.comm_mode != "none")
    config = {**spec.to_dict(), "config_hash": spec.config_hash(VERSIONS)}
    res = build_results(
        config, spec.task_config().to_dict(), VERSIONS, rows, aggregate(rows), {"wall_s": 1.0}
    )
    write_results(path, res)
    return path


# --- results files ---------------------------------------------------------------------------------------
def test_results_json_csv_and_summary_content(tmp_path):
    make_run(tmp_path, "COMM", seeds=(0, 1), s_rate=0.75, comm_mode="structured")
    res = load_results(tmp_path)
    assert res["config"]["label"] == "COMM" and res["config"]["seeds"] == [0, 1]
    assert res["task_config"]["episode_success_steps"] == 400
    assert res["versions"] == VERSIONS
    assert res["aggregates"]["metrics"]["S"]["mean"] == pytest.approx(0.75)
    assert all("wall_s" not in r for r in res["episodes"]) and len(res["episodes"]) == 8
    json.loads((tmp_path / "results.json").read_text(), parse_constant=pytest.fail)

    table = list(csv.reader(io.StringIO((tmp_path / "episodes.csv").read_text())))
    header = table[0]
    assert header[:4] == ["seed", "episode_id", "scene", "reset_seed"]
    assert header[4 : 4 + len(METRICS)] == list(METRICS)
    assert len(table) == 9 and table[1][header.index("S_steps")] == "300"

    summary = (tmp_path / "summary.md").read_text()
    assert "# Evaluation: COMM" in summary
    assert "| metric | mean | 95% CI | seed mean ± std | n |" in summary
    s_line = next(x for x in summary.splitlines() if x.startswith("| S ↑"))
    # seed means 0.75 and 0.75 -> std 0; CI over 4 episodes of 0/1 with mean 0.75: Wilson, inside [0, 1]
    # (the normal approximation's [0.26, 1.24] left it)
    assert s_line == "| S ↑ | 0.75 | [0.30, 0.95] | 0.75 ± 0.00 | 4 |"
    assert "Wilson score interval for rates" in summary


def test_nan_metric_is_null_in_json_and_blank_in_csv(tmp_path):
    make_run(tmp_path, "DDPPO", comm_mode="none")
    res = load_results(tmp_path)
    assert res["aggregates"]["metrics"]["comm_error_mean"]["mean"] is None
    assert res["episodes"][0]["comm_error_mean"] is None
    table = list(csv.DictReader(io.StringIO((tmp_path / "episodes.csv").read_text())))
    assert table[0]["comm_error_mean"] == ""
    assert "| COMM error (m) | - | - | - | 0 |" in (tmp_path / "summary.md").read_text()


def test_versions_are_recorded():
    v = collect_versions()
    assert set(v) == set(VERSIONS) and all(isinstance(x, str) and x for x in v.values())


def test_load_results_of_a_non_run_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="is not a finished evaluation run"):
        load_results(tmp_path)


# --- the report ------------------------------------------------------------------------------------------
@pytest.fixture
def runs(tmp_path):
    d = tmp_path / "runs"
    return [
        make_run(d / "ddppo", "DDPPO", seeds=(0, 1, 2), s_rate=0.25, comm_mode="none"),
        make_run(d / "comm", "COMM", s_rate=0.75, policy="comm"),
        make_run(d / "comm_xt", "COMM", s_rate=0.5, policy="comm", mask=["x_t"]),
        make_run(d / "comm_xh", "COMM", s_rate=0.5, policy="comm", mask=["x_h"]),
        make_run(d / "comm_half", "COMM", s_rate=1.0, policy="comm", num_humans=3, human_speed_scale=0.5),
        make_run(d / "ddppo3", "DDPPO", s_rate=0.25, comm_mode="none", num_humans=3),
        make_run(d / "single", "SDA-1H", s_rate=0.5, comm_mode="none", num_humans=1),
    ]


def section(md, title):
    start = md.index(title)
    end = md.find("\n## ", start + 1)
    return md[start:] if end < 0 else md[start:end]


def table_rows(text):
    return [line.split(" | ")[0].lstrip("| ") for line in text.splitlines() if line.startswith("| ")][1:]


def test_report_tables_have_the_right_rows(tmp_path, runs):
    report = build_report(runs, tmp_path / "report")
    md = report.read_text()
    t1 = section(md, "## Table I")
    assert table_rows(t1) == ["DDPPO (ddppo)", "COMM (comm) †", "SDA-1H (single) †"]
    assert "| Model | Int. | MH | S ↑ | S_steps ↓ | SPS ↑ | F ↑ | CR ↓ | CR_T ↓ | ES ↑ |" in t1
    ddppo = next(x for x in t1.splitlines() if x.startswith("| DDPPO"))
    assert ddppo.startswith("| DDPPO (ddppo) | - | ✓ | 0.25 ± 0.00 | 1200 ± 0.00 |")
    comm = next(x for x in t1.splitlines() if x.startswith("| COMM"))
    # One seed: ± is half the width of S's Wilson interval [0.301, 0.954] for 3 of 4.
    assert comm.startswith("| COMM (comm) † | ✓ | ✓ | 0.75 ± 0.33 |")
    assert "| SDA-1H (single) † | - | - |" in t1

    t2 = section(md, "## Table II")
    assert table_rows(t2) == ["COMM (comm)", "-x_h", "-x_t"]
    assert "| -x_h | 0.50 |" in t2

    t3 = section(md, "## Table III")
    assert "| Model | Int. | #H | Speed | S ↑ |" in t3
    assert table_rows(t3) == ["DDPPO (ddppo3)", "COMM (comm_half)"]
    assert "| COMM (comm_half) | ✓ | 3 | ½ | 1.00 |" in t3
    assert "| DDPPO (ddppo3) | - | 3 | 1 | 0.25 |" in t3

    for m in METRICS:
        png = tmp_path / "report" / "plots" / f"{m}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"](plots/{m}.png)" in md


def test_sections_only_for_matching_runs(tmp_path, runs):
    md = build_report(runs[:2], tmp_path / "r").read_text()
    assert "## Table I" in md and "## Table II" not in md and "## Table III" not in md
    md = build_report([runs[4]], tmp_path / "r3").read_text()
    assert "## Table I:" not in md and "## Table III" in md


def test_report_is_deterministic(tmp_path, runs):
    a = build_report(runs, tmp_path / "a").parent
    b = build_report(runs, tmp_path / "b").parent
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 1 + len(METRICS)
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_report_bad_input(tmp_path):
    with pytest.raises(ValueError, match="no result dirs given"):
        build_report([], tmp_path / "r")
    with pytest.raises(FileNotFoundError, match="not a finished evaluation run"):
        build_report([tmp_path / "missing"], tmp_path / "r")


def test_undefined_metric_plots_without_error(tmp_path):
    run = make_run(tmp_path / "ddppo", "DDPPO", comm_mode="none")
    out = build_report([run], tmp_path / "r")
    assert (out.parent / "plots" / "comm_error_mean.png").stat().st_size > 0


def test_compare_reads_results_json_as_its_episodes_csv(tmp_path):
    """`commnav compare` on two eval output folders equals the same on their episodes.csv alone."""
    import shutil

    from commnav.eval.compare import paired_comparison

    a = make_run(tmp_path / "a", "COMM", seeds=(0, 1), s_rate=0.75, comm_mode="structured")
    b = make_run(tmp_path / "b", "DDPPO", s_rate=0.25, comm_mode="none")
    for run in (a, b):
        (tmp_path / "csv" / run.name).mkdir(parents=True)
        shutil.copy(run / "episodes.csv", tmp_path / "csv" / run.name)
    full = paired_comparison(a, b)
    bare = paired_comparison(tmp_path / "csv" / "a", tmp_path / "csv" / "b")
    assert full["a"]["label"] == "COMM" and full["metrics"]["S"]["diff"] == pytest.approx(0.5)
    for m, stats in full["metrics"].items():
        assert stats == pytest.approx(bare["metrics"][m], nan_ok=True), m


# --- names, legends, old files ---------------------------------------------------------------------------
def test_runs_are_named_by_label_and_folder(tmp_path):
    from commnav.eval.formatting import run_names

    d = tmp_path / "runs"
    a = make_run(d / "comm-ft", "comm", policy="comm")
    b = make_run(d / "comm-ppo", "comm", policy="comm")
    c = make_run(d / "explorer", "explorer", comm_mode="none")
    md = build_report([a, b, c], tmp_path / "r").read_text()
    assert table_rows(section(md, "## Table I")) == ["comm (comm-ft) †", "comm (comm-ppo) †", "explorer †"]
    # Same label, same folder name: more of the path; a folder that is the label adds nothing.
    assert run_names(["x", "x"], [d / "a" / "x", d / "b" / "x"]) == ["x (a/x)", "x (b/x)"]
    assert run_names(["x", "y"], [d / "x", d / "z"]) == ["x", "y (z)"]


def test_tables_explain_their_columns_and_the_ci(tmp_path, runs):
    md = build_report(runs, tmp_path / "report").read_text()
    t1, t3 = section(md, "## Table I"), section(md, "## Table III")
    for table in (t1, t3):
        assert "Int.: interactive (✓ when the robot gets messages" in table
    assert "MH: multiple humans" in t1 and "#H: humans in the house" in t3
    assert "Wilson score interval for rates (S," in t1 and "normal approximation" in t1
    assert "Wilson score interval for rates" in section(md, "## Plots")


def test_old_results_files_without_the_ci_method_still_report(tmp_path, runs):
    """results.json written before `ci95_method` (docs/results hold some) are read, and said to be normal."""
    old = tmp_path / "old"
    shutil.copytree(runs[1], old)
    res = json.loads((old / "results.json").read_text())
    for st in res["aggregates"]["metrics"].values():
        del st["ci95_method"]
    (old / "results.json").write_text(json.dumps(res))
    md = build_report([runs[0], old], tmp_path / "r").read_text()
    assert "COMM (old): normal approximation for every metric (an older results file)" in md
    shipped = [
        p
        for p in sorted(ROOT.glob("docs/results/**/results.json"))
        if "ci95_method" not in next(iter(json.loads(p.read_text())["aggregates"]["metrics"].values()))
    ]
    assert shipped, "docs/results holds evaluation results written before ci95_method"
    md = build_report([p.parent for p in shipped], tmp_path / "shipped").read_text()
    assert "## Table I" in md and "95% CI: normal approximation" in md


# --- ES-loss decomposition (docs/EVALUATION.md) ------------------------------------------------------------
def loss_rows():
    """One row per case, the answer known: 2 ok (one with a late collision), 1 never found (it collided),
    3 collisions after found (2 robot into person, 1 person into still robot), 2 too few found steps."""
    cases = [  # S, CR, ES, kind
        (1, 0, 1, None),
        (1, 1, 1, "robot_into_person"),  # ES reached before the collision: ok
        (0, 1, 0, "person_into_moving_robot"),  # never found, whatever ended it
        (1, 1, 0, "robot_into_person"),
        (1, 1, 0, "robot_into_person"),
        (1, 1, 0, "person_into_still_robot"),
        (1, 0, 0, None),
        (1, 0, 0, None),
    ]
    rows = []
    for i, (s, cr, es, kind) in enumerate(cases):
        row = rows_for([0], 1.0)[0] | {"episode_id": f"d{i}", "S": s, "CR": cr, "ES": es}
        row |= {f"CR_{k}": int(k == kind) for k in COLLISION_KINDS}
        rows.append(row)
    return rows


def test_es_loss_decomposition_counts_each_episode_once():
    d = es_loss_decomposition(loss_rows())
    assert d["n"] == 8
    assert d["counts"] == {"never_found": 1, "collision_after_found": 3, "too_few_found_steps": 2, "ok": 2}
    assert d["kinds"] == {"robot_into_person": 2, "person_into_still_robot": 1, "person_into_moving_robot": 0}
    old = [{k: v for k, v in r.items() if not k.startswith("CR_") or k == "CR_T"} for r in loss_rows()]
    assert es_loss_decomposition(old)["kinds"] is None  # written before the episode log
    assert es_loss_decomposition(old)["counts"] == d["counts"]


def test_report_shows_the_es_loss_decomposition(tmp_path):
    rows = loss_rows()
    spec = EvalSpec(policy="explorer", episodes=EPISODES, seeds=[0], label="Explorer")
    config = {**spec.to_dict(), "config_hash": spec.config_hash(VERSIONS)}
    res = build_results(
        config, spec.task_config().to_dict(), VERSIONS, rows, aggregate(rows), {"wall_s": 1.0}
    )
    write_results(tmp_path / "new", res)
    header = next(csv.reader(io.StringIO((tmp_path / "new" / "episodes.csv").read_text())))
    assert header[-len(EPISODE_LOG_KEYS) :] != list(EPISODE_LOG_KEYS)  # only the kinds were given here
    assert header[-len(COLLISION_KINDS) :] == [f"CR_{k}" for k in COLLISION_KINDS]  # the log comes last
    md = build_report([tmp_path / "new"], tmp_path / "r").read_text()
    assert "## ES-loss decomposition" in md
    line = next(li for li in md.splitlines() if li.startswith("| Explorer (new) | 8 |"))
    assert (
        line == "| Explorer (new) | 8 | 1 (12%) | 3 (38%) | 2 (25%) | 1 (12%) | 0 (0%) | 2 (25%) | 2 (25%) |"
    )


def test_old_results_files_report_the_decomposition_without_collision_kinds(tmp_path):
    shipped = sorted(ROOT.glob("docs/results/**/results.json"))
    md = build_report([shipped[0].parent], tmp_path / "r").read_text()
    line = next(
        li
        for li in md.split("## ES-loss decomposition")[1].splitlines()
        if li.startswith("| ") and "n |" not in li and "---" not in li
    )
    assert line.count("not recorded") == len(COLLISION_KINDS)
    n = len(json.loads(shipped[0].read_text())["episodes"])
    assert f"| {n} |" in line


def test_a_masked_run_without_an_unmasked_twin_is_a_result_of_its_own(tmp_path):
    """A masked-message twin evaluated with the mask it was trained with (another checkpoint: no unmasked
    run of the same identity) was in no table: Tables I and III took unmasked runs only, Table II groups."""
    d = tmp_path / "runs"
    runs = [
        make_run(d / "arm", "ARM", s_rate=0.75, policy="ddppo-int", checkpoint="arm.pt"),
        make_run(
            d / "twin", "TWIN", s_rate=0.5, policy="ddppo-int", checkpoint="twin.pt", mask=["x_h", "x_t"]
        ),
        make_run(
            d / "twin3",
            "TWIN",
            s_rate=0.5,
            policy="ddppo-int",
            checkpoint="twin.pt",
            mask=["x_h"],
            num_humans=3,
        ),
        make_run(d / "arm_xh", "ARM", s_rate=0.5, policy="ddppo-int", checkpoint="arm.pt", mask=["x_h"]),
    ]
    md = build_report(runs, tmp_path / "report").read_text()
    assert table_rows(section(md, "## Table I")) == ["ARM (arm) †", "TWIN (twin) †"]
    assert table_rows(section(md, "## Table III")) == ["TWIN (twin3)"]
    assert table_rows(section(md, "## Table II")) == ["ARM (arm)", "-x_h"]  # the arm's own ablation only
