"""COMM / COMM_L error report: ``comm_report.md`` + ``comm_report.json`` + ``comm_errors.png`` (the paper's
Figure 4) from one or more `commnav pretrain-comm` run folders (``comm_run.json`` + ``val_predictions.npz``).

Written by ``commnav pretrain-comm`` for its own run and re-drawn over several runs by ``commnav report
RUN...`` (any folder holding a ``comm_run.json``). Errors are ground-plane (xy) distances in metres on the
VALIDATION houses (tasks.comm.comm_error's definition), split by x_h = 1 / x_h = 0. Rows: every run's
model, then two non-learned references computed on the first structured run's validation set:
- geometric dead reckoning (tasks.comm.geometric_estimate: x_l carried along x_d for x_t steps at the
  walking speed); with x_h = 0 nothing was seen, so it falls back to the mean-target guess;
- the mean target position: the mean train target (in the speaker frame), separately for x_h = 1 and 0.

Targets checked (docs/COMM.md): every structured COMM beats both references on mean error for x_h = 1 and for
x_h = 0 separately; COMM_L on colloquial utterances has a mean error within 25% of COMM_L on precise
ones, with a two-sided Wilcoxon signed-rank test on the instances both were evaluated on (Mann-Whitney U
when they share none). Same inputs -> byte-identical files (no timestamps in the PNG).
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

from commnav.eval.comm_references import (  # noqa: E402
    AGE_BINS,
    BOOTSTRAP_REPS,
    GATED,
    REFERENCES,
    beats,
    compare_on,
    load_reference_data,
    predict_comm,
)
from commnav.fileio import atomic_write_bytes  # noqa: E402
from commnav.policies.comm_net import load_comm  # noqa: E402

__all__ = ["PAPER_ERRORS_M", "REPORT_JSON", "REPORT_MD", "REPORT_PNG", "build_comm_report", "is_comm_run"]

REPORT_MD, REPORT_JSON, REPORT_PNG = "comm_report.md", "comm_report.json", "comm_errors.png"
RUN_FILE, PREDICTIONS_FILE, BEST_FILE = "comm_run.json", "val_predictions.npz", "best.pt"  # pretrain_comm's
#: The paper's mean target-prediction errors (Fig. 4 text, HSSD houses): x_h = 1 and x_h = 0.
PAPER_ERRORS_M = {"x_h=1": 2.52, "x_h=0": 3.8}
#: Colloquial COMM_L must be within this factor of precise COMM_L (docs/LANGUAGE.md).
COLLOQUIAL_TOLERANCE = 1.25
SPLITS = ("x_h=1", "x_h=0", "all")
_COLOURS = {"structured": ["#0068c9", "#4c9be8", "#003d75"], "precise": "#d80027", "colloquial": "#00a34a"}
_REF_COLOURS = {"geometric": "#7f7f7f", "mean": "#ff9f1c", "last_seen": "#8c564b"}


def is_comm_run(path: Path | str) -> bool:
    return (Path(path) / RUN_FILE).is_file()


def _load_run(path: Path) -> tuple[dict, dict]:
    path = Path(path)
    if not is_comm_run(path):
        raise FileNotFoundError(
            f"{path} is not a COMM run (no {RUN_FILE}): give a `commnav pretrain-comm` --out"
        )
    run = json.loads((path / RUN_FILE).read_text())
    pred_path = path / PREDICTIONS_FILE
    if not pred_path.is_file():
        raise FileNotFoundError(f"{pred_path} is missing: run `commnav pretrain-comm --out {path} --resume`")
    with np.load(pred_path) as z:
        arrays = {k: z[k] for k in z.files}
    return run, arrays


def split_stats(pred: np.ndarray, target: np.ndarray, x_h: np.ndarray) -> dict:
    """Per split: n, mean / median ground error, mean error vector (xy) and its 2x2 covariance."""
    e = pred[:, :2].astype(np.float64) - target[:, :2].astype(np.float64)
    dist = np.hypot(e[:, 0], e[:, 1])
    out = {}
    for name in SPLITS:
        sel = np.ones(len(dist), bool) if name == "all" else (x_h > 0.5) == (name == "x_h=1")
        n = int(sel.sum())
        if n == 0:
            out[name] = {"n": 0, "mean": None, "median": None, "mean_vec": None, "cov": None}
            continue
        cov = np.cov(e[sel].T) if n > 1 else np.zeros((2, 2))
        out[name] = {
            "n": n,
            "mean": float(dist[sel].mean()),
            "median": float(np.median(dist[sel])),
            "mean_vec": [float(v) for v in e[sel].mean(axis=0)],
            "cov": [[float(c) for c in row] for row in np.atleast_2d(cov)],
        }
    return out


def _style(run: dict) -> str:
    v = str(run.get("data", {}).get("verbaliser", "")).lower()
    return "colloquial" if "colloquial" in v else "precise" if "precise" in v else v


def collect_entries(run_dirs: list[Path]) -> list[dict]:
    entries, refs = [], None
    for d in run_dirs:
        run, arr = _load_run(Path(d))
        entries.append(
            {
                "label": run["label"],
                "kind": run["kind"],
                "style": _style(run) if run["kind"] == "language" else "structured",
                "run": str(d),
                "eval_set": "val: "
                + ("structured S" if run["kind"] == "structured" else _style(run) + " utterances"),
                "train_instances": run["data"]["train_instances"],
                "stats": split_stats(arr["pred"], arr["target"], arr["x_h"]),
                "_errors": np.hypot(*(arr["pred"][:, :2] - arr["target"][:, :2]).T),
                "_index": arr["index"],
                "_x_h": arr["x_h"],
            }
        )
        if refs is None and run["kind"] == "structured":
            refs = [
                ("geometric dead reckoning (reference)", "geometric", arr["ref_geometric"]),
                ("mean target position (reference)", "mean", arr["ref_mean"]),
            ]
            if "ref_last_seen" in arr:  # runs written before it have the two above only
                refs.insert(0, ("last seen x_l (reference)", "last_seen", arr["ref_last_seen"]))
            ref_arr, ref_run = arr, str(d)
    for label, style, pred in refs or []:
        entries.append(
            {
                "label": label,
                "kind": "reference",
                "style": style,
                "run": ref_run,
                "eval_set": "val: structured S",
                "train_instances": None,
                "stats": split_stats(pred, ref_arr["target"], ref_arr["x_h"]),
            }
        )
    return entries


def _m(v) -> str:
    return "–" if v is None else f"{v:.2f}"


def check_targets(entries: list[dict]) -> list[dict]:
    """The issue's targets as rows {target, result, pass}."""
    rows = []
    refs = [e for e in entries if e["kind"] == "reference"]
    for e in entries:
        if e["kind"] != "structured" or not refs:
            continue
        for split in ("x_h=1", "x_h=0"):
            mine = e["stats"][split]["mean"]
            others = [r["stats"][split]["mean"] for r in refs]
            ok = mine is not None and all(o is not None and mine < o for o in others)
            shown = ", ".join(f"{r['style']} {_m(r['stats'][split]['mean'])}" for r in refs)
            which = "both references" if len(refs) == 2 else f"all {len(refs)} references"
            rows.append(
                {
                    "target": f"{e['label']} beats {which} ({split})",
                    "result": f"{_m(mine)} m vs {shown} m",
                    "pass": bool(ok),
                }
            )
    prec = [e for e in entries if e["kind"] == "language" and e["style"] == "precise"]
    coll = [e for e in entries if e["kind"] == "language" and e["style"] == "colloquial"]
    if prec and coll:
        p, c = prec[0], coll[0]
        ratio = c["stats"]["all"]["mean"] / p["stats"]["all"]["mean"]
        test = _compare_errors(p, c)
        rows.append(
            {
                "target": f"COMM_L colloquial within {round((COLLOQUIAL_TOLERANCE - 1) * 100)}% of precise",
                "result": f"{_m(c['stats']['all']['mean'])} / {_m(p['stats']['all']['mean'])} m "
                f"= {ratio:.2f}x; {test}",
                "pass": bool(ratio <= COLLOQUIAL_TOLERANCE),
            }
        )
    return rows


