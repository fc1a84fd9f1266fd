"""Floorplan mesh import: OBJ, STL, PLY, GLB/glTF -> one Z-up, metre `trimesh.Trimesh`, floor at z = 0.

glTF (GLB/glTF) is Y-up by convention, so those files are turned Z-up unless told otherwise;
everything else is taken as Z-up. `scale` multiplies coordinates into metres (0.01 for centimetres).
The result is canonical: vertices quantised to MESH_QUANTUM, merged and sorted, faces sorted, so the
same geometry as OBJ/PLY/GLB/STL, in metres or millimetres, gives the same mesh bit for bit (and so
the same grid and content hash). A mesh that looks lying on its side or in other units (from its
height against its footprint) is rejected with the --up-axis / --scale that would fix it.
Bad input raises `SceneError` (a ValueError) with a one-line message naming the problem and the fix;
the checks that need the geometry sliced (walls present, enough connected free space) live in
`scenes.builder` and raise the same error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from commnav.scenes.config import MESH_QUANTUM

#: Extensions -> the up axis a file of that format has unless `up_axis` says otherwise.
SUPPORTED_FORMATS = {".obj": "z", ".stl": "z", ".ply": "z", ".glb": "y", ".gltf": "y"}
UP_AXES = ("auto", "y", "z")
#: A house taller than this (m) after scaling is probably in other units.
_SUSPICIOUS_HEIGHT = 20.0
#: The floor surface is looked for this high (m) above the mesh's lowest point (slabs, foundations).
_FLOOR_SEARCH_HEIGHT = 1.0
#: A floor level's horizontal faces cover at least this fraction of the plan's bounding box.
_FLOOR_MIN_COVER = 0.25
#: Taller than this (m), a mesh is checked for other units (one storey with its roof fits under it).
_MAX_STOREY_HEIGHT = 6.0
#: Height range (m) of a plausible one-storey plan when guessing a fix: for another up axis, for
#: other units (narrower: a tall plan must land on ordinary walls to be called feet).
_AXIS_HEIGHT_RANGE = (2.0, 6.0)
_UNIT_HEIGHT_RANGE = (2.0, 4.0)
#: A plausible plan's shorter side (m) when guessing other units.
_MIN_PLAN_SIDE = 3.0
#: Units tried when a mesh looks too big: name -> metres per unit.
_UNITS = {"feet": 0.3048, "inches": 0.0254, "centimetres": 0.01, "millimetres": 0.001}
#: Bytes read to tell a text file from a binary one.
_SNIFF_BYTES = 4096
#: Text signatures of each format's text form (GLB has none: it is binary only).
_TEXT_SIGNATURE = {".obj": "", ".stl": "solid", ".ply": "ply", ".gltf": "{"}


class SceneError(ValueError):
    """A floorplan or house folder that cannot be used; the message names the problem and the fix."""


class SceneWarning(UserWarning):
    """A floorplan that was usable after a repair (e.g. disconnected free regions dropped)."""


def load_floorplan_mesh(path: str | Path, scale: float = 1.0, up_axis: str = "auto") -> trimesh.Trimesh:
    """Read a floorplan mesh and return it Z-up, in metres (times `scale`), floor surface at z = 0.

    up_axis: "auto" (Y for GLB/glTF, Z otherwise), "y" or "z".
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if up_axis not in UP_AXES:
        raise SceneError(f"unknown up axis '{up_axis}': use one of {', '.join(UP_AXES)}")
    if not np.isfinite(scale) or scale <= 0:
        raise SceneError(f"scale must be a positive number (got {scale}): e.g. --scale 0.01 for centimetres")
    check_floorplan_path(path)
    kind = _sniff(path)
    try:
        scene = trimesh.load_scene(str(path))
        mesh = _as_single_mesh(scene)
    except SceneError:
        raise
    except Exception as exc:  # trimesh raises many types for corrupt files
        if kind == "text" and not _looks_like_text_format(path):
            raise SceneError(
                f"{path.name} is a text file, not a {suffix[1:].upper()} mesh: export the floor plan as "
                "OBJ, STL, PLY or GLB"
            ) from exc
        reason = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise SceneError(
            f"cannot read floorplan mesh {path.name} ({reason}): re-export it as OBJ, STL, PLY or GLB"
        ) from exc
    if mesh is None or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        if not _vertex_count(scene):
            what = "a text file" if kind == "text" else "a file"
            raise SceneError(
                f"{path.name} is not a mesh ({what} with no vertices in it): give the floor plan mesh "
                "(OBJ, STL, PLY or GLB)"
            )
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
    mesh = canonical_mesh(mesh)
    if len(mesh.faces) == 0:
        raise SceneError(
            f"floorplan mesh {path.name} has no triangles larger than {MESH_QUANTUM * 1000:.2g} mm: "
            "check --scale (metres expected)"
        )
    check_orientation_and_units(mesh, path.name, axis, scale)
    return mesh


def check_floorplan_path(path: str | Path) -> None:
    """The checks that need no parsing: the format, and that the path is an existing file."""
    path = Path(path)
    if path.suffix.lower() not in SUPPORTED_FORMATS:
        if path.is_dir():
            raise SceneError(f"{path} is a directory, not a mesh file: give the floor plan file in it")
        raise SceneError(
            f"unsupported floorplan format '{path.suffix}' ({path.name}): convert it to one of "
            f"{', '.join(sorted(SUPPORTED_FORMATS))}"
        )
    if path.is_dir():
        raise SceneError(f"{path} is a directory, not a mesh file: give the floor plan file in it")
    if not path.exists():
        raise SceneError(f"floorplan mesh {path} not found: check the path")
    if not path.is_file():
        raise SceneError(f"{path} is not a regular file: give the floor plan mesh file")
    if path.stat().st_size == 0:
        raise SceneError(f"floorplan mesh {path.name} is an empty file (0 bytes): export it again")


