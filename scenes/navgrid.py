"""The navigation grid: a boolean free-space raster of a house, with its world placement.

Convention: ``free[i, j]`` is row i (world y), column j (world x). The centre of cell (i, j) is
``(origin[0] + (j + 0.5) * resolution, origin[1] + (i + 0.5) * resolution)``; ``origin`` is the
world position of the grid's lower-left corner. Saved as ``navgrid.npy`` (uint8, 1 = free) with
``navgrid.json`` (origin, resolution, inflation radius) beside it.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from scipy import ndimage

import commnav.jit  # noqa: F401  (the one-time compile notice for the kernel below)
from commnav.fileio import atomic_write_bytes
from commnav.scenes.config import GRID_RESOLUTION


@dataclass
class NavGrid:
    free: np.ndarray  # (H, W) bool
    origin: tuple[float, float]
    resolution: float = GRID_RESOLUTION
    inflation_radius: float = 0.0

    # --- coordinates --------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape

    def world_to_cell(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world xy -> (..., 2) integer (row, col); may fall outside the grid."""
        xy = np.asarray(xy, dtype=np.float64)
        col = np.floor((xy[..., 0] - self.origin[0]) / self.resolution).astype(np.int64)
        row = np.floor((xy[..., 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return np.stack([row, col], axis=-1)

    def cell_to_world(self, rc: np.ndarray) -> np.ndarray:
        """(..., 2) (row, col) -> (..., 2) world xy of the cell centres."""
        rc = np.asarray(rc, dtype=np.float64)
        x = self.origin[0] + (rc[..., 1] + 0.5) * self.resolution
        y = self.origin[1] + (rc[..., 0] + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def in_bounds(self, rc: np.ndarray) -> np.ndarray:
        rc = np.asarray(rc)
        h, w = self.free.shape
        return (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)

    def is_free(self, xy: np.ndarray) -> np.ndarray:
        """Vectorised: True where the world point lies in a free cell (outside the grid = not free)."""
        xy = np.asarray(xy, dtype=np.float64)
        rc = self.world_to_cell(xy.reshape(-1, 2))
        ok = self.in_bounds(rc)
        out = np.zeros(len(rc), dtype=bool)
        out[ok] = self.free[rc[ok, 0], rc[ok, 1]]
        return out.reshape(xy.shape[:-1])

    def segment_free(self, a: np.ndarray, b: np.ndarray) -> bool:
        """True when every cell the straight segment a->b crosses is free (sampled at res/2)."""
        a = np.asarray(a, dtype=np.float64)[:2]
        b = np.asarray(b, dtype=np.float64)[:2]
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / (0.5 * self.resolution))) + 1)
        t = np.linspace(0.0, 1.0, n)[:, None]
        return bool(self.is_free(a + t * (b - a)).all())

    def segments_free(self, a: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """`segment_free` from one point a to each of ends (K, 2) -> (K,) bool, every segment sampled at
        the same fractions (res/2 along the longest). A compiled loop: a segment stops at its first
        blocked sample (the explorer's seen-map asks this every step: docs/bench/eval_profile/)."""
        a = np.asarray(a, dtype=np.float64)[:2]
        ends = np.asarray(ends, dtype=np.float64).reshape(-1, 2)
        if len(ends) == 0:
            return np.zeros(0, dtype=bool)
        longest = float(np.max(np.hypot(*(ends - a).T)))
        n = max(2, int(np.ceil(longest / (0.5 * self.resolution))) + 1)
        t = np.linspace(0.0, 1.0, n)
        ox, oy = float(self.origin[0]), float(self.origin[1])
        return _segments_free(self.free, ox, oy, float(self.resolution), a, ends, t)

    # --- derived grids ------------------------------------------------------------------------
    def inflated(self, radius: float) -> NavGrid:
        """A new grid whose free space keeps only cells at least `radius` from any occupied cell."""
        if radius <= 0:
            return NavGrid(self.free.copy(), self.origin, self.resolution, self.inflation_radius)
        # Distance (in cells) from each free cell to the nearest occupied cell; the border counts
        # as occupied so agents never leave the house.
        padded = np.pad(self.free, 1, constant_values=False)
        dist = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * self.resolution
        return NavGrid(dist > radius, self.origin, self.resolution, self.inflation_radius + radius)

    def largest_component(self) -> tuple[NavGrid, int]:
        """Keep the largest 8-connected free region; returns (grid, number of regions before)."""
        labels, n = ndimage.label(self.free, structure=np.ones((3, 3), dtype=int))
        if n <= 1:
            return self, n
        sizes = ndimage.sum(np.ones_like(labels), labels, index=np.arange(1, n + 1))
        keep = labels == (1 + int(np.argmax(sizes)))
        return NavGrid(keep, self.origin, self.resolution, self.inflation_radius), n

    def num_components(self) -> int:
        return int(ndimage.label(self.free, structure=np.ones((3, 3), dtype=int))[1])

    @property
    def free_area(self) -> float:
        return float(self.free.sum()) * self.resolution**2

    def sample_free(self, rng: np.random.Generator, n: int = 1) -> np.ndarray:
        """n uniformly random world points inside free cells (uniform within the cell too)."""
        cells = np.argwhere(self.free)
        if len(cells) == 0:
            raise ValueError("navigation grid has no free cell")
        pick = cells[rng.integers(0, len(cells), size=n)]
        jitter = rng.uniform(-0.5, 0.5, size=(n, 2)) * self.resolution
        return self.cell_to_world(pick) + jitter

    # --- persistence --------------------------------------------------------------------------
    def save(self, folder: Path, stem: str = "navgrid") -> None:
        folder = Path(folder)
        buf = io.BytesIO()
        np.save(buf, self.free.astype(np.uint8))
        atomic_write_bytes(folder / f"{stem}.npy", buf.getvalue())
        info = {
            "origin": [float(self.origin[0]), float(self.origin[1])],
            "resolution": float(self.resolution),
            "inflation_radius": float(self.inflation_radius),
            "shape": list(self.free.shape),
            "convention": "free[row=y, col=x]; cell centre = origin + (col+0.5, row+0.5) * resolution",
        }
        atomic_write_bytes(folder / f"{stem}.json", json.dumps(info, indent=2).encode())

    @classmethod
    def load(cls, folder: Path, stem: str = "navgrid") -> NavGrid:
        folder = Path(folder)
        npy, meta = folder / f"{stem}.npy", folder / f"{stem}.json"
        if not npy.exists() or not meta.exists():
            raise FileNotFoundError(
                f"no navigation grid in {folder} ({npy.name}/{meta.name} missing): rebuild it with "
                "`commnav scenes build --force`"
            )
        info = json.loads(meta.read_text())
        free = np.load(npy).astype(bool)
        return cls(free, tuple(info["origin"]), float(info["resolution"]), float(info["inflation_radius"]))


@numba.njit(cache=True)
def _segments_free(free, origin_x, origin_y, resolution, a, ends, t):
    """NavGrid.segments_free's loop: per sample point a + t * (end - a), the floor of its cell coordinate
    (as `world_to_cell`), outside the grid = blocked."""
    h, w = free.shape
    out = np.empty(len(ends), dtype=np.bool_)
    for k in range(len(ends)):
        dx, dy = ends[k, 0] - a[0], ends[k, 1] - a[1]
        ok = True
        for i in range(len(t)):
            col = math.floor((a[0] + t[i] * dx - origin_x) / resolution)
            row = math.floor((a[1] + t[i] * dy - origin_y) / resolution)
            if row < 0 or row >= h or col < 0 or col >= w or not free[int(row), int(col)]:
                ok = False
                break
        out[k] = ok
    return out
