"""`commnav plot-training RUN [RUN ...]`: learning curves of training runs -> RUN/learning_curves.png.

Reads each run's ``train_log.jsonl`` (policies/train_log.py) and draws, against env steps (over all
phases: a dotted line where one ends, e.g. DAgger -> PPO):
episode metrics (``S``, ``ES``, ``SPS``, ``F``: running means over the last episodes), every ``loss/*`` key,
and steps/s. Several runs are overlaid (labelled by folder name). The PNG embeds no timestamp, so the
same logs give the same bytes.
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)

from commnav.fileio import atomic_write_bytes  # noqa: E402
from commnav.policies.train_log import read_train_log  # noqa: E402

__all__ = ["PLOT_FILE", "plot_path", "plot_training"]

PLOT_FILE = "learning_curves.png"
EPISODE_KEYS = ("S", "ES", "SPS", "F")


def _series(rows: list[dict], key: str) -> tuple[list[float], list[float]]:
    xs, ys = [], []
    for r in rows:
        v = r.get(key)
        x = r.get("run_steps", r.get("steps"))
        if isinstance(v, int | float) and not isinstance(v, bool) and x is not None:
            xs.append(x)
            ys.append(v)
    return xs, ys


def plot_path(run_dirs: list[Path | str], out: Path | str | None) -> Path:
    """Where the PNG goes: `out` when it names a .png file; `out/learning_curves.png` when it is a folder
    (one that exists, or a name without a suffix); `run_dirs[0]/learning_curves.png` without `out`.
    `plot_training` makes missing folders (an --out in a new folder used to fail; an --out folder got a
    file of its name, or an IsADirectoryError)."""
    if out is None:
        return Path(run_dirs[0]) / PLOT_FILE
    out = Path(out)
    if out.is_dir() or not out.suffix:
        path = out / PLOT_FILE
    elif out.suffix.lower() == ".png":
        path = out
    else:
        raise ValueError(f"--out {out}: the plot is a PNG, give a .png path or a folder")
    return path


def plot_training(run_dirs: list[Path | str], out: Path | str | None = None) -> Path:
    """Draw the runs' curves; returns the PNG path (`plot_path`; default ``RUN/learning_curves.png``)."""
    if not run_dirs:
        raise ValueError("no run folder given: pass one or more training run folders (runs/train/NAME)")
    path = plot_path(run_dirs, out)
    runs = []
    for d in run_dirs:
        rows = read_train_log(d)
        if not rows:
            raise ValueError(f"{Path(d) / 'train_log.jsonl'} holds no update yet: wait for the first update")
        runs.append((Path(d).name, rows))
    loss_keys = sorted({k for _, rows in runs for r in rows for k in r if k.startswith("loss/")})
    panels = [("episode metrics (running mean)", list(EPISODE_KEYS)), ("losses", loss_keys)]
    panels.append(("throughput (env steps/s)", ["steps_per_s", "sps"]))  # ppo.py / dagger.py names
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8))
    for ax, (title, keys) in zip(axes, panels, strict=True):
        for name, rows in runs:
            for key in keys:
                xs, ys = _series(rows, key)
                if xs:
                    label = key if len(runs) == 1 else f"{name}: {key}"
                    ax.plot(xs, ys, label=label, linewidth=1.2)
        for _name, rows in runs:
            for prev, row in zip(rows, rows[1:], strict=False):
                if row.get("phase") != prev.get("phase"):  # e.g. DAgger -> PPO
                    ax.axvline(prev.get("run_steps", 0), color="grey", linestyle=":", linewidth=1)
        ax.set_title(title)
        ax.set_xlabel("env steps")
        if title == "losses" and loss_keys:
            ax.set_yscale("symlog", linthresh=1e-3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})
    plt.close(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return path
