"""`build_report`: finished runs -> report.md in the paper's table layouts + one bar chart per metric.

Which runs go where (a table is written only when some run matches it):
- Table I (main results): runs with no mask (or a mask that is no ablation: a masked run with no unmasked
  twin of the same identity, e.g. a masked-message twin evaluated as trained), at full human speed, with
  at most 2 humans. Columns Int.
  (comm_mode != "none") and MH (num_humans > 1), then S ... ES as mean ± std across seeds (the paper's
  ±); a run with one seed shows half the 95% CI's width instead, marked †. A note under the table
  spells out Int., MH and which interval the CIs are (Wilson for rates: `ci_legend`).
- Table II (component ablation): each group of >= 2 runs identical except for their mask (and label),
  with at least one masked run; rows "-x_h" etc., the unmasked run first under its own label. Means,
  as in the paper.
- Table III (more humans): runs with >= 3 humans (unmasked, or masked as in Table I), full speed before
  slower; #H and Speed columns. So every run is in some table.
- ES-loss decomposition (every run): why episodes are not ES successes (`aggregate.es_loss_decomposition`,
  docs/EVALUATION.md), counts and shares; the collision kinds read "not recorded" for a results file
  written before the episode log.
Runs are named by their label and, where it differs, their folder (`formatting.run_names`).
Rows keep the order of `result_dirs`, so the same inputs give byte-identical output (PNGs included:
no timestamps or version strings are embedded).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)

from commnav.fileio import atomic_write_bytes  # noqa: E402
from commnav.tasks.metrics import COLLISION_KINDS  # noqa: E402

from .aggregate import (  # noqa: E402
    LOSS_CATEGORIES,
    METRICS,
    NORMAL,
    TABLE_METRICS,
    WILSON,
    es_loss_decomposition,
)
from .formatting import HEADERS, fmt, fmt_pm, fmt_speed, markdown_table, run_names  # noqa: E402
from .results_io import load_results  # noqa: E402
from .spec import PAPER_MASKS  # noqa: E402

REPORT_MD = "report.md"
PLOTS_DIR = "plots"
CHECK = "✓"
#: Config fields that do not change what is measured: ignored when grouping runs for Table II.
_NOT_IDENTITY = ("label", "workers", "record", "config_hash", "mask")


@dataclass(frozen=True)
class Run:
    label: str
    path: Path
    config: dict
    metrics: dict  # aggregates["metrics"]
    decomposition: dict | None = None  # aggregate.es_loss_decomposition of its episodes

    @property
    def n_seeds(self) -> int:
        return len(self.config["seeds"])

    @property
    def interactive(self) -> bool:
        return self.config["comm_mode"] != "none"

    def group_key(self) -> str:
        """Identity without the mask: runs sharing it differ only by mask."""
        ident = {k: v for k, v in self.config.items() if k not in _NOT_IDENTITY}
        return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()


def load_runs(result_dirs: list[Path]) -> list[Run]:
    if not result_dirs:
        raise ValueError("no result dirs given: pass one or more evaluation output dirs")
    loaded = [(Path(d), load_results(Path(d))) for d in result_dirs]
    names = run_names([r["config"]["label"] for _, r in loaded], [path for path, _ in loaded])
    return [
        Run(name, path, res["config"], res["aggregates"]["metrics"], es_loss_decomposition(res["episodes"]))
        for (path, res), name in zip(loaded, names, strict=True)
    ]


# --- tables ------------------------------------------------------------------------------------------
def _mean(run: Run, m: str) -> str:
    return fmt(m, run.metrics[m]["mean"])


def _mean_pm(run: Run, m: str) -> str:
    st = run.metrics[m]
    if run.n_seeds > 1:
        return fmt_pm(m, st["seed_mean"], st["seed_std"])
    return fmt_pm(m, st["mean"], st["ci95_half"])


def _yes(flag: bool) -> str:
    return CHECK if flag else "-"


#: The paper's column "Int.", spelled out under every table that has it.
INT_LEGEND = f"Int.: interactive ({CHECK} when the robot gets messages: comm mode structured or language)."
#: How each `ci95_method` (eval/aggregate.py) is named in the report.
_CI_METHODS = {WILSON: "Wilson score interval", NORMAL: "normal approximation"}


def ci_legend(runs: list[Run]) -> str:
    """Which interval the runs' CIs are (eval/aggregate.py): Wilson for rates, normal otherwise. A results
    file written before `ci95_method` was recorded holds normal intervals for every metric."""
    wilson = [m for m in METRICS if any(r.metrics[m].get("ci95_method") == WILSON for r in runs)]
    normal = f"{_CI_METHODS[NORMAL]} (mean ± 1.96 sd / sqrt(n))"
    if wilson:
        rates = ", ".join(HEADERS.get(m, m).split(" ")[0] for m in wilson)
        text = f"95% CI: {_CI_METHODS[WILSON]} for rates ({rates}: every value 0 or 1), {normal} otherwise"
    else:
        text = f"95% CI: {normal}"
    old = [r.label for r in runs if not any("ci95_method" in st for st in r.metrics.values())]
    if wilson and old:
        text += f"; {', '.join(old)}: {_CI_METHODS[NORMAL]} for every metric (an older results file)"
    return text


def _ablation_groups(runs: list[Run]) -> list[list[Run]]:
    """Table II's groups: >= 2 runs identical but for their mask, at least one of them masked."""
    groups: dict[str, list[Run]] = {}
    for r in runs:
        groups.setdefault(r.group_key(), []).append(r)
    return [g for g in groups.values() if len(g) >= 2 and any(r.config["mask"] for r in g)]


