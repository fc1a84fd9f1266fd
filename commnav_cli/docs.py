"""docs/CLI.md, the command-line reference, generated from the typer app (so it cannot drift from it).

    python -m commnav_cli.docs            # rewrite docs/CLI.md
    python -m commnav_cli.docs --check    # exit 1 if docs/CLI.md is out of date

Plain text from click's own help records (no terminal width, no colours), one section per command.
A tool for a checkout (the editable install `make setup` makes): an installed wheel has no docs/.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from commnav.fileio import atomic_write_bytes
from commnav_cli.main import app

CLI_REFERENCE = Path(__file__).resolve().parent.parent / "docs" / "CLI.md"
REGENERATE = "python -m commnav_cli.docs"

_HEADER = f"""# `commnav` command reference

Every command, sub-command and option of the `commnav` command line, as `commnav COMMAND --help` prints
it. Generated from the CLI itself: do not edit by hand, run `{REGENERATE}` after changing an option
(`tests/test_cli_reference.py` fails while this file is out of date).
"""


def _paragraphs(text: str | None) -> str:
    """A docstring's paragraphs, each on one line (click wraps them for the terminal; markdown rewraps)."""
    blocks = [" ".join(line.strip() for line in block.splitlines()) for block in (text or "").split("\n\n")]
    return "\n\n".join(b.replace("\b", "").strip() for b in blocks if b.strip())


def _cell(text: str) -> str:
    """Table-cell text: `|` escaped, and `<` too, which markdown would read as an HTML tag (`<policy>`)."""
    return text.replace("|", "\\|").replace("<", "&lt;")


def _commands(command, ctx: typer.Context):
    """(context, command) for `command` and every visible sub-command, depth first, in the app's order."""
    yield ctx, command
    for name, sub in getattr(command, "commands", {}).items():
        if not sub.hidden:
            yield from _commands(sub, typer.Context(sub, info_name=name, parent=ctx))


def _section(ctx: typer.Context, command) -> str:
    usage = " ".join([ctx.command_path, *command.collect_usage_pieces(ctx)])  # get_usage wraps at $COLUMNS
    lines = [f"## `{ctx.command_path}`", "", "```", usage, "```", ""]
    if command.help:
        lines += [_paragraphs(command.help), ""]
    if getattr(command, "commands", None):
        subs = [(name, sub) for name, sub in command.commands.items() if not sub.hidden]
        lines += ["| command | what |", "|---|---|"]
        lines += [
            f"| `{ctx.command_path} {n}` | {_cell(_paragraphs(s.short_help or s.help))} |" for n, s in subs
        ]
        return "\n".join(lines) + "\n"
    records = [p.get_help_record(ctx) for p in command.params if not getattr(p, "hidden", False)]
    records = [r for r in records if r is not None]
    if records:
        lines += ["| option | meaning |", "|---|---|"]
        for opts, text in records:
            flags = opts.replace("|", "\\|")  # inside a code span `<` stays literal, `|` still splits cells
            lines.append(f"| `{flags}` | {_cell(' '.join(text.split()))} |")
    return "\n".join(lines) + "\n"


def cli_reference() -> str:
    """The markdown of docs/CLI.md for the current `commnav` app."""
    root = typer.main.get_command(app)
    sections = [_section(ctx, cmd) for ctx, cmd in _commands(root, typer.Context(root, info_name="commnav"))]
    return "\n".join([_HEADER, *sections])


def main(argv: list[str]) -> int:
    if not CLI_REFERENCE.parent.is_dir():
        print(
            f"error: no docs/ folder at {CLI_REFERENCE.parent}: run `{REGENERATE}` from a CommNav checkout "
            "installed editable (`make setup`), not from an installed wheel",
            file=sys.stderr,
        )
        return 2
    text = cli_reference()
    if argv == ["--check"]:
        current = CLI_REFERENCE.read_text() if CLI_REFERENCE.is_file() else ""
        if current != text:
            print(
                f"error: {CLI_REFERENCE} is out of date: regenerate it with `{REGENERATE}`",
                file=sys.stderr,
            )
            return 1
        return 0
    if argv:
        print(f"error: unknown arguments {argv}: run `{REGENERATE}` or add --check", file=sys.stderr)
        return 2
    atomic_write_bytes(CLI_REFERENCE, text.encode())
    print(f"wrote {CLI_REFERENCE}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