def canonical_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Quantise vertices to MESH_QUANTUM (floor surface at z = 0: see `_floor_level`), merge equal ones,
    drop degenerate and repeated faces, and sort: one bit-exact mesh whatever format or unit the geometry
    came in."""
    q = np.round(np.asarray(mesh.vertices, dtype=np.float64) / MESH_QUANTUM).astype(np.int64)
    q[:, 2] -= q[:, 2].min()
    unique, inverse = np.unique(q, axis=0, return_inverse=True)
    faces = inverse.reshape(-1)[np.asarray(mesh.faces, dtype=np.int64)]
    a, b, c = (unique[faces[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    keep = cross.any(axis=1)  # exact in integers: zero area -> dropped
    faces, a, b, c, cross = faces[keep], a[keep], b[keep], c[keep], cross[keep]
    floor = _floor_level(a, b, c, cross, unique)
    if floor:
        unique = unique - np.array([0, 0, floor], dtype=np.int64)  # a uniform shift keeps the sort
    # Rotate each face to start at its smallest index (winding kept), then sort and deduplicate.
    first = np.argmin(faces, axis=1)[:, None]
    faces = np.unique(np.take_along_axis(faces, (first + np.arange(3)) % 3, axis=1), axis=0)
    used, faces = np.unique(faces, return_inverse=True)
    return trimesh.Trimesh(
        vertices=unique[used] * MESH_QUANTUM, faces=faces.reshape(-1, 3).astype(np.int64), process=False
    )


def _floor_level(a, b, c, cross, vertices) -> int:
    """The floor's height (quantised units above the lowest point): the highest horizontal level within
    _FLOOR_SEARCH_HEIGHT of the bottom whose faces cover at least _FLOOR_MIN_COVER of the plan's
    bounding box (a floor slab's top, not its underside), else 0 (no floor: walls start at the bottom).

    The slice heights and obstacle heights count from the floor, so a 0.5 m slab or foundation under
    the floor must not be sliced as if it were furniture filling the whole house."""
    flat = (a[:, 2] == b[:, 2]) & (b[:, 2] == c[:, 2])
    flat &= a[:, 2] <= round(_FLOOR_SEARCH_HEIGHT / MESH_QUANTUM)
    if not flat.any():
        return 0
    span = vertices[:, :2].max(axis=0) - vertices[:, :2].min(axis=0)
    levels, where = np.unique(a[flat, 2], return_inverse=True)
    area2 = np.bincount(where, weights=np.abs(cross[flat, 2]).astype(np.float64))  # twice the area
    covering = levels[area2 >= 2.0 * _FLOOR_MIN_COVER * float(span[0]) * float(span[1])]
    return int(covering.max()) if len(covering) else 0


def check_orientation_and_units(mesh: trimesh.Trimesh, name: str, axis: str, scale: float) -> None:
    """Reject a mesh that lies on its side (taller than its footprint is wide) or is too tall for
    one storey when another up axis and/or unit makes it a plausible house; the message names them."""
    ex, ey, h = (float(v) for v in mesh.bounds[1] - mesh.bounds[0])
    lying, tall = h > min(ex, ey), h > _MAX_STOREY_HEIGHT
    if not (lying or tall):
        return
    other = "y" if axis == "z" else "z"
    fixes = []
    if lying:
        fixes.append((f"{other.upper()}-up", f"--up-axis {other}", (ex, h, ey), _AXIS_HEIGHT_RANGE))
    for unit, metres in _UNITS.items():
        fixes.append(
            (f"in {unit}", f"--scale {scale * metres:g}", (ex * metres, ey * metres, h * metres), None)
        )
        if lying:
            flip = (ex * metres, h * metres, ey * metres)
            fixes.append(
                (
                    f"{other.upper()}-up and in {unit}",
                    f"--up-axis {other} --scale {scale * metres:g}",
                    flip,
                    None,
                )
            )
    for looks, flags, (fx, fy, fh), heights in fixes:
        lo, hi = heights or _UNIT_HEIGHT_RANGE
        if lo <= fh <= hi and fh <= min(fx, fy) and (heights or min(fx, fy) >= _MIN_PLAN_SIDE):
            raise SceneError(
                f"floorplan mesh {name} is {h:.1f} m tall on a {ex:.1f} x {ey:.1f} m footprint: it looks "
                f"{looks}: pass {flags}"
            )
    if h > _SUSPICIOUS_HEIGHT:
        raise SceneError(
            f"floorplan mesh {name} is {h:.1f} m tall: it is probably not in metres "
            "(pass e.g. --scale 0.01 for centimetres) or not Z-up (--up-axis y)"
        )


def _sniff(path: Path) -> str:
    """ "text" or "binary", from the first bytes."""
    head = _head(path)
    if b"\0" in head:
        return "binary"
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:
        # A multi-byte character cut at the end of the sample is still text.
        if exc.start < len(head) - 4:
            return "binary"
    return "text"


def _head(path: Path) -> bytes:
    with path.open("rb") as f:
        return f.read(_SNIFF_BYTES)


def _looks_like_text_format(path: Path) -> bool:
    """Whether a text file starts the way its format's text form does (GLB is never text)."""
    signature = _TEXT_SIGNATURE.get(path.suffix.lower())
    if signature is None:
        return False
    return _head(path).decode("utf-8", errors="replace").lstrip().lower().startswith(signature)


def _vertex_count(scene) -> int:
    return sum(len(getattr(g, "vertices", ())) for g in getattr(scene, "geometry", {}).values())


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
