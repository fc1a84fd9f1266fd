"""The `commnav` command line: thin Typer wrappers, each parsing options and calling one library
function. Errors a user can fix are printed as one line (`error: ...`) with exit code 2."""

from __future__ import annotations

import functools
import importlib
import inspect
import json
import sys
import warnings
from pathlib import Path

import typer

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_show_locals=False,  # a bug's traceback, not pages of local variables
    help="CommNav: communication-enabled social navigation on MuJoCo.",
)
scenes_app = typer.Typer(no_args_is_help=True, help="Build and inspect houses.")
episodes_app = typer.Typer(no_args_is_help=True, help="Fixed, versioned evaluation episode sets.")
view_app = typer.Typer(no_args_is_help=True, help="Rerun recordings of episodes.")
bench_app = typer.Typer(no_args_is_help=True, help="Speed benchmarks (print ratios and steps/s).")
app.add_typer(scenes_app, name="scenes")
app.add_typer(episodes_app, name="episodes")
app.add_typer(view_app, name="view")
app.add_typer(bench_app, name="bench")

#: Bad input, as CommNav raises it (SceneError, EpisodeSetError, EvalConfigError, OverrideError are
#: ValueErrors): one line when CommNav's own code raised it (a library's ValueError is a bug: traceback).
USER_VALUE_ERRORS = (ValueError,)
#: A path the user gave that is missing or unusable: one line wherever it was raised (the message names
#: the path, and numpy/trimesh raise these for a bad --scene or mesh path as well as CommNav does).
USER_PATH_ERRORS = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)
#: CommNav's own packages: their folders (in the repository scenes/ tasks/ policies/ eval/ commnav/ beside
#: commnav_cli/; in a wheel site-packages/commnav/...), never a common parent that holds other code too.
_PACKAGES = ("commnav", "commnav.scenes", "commnav.tasks", "commnav.policies", "commnav.eval", "commnav_cli")


@functools.cache
def _package_folders() -> tuple[Path, ...]:
    return tuple(Path(importlib.import_module(name).__file__).resolve().parent for name in _PACKAGES)


def raised_by_commnav(exc: BaseException) -> bool:
    """True when the innermost Python frame of `exc` is CommNav's own code (a check it made), false when
    a library raised it (numpy, json, torch...)."""
    tb = exc.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    where = Path(tb.tb_frame.f_code.co_filename).resolve()
    return any(where.is_relative_to(p) for p in _package_folders())


def is_user_error(exc: BaseException) -> bool:
    if isinstance(exc, USER_PATH_ERRORS):
        return True
    return isinstance(exc, USER_VALUE_ERRORS) and raised_by_commnav(exc)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """CommNav's own warnings (about the user's input: a house's disconnected regions, an opening left
    outdoors, a checkpoint without a digest) as one line, `warning: ...`; Python's format named a CLI
    source line and printed its code. Told apart by their category's module (no import: a SceneWarning
    must not load torch to check for a CheckpointWarning)."""
    if category.__module__.startswith("commnav."):
        typer.echo(f"warning: {message}", err=True)
    else:
        _PYTHON_SHOWWARNING(message, category, filename, lineno, file, line)


_PYTHON_SHOWWARNING = warnings.showwarning


#: Exit code of a command stopped by Ctrl-C (128 + SIGINT, as shells report it).
INTERRUPTED_EXIT = 130
INTERRUPTED_RESUME = "interrupted: rerun with --resume"
INTERRUPTED_RERUN = "interrupted: rerun the same command to resume (finished work is kept)"
INTERRUPTED = "interrupted"


def resumes_on_rerun(fn):
    """Marks a command that picks up where it stopped when rerun as it was (eval: its episode log;
    scenes build: the houses already built), for the Ctrl-C line of `user_errors`."""
    fn.interrupted_message = INTERRUPTED_RERUN
    return fn


def _interrupted_message(fn) -> str:
    if "resume" in inspect.signature(fn).parameters:
        return INTERRUPTED_RESUME
    return getattr(fn, "interrupted_message", INTERRUPTED)