def _main_kind(runs: list[Run]) -> list[Run]:
    """Runs that are results of their own (Tables I and III): unmasked, or masked outside any ablation
    group (a masked-message twin evaluated with the mask it was trained with)."""
    ablated = {id(r) for g in _ablation_groups(runs) for r in g if r.config["mask"]}
    return [r for r in runs if id(r) not in ablated]


def table_main(runs: list[Run]) -> str | None:
    rows = [r for r in _main_kind(runs) if r.config["human_speed_scale"] == 1 and r.config["num_humans"] <= 2]
    if not rows:
        return None
    body = [
        [
            r.label + (" †" if r.n_seeds == 1 else ""),
            _yes(r.interactive),
            _yes(r.config["num_humans"] > 1),
            *(_mean_pm(r, m) for m in TABLE_METRICS),
        ]
        for r in rows
    ]
    table = markdown_table(["Model", "Int.", "MH", *(HEADERS[m] for m in TABLE_METRICS)], body)
    note = (
        f"{INT_LEGEND} MH: multiple humans ({CHECK} when the house holds more than one). "
        "± : std across evaluation seeds. † one seed: ± is half the width of the 95% CI over episodes "
        f"({ci_legend(rows)})."
    )
    return f"## Table I: main results\n\n{table}\n{note}\n"


def _mask_label(mask: list[str]) -> str:
    return " ".join(f"-{m}" for m in mask)


def _mask_order(mask: list[str]) -> tuple:
    order = {m: i for i, m in enumerate(PAPER_MASKS)}
    return (len(mask), [order.get(m, len(order)) for m in mask], mask)


def table_ablation(runs: list[Run]) -> str | None:
    sections = []
    for members in _ablation_groups(runs):
        base = [r for r in members if not r.config["mask"]]
        masked = sorted((r for r in members if r.config["mask"]), key=lambda r: _mask_order(r.config["mask"]))
        body = [[r.label, *(_mean(r, m) for m in TABLE_METRICS)] for r in base]
        body += [[_mask_label(r.config["mask"]), *(_mean(r, m) for m in TABLE_METRICS)] for r in masked]
        title = base[0].label if base else members[0].config["policy"]
        sections.append(
            f"### {title}\n\n" + markdown_table(["Ablation", *(HEADERS[m] for m in TABLE_METRICS)], body)
        )
    if not sections:
        return None
    return "## Table II: ablation of S components (masked at test time)\n\n" + "\n".join(sections)


def table_more_humans(runs: list[Run]) -> str | None:
    rows = [r for r in _main_kind(runs) if r.config["num_humans"] >= 3]
    if not rows:
        return None
    rows = sorted(rows, key=lambda r: -r.config["human_speed_scale"])  # stable: input order within a speed
    body = [
        [
            r.label,
            _yes(r.interactive),
            str(r.config["num_humans"]),
            fmt_speed(r.config["human_speed_scale"]),
            *(_mean(r, m) for m in TABLE_METRICS),
        ]
        for r in rows
    ]
    table = markdown_table(["Model", "Int.", "#H", "Speed", *(HEADERS[m] for m in TABLE_METRICS)], body)
    note = f"{INT_LEGEND} #H: humans in the house. Speed: their walking speed (1 = full)."
    return f"## Table III: more humans, full and reduced speed\n\n{table}\n{note}\n"


def runs_table(runs: list[Run]) -> str:
    body = []
    for r in runs:
        c = r.config
        body.append(
            [
                r.label,
                f"`{r.path}`",
                f"`{c['policy']}`",
                f"{c['num_episodes']} {c['episode_set']}".strip(),
                ",".join(map(str, c["seeds"])),
                str(c["num_humans"]),
                fmt_speed(c["human_speed_scale"]),
                c["comm_mode"],
                ", ".join(c["mask"]) or "-",
                c["config_hash"][:12],
            ]
        )
    return markdown_table(
        ["Run", "dir", "policy", "episodes", "seeds", "#H", "speed", "comm", "mask", "config"], body
    )