def _compare_errors(a: dict, b: dict) -> str:
    from scipy import stats

    common, ia, ib = np.intersect1d(a["_index"], b["_index"], return_indices=True)
    if len(common) >= 10:
        res = stats.wilcoxon(a["_errors"][ia], b["_errors"][ib])
        return f"Wilcoxon signed-rank on {len(common)} shared instances: p = {res.pvalue:.3g}"
    res = stats.mannwhitneyu(a["_errors"], b["_errors"])
    return f"Mann-Whitney U ({len(a['_errors'])} vs {len(b['_errors'])} instances): p = {res.pvalue:.3g}"


def markdown(entries: list[dict], targets: list[dict]) -> str:
    head = [
        "model",
        "eval set",
        "train n",
        "n x_h=1 / 0",
        "mean x_h=1",
        "median x_h=1",
        "mean x_h=0",
        "median x_h=0",
        "mean all",
    ]
    lines = ["# COMM target-prediction error (validation houses)\n"]
    lines.append(
        "Ground-plane distance between the estimated and the true target position, metres, in the speaker's "
        "frame. References use the first structured run's validation instances.\n"
    )
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for e in entries:
        s = e["stats"]
        lines.append(
            f"| {e['label']} | {e['eval_set']} | {e['train_instances'] or '–'} "
            f"| {s['x_h=1']['n']} / {s['x_h=0']['n']} "
            f"| {_m(s['x_h=1']['mean'])} | {_m(s['x_h=1']['median'])} | {_m(s['x_h=0']['mean'])} "
            f"| {_m(s['x_h=0']['median'])} | {_m(s['all']['mean'])} |"
        )
    lines.append(
        f"| paper (HSSD houses, Fig. 4) | | 2.4 M | | ≈{PAPER_ERRORS_M['x_h=1']} | "
        f"| ≈{PAPER_ERRORS_M['x_h=0']} | | |"
    )
    if targets:
        lines += ["\n## Targets\n", "| target | result | pass |", "|---|---|---|"]
        lines += [f"| {t['target']} | {t['result']} | {'yes' if t['pass'] else 'NO'} |" for t in targets]
    lines.append(f"\n![errors]({REPORT_PNG})\n")
    lines.append(
        "Figure (the paper's Fig. 4): each dot is a model's mean error vector (estimate - truth) in the "
        "speaker's ground plane, the ellipse its 1-sigma spread; closer to the origin and smaller is "
        "better.\n"
    )
    return "\n".join(lines)


