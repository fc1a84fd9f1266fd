"""Top-down preview of a house folder as PNG bytes (PIL; deterministic for the same inputs).

Walls are dark, furniture brown, navigable floor white, floor too close to obstacles grey, the
outside darker; doorways green (wide openings light green), closed outer doors orange; the robot
spawn red, human spawns blue;
a 1 m grid over the floor and a 1 m scale bar with the house name underneath.
`render_preview_with_legend` adds a key to those colours below (what `commnav scenes show` writes; the
house folder's own preview.png stays without it, as it is part of the house's content hash).
`render_topdown_state` draws the same plan with the robot and humans where they are now.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from commnav.scenes.config import HUMAN_RADIUS, ROBOT_RADIUS, WALL_THICKNESS
from commnav.scenes.navgrid import NavGrid

#: Preview width the pixel-per-cell factor aims for.
_TARGET_WIDTH = 800
_MAX_PIXELS_PER_CELL = 4
_FOOTER = 28
#: Box kind -> colour key; "door" boxes are closed outer doors (the world's edge on imports).
_BOX_COLOR = {"wall": "wall", "furniture": "furniture", "door": "closed_door"}
_COLORS = {
    "outside": (70, 72, 78),
    "floor": (205, 205, 200),
    "navigable": (250, 250, 247),
    "grid": (222, 226, 234),
    "wall": (38, 38, 44),
    "furniture": (150, 104, 68),
    "door": (40, 170, 80),
    "closed_door": (200, 120, 30),
    "outer": (200, 120, 30),
    "opening": (140, 215, 150),
    "robot": (220, 40, 40),
    "human": (40, 90, 220),
    "target": (250, 200, 40),
    "text": (20, 20, 20),
    "footer": (255, 255, 255),
}


def render_preview(folder: Path, meta: dict) -> bytes:
    """PNG bytes of the house in `folder` (its occupancy/navgrid files) described by `meta`."""
    occupancy = NavGrid.load(folder, "occupancy")
    nav = NavGrid.load(folder, "navgrid")
    image, to_px, ppc = _house_layer(occupancy, nav, meta)
    draw = ImageDraw.Draw(image)
    spawn = meta.get("spawn", {})
    if spawn:
        rx, ry, _ = spawn["robot"]
        _disc(draw, to_px(rx, ry), ROBOT_RADIUS / occupancy.resolution * ppc, _COLORS["robot"])
        for hx, hy in spawn.get("humans", []):
            _disc(draw, to_px(hx, hy), HUMAN_RADIUS / occupancy.resolution * ppc, _COLORS["human"])
    _footer(
        draw,
        image,
        occupancy.resolution,
        ppc,
        f"{meta.get('name', '')}  {meta.get('free_area', 0):.1f} m2 navigable",
    )
    buf = io.BytesIO()
    image.save(buf, format="PNG", optimize=False)
    return buf.getvalue()


#: The legend's entries: (colour key, label), in reading order; door kinds only when the house has one.
_LEGEND = (
    ("wall", "wall"),
    ("furniture", "furniture"),
    ("navigable", "navigable floor"),
    ("floor", "floor too close to obstacles"),
    ("outside", "outside"),
    ("door", "doorway"),
    ("opening", "wide opening"),
    ("outer", "outer door"),
    ("closed_door", "closed outer door"),
    ("robot", "robot spawn"),
    ("human", "human spawns"),
)
_DOOR_KEYS = ("door", "opening", "outer")
_SWATCH = 10
_LEGEND_ROW = 16


def legend_entries(meta: dict) -> list[tuple[str, str]]:
    """(colour key, label) of what the preview of `meta` can show: door kinds and closed doors only
    where the house has them, spawns only when it has spawns."""
    doors = {d.get("kind", "door") for d in meta.get("doors", [])}
    boxes = {b["kind"] for b in meta.get("boxes", [])}
    spawn = bool(meta.get("spawn"))
    out = []
    for key, label in _LEGEND:
        if key in _DOOR_KEYS and key not in doors:
            continue
        if key == "closed_door" and "door" not in boxes:
            continue
        if key in ("robot", "human") and not spawn:
            continue
        same = next((i for i, (k, _) in enumerate(out) if _COLORS[k] == _COLORS[key]), None)
        if same is None:
            out.append((key, label))
        else:  # one swatch per colour (open and closed outer doors share one)
            out[same] = (out[same][0], f"{out[same][1]} / {label}")
    return out


def render_preview_with_legend(folder: Path, meta: dict) -> bytes:
    """PNG bytes: `render_preview` with a colour key underneath (entries wrap to the image width)."""
    plan = Image.open(io.BytesIO(render_preview(folder, meta))).convert("RGB")
    font = ImageFont.load_default()
    entries = legend_entries(meta)
    probe = ImageDraw.Draw(plan)
    widths = [_SWATCH + 6 + int(probe.textlength(label, font=font)) + 14 for _, label in entries]
    rows, x = [[]], 8
    for entry, width in zip(entries, widths, strict=True):
        if rows[-1] and x + width > plan.width:
            rows.append([])
            x = 8
        rows[-1].append((entry, x))
        x += width
    image = Image.new("RGB", (plan.width, plan.height + len(rows) * _LEGEND_ROW + 6), _COLORS["footer"])
    image.paste(plan, (0, 0))
    draw = ImageDraw.Draw(image)
    for r, row in enumerate(rows):
        y = plan.height + 3 + r * _LEGEND_ROW
        for (key, label), x in row:
            box = [x, y + 2, x + _SWATCH, y + 2 + _SWATCH]
            draw.rectangle(box, fill=_COLORS[key], outline=_COLORS["text"])
            draw.text((x + _SWATCH + 6, y + 1), label, fill=_COLORS["text"], font=font)
    buf = io.BytesIO()
    image.save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def render_topdown_state(scene, robot_pose, human_positions, target_index: int | None = None) -> np.ndarray:
    """RGB (H, W, 3) uint8 top-down view of a loaded house (`catalog.SceneAsset`) with the robot at
    `robot_pose` (x, y, yaw; heading drawn) and humans at `human_positions` (N, 2); the target (index
    `target_index`) is drawn filled. For `render_mode="rgb_array"`."""
    base, ppc = _cached_house_layer(scene)
    image = base.copy()
    draw = ImageDraw.Draw(image)
    res = scene.occupancy.resolution
    to_px = _to_px(scene.occupancy, ppc)
    for k, (hx, hy) in enumerate(np.asarray(human_positions, dtype=float).reshape(-1, 2)):
        centre, radius = to_px(hx, hy), HUMAN_RADIUS / res * ppc
        if k == target_index:
            x, y = centre
            draw.ellipse([x - radius, y - radius, x + radius, y + radius], fill=_COLORS["target"])
        _disc(draw, centre, radius, _COLORS["human"])
    x, y, yaw = (float(v) for v in np.asarray(robot_pose, dtype=float)[:3])
    radius = ROBOT_RADIUS / res * ppc
    _disc(draw, to_px(x, y), radius, _COLORS["robot"])
    nose = to_px(x + 2 * ROBOT_RADIUS * np.cos(yaw), y + 2 * ROBOT_RADIUS * np.sin(yaw))
    draw.line([to_px(x, y), nose], fill=_COLORS["robot"], width=3)
    return np.asarray(image)


_LAYER_CACHE: dict = {}
_LAYER_CACHE_SIZE = 8


def _cached_house_layer(scene) -> tuple[Image.Image, int]:
    key = (str(scene.folder), scene.meta.get("content_hash", ""))
    if key not in _LAYER_CACHE:
        if len(_LAYER_CACHE) >= _LAYER_CACHE_SIZE:
            _LAYER_CACHE.pop(next(iter(_LAYER_CACHE)))
        image, _, ppc = _house_layer(scene.occupancy, scene.navgrid, scene.meta)
        draw = ImageDraw.Draw(image)
        _footer(draw, image, scene.occupancy.resolution, ppc, scene.name)
        _LAYER_CACHE[key] = (image, ppc)
    return _LAYER_CACHE[key]


def _to_px(occupancy: NavGrid, ppc: int):
    h = occupancy.shape[0]
    res, (ox, oy) = occupancy.resolution, occupancy.origin

    def to_px(x: float, y: float) -> tuple[float, float]:
        return ((x - ox) / res * ppc, (h - (y - oy) / res) * ppc)

    return to_px


def _house_layer(occupancy: NavGrid, nav: NavGrid, meta: dict):
    """The static picture: floor, 1 m grid, boxes, doors; returns (image, world->pixel, pixels per cell)."""
    h, w = occupancy.shape
    ppc = int(np.clip(_TARGET_WIDTH // max(w, 1), 1, _MAX_PIXELS_PER_CELL))
    res = occupancy.resolution
    ox, oy = occupancy.origin

    base = np.empty((h, w, 3), dtype=np.uint8)
    base[:] = _COLORS["outside"]
    base[occupancy.free] = _COLORS["floor"]
    base[nav.free] = _COLORS["navigable"]
    # 1 m grid lines over the floor.
    cols = np.arange(w)
    rows = np.arange(h)
    on_x = np.floor((ox + (cols + 1) * res) + 1e-9) != np.floor((ox + cols * res) + 1e-9)
    on_y = np.floor((oy + (rows + 1) * res) + 1e-9) != np.floor((oy + rows * res) + 1e-9)
    grid = (on_y[:, None] | on_x[None, :]) & occupancy.free
    base[grid] = _COLORS["grid"]
    img_arr = np.repeat(np.repeat(base[::-1], ppc, axis=0), ppc, axis=1)  # row 0 = top = max y

    image = Image.new("RGB", (w * ppc, h * ppc + _FOOTER), _COLORS["footer"])
    image.paste(Image.fromarray(img_arr), (0, 0))
    draw = ImageDraw.Draw(image)
    px = _to_px(occupancy, ppc)
    for b in sorted(meta.get("boxes", []), key=lambda b: b["kind"] != "furniture"):  # walls drawn last
        (cx, cy, _), (hx, hy, _) = b["pos"], b["size"]
        x0, y0 = px(cx - hx, cy + hy)
        x1, y1 = px(cx + hx, cy - hy)
        draw.rectangle([x0, y0, x1 - 1, y1 - 1], fill=_COLORS[_BOX_COLOR[b["kind"]]])
    for door in meta.get("doors", []):
        cx, cy = door["center"]
        half = 0.5 * door["width"]
        a, b = (
            ((cx - half, cy), (cx + half, cy))
            if door["wall_axis"] == "x"
            else ((cx, cy - half), (cx, cy + half))
        )
        thick = max(2, int(round(WALL_THICKNESS / res * ppc)))
        draw.line([px(*a), px(*b)], fill=_COLORS[door.get("kind", "door")], width=thick)
    return image, px, ppc


def _footer(draw: ImageDraw.ImageDraw, image: Image.Image, res: float, ppc: int, label: str) -> None:
    """1 m scale bar and a label under the plan."""
    font = ImageFont.load_default()
    bar = 1.0 / res * ppc
    y = image.height - _FOOTER // 2
    draw.line([(8, y), (8 + bar, y)], fill=_COLORS["text"], width=3)
    draw.line([(8, y - 5), (8, y + 5)], fill=_COLORS["text"], width=2)
    draw.line([(8 + bar, y - 5), (8 + bar, y + 5)], fill=_COLORS["text"], width=2)
    draw.text((14 + bar, y - 6), "1 m", fill=_COLORS["text"], font=font)
    draw.text((60 + bar, y - 6), label, fill=_COLORS["text"], font=font)


def _disc(draw: ImageDraw.ImageDraw, centre: tuple[float, float], radius: float, color) -> None:
    x, y = centre
    draw.ellipse([x - radius, y - radius, x + radius, y + radius], outline=color, width=2)
    draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=color)
