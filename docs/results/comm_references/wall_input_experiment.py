"""What a wall input is worth to COMM (docs/results/comm_references.md, "What it does not learn").

A small MLP corrects the shipped COMM's estimate from what COMM does not see: the walk from x_l along x_d
stopped at the first wall of the house (carried - x_l, its length, whether it met a wall). Trained on a
sampled set's train split (x_h = 1, x_t > 0), measured on the validation split of every dataset given,
paired with the episode bootstrap. A probe, not a shipped model.

    python docs/results/comm_references/wall_input_experiment.py data/comm/samp data/comm/enc
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from commnav.eval.comm_references import (
    cluster_bootstrap_ci,
    load_reference_data,
    predict_comm,
    walk_met_a_wall,
)
from commnav.policies.comm_net import load_comm


def features(data, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = data.fields
    x_l, carried = f["x_l"].astype(np.float64), data.references["carried"]
    run = np.hypot(*(carried - x_l)[:, :2].T)
    cols = [
        f["x_t"] / 100.0,
        pred[:, :2],
        x_l[:, :2],
        f["x_d"][:, :2],
        (carried - x_l)[:, :2],
        run,
        f["x_t"] / 12.0,  # the walk at the walking speed (1/12 m per step)
        walk_met_a_wall(data),
        (carried - pred)[:, :2],
    ]
    moving = (f["x_h"] > 0.5) & (f["x_t"] > 0)
    return np.column_stack(cols).astype(np.float32), moving


def main(train_root: str, eval_roots: list[str]) -> None:
    torch.manual_seed(0)
    torch.set_num_threads(1)
    comm = load_comm("policies/checkpoints/comm_st_mlp.pt")
    t0 = time.time()
    train = load_reference_data(train_root, "train")
    pred = predict_comm(comm, train)
    x, sel = features(train, pred)
    x = x[sel]
    y = (train.fields["target"][:, :2] - pred[:, :2])[sel].astype(np.float32)
    mu, sd = x.mean(0), x.std(0) + 1e-6
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 128), torch.nn.ReLU(), torch.nn.Linear(128, 128), torch.nn.ReLU(),
        torch.nn.Linear(128, 2),
    )  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    xt, yt = torch.from_numpy((x - mu) / sd), torch.from_numpy(y)
    for _ in range(6):
        perm = torch.randperm(len(xt))
        for i in range(0, len(xt), 1024):
            idx = perm[i : i + 1024]
            loss = torch.nn.functional.huber_loss(net(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    print(f"trained on {len(x)} instances in {time.time() - t0:.0f} s")
    for root in eval_roots:
        data = load_reference_data(root, "val")
        pred = predict_comm(comm, data)
        xv, moving = features(data, pred)
        with torch.no_grad():
            corrected = pred.copy()
            corrected[moving, :2] += net(torch.from_numpy((xv[moving] - mu) / sd)).numpy()
        t = data.fields["target"].astype(np.float64)
        err_comm = np.hypot(*(pred - t)[:, :2].T)
        err_new = np.hypot(*(corrected - t)[:, :2].T)
        walled = walk_met_a_wall(data)
        masks = {"x_t > 0": moving, "x_t > 0, wall": moving & walled, "x_t > 0, no wall": moving & ~walled}
        ci = cluster_bootstrap_ci(err_new - err_comm, data.episode_ids, masks)
        for name, m in masks.items():
            print(
                f"{root} {name:16s} n={m.sum():6d} COMM {err_comm[m].mean():.3f} COMM + wall input "
                f"{err_new[m].mean():.3f} difference {(err_new - err_comm)[m].mean():+.3f} "
                f"[{ci[name][0]:+.3f}, {ci[name][1]:+.3f}]"
            )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[1:])
