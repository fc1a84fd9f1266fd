"""`commnav pretrain-comm`: supervised pretraining of COMM (structured S) or COMM_L (utterances) to regress
the target's current position in the speaker's frame (docs/TASK.md §10; the paper's pretext task).

Read top to bottom: options (``PretrainArgs``) -> data (a `commnav collect` dataset; for COMM_L its
language JSONL, embedded once by the frozen text encoder and cached on disk) -> normalisation from the
train split -> AdamW + cosine schedule, epochs over shuffled minibatches -> after every epoch the mean
ground-plane error on the VALIDATION houses, ``last.pt`` (resumable) and ``best.pt`` (the model to use)
-> early stopping when the validation error has not improved for ``patience`` epochs.

Loss: Huber (delta 1 m) on the 3D position in metres by default, ``loss="l2"`` for the squared error.
Huber because the metric is the mean distance and x_h = 0 targets are far and spread out: the squared
error lets those few large residuals dominate the gradient (and pulls towards the conditional mean).

A non-finite loss, gradient, optimiser step, weight, optimiser moment or validation error stops training
with :class:`NonFiniteLossError` (policies/divergence.py) naming the epoch and step; ``best.pt``/``last.pt``
are left as they were (the last good epoch).

Writes into ``out``: ``best.pt``, ``last.pt``, ``comm_run.json`` (options, data sizes, history, wall time,
samples/s) and ``val_predictions.npz`` (for the report: per validation instance the prediction, target,
x_h, and for COMM the two non-learned references). The report (eval/comm_report.py) is drawn from
those by the CLI.
"""

from __future__ import annotations

import io
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from commnav.fileio import atomic_write_bytes, file_sha256
from commnav.policies.checkpoint import capture_rng, load_checkpoint, restore_rng, save_checkpoint
from commnav.policies.comm_net import (
    CHECKPOINT_KIND,
    DEFAULT_TEXT_ENCODER,
    TRAJ_ENCODERS,
    CommConfig,
    TextEncoder,
    build_model,
    geometric_estimates,
    residual_base,
    scalar_features,
)
from commnav.policies.divergence import (
    TrainingDiverged,
    nonfinite_grads,
    nonfinite_state,
    try_step,
)
from commnav.tasks.comm_data import CommDataset
from commnav.tasks.config import TaskConfig

__all__ = ["LOSSES", "RUN_FILE", "PREDICTIONS_FILE", "NonFiniteLossError", "PretrainArgs", "pretrain_comm"]

LOSSES = ("huber", "l2")
PRECISIONS = ("auto", "bf16", "fp32")
RUN_FILE = "comm_run.json"
RUN_FORMAT = "commnav-comm-run-v1"
PREDICTIONS_FILE = "val_predictions.npz"
BEST, LAST = "best.pt", "last.pt"
#: Huber's delta in metres: residuals beyond it are penalised linearly (like the distance metric).
HUBER_DELTA_M = 1.0
_STRUCT_FIELDS = ("x_h", "x_t", "x_l", "x_d", "x_p", "target")
_EVAL_BATCH = 8192


#: The divergence error of every training loop (policies/divergence.py), under the name this module had.
NonFiniteLossError = TrainingDiverged