def user_errors(fn):
    """Bad input becomes one clear line and exit code 2; everything else (RuntimeErrors from torch or
    NCCL, a failed episode, a library's own ValueError) propagates with its traceback (exit code 1).
    Ctrl-C prints one line saying how to continue (`_interrupted_message`) and exits 130."""
    interrupted = _interrupted_message(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            with warnings.catch_warnings():
                warnings.showwarning = _show_warning
                return fn(*args, **kwargs)
        except KeyboardInterrupt:
            typer.echo(interrupted, err=True)
            raise typer.Exit(INTERRUPTED_EXIT) from None
        except (*USER_VALUE_ERRORS, *USER_PATH_ERRORS) as e:
            if not is_user_error(e):
                raise
            typer.echo(f"error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", err=True)
            raise typer.Exit(2) from None

    return wrapper


SCENES_OPT = typer.Option(
    None, "--scenes", help="scene folder (default $COMMNAV_SCENES, else ~/.local/share/commnav/scenes)"
)
EPISODE_SET_OPT = typer.Option(
    None,
    "--episode-set",
    help="episode set file (default: the shipped benchmark set on the default houses, else the set "
    "in <scenes>/episodes/, built when missing)",
)
HOUSE_OPT = typer.Option(None, "--house", help="only this house (repeatable)")
VERBALISER_OPT = typer.Option(
    None, "--verbaliser", help="language mode's voice: template (default) | precise | colloquial"
)
SPLIT_OPT = typer.Option(
    None, help="train | val | test | import (default: test, or import without test houses)"
)
SET_OPT = typer.Option(None, "--set", help="a task constant, key=value (repeatable), e.g. sight_range=4.0")
CONFIG_OPT = typer.Option(None, "--config", help="task constants from a JSON or TOML file")
#: What --workers means, in every command (commnav/cores.py).
WORKERS_HELP = "worker processes; 0 = one per CPU core (the same in every command)"


# --- scenes ------------------------------------------------------------------------------------------
@scenes_app.command("build")
@user_errors
@resumes_on_rerun
def scenes_build(
    meshes: list[Path] = typer.Argument(
        None, help="floorplan meshes to import (same as --from-mesh; several may follow one flag)"
    ),
    out: Path = typer.Option(
        None,
        "--out",
        help="scene folder to write (default $COMMNAV_SCENES, else ~/.local/share/commnav/scenes)",
    ),
    split: str = typer.Option("all", help="train | val | test | all (train + test)"),
    count: int = typer.Option(None, help="houses per split (default: 32 train, 12 test, 4 val)"),
    seed: int = typer.Option(0, help="base seed (splits use disjoint seed ranges)"),
    from_mesh: list[Path] = typer.Option(
        None, "--from-mesh", help="import a floorplan mesh instead of generating (repeatable)"
    ),
    scale: float = typer.Option(1.0, help="scale imported meshes to metres"),
    up_axis: str = typer.Option(
        "auto", "--up-axis", help="up axis of imported meshes: auto | y | z (auto: Y for GLB/glTF)"
    ),
    force: bool = typer.Option(False, help="rebuild houses that already exist"),
    workers: int = typer.Option(0, help=WORKERS_HELP),
    strict: bool = typer.Option(
        False, help="fail (instead of warn) on disconnected free space or floor left outdoors (imports)"
    ),
    max_door_width: float = typer.Option(
        None,
        "--max-door-width",
        help="imports: widest opening in the outer walls (m) closed as a door (default 3.2); wider "
        "ones leave the space behind them outdoors (docs/OWN_HOUSES.md)",
    ),
):
    """Build procedural houses (or import floorplan meshes: `--from-mesh A.obj B.glb` or just
    `A.obj B.glb`) into MJCF scene folders."""
    from commnav.scenes.catalog import build_scenes

    # Typer options take one value each: meshes after the flag arrive as positional arguments.
    build_scenes(
        out=out,
        split=split,
        count=count,
        seed=seed,
        from_mesh=[*(from_mesh or []), *(meshes or [])] or None,
        scale=scale,
        up_axis=up_axis,
        force=force,
        workers=workers,
        strict=strict,
        progress=True,
        max_door_width=max_door_width,
    )


@scenes_app.command("show")
@user_errors
def scenes_show(
    name: str,
    scenes: Path = SCENES_OPT,
    root: Path = typer.Option(None, "--root", hidden=True, help="old name of --scenes"),
    out: Path = typer.Option(None, "--out", help="preview PNG to write (default runs/scenes/<house>.png)"),
):
    """Print a house's metadata and write its top-down preview PNG, with a colour legend."""
    from commnav.scenes.catalog import show_scene

    meta, png = show_scene(name, scenes or root, out or Path("runs/scenes") / f"{Path(name).name}.png")
    typer.echo(json.dumps({k: v for k, v in meta.items() if k != "boxes"}, indent=2))
    typer.echo(f"preview: {png}")


# --- episodes ----------------------------------------------------------------------------------------
@episodes_app.command("build")
@user_errors
def episodes_build(
    split: str = SPLIT_OPT,
    count: int = typer.Option(400),
    num_humans: int = typer.Option(2),
    seed: int = typer.Option(0),
    scenes: Path = SCENES_OPT,
    house: list[str] = HOUSE_OPT,
    out: Path = typer.Option(
        None, help="file to write (default: <scenes>/episodes/episodes_<split>_...json)"
    ),
    set_: list[str] = typer.Option(
        None, "--set", help="sampling constant, key=value (repeatable), e.g. ignore_robot_prob=0.5"
    ),
    config: Path = CONFIG_OPT,
    strict: bool = typer.Option(
        False, help="fail (instead of warn) when a house cannot host an episode (it is left out otherwise)"
    ),
):
    """Sample a fixed episode set over the houses of a split (or the named --house ones)."""
    from commnav.eval.overrides import sampling_config
    from commnav.tasks.episodes import build_episode_set_file

    path = build_episode_set_file(
        split=split,
        count=count,
        num_humans=num_humans,
        seed=seed,
        scenes_root=scenes,
        out=out,
        houses=house or None,
        cfg=sampling_config(num_humans, config, set_ or ()),
        strict=strict,
    )
    typer.echo(f"wrote {path}")


# --- view ----------------------------------------------------------------------------------------------
@view_app.command("episode")
@user_errors
def view_episode(
    policy: str = typer.Option("oracle"),
    index: int = typer.Option(0, help="episode index in the set"),
    split: str = SPLIT_OPT,
    num_humans: int = typer.Option(2),
    scenes: Path = SCENES_OPT,
    episode_set: Path = EPISODE_SET_OPT,
    house: list[str] = HOUSE_OPT,
    comm_mode: str = typer.Option(None, help="none | structured | language (default: the policy's)"),
    verbaliser: str = VERBALISER_OPT,
    out: Path = typer.Option(Path("runs/episode.rrd"), help=".rrd file to write"),
):
    """Run one episode of the fixed set and write a rerun recording (open with `rerun FILE`)."""
    from commnav.eval.recordings import record_set_episode

    metrics = record_set_episode(
        policy=policy,
        index=index,
        split=split,
        num_humans=num_humans,
        scenes_root=scenes,
        comm_mode=comm_mode,
        verbaliser=verbaliser,
        out=out,
        episode_set=episode_set,
        houses=house or None,
    )
    typer.echo(json.dumps(metrics, indent=1))
    typer.echo(f"wrote {out}")


# --- evaluation ------------------------------------------------------------------------------------------
@app.command("eval")
@user_errors
@resumes_on_rerun
def eval_cmd(
    policy: str = typer.Option(
        ...,
        help="a scripted policy (oracle | explorer | explorer-comm | asker | asker-masked | random | still), "
        "a learned policy name with --checkpoint, or a checkpoint PATH.pt",
    ),
    checkpoint: Path = typer.Option(None, help="the learned policy's checkpoint (.pt)"),
    episodes: int = typer.Option(
        400, help="the set's first N episodes; a larger N into the same --out extends that run (reused)"
    ),
    split: str = SPLIT_OPT,
    seeds: int = typer.Option(1),
    num_humans: int = typer.Option(None, "--num-humans", help="humans per episode (default 2)"),
    human_speed: float = typer.Option(None, "--human-speed", help="walking speed multiplier (default 1)"),
    comm_mode: str = typer.Option(
        None, "--comm-mode", help="structured | language | none (default: the policy's)"
    ),
    mask: str = typer.Option(
        None,
        help="message components to ablate: x_h,x_t,x_l,x_d,x_p,x_p20,x_p50 (default: the mask a learned "
        "policy was trained with, e.g. a masked-message twin's; --mask '' for none)",
    ),
    verbaliser: str = VERBALISER_OPT,
    workers: int = typer.Option(2, help=f"{WORKERS_HELP}; 1 runs in this process"),
    record: int = typer.Option(0, help="write rerun recordings of K episodes"),
    out: Path = typer.Option(None, help="result folder (default runs/eval/<policy>)"),
    scenes: Path = SCENES_OPT,
    episode_set: Path = EPISODE_SET_OPT,
    house: list[str] = HOUSE_OPT,
    set_: list[str] = SET_OPT,
    config: Path = CONFIG_OPT,
    force: bool = typer.Option(False, help="overwrite a result folder holding a different run"),
    strict: bool = typer.Option(
        False, help="fail (instead of warn and skip) on a house that cannot host an episode"
    ),
):
    """Evaluate a policy on a fixed episode set; writes results.json, episodes.csv, summary.md."""
    from commnav.eval.api import evaluate

    out = out or Path("runs/eval") / (Path(policy).stem if policy.endswith(".pt") else policy)
    evaluate(
        policy=policy,
        checkpoint=checkpoint,
        out=out,
        episodes=episodes,
        split=split,
        seeds=seeds,
        num_humans=num_humans,
        human_speed=human_speed,
        comm_mode=comm_mode,
        mask=mask,
        verbaliser=verbaliser,
        workers=workers,
        record=record,
        scenes_root=scenes,
        episode_set=episode_set,
        houses=house or None,
        config_file=config,
        set_items=set_ or (),
        force=force,
        strict=strict,
    )
    typer.echo((out / "summary.md").read_text())


# --- communication data ----------------------------------------------------------------------------------
@app.command("collect")
@user_errors
def collect_cmd(
    out: Path = typer.Option(..., help="dataset folder, e.g. data/comm/<name>"),
    mode: str = typer.Option(
        "sampled", help="sampled (crowd-only, fast) | encounters (a policy drives the robot)"
    ),
    instances: int = typer.Option(100_000, help="instances in all (train + validation)"),
    every: int = typer.Option(None, help="sampled mode: sample every k steps (default 5)"),
    policy: str = typer.Option("explorer", help="encounters mode: explorer | random"),
    split: str = typer.Option("train", help="scene split to draw houses from: train | val (test: never)"),
    val_houses: float = typer.Option(
        None,
        "--val-houses",
        help="houses held out for validation: a count K or a fraction < 1 (default 0.125)",
    ),
    workers: int = typer.Option(1, help=f"{WORKERS_HELP}; 1 runs in this process; one shard per chunk"),
    chunk_size: int = typer.Option(
        None,
        "--chunk-size",
        help="instances per chunk/shard (default 20000, less when a split has fewer than 20000 per house)",
    ),
    seed: int = typer.Option(0),
    resume: bool = typer.Option(False, help="continue an interrupted collection (same options)"),
    verbalise: str = typer.Option(
        None, help="also write the language subset language/<name>.jsonl: precise | colloquial | llm"
    ),
    verbalise_instances: int = typer.Option(
        None,
        "--verbalise-instances",
        help="--verbalise: training instances to phrase (default 7000, the paper's language subset; "
        "never every instance unless the dataset is that small)",
    ),
    verbalise_val: int = typer.Option(
        None,
        "--verbalise-val",
        help="--verbalise: validation instances to phrase (default: in proportion to the validation houses)",
    ),
    xh0_share: float = typer.Option(
        None,
        "--xh0-share",
        help="sampled mode: share of x_h = 0 instances (target never seen) in every chunk, e.g. 0.25 "
        "(default: as they come, ~3-6%)",
    ),
    llm_url: str = typer.Option(None, "--llm-url", help="--verbalise llm: the chat-completions endpoint"),
    llm_model: str = typer.Option(None, "--llm-model", help="--verbalise llm: the model name"),
    llm_timeout: float = typer.Option(None, "--llm-timeout", help="--verbalise llm: seconds per request"),
    scenes: Path = SCENES_OPT,
    set_: list[str] = SET_OPT,
    config: Path = CONFIG_OPT,
    progress: bool = typer.Option(True, help="show the progress bar"),
):
    """Collect the communication dataset (S + the target's true position) into memory-mappable shards."""
    from commnav.eval.collect import (
        DEFAULT_EVERY,
        DEFAULT_LANGUAGE_INSTANCES,
        DEFAULT_VAL_HOUSES,
        CollectOptions,
        collect,
        write_language,
    )
    from commnav.eval.overrides import task_overrides

    if verbalise is not None and verbalise not in ("precise", "colloquial", "llm"):
        raise ValueError(f"unknown --verbalise {verbalise!r}: use precise, colloquial or llm")
    res = collect(
        CollectOptions(
            out=out,
            mode=mode,
            instances=instances,
            every=DEFAULT_EVERY if every is None else every,
            split=split,
            val_houses=DEFAULT_VAL_HOUSES if val_houses is None else val_houses,
            policy=policy,
            seed=seed,
            workers=workers,
            chunk_size=chunk_size,
            scenes_root=scenes,
            task=task_overrides(config, set_ or ()),
            resume=resume,
            progress=progress,
            xh0_share=xh0_share,
        )
    )
    xh0 = res.get("xh0")
    unseen = f"; x_h = 0: {xh0['train']} train, {xh0['val']} val" if xh0 else ""
    typer.echo(
        f"{res['splits']['train']} train + {res['splits']['val']} val instances in {out} "
        f"({res['made']} new, {res['wall_s']:.1f} s, {res['rate']:,.0f} instances/s; "
        f"{res['cpu_rate']:,.0f} per CPU-second{unseen})"
    )
    if verbalise is not None:
        kw = {"url": llm_url, "model": llm_model, "timeout": llm_timeout} if verbalise == "llm" else {}
        n = DEFAULT_LANGUAGE_INSTANCES if verbalise_instances is None else verbalise_instances
        if verbalise_val is None:  # the structured data's own train : val proportion (houses)
            s = res["splits"]
            verbalise_val = round(n * s["val"] / s["train"]) if s["train"] else n
        for path in write_language(
            out,
            verbalise,
            seed=seed,
            n=n,
            n_val=verbalise_val,
            verbaliser_kwargs={k: v for k, v in kw.items() if v},
        ):
            typer.echo(f"wrote {path}")


@app.command("compare")
@user_errors
def compare_cmd(
    runs: list[Path] = typer.Argument(
        ..., help="A B (two evaluation output folders), or with --vs: A's runs, one per training seed"
    ),
    vs: list[Path] = typer.Option(None, "--vs", help="B's runs, one per training seed (repeat the option)"),
    out: Path = typer.Option(None, help="also write compare.json and compare.md here"),
):
    """Paired difference A - B of two evaluation runs over their shared episodes, with 95% CIs (much
    tighter than comparing the runs' own CIs: the episode is the unit). Several training seeds per side:
    `compare A1 A2 A3 --vs B1 --vs B2 --vs B3` (each episode averaged over a side's runs; each run's
    own mean and the spread over runs are shown too)."""
    from commnav.eval.compare import compare_runs, compare_sides

    run_a, run_b = compare_sides(runs, vs)
    _, md = compare_runs(run_a, run_b, out)
    typer.echo(md)


@app.command("results")
@user_errors
def results_cmd(
    manifest: Path = typer.Option(
        None, help="the tables (docs/RESULTS_TOOL.md; default docs/results/results.toml)"
    ),
    out: Path = typer.Option(
        None, help="the markdown file to fill, its .json beside (default docs/results/RESULTS.md)"
    ),
    check: bool = typer.Option(False, "--check", help="write nothing; exit 1 when the files are stale"),
    print_commands: bool = typer.Option(
        False, "--print-commands", help="print the commands that produce every run, in order (pipe to bash)"
    ),
):
    """The paper-style tables regenerated from committed per-episode files, by a manifest: fills each
    table's marked block of the markdown file, leaving the prose as it is, and writes every number to the
    .json beside it (docs/RESULTS_TOOL.md)."""
    from commnav.eval import results

    manifest = manifest or results.DEFAULT_MANIFEST
    out = out or results.DEFAULT_OUT
    if print_commands:
        typer.echo("\n".join(results.commands(manifest)))
    elif check:
        stale = results.check_results(manifest, out)
        if stale:
            typer.echo(f"stale: {stale}", err=True)
            raise typer.Exit(1)
        typer.echo(f"{out} and {results.json_path(out)} are up to date")
    else:
        done = results.build_results(manifest, out)
        verb = "created" if done["created"] else "filled"
        typer.echo(f"{verb} {done['tables']} table(s) in {done['markdown']}; every number in {done['json']}")


@app.command("report")
@user_errors
def report_cmd(
    result_dirs: list[Path] = typer.Argument(None),
    out: Path = typer.Option(Path("runs/report")),
    comm_data: list[Path] = typer.Option(
        None,
        "--comm-data",
        help="COMM report: also compare each COMM with the honest references on this `commnav collect` "
        "dataset's validation split (repeatable: sampled and encounters sets)",
    ),
    comm_checkpoint: list[Path] = typer.Option(
        None, "--comm-checkpoint", help="COMM report: a COMM checkpoint to compare too (e.g. a shipped one)"
    ),
    scenes: Path = SCENES_OPT,
):
    """Combine result folders into the paper's tables (markdown) and bar charts. `commnav pretrain-comm`
    run folders (holding comm_run.json) go into the COMM error report (comm_report.md) instead."""
    from commnav.eval.comm_report import build_comm_report, is_comm_run

    result_dirs = result_dirs or []
    comm_runs = [d for d in result_dirs if is_comm_run(d)]
    eval_runs = [d for d in result_dirs if not is_comm_run(d)]
    if comm_runs or comm_checkpoint or comm_data:
        md = build_comm_report(comm_runs, out, comm_data or (), comm_checkpoint or (), scenes)
        typer.echo(Path(md).read_text())
    if eval_runs or not (comm_runs or comm_checkpoint or comm_data):
        from commnav.eval.report import build_report

        path = build_report(eval_runs, out)
        typer.echo(Path(path).read_text())


@app.command("plot-training")
@user_errors
def plot_training_cmd(
    runs: list[Path] = typer.Argument(..., help="training run folders (holding train_log.jsonl)"),
    out: Path = typer.Option(
        None, "--out", help="a .png path, or a folder to write learning_curves.png into (default RUN/)"
    ),
):
    """Learning curves (S, ES, SPS, losses, steps/s against env steps) of one or more training runs."""
    from commnav.eval.training_plot import plot_training

    typer.echo(f"wrote {plot_training(runs, out)}")


# --- COMM pretraining -------------------------------------------------------------------------------------
@app.command("pretrain-comm")
@user_errors
def pretrain_comm_cmd(
    data: Path = typer.Option(
        ..., "--data", help="dataset folder written by `commnav collect` (data/comm/NAME)"
    ),
    out: Path = typer.Option(None, "--out", help="run folder (default runs/comm/<encoder or language>)"),
    traj_encoder: str = typer.Option("st-mlp", "--traj-encoder", help="COMM: st-mlp | tcn | transformer"),
    residual: bool = typer.Option(
        False, "--residual", help="COMM: predict the offset from the last-seen x_l (a zero output is x_l)"
    ),
    language: str = typer.Option(
        None,
        "--language",
        help="train COMM_L on <data>/language/NAME.jsonl (precise | colloquial | FILE.jsonl)",
    ),
    text_encoder: str = typer.Option(
        None, "--text-encoder", help="COMM_L: local Hugging Face model folder (default: the shipped MiniLM)"
    ),
    epochs: int = typer.Option(None, help="most epochs (default 5 for COMM, 300 for COMM_L)"),
    patience: int = typer.Option(None, help="early stopping: epochs without a better val error (3 / 30)"),
    batch_size: int = typer.Option(None, "--batch-size", help="minibatch (default 1024 / 256)"),
    lr: float = typer.Option(2e-3, help="AdamW learning rate (cosine decay)"),
    loss: str = typer.Option("huber", help="huber (delta 1 m) | l2"),
    max_instances: int = typer.Option(
        None, "--max-instances", help="use only N train instances (spread over the split: every house)"
    ),
    max_val: int = typer.Option(
        None, "--max-val", help="use only N validation instances (spread over the split: every house)"
    ),
    seed: int = typer.Option(0),
    threads: int = typer.Option(None, help="torch threads (default: idle cores by the load average, 1-2)"),
    precision: str = typer.Option(
        "auto", help="training forward pass: auto (bf16 on CPUs with native bf16) | bf16 | fp32"
    ),
    resume: bool = typer.Option(False, help="continue the run in --out from its last.pt"),
    force: bool = typer.Option(False, help="start over in an --out holding another run"),
    label: str = typer.Option(None, help="name in the report"),
):
    """Pretrain COMM (structured S) or COMM_L (--language) to regress the target's position; writes
    best.pt / last.pt, comm_run.json and the error report (comm_report.md, .json, comm_errors.png)."""
    from commnav.eval.comm_report import build_comm_report
    from commnav.policies.pretrain_comm import NonFiniteLossError, PretrainArgs, pretrain_comm

    name = traj_encoder if language is None else f"comm_l_{Path(language).stem}"
    args = PretrainArgs(
        data=data,
        out=out or Path("runs/comm") / name,
        traj_encoder=traj_encoder,
        residual=residual,
        language=language,
        text_encoder=text_encoder,
        epochs=epochs,
        patience=patience,
        batch_size=batch_size,
        lr=lr,
        loss=loss,
        max_instances=max_instances,
        max_val=max_val,
        seed=seed,
        threads=threads,
        precision=precision,
        resume=resume,
        force=force,
        label=label,
        progress=sys.stderr.isatty(),
    )
    try:
        summary = pretrain_comm(args)
    except NonFiniteLossError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None
    typer.echo(
        f"{summary['label']}: best val error {summary['best_val_mean_error_m']:.3f} m at epoch "
        f"{summary['best_epoch']} ({summary['stopped']}); {summary['samples_per_s']:,.0f} samples/s; "
        f"{summary['checkpoint']}"
    )
    typer.echo(Path(build_comm_report([args.out], args.out)).read_text())


# --- training ------------------------------------------------------------------------------------------
#: The options `train` and `finetune` share: name -> (type, typer option, the setting it gives). A flag
#: left out is "not given" (None), so an experiment file's value stands and a conflict can be seen.
_TRAIN_OPTIONS = {
    "bc_steps": (
        int,
        typer.Option(None, "--bc-steps", help="DAgger warm-start steps (default 1,000,000; 0: pure PPO)"),
        "bc_steps",
    ),
    "ppo_steps": (
        int,
        typer.Option(None, "--ppo-steps", help="PPO steps after the warm start (default 0)"),
        "ppo_steps",
    ),
    "num_envs": (int, typer.Option(None, "--num-envs", help="envs per rank (default 4)"), "num_envs"),
    "workers": (
        int,
        typer.Option(None, "--workers", help=f"env {WORKERS_HELP} per rank (default 2)"),
        "workers",
    ),
    "num_humans": (
        int,
        typer.Option(None, "--num-humans", help="people per episode (default 2)"),
        "num_humans",
    ),
    "seed": (int, typer.Option(None, "--seed", help="the run's one seed (default 0)"), "seed"),
    "teacher": (
        str,
        typer.Option(
            None,
            "--teacher",
            help="DAgger's scripted teacher: oracle | explorer | explorer-comm | asker | asker-masked "
            "(default: the policy's own, explorer or explorer-comm)",
        ),
        "teacher",
    ),
    "message_mask": (
        str,
        typer.Option(
            None,
            "--message-mask",
            help="message components zeroed in training (x_h,x_t,x_l,x_d,x_p: a masked-message twin)",
        ),
        "message_mask",
    ),
    "bc_lr": (float, typer.Option(None, "--bc-lr", help="DAgger learning rate (default 5e-4)"), "dagger.lr"),
    "bc_rollout": (
        int,
        typer.Option(
            None, "--bc-rollout", help="steps per env per DAgger iteration (BPTT length) (default 128)"
        ),
        "dagger.rollout",
    ),
    "bc_replay": (
        int,
        typer.Option(None, "--bc-replay", help="the last K rollouts are replayed (default 8)"),
        "dagger.replay",
    ),
    "bc_epochs": (
        int,
        typer.Option(None, "--bc-epochs", help="passes over the replay per iteration (default 2)"),
        "dagger.epochs",
    ),
    "bc_beta_fraction": (
        float,
        typer.Option(
            None,
            "--bc-beta-fraction",
            help="the teacher drives with probability 1 -> 0 over this fraction (default 0.3)",
        ),
        "dagger.beta_fraction",
    ),
    "bc_loss": (str, typer.Option(None, "--bc-loss", help="mse | nll (default mse)"), "dagger.loss"),
    "save_every": (
        int,
        typer.Option(None, "--save-every", help="DAgger iterations between checkpoints (default 100)"),
        "dagger.save_every",
    ),
    "keep_snapshots": (
        bool,
        typer.Option(
            None,
            "--keep-snapshots/--no-keep-snapshots",
            help="keep every DAgger checkpoint's weights as dagger/snapshots/it<N>.pt (default no)",
        ),
        "dagger.keep_snapshots",
    ),
    "device": (str, typer.Option(None, "--device", help="cpu | cuda (default cpu)"), "device"),
    "scenes": (Path, SCENES_OPT, "scenes"),
    "dagger": (
        list[str],
        typer.Option(
            None, "--dagger", help="a DAgger option KEY=VALUE (policies.dagger.DAggerArgs; repeatable)"
        ),
        None,
    ),
    "ppo": (
        list[str],
        typer.Option(None, "--ppo", help="a PPO option KEY=VALUE (policies.ppo.PPOArgs; repeatable)"),
        None,
    ),
    "set_items": (list[str], SET_OPT, None),
    "config": (
        Path,
        typer.Option(
            None,
            "--config",
            help="experiment file (TOML: every setting; a run folder's settings.toml reproduces that run)",
        ),
        None,
    ),
    "resume": (
        bool,
        typer.Option(False, "--resume", help="continue the run in --out where it stopped"),
        None,
    ),
    "force": (bool, typer.Option(False, "--force", help="restart a run in a non-empty --out"), None),
}


def _with_train_options(fn):
    """Adds the shared options to a command's signature; the command receives them as `opts` (a dict)."""
    own = [p for p in inspect.signature(fn).parameters.values() if p.name != "opts"]
    shared = [
        inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=option, annotation=kind)
        for name, (kind, option, _) in _TRAIN_OPTIONS.items()
    ]

    @functools.wraps(fn)
    def wrapper(**kw):
        opts = {name: kw.pop(name) for name in _TRAIN_OPTIONS}
        return fn(**kw, opts=opts)

    wrapper.__signature__ = inspect.signature(fn).replace(parameters=own + shared)
    wrapper.__annotations__ = {
        **{k: v for k, v in fn.__annotations__.items() if k != "opts"},
        **{name: kind for name, (kind, _, _) in _TRAIN_OPTIONS.items()},
    }
    del wrapper.__wrapped__  # typer must read the signature above, not fn's
    return wrapper