def _colour(e: dict, k: int) -> str:
    if e["kind"] == "reference":
        return _REF_COLOURS.get(e["style"], "#999999")
    if e["kind"] == "structured":
        c = _COLOURS["structured"]
        return c[k % len(c)]
    return _COLOURS.get(e["style"], "#9467bd")


def figure(entries: list[dict]) -> bytes:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.8), dpi=100)
    for ax, split in zip(axes, ("x_h=1", "x_h=0"), strict=True):
        lim = 1.0
        k_struct = 0
        for e in entries:
            st = e["stats"][split]
            colour = _colour(e, k_struct)
            k_struct += e["kind"] == "structured"
            if st["n"] == 0:
                continue
            mx, my = st["mean_vec"]
            vals, vecs = np.linalg.eigh(np.asarray(st["cov"]))
            vals = np.clip(vals, 0.0, None)
            angle = math.degrees(math.atan2(vecs[1, -1], vecs[0, -1]))
            w, h = 2 * math.sqrt(vals[-1]), 2 * math.sqrt(vals[0])
            ax.add_patch(Ellipse((mx, my), w, h, angle=angle, fill=False, color=colour, lw=1.5))
            ax.plot([mx], [my], "o", color=colour, label=f"{e['label']} ({_m(st['mean'])} m)")
            lim = max(lim, abs(mx) + w / 2, abs(my) + w / 2)
        ax.plot([0], [0], "o", color="black", ms=4)
        ax.set_xlim(-lim * 1.1, lim * 1.1)
        ax.set_ylim(-lim * 1.1, lim * 1.1)
        ax.set_aspect("equal")
        ax.axhline(0, color="#dddddd", lw=0.8, zorder=0)
        ax.axvline(0, color="#dddddd", lw=0.8, zorder=0)
        ax.set_title(f"{split}: mean error vector, 1-sigma ellipse")
        ax.set_xlabel("error x (m, speaker forward)")
        ax.set_ylabel("error y (m, speaker left)")
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


# --- honest references (eval/comm_references.py) ------------------------------------------------------------
def _structured_models(run_dirs: list[Path], checkpoints: list[Path]) -> list[tuple[str, object]]:
    """(label, CommEstimator) of every structured run's best.pt and every given checkpoint."""
    models = []
    for d in run_dirs:
        run = json.loads((Path(d) / RUN_FILE).read_text())
        if run["kind"] == "structured":
            models.append((run["label"], load_comm(Path(d) / BEST_FILE)))
    for path in checkpoints:
        comm = load_comm(path)
        if comm.kind != "structured":
            raise ValueError(
                f"{path} is a COMM_L (language) checkpoint: the references read structured S; pass a COMM one"
            )
        models.append((f"COMM ({Path(path).name})", comm))
    return models


def reference_sections(
    run_dirs: list[Path], checkpoints: list[Path], datasets: list[Path], scenes_root: Path | None = None
) -> list[dict]:
    """One section per (dataset, model): the model against the honest references on the dataset's
    validation split (comm_references.compare_on)."""
    models = _structured_models(run_dirs, checkpoints)
    if datasets and not models:
        raise ValueError(
            "--comm-data needs a structured COMM to compare: give a `commnav pretrain-comm` run folder "
            "or --comm-checkpoint policies/checkpoints/comm_st_mlp.pt"
        )
    sections = []
    for root in datasets:
        data = load_reference_data(root, "val", scenes_root)
        for label, comm in models:
            sections.append(compare_on(data, predict_comm(comm, data), label))
    return sections