@dataclass
class PretrainArgs:
    """Options of one pretraining run (``commnav pretrain-comm --help`` shows them)."""

    data: Path
    """the dataset folder written by `commnav collect` (data/comm/<name>)"""
    out: Path
    """run folder: checkpoints, comm_run.json, val_predictions.npz, the report"""
    traj_encoder: str = "st-mlp"
    """COMM's trajectory encoder: st-mlp | tcn | transformer"""
    residual: bool = False
    """COMM: predict the offset from the last-seen x_l (a zero output is x_l; CommConfig.residual)"""
    language: str | None = None
    """train COMM_L on <data>/language/<language>.jsonl (a verbaliser name) or on this JSONL path"""
    text_encoder: str | None = None
    """COMM_L's frozen text encoder: a local Hugging Face model folder (default: the shipped MiniLM)"""
    epochs: int | None = None
    """most epochs (default 5 for COMM, 300 for COMM_L)"""
    patience: int | None = None
    """stop after this many epochs without a better validation error (default 3 / 30)"""
    batch_size: int | None = None
    """minibatch size (default 1024 for COMM, 256 for COMM_L)"""
    lr: float = 2e-3
    """AdamW learning rate (cosine-decayed to 5% over the epochs)"""
    weight_decay: float = 1e-4
    loss: str = "huber"
    """huber (delta 1 m) | l2"""
    max_instances: int | None = None
    """use only N train instances (spread evenly over the split, so over every house)"""
    max_val: int | None = None
    """use only N validation instances (spread evenly over the split, so over every house)"""
    seed: int = 0
    precision: str = "auto"
    """training forward pass: bf16 (autocast; 1.7x the samples/s of fp32 with AMX/AVX512-BF16) | fp32 |
    auto (bf16 where the CPU has native bf16, else fp32); validation and the checkpoint stay fp32"""
    threads: int | None = None
    """torch threads (default: the cores left idle by the load average, 1 or 2; see default_threads)"""
    resume: bool = False
    """continue the run in `out` from its last.pt"""
    force: bool = False
    """start over in an `out` that holds another run"""
    label: str | None = None
    """name in the report (default COMM (<encoder>) / COMM_L (<verbaliser>))"""
    progress: bool = True

    def __post_init__(self) -> None:
        self.data, self.out = Path(self.data), Path(self.out)
        if self.traj_encoder not in TRAJ_ENCODERS:
            raise ValueError(
                f"unknown --traj-encoder {self.traj_encoder!r}: use one of {', '.join(TRAJ_ENCODERS)}"
            )
        if self.precision not in PRECISIONS:
            raise ValueError(f"unknown --precision {self.precision!r}: use one of {', '.join(PRECISIONS)}")
        if self.loss not in LOSSES:
            raise ValueError(f"unknown --loss {self.loss!r}: use one of {', '.join(LOSSES)}")
        if self.residual and self.language is not None:
            raise ValueError("--residual is for structured COMM (it adds x_l): drop it or --language")
        if self.text_encoder is not None and self.language is None:
            raise ValueError("--text-encoder is for COMM_L: add --language precise|colloquial|FILE.jsonl")
        for name in ("epochs", "patience", "batch_size", "max_instances", "max_val", "threads"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1 (got {v})")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"--lr must be a positive number (got {self.lr})")

    @property
    def kind(self) -> str:
        return "structured" if self.language is None else "language"

    def resolved(self) -> PretrainArgs:
        """Kind-dependent defaults filled in."""
        lang = self.kind == "language"
        return replace(
            self,
            epochs=self.epochs or (300 if lang else 5),
            patience=self.patience or (30 if lang else 3),
            batch_size=self.batch_size or (256 if lang else 1024),
            threads=self.threads or default_threads(),
            precision=resolve_precision(self.precision),
        )

    def identity(self) -> dict:
        """What must match for --resume to continue a run (not epochs/patience/progress/threads)."""
        d = {k: v for k, v in asdict(self).items() if k not in ("epochs", "patience", "resume", "force")}
        d.pop("progress"), d.pop("threads"), d.pop("label")
        if not d["residual"]:
            d.pop("residual")  # runs from before the option resume as they were
        return {k: str(v) if isinstance(v, Path) else v for k, v in d.items()}


def resolve_precision(precision: str) -> str:
    """'auto' -> bf16 where oneDNN has native bf16 kernels (emulated bf16 is slower than fp32), else fp32."""
    if precision != "auto":
        return precision
    try:
        native = bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        native = False
    return "bf16" if native else "fp32"


def default_threads() -> int:
    """2 on an idle 2-core machine, 1 when other work holds a core. torch's threads spin-wait for each
    other: with both cores busy elsewhere, 2 threads trained 5x SLOWER than 1 (400 vs 2,000 samples/s
    at load 11 on this machine), so only cores the load average leaves free are used."""
    cores = os.cpu_count() or 1
    free = cores - os.getloadavg()[0]
    return max(1, min(2, cores, int(free + 0.5)))


# --- data ---------------------------------------------------------------------------------------------
@dataclass
class Split:
    """One split as tensors: ``inputs`` (tuple for the model's forward), ``target`` (N,3) metres, ``x_h``
    (N,), ``index`` (rows in the dataset's split, for pairing runs in the report)."""

    inputs: tuple[torch.Tensor, ...]
    target: torch.Tensor
    x_h: np.ndarray
    index: np.ndarray
    fields: dict | None = None  # structured only: the raw S arrays (for the references)

    def __len__(self) -> int:
        return int(self.target.shape[0])


def _check_finite(arrays: dict, where: str, fix: str) -> None:
    for k, v in arrays.items():
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            bad = int((~np.isfinite(v)).reshape(len(v), -1).any(axis=1).argmax())
            raise ValueError(f"{where}: field {k} has a NaN/inf (first at row {bad}): {fix}")


def spread_rows(total: int, k: int | None) -> np.ndarray | None:
    """k rows spread evenly over 0..total-1 (None: all). A split's rows are in chunk order and a chunk
    is one house, so the first k rows would be the first houses only (20,000 validation instances were
    one of the four validation houses)."""
    if k is None or k >= total:
        return None
    return (np.arange(k, dtype=np.int64) * total) // k


def _load_rows(ds: CommDataset, split: str, rows: np.ndarray | None) -> dict[str, np.ndarray]:
    if rows is None:
        return ds.load(split, fields=list(_STRUCT_FIELDS))
    out = {k: [] for k in _STRUCT_FIELDS}
    start = 0
    for shard, arrays in ds.iter_shards(split, fields=list(_STRUCT_FIELDS)):
        lo, hi = np.searchsorted(rows, [start, start + shard["count"]])
        if hi > lo:
            local = rows[lo:hi] - start
            for k in _STRUCT_FIELDS:
                out[k].append(np.asarray(arrays[k][local]))  # a gather from the memory map
        start += shard["count"]
    return {k: np.concatenate(v) for k, v in out.items()}


def load_structured(ds: CommDataset, split: str, limit: int | None) -> Split:
    """The split's S fields and targets; with ``limit``, that many instances spread over the whole split
    (every house), not its first rows."""
    rows = spread_rows(ds.count(split), limit)
    arrays = _load_rows(ds, split, rows)
    _check_finite(
        arrays, f"{ds.root} {split} split", f"collect the dataset again (`commnav collect --out {ds.root}`)"
    )
    n = len(arrays["target"])
    scalars = scalar_features(arrays["x_h"], arrays["x_t"], arrays["x_l"], arrays["x_d"])
    x_p = torch.from_numpy(np.ascontiguousarray(arrays["x_p"], dtype=np.float32))
    return Split(
        inputs=(scalars, x_p),
        target=torch.from_numpy(np.ascontiguousarray(arrays["target"], dtype=np.float32)),
        x_h=np.asarray(arrays["x_h"], dtype=np.float32),
        index=np.arange(n, dtype=np.int64) if rows is None else rows,
        fields={k: arrays[k] for k in ("x_h", "x_t", "x_l", "x_d")},
    )


def language_files(data: Path, language: str) -> list[Path]:
    """The language subset's files: ``<name>.jsonl`` and, when there, ``<name>.val.jsonl`` beside it
    (`commnav collect --verbalise` writes the validation rows there); rows carry their split."""
    p = Path(language)
    path = p if p.suffix == ".jsonl" else data / "language" / f"{language}.jsonl"
    if not path.is_file():
        raise FileNotFoundError(
            f"no language file {path}: write it with `commnav collect --out {data} --verbalise "
            f"{p.stem} --instances 7000` (or pass --language FILE.jsonl)"
        )
    val = path.with_name(f"{path.stem}.val.jsonl")
    return [path, val] if val.is_file() else [path]


def read_language(path: Path) -> list[dict]:
    rows = []
    with open(path, encoding="utf-8") as f:
        for i, line in enumerate(f):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                _ = (row["split"], row["utterance"], row["x_h"], row["index"])
                if len(row["target"]) != 3:
                    raise ValueError("target is not 3 numbers")
            except (ValueError, KeyError, TypeError) as exc:
                raise ValueError(
                    f"{path} line {i + 1} is not a language row ({type(exc).__name__}: {exc}): "
                    "write the file again with `commnav collect --verbalise`"
                ) from None
            rows.append(row)
    return rows


def embed_cached(path: Path, texts: list[str], encoder: TextEncoder) -> np.ndarray:
    """The utterances' embeddings, computed once per (encoder, file content) and cached beside the file."""
    key = f"{path.stem}.{encoder.identity}.{file_sha256(path)[:16]}.npy"
    cache = path.parent / ".embeddings" / key
    if cache.is_file():
        try:
            emb = np.load(cache)
            if emb.shape == (len(texts), encoder.dim):
                return emb
        except (OSError, ValueError):
            pass  # a damaged cache is recomputed
    emb = encoder.encode(texts)
    cache.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.save(buf, emb)
    atomic_write_bytes(cache, buf.getvalue())
    return emb


def load_language(paths: list[Path], encoder: TextEncoder) -> tuple[Split, Split, str]:
    rows, embs = [], []
    for path in paths:
        file_rows = read_language(path)
        rows += file_rows
        embs.append(embed_cached(path, [r["utterance"] for r in file_rows], encoder))
    emb = np.concatenate(embs)
    path = paths[0]
    names = sorted({r.get("verbaliser", path.stem) for r in rows})
    splits = []
    for split in ("train", "val"):
        sel = [i for i, r in enumerate(rows) if r["split"] == split]
        if not sel:
            raise ValueError(
                f"{path} has no {split!r} rows: write the language subset over both splits "
                "(`commnav collect --verbalise ...`)"
            )
        target = np.array([rows[i]["target"] for i in sel], dtype=np.float32)
        _check_finite({"target": target}, f"{path} {split} rows", "write the language file again")
        splits.append(
            Split(
                inputs=(torch.from_numpy(emb[sel]),),
                target=torch.from_numpy(target),
                x_h=np.array([rows[i]["x_h"] for i in sel], dtype=np.float32),
                index=np.array([rows[i]["index"] for i in sel], dtype=np.int64),
            )
        )
    return splits[0], splits[1], "/".join(names)


def normalisation(train: Split, kind: str, residual: bool = False) -> dict:
    def ms(x: torch.Tensor, dims) -> tuple[np.ndarray, np.ndarray]:
        x64 = x.double()
        return x64.mean(dim=dims).numpy(), x64.std(dim=dims).numpy()

    # A residual head regresses the offset from x_l (CommConfig.residual): normalise that instead.
    target = train.target - residual_base(train.inputs[0]) if residual else train.target
    stats = {"target": ms(target, 0)}
    if kind == "structured":
        stats["scalars"] = ms(train.inputs[0], 0)
        # Per coordinate over all points: a path is a shape, one scale for all its points.
        stats["path"] = ms(train.inputs[1].reshape(-1, 3), 0)
    else:
        stats["text"] = ms(train.inputs[0], 0)
    return stats


def mean_target_by_xh(train: Split) -> dict[int, np.ndarray]:
    """The 'mean target position' reference: the train targets' mean, separately for x_h = 1 and 0."""
    t = train.target.double().numpy()
    out = {}
    for v in (0, 1):
        sel = (train.x_h > 0.5) == bool(v)
        out[v] = t[sel].mean(axis=0) if sel.any() else t.mean(axis=0)
    return out


# --- training --------------------------------------------------------------------------------------
def compute_loss(pred_m: torch.Tensor, target_m: torch.Tensor, loss: str) -> torch.Tensor:
    """Loss on positions in metres (mean over batch and coordinates)."""
    if loss == "huber":
        return F.huber_loss(pred_m, target_m, delta=HUBER_DELTA_M)
    return F.mse_loss(pred_m, target_m)


@torch.no_grad()
def predict(model, split: Split) -> np.ndarray:
    model.eval()
    out = []
    for i in range(0, len(split), _EVAL_BATCH):
        out.append(model.predict(*(x[i : i + _EVAL_BATCH] for x in split.inputs)))
    return torch.cat(out).numpy() if out else np.zeros((0, 3), np.float32)


def ground_error(pred: np.ndarray, target) -> np.ndarray:
    """Ground-plane (xy) distance per instance, metres (tasks.comm.comm_error's definition)."""
    t = np.asarray(target, dtype=np.float64)
    return np.hypot(pred[:, 0] - t[:, 0], pred[:, 1] - t[:, 1])


def _progress(enabled: bool):
    from commnav.progress import progress_bar

    return progress_bar(field="rate", disable=not enabled)


def _write_json(path: Path, obj: dict) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=1, sort_keys=True) + "\n").encode())