def _run_training(opts: dict, own_flags: dict, defaults: dict | None = None) -> None:
    """Resolve every setting (file, flags, KEY=VALUE items), check, run; divergence is one line."""
    from commnav.policies.divergence import TrainingDiverged
    from commnav.policies.settings import resolve_settings
    from commnav.policies.train import run_training

    flags = {
        key: (f"--{name.replace('_', '-')}", str(v) if isinstance(v, Path) else v)
        for name, (_, _, key) in _TRAIN_OPTIONS.items()
        if key is not None and (v := opts[name]) is not None
    }
    out = own_flags.pop("out", (None, None))[1]
    flags.update({k: (flag, str(v) if isinstance(v, Path) else v) for k, (flag, v) in own_flags.items()})
    if out is None:  # runs/train/<policy>[-ft], the policy as given, in the file, or the default
        base = resolve_settings(opts["config"], flags, defaults=defaults)
        out = Path("runs/train") / (f"{base.policy}-ft" if base.finetune_from else base.policy)
    settings = resolve_settings(
        opts["config"],
        flags,
        set_items=opts["set_items"] or (),
        dagger_items=opts["dagger"] or (),
        ppo_items=opts["ppo"] or (),
        defaults=defaults,
        resume_run=out if opts["resume"] else None,
    )
    try:
        path = run_training(settings, out, resume=opts["resume"], force=opts["force"])
    except TrainingDiverged as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"{settings.policy}: {path}")


