"""docs/CLI.md is the typer app's own reference (commnav_cli/docs.py): it must match the CLI as it is."""

from __future__ import annotations

import subprocess
import sys

from commnav_cli import docs
from commnav_cli.main import app


def test_cli_reference_is_up_to_date():
    assert docs.CLI_REFERENCE.read_text() == docs.cli_reference(), (
        f"docs/CLI.md is out of date with the commnav CLI: regenerate it with `{docs.REGENERATE}` "
        "(from the repository root, in the project's venv) and commit it"
    )


def test_cli_reference_lists_every_command_and_option():
    import typer

    text = docs.cli_reference()
    root = typer.main.get_command(app)
    for name, command in root.commands.items():
        assert f"## `commnav {name}`" in text
        for sub in getattr(command, "commands", {}):
            assert f"## `commnav {name} {sub}`" in text
    train = root.commands["train"]
    for param in train.params:
        if not param.hidden and param.opts[0].startswith("--"):
            assert f"`{param.opts[0]}" in text.split("## `commnav train`")[1].split("\n## ")[0], param.opts


def test_check_mode_reports_a_stale_file_with_the_command_to_regenerate(tmp_path, monkeypatch):
    stale = tmp_path / "CLI.md"
    stale.write_text("# old\n")
    monkeypatch.setattr(docs, "CLI_REFERENCE", stale)
    assert docs.main(["--check"]) == 1
    assert docs.main([]) == 0 and stale.read_text() == docs.cli_reference()
    assert docs.main(["--check"]) == 0


def test_outside_a_checkout_it_refuses_instead_of_writing_beside_the_package(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(docs, "CLI_REFERENCE", tmp_path / "site-packages" / "docs" / "CLI.md")
    assert docs.main([]) == 2
    assert "from a CommNav checkout" in capsys.readouterr().err
    assert not (tmp_path / "site-packages").exists()


def test_reference_does_not_depend_on_the_terminal():
    env = {"COLUMNS": "40", "TERM": "dumb", "NO_COLOR": "1"}
    code = "from commnav_cli import docs; import sys; sys.stdout.write(docs.cli_reference())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout == docs.cli_reference()