def _write_npz(path: Path, **arrays) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def _lr_factor(epoch: int, epochs: int) -> float:
    """Cosine from 1 to 0.05 over the epochs (epoch counted from 0)."""
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * epoch / max(1, epochs)))


def pretrain_comm(args: PretrainArgs) -> dict:
    """Train one COMM / COMM_L; returns the run summary (also written to ``out/comm_run.json``)."""
    args = args.resolved()
    out = args.out
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file: give a folder for the run")
    has_run = (out / LAST).exists() or (out / RUN_FILE).exists()
    if args.resume and not (out / LAST).exists():
        raise FileNotFoundError(f"--resume: no {LAST} in {out}: start the run without --resume")
    if has_run and not (args.resume or args.force):
        raise ValueError(f"{out} holds a COMM run: pass --resume to continue it or --force to start over")
    torch.set_num_threads(args.threads)

    # Data.
    ds = CommDataset(args.data)
    manifest_sha = file_sha256(ds.root / "manifest.json")
    task_cfg = TaskConfig.from_overrides(**ds.manifest["config"]["task"])
    path_length = int(task_cfg.path_length)
    t_load = time.perf_counter()
    data_info: dict = {"root": str(ds.root), "manifest_sha256": manifest_sha}
    if args.kind == "structured":
        train = load_structured(ds, "train", args.max_instances)
        val = load_structured(ds, "val", args.max_val)
        model_cfg = CommConfig(
            kind="structured", traj_encoder=args.traj_encoder, path_length=path_length, residual=args.residual
        )
        label = args.label or f"COMM ({args.traj_encoder}{', residual' if args.residual else ''})"
    else:
        lang_paths = language_files(ds.root, args.language)
        encoder = TextEncoder(args.text_encoder)
        train, val, verbaliser = load_language(lang_paths, encoder)
        if args.max_instances:
            train = _head(train, args.max_instances)
        if args.max_val:
            val = _head(val, args.max_val)
        data_info.update(
            language_files=[str(p) for p in lang_paths],
            language_sha256=[file_sha256(p) for p in lang_paths],
            verbaliser=verbaliser,
        )
        model_cfg = CommConfig(
            kind="language",
            path_length=path_length,
            text_dim=encoder.dim,
            text_encoder=encoder.spec
            if encoder.spec == DEFAULT_TEXT_ENCODER
            else str(encoder.path.resolve()),
            text_encoder_id=encoder.identity,
        )
        label = args.label or f"COMM_L ({verbaliser})"
    if len(train) == 0 or len(val) == 0:
        raise ValueError(
            f"{ds.root}: {len(train)} train and {len(val)} validation instances: collect both splits "
            "(validation houses are needed for early stopping)"
        )
    data_info.update(
        train_instances=len(train), val_instances=len(val), load_s=round(time.perf_counter() - t_load, 2)
    )

    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    model = build_model(model_cfg)
    stats = normalisation(train, args.kind, args.residual)
    model.set_normalisation(stats)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    state = {"epoch": 0, "best": math.inf, "best_epoch": -1, "bad_epochs": 0, "history": [], "train_s": 0.0}
    payload_common = {
        "kind": CHECKPOINT_KIND,
        "config": {"model": asdict(model_cfg), "args": args.identity(), "label": label},
        "data": data_info,
        "normalisation": model.normalisation(),
    }

    if args.resume:
        ckpt = load_checkpoint(out / LAST, kind=CHECKPOINT_KIND, fix=f"delete {out / LAST} and start over")
        if ckpt["config"]["args"] != args.identity() or ckpt["data"]["manifest_sha256"] != manifest_sha:
            raise ValueError(
                f"--resume: {out / LAST} was trained with other options or data: use the same options, "
                "or a new --out"
            )
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        restore_rng(ckpt["rng"])
        state = dict(ckpt["train"])
        state["history"] = list(state["history"])

    n = len(train)
    bs = args.batch_size
    bf16 = args.precision == "bf16"
    steps_per_epoch = math.ceil(n / bs)
    stop = "epochs"
    if state["bad_epochs"] >= args.patience:
        stop = "early"
    with _progress(args.progress) as bar:
        task = bar.add_task("", total=steps_per_epoch * args.epochs, rate="- samples/s")
        bar.update(task, completed=steps_per_epoch * state["epoch"])
        while state["epoch"] < args.epochs and stop != "early":
            epoch = state["epoch"]
            model.train()
            # The schedule is a function of (epoch, epochs), set here: a resumed run, even with more
            # --epochs, continues on the same curve as an uninterrupted one.
            for group in opt.param_groups:
                group["lr"] = args.lr * _lr_factor(epoch, args.epochs)
            perm = torch.randperm(n, generator=torch.Generator().manual_seed(args.seed * 100003 + epoch))
            t0, c0 = time.perf_counter(), time.process_time()
            loss_sum = 0.0
            for step in range(steps_per_epoch):
                idx = perm[step * bs : (step + 1) * bs]
                # bf16: the matrix products in bf16 (AMX), accumulation, loss and optimizer in fp32.
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    out_n = model(*(x[idx] for x in train.inputs))
                pred = model.to_metres(out_n.float(), train.inputs[0][idx])
                loss = compute_loss(pred, train.target[idx], args.loss)
                value = float(loss.item())
                if not math.isfinite(value):
                    raise NonFiniteLossError(_nonfinite_msg("training loss", value, epoch, step, out, state))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                bad = nonfinite_grads(model) or try_step(opt)
                if bad:
                    raise NonFiniteLossError(_nonfinite_msg(bad, None, epoch, step, out, state))
                loss_sum += value
                done = min((step + 1) * bs, n)
                bar.update(
                    task,
                    advance=1,
                    description=f"{label} epoch {epoch + 1}/{args.epochs}",
                    rate=f"{done / max(time.perf_counter() - t0, 1e-9):,.0f} samples/s",
                )
            train_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
            err = ground_error(predict(model, val), val.target.numpy())
            val_mean = float(err.mean())
            bad = nonfinite_state(model, (opt,))
            if bad or not math.isfinite(val_mean):
                raise NonFiniteLossError(
                    _nonfinite_msg(
                        bad or "validation error", None if bad else val_mean, epoch, None, out, state
                    )
                )
            state["train_s"] += train_s
            state["epoch"] = epoch + 1
            state["history"].append(
                {
                    "epoch": epoch + 1,
                    "train_loss": loss_sum / steps_per_epoch,
                    "val_mean_error_m": val_mean,
                    "train_s": round(train_s, 2),
                    "samples_per_s": round(n / train_s, 1),
                    # CPU time of all threads: on a shared machine this, not wall time, is the cost.
                    "samples_per_cpu_s": round(n / max(cpu_s, 1e-9), 1),
                }
            )
            improved = val_mean < state["best"]
            if improved:
                state.update(best=val_mean, best_epoch=epoch + 1, bad_epochs=0)
                save_checkpoint(
                    out / BEST,
                    {**payload_common, "model": model.state_dict(), "train_summary": _summary_of(state)},
                )
            else:
                state["bad_epochs"] += 1
            # last.pt after best.pt: a kill between the two resumes from the previous epoch and redoes it.
            save_checkpoint(
                out / LAST,
                {
                    **payload_common,
                    "model": model.state_dict(),
                    "optimizer": opt.state_dict(),
                    "rng": capture_rng(),
                    "train": state,
                },
            )
            bar.update(task, description=f"{label} epoch {epoch + 1}: val {val_mean:.3f} m")
            if not args.progress:  # a log line per epoch where there is no bar (a pipe, a batch job)
                h = state["history"][-1]
                print(
                    f"{label} epoch {epoch + 1}/{args.epochs}: val {val_mean:.3f} m, train loss "
                    f"{h['train_loss']:.4f}, {h['samples_per_s']:,.0f} samples/s",
                    file=sys.stderr,
                    flush=True,
                )
            if state["bad_epochs"] >= args.patience:
                stop = "early"

    # The best epoch's predictions on the validation houses (and the references) for the report.
    best = load_checkpoint(out / BEST, kind=CHECKPOINT_KIND)
    model.load_state_dict(best["model"])
    pred = predict(model, val)
    refs = {}
    mean_ref = mean_target_by_xh(train)
    vt = val.x_h > 0.5
    refs["ref_mean"] = np.where(vt[:, None], mean_ref[1], mean_ref[0]).astype(np.float32)
    if val.fields is not None:
        speed = task_cfg.walking_speed * task_cfg.control_timestep
        geo = geometric_estimates(val.fields, speed)
        # x_h = 0: nothing was seen, dead reckoning has no estimate; use the mean-target guess there.
        geo[~vt] = mean_ref[0]
        refs["ref_geometric"] = geo.astype(np.float32)
        # The last-seen position itself (eval/comm_report.py), with the same x_h = 0 fallback.
        seen_at = np.asarray(val.fields["x_l"], dtype=np.float64).copy()
        seen_at[~vt] = mean_ref[0]
        refs["ref_last_seen"] = seen_at.astype(np.float32)
    _write_npz(
        out / PREDICTIONS_FILE,
        pred=pred,
        target=val.target.numpy(),
        x_h=val.x_h,
        index=val.index,
        **refs,
    )
    hist = state["history"]
    summary = {
        "format": RUN_FORMAT,
        "label": label,
        "kind": args.kind,
        "model": asdict(model_cfg),
        "parameters": sum(p.numel() for p in model.parameters()),
        "args": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(args).items()},
        "loss": f"huber (delta {HUBER_DELTA_M} m)" if args.loss == "huber" else "l2 (mean squared error)",
        "data": data_info,
        "walking_speed_per_step": task_cfg.walking_speed * task_cfg.control_timestep,
        "history": hist,
        "epochs_run": state["epoch"],
        "best_epoch": state["best_epoch"],
        "best_val_mean_error_m": state["best"],
        "stopped": stop,
        "train_s": round(state["train_s"], 1),
        "samples_per_s": round(sum(h["samples_per_s"] for h in hist) / len(hist), 1) if hist else None,
        "samples_per_cpu_s": round(sum(h["samples_per_cpu_s"] for h in hist) / len(hist), 1)
        if hist
        else None,
        "threads": args.threads,
        "precision": args.precision,
        "load_average": list(os.getloadavg()),
        "checkpoint": str(out / BEST),
    }
    _write_json(out / RUN_FILE, summary)
    return summary


def _head(split: Split, k: int) -> Split:
    return Split(tuple(x[:k] for x in split.inputs), split.target[:k], split.x_h[:k], split.index[:k])


def _summary_of(state: dict) -> dict:
    return {
        "epoch": state["epoch"],
        "best_val_mean_error_m": state["best"],
        "best_epoch": state["best_epoch"],
    }


def _nonfinite_msg(
    what: str, value: float | None, epoch: int, step: int | None, out: Path, state: dict
) -> str:
    """``what`` became ``value`` (or, with value None, ``what`` says it all: "gradient of x is ...")."""
    where = f"epoch {epoch + 1}" + (f" step {step + 1}" if step is not None else "")
    kept = (
        f"kept the last good checkpoint {out / LAST} (epoch {state['epoch']}, best {out / BEST})"
        if state["epoch"] > 0
        else "no epoch had finished, so no checkpoint was written"
    )
    became = what if value is None else f"{what} became {value}"
    return f"{became} at {where}: stopped; {kept}. Lower --lr (or use --loss huber) and start again (--force)"