@app.command("train")
@user_errors
@_with_train_options
def train_cmd(
    policy: str = typer.Option(None, "--policy", help="ddppo | ddppo-int | sda (default ddppo)"),
    out: Path = typer.Option(None, "--out", help="run folder (default runs/train/<policy>)"),
    encoder: str = typer.Option(None, "--encoder", help="scan (CPU default) | cnn (default scan)"),
    core: str = typer.Option(None, "--core", help="gru | lstm (default gru)"),
    hidden: int = typer.Option(None, "--hidden", help="core width (default 128)"),
    opts: dict = None,
):
    """Train a learned policy: DAgger warm start from the scripted teacher (--bc-steps), then PPO
    (--ppo-steps); --bc-steps 0 is pure RL. Launch with torchrun for DD-PPO over several ranks.
    Settings, experiment files and --resume: docs/TRAINING_SETTINGS.md."""
    own = {
        "policy": ("--policy", policy),
        "net.encoder": ("--encoder", encoder),
        "net.core": ("--core", core),
        "net.hidden": ("--hidden", hidden),
    }
    _run_training(opts, {**own, "out": ("--out", out)} if out else own)


@app.command("finetune")
@user_errors
@_with_train_options
def finetune_cmd(
    from_: Path = typer.Option(None, "--from", help="a trained policy checkpoint (e.g. a ddppo policy.pt)"),
    policy: str = typer.Option(
        None,
        "--policy",
        help="comm | comm-l (also ddppo-int, sda: same start), or the source's own policy (e.g. ddppo with "
        "--bc-steps 0 --ppo-steps N: PPO after a DAgger student) (default comm)",
    ),
    comm: Path = typer.Option(None, "--comm", help="the frozen COMM checkpoint (default: the shipped one)"),
    out: Path = typer.Option(None, "--out", help="run folder (default runs/train/<policy>-ft)"),
    verbaliser: str = VERBALISER_OPT,
    opts: dict = None,
):
    """Fine-tune a trained baseline with a frozen COMM input (zero-initialised: unchanged at step 0),
    the paper's recipe, or continue a policy under a new recipe; same warm start / PPO options as
    `train`."""
    own = {
        "finetune_from": ("--from", from_),
        "policy": ("--policy", policy),
        "comm": ("--comm", comm),
        "verbaliser": ("--verbaliser", verbaliser),
    }
    if out:
        own["out"] = ("--out", out)
    if from_ is None and opts["config"] is None:
        raise ValueError(
            "finetune needs --from CKPT (a trained policy checkpoint), or a --config that names one"
        )
    _run_training(opts, own, defaults={"policy": "comm"})


