"""Floorplan mesh import: OBJ, STL, PLY, GLB/glTF -> one Z-up, metre `trimesh.Trimesh`, floor at z = 0.

glTF (GLB/glTF) is Y-up by convention, so those files are turned Z-up unless told otherwise;
everything else is taken as Z-up. `scale` multiplies coordinates into metres (0.01 for centimetres).
Bad input raises `SceneError` (a ValueError) with a one-line message naming the problem and the fix;
the checks that need the geometry sliced (walls present, enough connected free space) live in
`scenes.builder` and raise the same error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

#: Extensions -> the up axis a file of that format has unless `up_axis` says otherwise.
SUPPORTED_FORMATS = {".obj": "z", ".stl": "z", ".ply": "z", ".glb": "y", ".gltf": "y"}
UP_AXES = ("auto", "y", "z")
#: A house taller than this (m) after scaling is probably in other units.
_SUSPICIOUS_HEIGHT = 20.0


class SceneError(ValueError):
    """A floorplan or house folder that cannot be used; the message names the problem and the fix."""


class SceneWarning(UserWarning):
    """A floorplan that was usable after a repair (e.g. disconnected free regions dropped)."""


def load_floorplan_mesh(path: str | Path, scale: float = 1.0, up_axis: str = "auto") -> trimesh.Trimesh:
    """Read a floorplan mesh and return it Z-up, in metres (times `scale`), with its lowest point at z = 0.

    up_axis: "auto" (Y for GLB/glTF, Z otherwise), "y" or "z".
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_FORMATS:
        raise SceneError(
            f"unsupported floorplan format '{path.suffix}' ({path.name}): convert it to one of "
            f"{', '.join(sorted(SUPPORTED_FORMATS))}"
        )
    if up_axis not in UP_AXES:
        raise SceneError(f"unknown up axis '{up_axis}': use one of {', '.join(UP_AXES)}")
    if not np.isfinite(scale) or scale <= 0:
        raise SceneError(f"scale must be a positive number (got {scale}): e.g. --scale 0.01 for centimetres")
    if not path.is_file():
        raise SceneError(f"floorplan mesh {path} not found: check the path")
    try:
        scene = trimesh.load_scene(str(path))
        mesh = _as_single_mesh(scene)
    except SceneError:
        raise
    except Exception as exc:  # trimesh raises many types for corrupt files
        reason = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise SceneError(
            f"cannot read floorplan mesh {path.name} ({reason}): re-export it as OBJ, STL, PLY or GLB"
        ) from exc
    if mesh is None or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise SceneError(
            f"floorplan mesh {path.name} is empty (no triangles): export the walls as a surface mesh"
        )
    if not np.isfinite(mesh.vertices).all():
        raise SceneError(f"floorplan mesh {path.name} has NaN/inf vertices: repair it in your modelling tool")

    axis = SUPPORTED_FORMATS[suffix] if up_axis == "auto" else up_axis
    if axis == "y":
        # Y-up -> Z-up: rotate +90 deg about x, (x, y, z) -> (x, -z, y); keeps handedness.
        mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0]))
    if scale != 1.0:
        mesh.apply_scale(scale)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2]])

    height = float(mesh.bounds[1, 2])
    if height > _SUSPICIOUS_HEIGHT:
        raise SceneError(
            f"floorplan mesh {path.name} is {height:.1f} m tall: it is probably not in metres "
            "(pass e.g. --scale 0.01 for centimetres) or not Z-up (--up-axis y)"
        )
    return mesh


def _as_single_mesh(scene: trimesh.Scene) -> trimesh.Trimesh | None:
    """All triangle geometry of a loaded scene, with its node transforms applied, as one mesh."""
    meshes = []
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
            part = geom.copy()
            part.apply_transform(transform)
            meshes.append(part)
    if not meshes:
        return None
    mesh = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
    # Drop visuals (textures are not needed and keep files large).
    return trimesh.Trimesh(
        vertices=np.asarray(mesh.vertices, dtype=np.float64), faces=np.asarray(mesh.faces), process=True
    )