def reference_targets(sections: list[dict]) -> list[dict]:
    """COMM beats the last-seen x_l overall and for x_h = 1, x_t > 0 (mean error, CI of the paired
    difference below 0), per section."""
    rows = []
    for sec in sections:
        for group in ("all", "x_h = 1, x_t > 0"):
            row = next(g for g in sec["groups"] if g["group"] == group)
            d, err = row["comm_minus"]["last_seen"], row["mean_error_m"]
            lo, hi = d["ci95"]
            where = f"{Path(sec['data']).name} ({sec['mode']})"
            rows.append(
                {
                    "target": f"{sec['model']} beats last seen x_l on {where}, {group}",
                    "result": f"{_m(err['comm'])} vs {_m(err['last_seen'])} m, "
                    f"difference {_d(d['mean'])} [{_d(lo)}, {_d(hi)}] m, n = {row['n']}",
                    "pass": bool(beats(sec, group)),
                }
            )
    return rows


def _d(v) -> str:
    return "–" if v is None else f"{v:+.3f}"


def references_markdown(sections: list[dict]) -> str:
    if not sections:
        return ""
    lines = [
        "\n## Against honest references\n",
        "Validation split of each dataset, mean ground error in metres. References: last seen x_l; x_l "
        "carried along x_d at the walking speed for x_t steps and stopped at the first wall (the house's "
        "nav grid); the unbounded dead reckoning; the train split's mean target. With x_h = 0 (nothing "
        "seen) every reference is the x_h = 0 mean target. Paired differences COMM - reference with 95% "
        "bootstrap CIs over episodes (negative: COMM is better). Gated COMM: COMM with x_l while the speaker "
        "sees the target (x_h = 1, x_t = 0, where the target is at x_l). The last two groups split x_h = 1, "
        "x_t > 0 by whether the carried walk met a wall.\n",
    ]
    refs = list(REFERENCES)
    for sec in sections:
        lines.append(
            f"### {sec['model']} on {sec['data']} ({sec['mode']}, {sec['split']}: {sec['instances']} "
            f"instances, {sec['episodes']} episodes)\n"
        )
        head = [
            "group",
            "n",
            "COMM",
            *(REFERENCES[r] for r in refs),
            "COMM - x_l [95% CI]",
            "COMM - carried",
            "gated COMM",
            "gated - x_l",
        ]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        for g in sec["groups"]:
            m = g["mean_error_m"]
            diffs = [g["comm_minus"][r] for r in ("last_seen", "carried")]
            gated = g["gated_minus_last_seen"]
            shown = [f"{_d(x['mean'])} [{_d(x['ci95'][0])}, {_d(x['ci95'][1])}]" for x in diffs]
            cells = [g["group"], str(g["n"]), _m(m["comm"]), *(_m(m[r]) for r in refs), *shown]
            cells += [_m(m[GATED]), f"{_d(gated['mean'])} [{_d(gated['ci95'][0])}, {_d(gated['ci95'][1])}]"]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def build_comm_report(
    run_dirs: list[Path],
    out: Path,
    comm_data: list[Path] = (),
    checkpoints: list[Path] = (),
    scenes_root: Path | None = None,
) -> Path:
    """Write comm_report.md/.json/.png for the runs into ``out``; returns the markdown path. With
    ``comm_data`` (datasets written by `commnav collect`), every structured COMM (the runs' best.pt and
    ``checkpoints``) is also compared with the honest references on each dataset's validation split."""
    if not run_dirs and not checkpoints:
        raise ValueError(
            "no COMM runs given: pass one or more `commnav pretrain-comm` --out folders or --comm-checkpoint"
        )
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"report out {out} is a file: give a directory")
    run_dirs = [Path(d) for d in run_dirs]
    for d in run_dirs:
        _load_run(d)  # a bad run folder fails before anything is written
    sections = reference_sections(
        run_dirs, [Path(c) for c in checkpoints], [Path(c) for c in comm_data], scenes_root
    )
    out.mkdir(parents=True, exist_ok=True)
    entries = collect_entries(run_dirs)
    targets = check_targets(entries) + reference_targets(sections)
    public = [{k: v for k, v in e.items() if not k.startswith("_")} for e in entries]
    doc = {
        "format": "commnav-comm-report-v1",
        "paper_errors_m": PAPER_ERRORS_M,
        "entries": public,
        "targets": targets,
    }
    if sections:
        doc["references"] = {
            "age_bins": [[name, lo, None if math.isinf(hi) else hi] for name, lo, hi in AGE_BINS],
            "bootstrap_reps": BOOTSTRAP_REPS,
            "sections": sections,
        }
    atomic_write_bytes(out / REPORT_JSON, (json.dumps(doc, indent=1) + "\n").encode())
    atomic_write_bytes(out / REPORT_PNG, figure(entries))
    atomic_write_bytes(out / REPORT_MD, (markdown(entries, targets) + references_markdown(sections)).encode())
    return out / REPORT_MD