# --- benchmarks --------------------------------------------------------------------------------------------
@bench_app.command("geodesic")
@user_errors
def bench_geodesic_cmd(
    scene: Path = typer.Option(None, help="a house folder (default: a synthetic house)"),
    queries: int = typer.Option(2000),
):
    """Cost of geodesic distance / path queries."""
    from commnav.scenes.bench import bench_geodesic

    bench_geodesic(scene, queries)


@bench_app.command("scenes")
@user_errors
def bench_scenes_cmd(
    count: int = typer.Option(200, help="houses to build (into a temp folder)"),
    workers: int = typer.Option(0, help=WORKERS_HELP),
    split: str = typer.Option("train", help="train | val | test"),
    baseline: Path = typer.Option(
        None, help="another checkout (with its own .venv) to build the same houses: prints the ratio"
    ),
    repeats: int = typer.Option(1, help="timed runs per checkout (alternating with --baseline)"),
    keep: Path = typer.Option(None, help="build into this new folder and keep it (default: a temp folder)"),
):
    """`commnav scenes build` timed: houses/s, the projected time for 10,000 houses, peak memory of the
    main process and its workers, the load, and with --baseline the ratio and a byte-identity check."""
    from commnav.scenes.bench import bench_scenes

    bench_scenes(count, workers, split, baseline, repeats, keep, print_fn=typer.echo)


