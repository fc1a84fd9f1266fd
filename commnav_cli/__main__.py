"""`python -m commnav_cli ...` (and `torchrun -m commnav_cli train ...`): the same app as `commnav`."""

from commnav_cli.main import app

if __name__ == "__main__":
    app()
