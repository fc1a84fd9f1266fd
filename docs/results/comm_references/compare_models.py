"""Paired error difference of two COMM checkpoints, A - B, per group of eval/comm_references.py, with the
episode bootstrap (docs/results/comm_references.md, "Fixes tried").

    python docs/results/comm_references/compare_models.py DATA A.pt B.pt
"""

from __future__ import annotations

import sys

import numpy as np

from commnav.eval.comm_references import (
    cluster_bootstrap_ci,
    group_masks,
    load_reference_data,
    predict_comm,
    walk_met_a_wall,
)
from commnav.policies.comm_net import load_comm


def main(root: str, a_path: str, b_path: str) -> None:
    data = load_reference_data(root, "val")
    target = data.fields["target"].astype(np.float64)
    err = {}
    for key, path in (("A", a_path), ("B", b_path)):
        pred = predict_comm(load_comm(path), data)
        err[key] = np.hypot(*(pred - target)[:, :2].T)
    masks = group_masks(data.fields["x_h"], data.fields["x_t"], walk_met_a_wall(data))
    diff = err["A"] - err["B"]
    ci = cluster_bootstrap_ci(diff, data.episode_ids, masks)
    print(f"{root}, validation split: A = {a_path}, B = {b_path}\n")
    print("| group | n | A | B | A - B [95% CI] |\n|---|---|---|---|---|")
    for name, m in masks.items():
        print(
            f"| {name} | {m.sum()} | {err['A'][m].mean():.3f} | {err['B'][m].mean():.3f} | "
            f"{diff[m].mean():+.3f} [{ci[name][0]:+.3f}, {ci[name][1]:+.3f}] |"
        )


if __name__ == "__main__":
    main(*sys.argv[1:4])