@bench_app.command("env")
@user_errors
def bench_env_cmd(
    steps: int = typer.Option(2000),
    backend: list[str] = typer.Option(["column", "raycast"], help="depth backends; raycast is always added"),
    scenes: Path = SCENES_OPT,
    episode_set: Path = typer.Option(None, "--episode-set", help="benchmark in this set's houses"),
    house: list[str] = HOUSE_OPT,
    num_envs: int = typer.Option(8),
    baseline: Path = typer.Option(
        None, help="another checkout (with its own .venv) to run alternately: prints the ratios"
    ),
    rounds: int = typer.Option(None, help="alternating A/B rounds with --baseline (default 3)"),
):
    """Env steps/s on 1 core and all cores (ratios to the raycast backend), per-phase costs, memory, the
    load; with --baseline first the ratio to another checkout (alternating runs, CPU time too)."""
    from commnav.tasks.bench import bench_env

    bench_env(
        steps=steps,
        backends=tuple(backend),
        scenes_root=scenes,
        num_envs=num_envs,
        episode_set=episode_set,
        houses=house or None,
        baseline=baseline,
        rounds=rounds,
    )


@bench_app.command("collect")
@user_errors
def bench_collect_cmd(
    instances: int = typer.Option(200_000),
    workers: int = typer.Option(0, help=WORKERS_HELP),
    every: int = typer.Option(None, help="sample every k steps (default 5)"),
    scenes: Path = SCENES_OPT,
):
    """Sampled-mode collection speed: instances/s over all workers, and a one-process profile."""
    from commnav.eval.collect import DEFAULT_EVERY, bench_collect

    bench_collect(instances, workers, DEFAULT_EVERY if every is None else every, scenes)


