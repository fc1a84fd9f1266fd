"""The current benchmarks table from the raw outputs of docs/bench/current.sh.

Usage: python docs/bench/current_table.py OUT_DIR [--update docs/BENCHMARKS.md]
Reads OUT_DIR/machine.txt and OUT_DIR/<row>.txt (plus <row>_train_log.jsonl for the training rows),
writes OUT_DIR/TABLE.md, and with --update replaces the block between the CURRENT_BEGIN / CURRENT_END
markers of that file with the same table. A row whose file is missing says "not run"; one whose command
failed or printed no figure says so (with its exit status): the table never shows a figure it did not
read from a raw file. Standard library only (it runs without the package installed).
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

BEGIN = "<!-- CURRENT_BEGIN (docs/bench/current.sh writes this block) -->"
END = "<!-- CURRENT_END -->"
#: Memory counts as flat when the end of the build holds at most this much more than a quarter into it.
FLAT_MEMORY_SLACK = 1.10


def _num(text: str) -> float:
    return float(text.replace(",", ""))


def _fields(text: str) -> dict[str, str]:
    """The `key: value` lines current.sh writes around a command (command, load_before, exit, ...)."""
    out = {}
    for line in text.splitlines():
        m = re.match(r"^(command|load_before|load_after|exit|wall_s|[a-z_]+): (.*)$", line)
        if m and m.group(1) not in out:
            out[m.group(1)] = m.group(2).strip()
    return out


class Row:
    """One line of the table: what is timed, the command, the figure, the goal, met or not, the load."""

    def __init__(self, out: Path, name: str, loop: str, goal: str):
        self.name, self.loop, self.goal = name, loop, goal
        path = out / f"{name}.txt"
        self.text = path.read_text() if path.is_file() else None
        self.fields = _fields(self.text) if self.text is not None else {}
        self.figure, self.met = "not run", ""

    @property
    def ran(self) -> bool:
        return self.text is not None

    def fail(self, why: str = "printed no figure") -> None:
        self.figure = f"failed (exit {self.fields.get('exit', '?')}): {why}"
        self.met = "-"

    def markdown(self) -> str:
        cmd = self.fields.get("command", "")
        cmd = re.sub(r"^\S*python\S* -m commnav_cli", "commnav", cmd)
        cmd = re.sub(r" --out \S+", "", cmd)
        load = (
            f"{self.fields.get('load_before', '?')} -> {self.fields.get('load_after', '?')}"
            if self.ran
            else ""
        )
        cmd = f"`{cmd}`" if cmd else ""
        exit_status = self.fields.get("exit", "0")
        if self.ran and exit_status != "0" and not self.figure.startswith("failed"):
            self.figure += f" (printed before the command failed: exit {exit_status})"
        return f"| {self.loop} | {cmd} | {self.figure} | {self.goal} | {self.met} | {load} |"


def _met(ok: bool) -> str:
    return "**met**" if ok else "not met"


def eval_row(row: Row, goal_s: float) -> None:
    runs = re.findall(r"this #\d+: whole command ([\d.]+) s.*?([\d,]+) env-steps/s \(", row.text or "")
    if not runs:
        return row.fail()
    best = min(float(w) for w, _ in runs)
    row.figure = f"**{best:.1f} s** whole command"
    ratio = re.search(r"ratio \(baseline / this, best of \d+\): ([\d.]+)x", row.text)
    if ratio:
        same = re.search(r"identical \(timing aside\): (\w+)", row.text)
        row.figure += (
            f"; {ratio.group(1)}x the baseline (episodes identical: {same.group(1) if same else '?'})"
        )
    compile_s = re.search(r"this: first 1-episode run .*?compile ([\d.]+) s", row.text)
    if compile_s:
        row.figure += f"; numba compile {compile_s.group(1)} s apart"
    row.met = _met(best <= goal_s)


def train_row(row: Row, out: Path, goal: float) -> None:
    log = out / f"{row.name}_train_log.jsonl"
    if row.fields.get("exit") != "0" or not log.is_file():
        return row.fail("no training log")
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    if not rows:
        return row.fail("empty training log")
    steps = int(rows[-1]["run_steps"])
    whole = steps / float(row.fields["wall_s"])
    figure = f"{whole:,.0f} env-steps/s over the whole command ({steps:,} steps)"
    rate = whole
    if len(rows) >= 2 and rows[-1]["time"] > rows[0]["time"]:
        rate = (rows[-1]["run_steps"] - rows[0]["run_steps"]) / (rows[-1]["time"] - rows[0]["time"])
        figure = f"**{rate:,.0f} env-steps/s** after the first update; " + figure
    row.figure, row.met = figure, _met(rate >= goal)


def bench_train_row(row: Row) -> None:
    m = re.search(r"end-to-end: ([\d,]+) env-steps/s", row.text or "")
    if not m:
        return row.fail()
    row.figure = f"**{m.group(1)} env-steps/s** end to end (the PPO loop, 8 envs on 2 workers)"
    phases = re.search(r"per 1,000 steps \(wall s\): (.*?)\s+\[", row.text)
    if phases:
        row.figure += f"; per 1,000 steps {phases.group(1)}"
    row.met = _met(_num(m.group(1)) >= 3500)


def env_rows(one: Row, vec: Row) -> None:
    text = one.text or ""
    m1 = re.search(r"│ column\s+│\s+([\d,]+) │\s+[\d,]+ │\s+([\d,]+) │", text)
    mv = re.search(
        r"ProcessVectorEnv, 8 envs on 2 workers, column\s+│\s+([\d,]+) │.*?│\s+([\d,]+) │\s+[\d.]+x │\s*$",
        text,
        re.M,
    )
    if m1:
        one.figure = f"**{m1.group(1)} steps/s** ({m1.group(2)} per CPU-second)"
        one.met = _met(_num(m1.group(1)) >= 10_000)
    else:
        one.fail()
    if mv:
        vec.figure = f"**{mv.group(1)} steps/s** ({mv.group(2)} per CPU-second)"
        vec.met = _met(_num(mv.group(1)) >= 8_000)
    else:
        vec.fail()


def scenes_row(row: Row) -> None:
    text = row.text or ""
    m = re.search(
        r"this: ([\d.]+) houses/s \((\d+) in [\d.]+ s, command [\d.]+ s, CPU [\d.]+ s = (\d+) ms per "
        r"house\); "
        r"projected ([\d,]+) houses: ([\d.]+) min",
        text,
    )
    mem = re.search(
        r"this: .*\n\s+peak RSS main (\d+) MB, largest worker (\d+) MB; RSS a quarter in / at the end: "
        r"main (\d+) MB / (\d+) MB, worker (\d+) MB / (\d+) MB",
        text,
    )
    if not (m and mem):
        return row.fail()
    per_s, count, ms, target, minutes = m.groups()
    peak_main, peak_worker, mq, me, wq, we = (int(v) for v in mem.groups())
    flat = me <= FLAT_MEMORY_SLACK * mq and we <= FLAT_MEMORY_SLACK * wq
    projected = count != target.replace(",", "")
    row.figure = (
        f"**{float(minutes):.1f} min**{' projected from ' + count + ' houses' if projected else ''} "
        f"({per_s} houses/s, {ms} ms CPU a house); peak RSS main {peak_main} MB, worker {peak_worker} MB; "
        f"RSS a quarter in / at the end: main {mq} / {me} MB, worker {wq} / {we} MB"
    )
    ratio = re.search(r"build time ([\d.]+)x, CPU time ([\d.]+)x; houses (.*)$", text, re.M)
    if ratio:
        row.figure += f"; {ratio.group(1)}x the baseline (CPU {ratio.group(2)}x), houses {ratio.group(3)}"
    row.met = _met(float(minutes) <= 15 and flat) + ("" if flat else " (memory grows)")


def collect_row(row: Row) -> None:
    m = re.search(r"([\d.]+) s wall, ([\d,]+) instances/s", row.text or "")
    if not m:
        return row.fail()
    row.figure = f"**{m.group(2)} instances/s** ({m.group(1)} s)"
    row.met = _met(_num(m.group(2)) >= 20_000)


def pretrain_row(row: Row) -> None:
    if row.fields.get("exit") != "0":
        return row.fail()
    minutes = float(row.fields["wall_s"]) / 60
    row.figure, row.met = f"**{minutes:.1f} min** whole command", _met(minutes <= 10)


def _max_load(row: Row) -> float:
    loads = [row.fields.get("load_before", ""), row.fields.get("load_after", "")]
    return max((float(v) for v in loads if re.fullmatch(r"[\d.]+", v)), default=0.0)


def table(out: Path) -> str:
    machine = _fields((out / "machine.txt").read_text()) if (out / "machine.txt").is_file() else {}
    rows = {
        "eval_explorer": Row(
            out, "eval_explorer", "`commnav eval --policy explorer --episodes 400 --workers 2`", "<= 60 s"
        ),
        "eval_ddppo": Row(
            out, "eval_ddppo", "`commnav eval` of `ddppo.pt`, 400 episodes, 2 workers", "<= 60 s"
        ),
        "dagger": Row(out, "dagger", "DAgger end to end, 8 envs, 2 workers", ">= 2,500 env-steps/s"),
        "ppo": Row(
            out, "ppo", "PPO end to end, a real `commnav train --ppo-steps N`", ">= 3,500 env-steps/s"
        ),
        "bench_train": Row(out, "bench_train", "the PPO loop alone (`bench train`)", ">= 3,500 env-steps/s"),
        "vec": Row(out, "bench_env", "`ProcessVectorEnv`, 8 envs on 2 workers", ">= 8,000 steps/s"),
        "env": Row(out, "bench_env", "1 env, default config", ">= 10,000 steps/s"),
        "scenes": Row(
            out, "scenes", "`commnav scenes build --count 10000 --split train`", "<= 15 min, memory flat"
        ),
        "collect": Row(out, "collect", "sampled COMM collection, 200,000 instances", ">= 20,000 instances/s"),
        "pretrain": Row(out, "pretrain", "COMM pretraining, 1 M instances, 5 epochs", "<= 10 min"),
    }
    for name in ("eval_explorer", "eval_ddppo"):
        if rows[name].ran:
            eval_row(rows[name], 60.0)
    for name, goal in (("dagger", 2500.0), ("ppo", 3500.0)):
        if rows[name].ran:
            train_row(rows[name], out, goal)
    if rows["bench_train"].ran:
        bench_train_row(rows["bench_train"])
    if rows["env"].ran:
        env_rows(rows["env"], rows["vec"])
    if rows["scenes"].ran:
        scenes_row(rows["scenes"])
    if rows["collect"].ran:
        collect_row(rows["collect"])
    if rows["pretrain"].ran:
        pretrain_row(rows["pretrain"])
    else:
        rows.pop("pretrain")  # optional (needs a collected set)
    order = ("env", "vec", "eval_explorer", "eval_ddppo", "dagger", "ppo", "bench_train", "scenes", "collect")
    loaded = [r.loop for r in rows.values() if r.ran and _max_load(r) > _num(machine.get("cores", "2"))]
    load_note = (
        f" **Measured under load**: the 1-minute load exceeded the {machine.get('cores', '?')} cores around "
        f"{len(loaded)} of the rows, so their wall-clock figures are +-50%; rerun `docs/bench/current.sh` "
        "in a quiet window for reference figures."
        if loaded
        else ""
    )
    lines = [
        f"Measured {machine.get('date', '?')}, commit {machine.get('commit', '?')}, by "
        "[bench/current.sh](bench/current.sh) (raw output: [bench/current/](bench/current/)). Machine: "
        f'{machine.get("cores", "?")} cores "{machine.get("cpu", "?")}", {machine.get("ram", "?")} RAM, '
        f"{machine.get('software', '?')}. 1-minute load at the start {machine.get('load_at_start', '?')}, "
        f"at the end {machine.get('load_at_end', '?')}"
        + (" (QUICK=1: small counts, not figures)" if machine.get("quick") == "1" else "")
        + "."
        + load_note,
        "",
        "| loop | command | result | goal | met | 1-min load before -> after |",
        "|---|---|---|---|---|---|",
    ]
    lines += [rows[k].markdown() for k in (*order, "pretrain") if k in rows]
    return "\n".join(lines) + "\n"


def update_block(doc: Path, block: str) -> None:
    text = doc.read_text()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{doc} has no {BEGIN} ... {END} block: add the two markers where the table goes")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    doc.write_text(f"{head}{BEGIN}\n{block}{END}{tail}")


def main(argv: list[str]) -> None:
    if not argv or argv[0].startswith("-"):
        raise SystemExit("usage: current_table.py OUT_DIR [--update docs/BENCHMARKS.md]")
    out = Path(argv[0])
    block = table(out)
    (out / "TABLE.md").write_text(block)
    if len(argv) >= 3 and argv[1] == "--update":
        update_block(Path(argv[2]), block)
    print(block)


if __name__ == "__main__":
    main(sys.argv[1:])
