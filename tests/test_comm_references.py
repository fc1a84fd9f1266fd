"""COMM against honest references (eval/comm_references.py, docs/results/comm_references.md): the
wall-stopped walk, the episode bootstrap, the groups, the report section and the residual COMM head."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from commnav.eval import comm_references as cr
from commnav.eval.comm_report import REPORT_JSON, build_comm_report
from commnav.policies import pretrain_comm as pc
from commnav.policies.checkpoint import load_checkpoint
from commnav.policies.comm_net import CommConfig, build_model, load_comm
from commnav.scenes.navgrid import NavGrid
from tests.comm_synth import write_synthetic_dataset

P = 20
RES = 0.05


def walled_grid() -> NavGrid:
    """A 20 x 20 m free square (origin at (-10, -10)) with a wall along world x = 3 m."""
    free = np.ones((400, 400), dtype=bool)
    free[:, int((3.0 + 10.0) / RES)] = False  # one cell thick: the walk must not step over it
    return NavGrid(free, (-10.0, -10.0), RES)


def test_carried_stops_before_the_first_wall_and_goes_on_elsewhere():
    grid = walled_grid()
    pose = np.zeros((4, 3))
    x_l = np.array([[1.0, 0.0, 0.9], [1.0, 0.0, 0.9], [1.0, 0.0, 0.9], [1.0, 0.0, 0.9]])
    x_d = np.array([[1.0, 0.0, 0.0], [-2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    x_t = np.array([60.0, 60.0, 60.0, 12.0])  # 5 m, 5 m, 5 m, 1 m at 1/12 m per step
    est = cr.carried_estimates(x_l, x_d, x_t, pose, grid, 1.0 / 12.0)
    assert 2.9 < est[0, 0] < 3.0 and est[0, 1] == 0.0  # stopped just before the wall at x = 3
    np.testing.assert_allclose(est[1], [-4.0, 0.0, 0.9], atol=1e-9)  # away from it: the whole 5 m
    np.testing.assert_allclose(est[2], x_l[2])  # no heading: x_l
    np.testing.assert_allclose(est[3], [2.0, 0.0, 0.9], atol=1e-9)  # short of the wall: the whole 1 m


def test_carried_places_the_speaker_frame_in_the_house():
    """The speaker stands at world (0, -3) facing +y: its +x is world +y, its +y is world -x. Walking
    its -y (world +x) from x_l = (0, 0) meets the wall at world x = 3 after 3 m."""
    grid = walled_grid()
    pose = np.array([[0.0, -3.0, math.pi / 2]])
    est = cr.carried_estimates(
        np.zeros((1, 3)), np.array([[0.0, -1.0, 0.0]]), np.array([120.0]), pose, grid, 1.0 / 12.0
    )
    assert -3.0 < est[0, 1] < -2.9 and abs(est[0, 0]) < 1e-9
    # Facing -y instead, the same speaker-frame walk goes to world -x: no wall in 10 m.
    pose[0, 2] = -math.pi / 2
    est = cr.carried_estimates(
        np.zeros((1, 3)), np.array([[0.0, -1.0, 0.0]]), np.array([120.0]), pose, grid, 1.0 / 12.0
    )
    np.testing.assert_allclose(est[0], [0.0, -10.0, 0.0], atol=1e-9)


def test_groups_split_the_seen_instances_by_age():
    x_h = np.array([1, 1, 1, 1, 1, 1, 0, 0], np.float32)
    x_t = np.array([0, 1, 50, 51, 200, 201, 0, 300], np.float32)
    m = cr.group_masks(x_h, x_t)
    assert list(m) == list(cr.GROUPS)
    bins = [m[f"x_h = 1, {name}"] for name, _, _ in cr.AGE_BINS]
    assert (np.sum(bins, axis=0) == x_h).all()  # every seen instance in exactly one bin
    assert m["x_h = 1, x_t > 0"].sum() == 5 and m["x_h = 0"].sum() == 2 and m["all"].sum() == 8
    assert m["x_h = 1, x_t 51-200"].tolist() == [False, False, False, True, True, False, False, False]
    walled = np.array([0, 1, 0, 1, 0, 0, 1, 0], bool)
    w = cr.group_masks(x_h, x_t, walled)
    assert w["x_h = 1, x_t > 0, walk met a wall"].tolist() == [
        False,
        True,
        False,
        True,
        False,
        False,
        False,
        False,
    ]
    assert (w["x_h = 1, x_t > 0, walk met a wall"] ^ w["x_h = 1, x_t > 0, walk met no wall"]).sum() == 5


def test_episode_bootstrap_is_deterministic_and_wider_than_instances_when_episodes_differ():
    rng = np.random.default_rng(0)
    episodes = np.repeat(np.arange(30), 50)
    values = rng.normal(0, 1, 30)[episodes] + rng.normal(0, 0.1, len(episodes))  # mostly the episode's
    masks = {"all": np.ones(len(values), bool), "none": np.zeros(len(values), bool)}
    a = cr.cluster_bootstrap_ci(values, episodes, masks, reps=500)
    assert a == cr.cluster_bootstrap_ci(values, episodes, masks, reps=500)
    lo, hi = a["all"]
    assert lo < values.mean() < hi
    lo_i, hi_i = cr.cluster_bootstrap_ci(values, np.arange(len(values)), masks, reps=500)["all"]
    assert hi - lo > 3 * (hi_i - lo_i)  # 30 episodes, not 1,500 independent instances
    assert all(math.isnan(v) for v in a["none"])


@pytest.fixture(scope="module")
def data_and_scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("commref")
    data = write_synthetic_dataset(root / "data", n_train=1200, n_val=300, path_length=P, shard=500)
    scenes = root / "scenes"
    for house in ("train_000", "val_000"):
        (scenes / house).mkdir(parents=True)
        walled_grid().save(scenes / house)
    return data, scenes


def test_references_on_a_dataset(data_and_scenes):
    data, scenes = data_and_scenes
    ref = cr.load_reference_data(data, "val", scenes)
    f = ref.fields
    seen = f["x_h"] > 0.5
    assert len(ref) == 300 and ref.episodes == 300  # the synthetic set: one instance per episode
    np.testing.assert_array_equal(ref.references["last_seen"][seen], f["x_l"][seen].astype(np.float64))
    train = pc.CommDataset(data).load("train", fields=["x_h", "target"])
    unseen_mean = train["target"][train["x_h"] < 0.5].astype(np.float64).mean(axis=0)
    for key in cr.REFERENCES:
        np.testing.assert_allclose(
            ref.references[key][~seen], np.broadcast_to(unseen_mean, (int((~seen).sum()), 3))
        )
    # COMM = the last seen x_l: every paired difference to it is 0 with a CI of 0.
    sec = cr.compare_on(ref, ref.references["last_seen"], "x_l itself")
    row = {g["group"]: g for g in sec["groups"]}
    assert row["all"]["comm_minus"]["last_seen"] == {"mean": 0.0, "ci95": [0.0, 0.0]}
    assert cr.beats(sec, "all") is False
    assert sum(row[f"x_h = 1, {name}"]["n"] for name, _, _ in cr.AGE_BINS) == row["x_h = 1"]["n"]
    err = np.hypot(*(f["x_l"][seen, :2] - f["target"][seen, :2]).T)
    assert row["x_h = 1"]["mean_error_m"]["last_seen"] == pytest.approx(float(err.mean()))
    # Gated COMM takes x_l where the speaker sees the target: there its error is x_l's.
    now = row["x_h = 1, x_t = 0"]
    assert now["n"] > 0 and now["mean_error_m"][cr.GATED] == now["mean_error_m"]["last_seen"]
    walls = cr.walk_met_a_wall(ref)
    assert row["x_h = 1, x_t > 0, walk met a wall"]["n"] == int((walls & seen & (f["x_t"] > 0)).sum())
    # The truth itself beats x_l with the CI below 0.
    truth = cr.compare_on(ref, f["target"].astype(np.float64), "oracle")
    assert cr.beats(truth, "all") is True and cr.beats(truth, "x_h = 1, x_t > 0") is True


def test_report_section_json_markdown_and_cli(tmp_path, data_and_scenes):
    data, scenes = data_and_scenes
    run = tmp_path / "run"
    pc.pretrain_comm(pc.PretrainArgs(data=data, out=run, epochs=1, batch_size=256, progress=False, threads=1))
    md = build_comm_report([run], tmp_path / "rep", comm_data=[data], scenes_root=scenes)
    doc = json.loads((tmp_path / "rep" / REPORT_JSON).read_text())
    (sec,) = doc["references"]["sections"]
    assert sec["model"] == "COMM (st-mlp)" and sec["instances"] == 300
    assert [g["group"] for g in sec["groups"]] == list(cr.GROUPS)
    names = [t["target"] for t in doc["targets"]]
    assert "COMM (st-mlp) beats last seen x_l on data (synthetic), x_h = 1, x_t > 0" in names
    assert "last seen x_l (reference)" in [e["label"] for e in doc["entries"]]
    text = md.read_text()
    assert "## Against honest references" in text and "| x_h = 1, x_t 51-200 |" in text
    first = (tmp_path / "rep" / REPORT_JSON).read_bytes()
    build_comm_report([run], tmp_path / "rep", comm_data=[data], scenes_root=scenes)
    assert (tmp_path / "rep" / REPORT_JSON).read_bytes() == first  # same inputs, same report
    with pytest.raises(ValueError, match="no COMM runs given: .* or --comm-checkpoint"):
        build_comm_report([], tmp_path / "r2", comm_data=[data])
    with pytest.raises(ValueError, match="no 'val' instances|unknown split"):
        cr.load_reference_data(data, "test", scenes)

    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    cli = [sys.executable, "-m", "commnav_cli", "report", "--comm-checkpoint", str(run / "best.pt")]
    r = subprocess.run(
        [*cli, "--comm-data", str(data), "--scenes", str(scenes), "--out", str(tmp_path / "r3")],
        capture_output=True,
        text=True,
        env=env,
    )
    assert r.returncode == 0, r.stderr
    assert "### COMM (best.pt) on" in r.stdout and "COMM - x_l [95% CI]" in r.stdout


def test_residual_head_outputs_x_l_at_zero_and_trains(tmp_path, data_and_scenes):
    data, _ = data_and_scenes
    model = build_model(CommConfig(path_length=P, residual=True))
    with torch.no_grad():
        model.regressor[-1].weight.zero_()
        model.regressor[-1].bias.zero_()
    scalars = torch.tensor([[1.0, 7.0, 2.0, -1.0, 0.9, 0.0, 1.0, 0.0], [0.0, 9.0, 0.0, 0.0, 0.0, 0, 0, 0]])
    out = model.predict(scalars, torch.randn(2, P, 3))
    torch.testing.assert_close(out, torch.tensor([[2.0, -1.0, 0.9], [0.0, 0.0, 0.0]]))  # x_l; the speaker
    # While the speaker sees the target (x_h = 1, x_t = 0) it is at x_l: no offset, whatever the weights.
    torch.manual_seed(0)
    model = build_model(CommConfig(path_length=P, residual=True))
    now = torch.tensor([[1.0, 0.0, 2.0, -1.0, 0.9, 0.0, 1.0, 0.0], [1.0, 1.0, 2.0, -1.0, 0.9, 0.0, 1.0, 0.0]])
    out = model.predict(now, torch.randn(2, P, 3))
    assert torch.equal(out[0], now[0, 2:5]) and not torch.equal(out[1], now[1, 2:5])
    with pytest.raises(ValueError, match="residual COMM head needs structured S"):
        CommConfig(kind="language", residual=True)
    with pytest.raises(ValueError, match="--residual is for structured COMM"):
        pc.PretrainArgs(data=data, out=tmp_path / "x", residual=True, language="precise")

    s = pc.pretrain_comm(
        pc.PretrainArgs(
            data=data,
            out=tmp_path / "res",
            residual=True,
            epochs=2,
            batch_size=256,
            progress=False,
            threads=1,
        )
    )
    assert s["label"] == "COMM (st-mlp, residual)" and s["model"]["residual"] is True
    ckpt = load_checkpoint(tmp_path / "res" / "best.pt")
    assert ckpt["config"]["args"]["residual"] is True
    est = load_comm(tmp_path / "res" / "best.pt")
    assert est.config.residual
    z = np.load(tmp_path / "res" / pc.PREDICTIONS_FILE)
    err = np.hypot(*(z["pred"][:, :2] - z["target"][:, :2]).T).mean()
    assert err == pytest.approx(s["best_val_mean_error_m"], rel=1e-5)
    # A run without the option keeps its old resume identity (no residual key).
    assert "residual" not in pc.PretrainArgs(data=data, out=tmp_path / "y").identity()


def test_shipped_comm_is_the_old_formula_bit_for_bit():
    """The shipped COMM loads with residual off and predicts exactly denormalise(regressor(...)), the
    computation before the option existed."""
    comm = load_comm("policies/checkpoints/comm_st_mlp.pt")
    assert comm.config.residual is False
    rng = np.random.default_rng(3)
    n = 64
    scalars = torch.from_numpy(
        np.concatenate(
            [rng.integers(0, 2, (n, 1)), rng.integers(0, 300, (n, 1)), rng.normal(0, 3, (n, 6))], axis=1
        ).astype(np.float32)
    )
    x_p = torch.from_numpy(rng.normal(0, 2, (n, 100, 3)).astype(np.float32))
    with torch.no_grad():
        old = comm.model(scalars, x_p) * comm.model.target_std + comm.model.target_mean
        new = comm.model.predict(scalars, x_p)
    assert torch.equal(old, new)
