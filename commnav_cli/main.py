"""The `commnav` command line: thin Typer wrappers, each calling one library function."""

from __future__ import annotations

import typer

app = typer.Typer(no_args_is_help=True, add_completion=False, help="CommNav: communication-enabled social navigation.")
scenes_app = typer.Typer(no_args_is_help=True, help="Build and inspect houses.")
app.add_typer(scenes_app, name="scenes")
bench_app = typer.Typer(no_args_is_help=True, help="Speed benchmarks (print ratios and steps/s).")
app.add_typer(bench_app, name="bench")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