#: Column headers of the ES-loss decomposition (aggregate.LOSS_CATEGORIES, tasks.metrics.COLLISION_KINDS).
LOSS_HEADERS = {
    "never_found": "never found",
    "collision_after_found": "collision after found",
    "too_few_found_steps": "too few found steps",
    "ok": "ok (ES)",
    "robot_into_person": "↳ robot into person",
    "person_into_still_robot": "↳ person into still robot",
    "person_into_moving_robot": "↳ person into moving robot",
}
NOT_RECORDED = "not recorded"
LOSS_LEGEND = (
    "Each episode (x seed) is in exactly one of never found, collision after found, too few found steps and "
    "ok: ok = ES; otherwise never found (S = 0), "
    "else a human collision after the target was found (CR; the collision ends the episode), else too few "
    "found steps (found, no collision, fewer than `episode_success_steps`). The ↳ columns split the "
    "collisions after found by who moved into whom (docs/TASK.md §9): the robot moving into the person, "
    "the person walking into a (nearly) still robot, or into a moving robot that approached slower than "
    f"the person; '{NOT_RECORDED}': a results file written before the episode log. Cells: count (share of n)."
)


def _count_share(count: int, n: int) -> str:
    return f"{count} ({count / n:.0%})" if n else "-"


def table_loss_decomposition(runs: list[Run]) -> str | None:
    """Why episodes fail ES, per run (docs/EVALUATION.md); None when no run has episodes."""
    body = []
    for r in runs:
        d = r.decomposition
        if not d or not d["n"]:
            continue
        n = d["n"]
        cells = [_count_share(d["counts"][c], n) for c in LOSS_CATEGORIES]
        kinds = d["kinds"]
        kind_cells = [NOT_RECORDED if kinds is None else _count_share(kinds[k], n) for k in COLLISION_KINDS]
        body.append([r.label, str(n), *cells[:2], *kind_cells, *cells[2:]])
    if not body:
        return None
    header = [
        "Run",
        "n",
        *(LOSS_HEADERS[c] for c in LOSS_CATEGORIES[:2]),
        *(LOSS_HEADERS[k] for k in COLLISION_KINDS),
        *(LOSS_HEADERS[c] for c in LOSS_CATEGORIES[2:]),
    ]
    return f"## ES-loss decomposition\n\n{markdown_table(header, body)}\n{LOSS_LEGEND}\n"


# --- plots -------------------------------------------------------------------------------------------
def bar_chart(runs: list[Run], metric: str) -> bytes:
    """PNG bytes: one bar per run (its mean over episodes), error bars = 95% CI; undefined means empty."""
    means, lo, hi = [], [], []
    for r in runs:
        st = r.metrics[metric]
        m = st["mean"]
        ci = st["ci95"]
        ok = m is not None and not (isinstance(m, float) and math.isnan(m))
        means.append(m if ok else 0.0)
        ci_ok = ok and ci and all(c is not None for c in ci)
        lo.append(m - ci[0] if ci_ok else 0.0)
        hi.append(ci[1] - m if ci_ok else 0.0)
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(runs) + 1.5), 3.6), dpi=100)
    x = list(range(len(runs)))
    ax.bar(x, means, yerr=[lo, hi], capsize=4, color="#4C72B0", edgecolor="black", linewidth=0.5)
    ax.set_xticks(x, [r.label for r in runs], rotation=30, ha="right")
    ax.set_ylabel(HEADERS.get(metric, metric))
    ax.set_title(f"{HEADERS.get(metric, metric)} (error bars: 95% CI)")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


# --- the report --------------------------------------------------------------------------------------
def build_report(result_dirs: list[Path], out: Path) -> Path:
    """Write `out/report.md` and `out/plots/<metric>.png` for the runs in result_dirs; return report.md."""
    runs = load_runs(result_dirs)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"report out {out} is a file: give a directory")
    (out / PLOTS_DIR).mkdir(parents=True, exist_ok=True)
    parts = ["# CommNav evaluation report\n", "## Runs\n\n" + runs_table(runs)]
    tables = (table_main(runs), table_ablation(runs), table_more_humans(runs), table_loss_decomposition(runs))
    parts += [t for t in tables if t]
    plots = [f"## Plots (mean over episodes, 95% CI)\n\n{ci_legend(runs)}.\n"]
    for m in METRICS:
        name = f"{m}.png"
        atomic_write_bytes(out / PLOTS_DIR / name, bar_chart(runs, m))
        plots.append(f"![{m}]({PLOTS_DIR}/{name})")
    parts.append("\n".join(plots) + "\n")
    report = out / REPORT_MD
    atomic_write_bytes(report, "\n".join(parts).encode())
    return report