@bench_app.command("train")
@user_errors
def bench_train_cmd(
    algo: str = typer.Option("ppo", help="ppo | dagger (the scripted teacher inside the env workers)"),
    policy: str = typer.Option("ddppo", help="learned policy config"),
    encoder: str = typer.Option("scan", help="scan | cnn"),
    core: str = typer.Option("gru", help="gru | lstm"),
    hidden: int = typer.Option(128, help="recurrent core width"),
    num_envs: int = typer.Option(8, "--num-envs", help="envs (one rank)"),
    workers: int = typer.Option(2, help=f"env {WORKERS_HELP}"),
    rollout: int = typer.Option(128, help="steps per env per update"),
    updates: int = typer.Option(8, help="timed updates (PPO) / iterations (DAgger)"),
    warmup: int = typer.Option(
        None,
        help="untimed iterations first (spawn, compiles, caches; DAgger: fills the replay) [ppo 2, dagger 8]",
    ),
    bf16: bool = typer.Option(False, help="bf16 autocast in the update"),
    update_threads: int = typer.Option(None, "--update-threads", help="torch threads in the update phase"),
    baseline: Path = typer.Option(
        None, help="another checkout (with its own .venv): whole `commnav train` runs, alternating: the ratio"
    ),
    repeats: int = typer.Option(1, help="alternating runs per checkout with --baseline"),
    overlap: bool = typer.Option(
        False, help="DAgger: collect the next rollout during each update (--dagger overlap=true)"
    ),
    scenes: Path = SCENES_OPT,
):
    """End-to-end training env-steps/s (env + inference + update), per phase, with the load average and
    the ratio to the paper's DD-PPO speed; --baseline adds the ratio to another checkout's code."""
    from commnav.policies.bench_train import bench_train

    bench_train(
        algo=algo,
        baseline=baseline,
        repeats=repeats,
        overlap=overlap,
        policy=policy,
        encoder=encoder,
        core=core,
        hidden=hidden,
        num_envs=num_envs,
        workers=workers,
        rollout=rollout,
        updates=updates,
        warmup=warmup,
        bf16=bf16,
        update_threads=update_threads,
        scenes_root=scenes,
        print_fn=typer.echo,
    )


@bench_app.command("eval")
@user_errors
def bench_eval_cmd(
    policy: str = typer.Option("explorer", help="scripted name or checkpoint .pt"),
    episodes: int = typer.Option(400),
    workers: int = typer.Option(2, help=f"{WORKERS_HELP}, of the timed eval"),
    baseline: Path = typer.Option(
        None, help="another checkout (with its own .venv) to run alternately: prints the ratio"
    ),
    repeats: int = typer.Option(1, help="timed runs per checkout"),
    scenes: Path = SCENES_OPT,
):
    """The whole `commnav eval` command's wall time, episodes/s and env-steps/s, the load, the first run's
    numba compile time apart, and with --baseline the ratio to another checkout (alternating runs)."""
    from commnav.eval.bench import bench_eval

    bench_eval(policy, episodes, workers, baseline, repeats, scenes, print_fn=typer.echo)


def main() -> None:
    app()


if __name__ == "__main__":
    sys.exit(main())
