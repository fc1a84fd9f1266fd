"""The one-time numba compile notice (commnav/jit.py): printed once, to stderr, only with a cold cache."""

from __future__ import annotations

import os
import subprocess
import sys

from commnav.jit import COMPILE_NOTICE

#: Calls one small CommNav kernel (scenes/outline.py's ray counter) on a tiny grid.
PROBE = """
import numpy as np
from commnav.scenes import outline
occ = np.zeros((8, 8), dtype=np.bool_)
occ[0] = True
outline._ray_hits(occ, np.array([4]), np.array([4]), np.array([[1.0, 0.0]]), 10)
"""


def _run_probe(cache_dir) -> subprocess.CompletedProcess:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache_dir)}
    return subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=300, check=True
    )


def test_cold_cache_announces_the_compile_once_and_a_warm_one_is_silent(tmp_path):
    cold = _run_probe(tmp_path)
    assert cold.stderr.count("compiling kernels (once per machine)") == 1, cold.stderr
    assert COMPILE_NOTICE in cold.stderr and COMPILE_NOTICE not in cold.stdout
    warm = _run_probe(tmp_path)
    assert "compiling kernels" not in warm.stderr, warm.stderr
