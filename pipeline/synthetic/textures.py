"""Procedural textures for the synthetic building, all made from a seeded generator.

Images are H×W×3 uint8 RGB. Posters also come from scikit-image's bundled sample images, which
ship inside the package (nothing is downloaded).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

PX_PER_M = 200  # texture resolution: 200 px per metre, ~1.5 texels per image pixel at 2 m

# scikit-image samples that are files inside the installed package
_SKIMAGE_POSTERS = (
    "astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg", "hubble_deep_field.jpg",
    "motorcycle_left.png", "ihc.png", "retina.jpg", "camera.png", "coins.png", "page.png",
    "text.png", "moon.png", "horse.png", "logo.png", "color.png", "clock_motion.png",
)


def _noise(rng: np.random.Generator, h: int, w: int, scale: float, amplitude: float) -> np.ndarray:
    """Smooth noise: white noise blurred at `scale` pixels, zero mean, std ≈ amplitude."""
    n = rng.standard_normal((h, w)).astype(np.float32)
    if scale > 0:
        n = ndimage.gaussian_filter(n, scale, mode="wrap")  # tileable
    std = n.std()
    return n * (amplitude / std if std > 0 else 0.0)


def _to_u8(img: np.ndarray) -> np.ndarray:
    rounded = np.rint(img)
    return np.clip(rounded, 0, 255, out=rounded).astype(np.uint8)


def _colorized(gray: np.ndarray, color: np.ndarray) -> np.ndarray:
    """`gray` tinted by `color` (0–255 per channel) as uint8 RGB. Channel by channel: the
    same products as `gray[..., None] * scale` (a broadcast over a last axis of 3 is numpy's
    slowest loop), in a quarter of the time."""
    scale = np.asarray(color, np.float32) / 255.0
    out = np.empty(gray.shape + (3,), np.uint8)
    for channel in range(3):
        out[..., channel] = _to_u8(gray * scale[channel])
    return out


def ceiling_tiles(rng: np.random.Generator, period_m: float = 2.4,
                  tile_m: float = 0.6) -> np.ndarray:
    """Suspended-ceiling tiles with a light panel: one period of a strongly repeating pattern."""
    size = int(period_m * PX_PER_M)
    tile = int(tile_m * PX_PER_M)
    img = np.full((size, size), 228.0, np.float32) + _noise(rng, size, size, 1.0, 6.0)
    for k in range(0, size + 1, tile):  # the grid of T-bars
        img[max(0, k - 3):k + 3, :] = 150.0
        img[:, max(0, k - 3):k + 3] = 150.0
    # pinhole dots of acoustic tiles, the same in every tile
    dots = rng.integers(8, tile - 8, size=(40, 2))
    for ty in range(0, size, tile):
        for tx in range(0, size, tile):
            for dy, dx in dots:
                cv2.circle(img, (tx + int(dx), ty + int(dy)), 2, 185.0, -1)
    # a luminous panel covering two tiles, with a frame and louvres
    y0, x0 = tile + 6, 6
    y1, x1 = 2 * tile - 6, 2 * tile - 6
    img[y0:y1, x0:x1] = 252.0
    cv2.rectangle(img, (x0, y0), (x1, y1), 120.0, 5)
    for x in range(x0 + 20, x1 - 10, 24):
        img[y0 + 6:y1 - 6, x:x + 3] = 205.0
    rgb = np.stack([img, img, img * 0.98], axis=-1)
    return _to_u8(rgb)


def carpet(rng: np.random.Generator, color: np.ndarray, period_m: float = 1.0) -> np.ndarray:
    """Low-contrast carpet tile: fine noise over a faint repeating weave."""
    size = int(period_m * PX_PER_M)
    base = 0.75 + _noise(rng, size, size, 1.2, 0.08) + _noise(rng, size, size, 8.0, 0.05)
    yy, xx = np.mgrid[0:size, 0:size]
    base += 0.04 * np.sin(2 * np.pi * (xx + yy) / (size / 8))
    return _colorized(np.clip(base, 0, 1.3) * 255, color)


def floor_tiles(rng: np.random.Generator, color: np.ndarray, tile_m: float = 0.5,
                period_tiles: int = 8) -> np.ndarray:
    """Linoleum tiles for corridors: a period of 8×8 tiles, each with its own shade and
    speckle, so the floor repeats its grid every tile but its pixels only every 4 m."""
    tile = int(tile_m * PX_PER_M)
    size = period_tiles * tile
    img = 0.8 + _noise(rng, size, size, 0.8, 0.06)
    shades = rng.uniform(0.88, 1.0, size=(period_tiles, period_tiles)).astype(np.float32)
    img *= np.kron(shades, np.ones((tile, tile), np.float32))
    img[::tile, :] = 0.5
    img[:, ::tile] = 0.5
    return _colorized(img * 255, color)


def plain_wall(rng: np.random.Generator, color: np.ndarray, width_m: float = 2.0) -> np.ndarray:
    """A painted wall: nearly textureless."""
    w, h = int(width_m * PX_PER_M), int(3.0 * PX_PER_M)
    img = 1.0 + _noise(rng, h, w, 3.0, 0.015)
    return _colorized(img * 255, color)


def brick_wall(rng: np.random.Generator, color: np.ndarray, width_m: float = 6.0) -> np.ndarray:
    """Bricks with their own shades: the bond repeats, the pixels only every 6 m."""
    w, h = int(width_m * PX_PER_M), int(3.0 * PX_PER_M)
    bw, bh = int(0.24 * PX_PER_M), int(0.075 * PX_PER_M)
    img = np.zeros((h, w), np.float32) + 0.55  # mortar
    row = 0
    for y in range(0, h, bh):
        shift = (bw // 2) * (row % 2)
        for x in range(-shift, w, bw):
            shade = 0.8 + 0.15 * rng.standard_normal()
            cv2.rectangle(img, (x + 2, y + 2), (x + bw - 3, y + bh - 3), float(shade), -1)
        row += 1
    img += _noise(rng, h, w, 1.0, 0.05)
    return _colorized(np.clip(img, 0, 1.2) * 255, color)


def wood_panels(rng: np.random.Generator, color: np.ndarray, width_m: float = 4.8) -> np.ndarray:
    w, h = int(width_m * PX_PER_M), int(3.0 * PX_PER_M)
    xx = np.arange(w, dtype=np.float32)[None, :]
    yy = np.arange(h, dtype=np.float32)[:, None]
    panel = int(0.6 * PX_PER_M)
    phase = np.repeat(rng.uniform(0, 40, size=w // panel + 1), panel)[None, :w]  # per board
    grain = (0.85 + 0.08 * np.sin(xx / 3.0 + 4 * np.sin((yy + phase) / 40.0))
             + _noise(rng, h, w, 1.5, 0.04) + _noise(rng, h, w, 12.0, 0.05))
    grain[:, ::panel] = 0.45
    grain[int(0.9 * PX_PER_M)::int(1.2 * PX_PER_M), :] *= 0.7  # a rail at chair height
    return _colorized(np.clip(grain, 0, 1.2) * 255, color)


def wallpaper(rng: np.random.Generator, color: np.ndarray, width_m: float = 0.8) -> np.ndarray:
    """A repeating printed motif: strongly self-similar, a source of aliased matches."""
    w, h = int(width_m * PX_PER_M), int(3.0 * PX_PER_M)
    img = np.full((h, w), 0.9, np.float32) + _noise(rng, h, w, 1.0, 0.02)
    cell = int(0.2 * PX_PER_M)
    motif = rng.integers(3, cell - 3, size=(5, 2))
    for y in range(0, h, cell):
        for x in range(0, w, cell):
            for k, (dy, dx) in enumerate(motif):
                cv2.circle(img, (x + int(dx), y + int(dy)), 3 + k, 0.55, -1 if k % 2 else 2)
    return _colorized(img * 255, color)


WALL_STYLES = ("plain", "brick", "wood", "wallpaper")


def wall(style: str, rng: np.random.Generator, color: np.ndarray,
         plain_width_m: float = 2.0) -> np.ndarray:
    """A wall texture of `style`; painted walls `plain_width_m` wide before they repeat."""
    if style == "plain":
        return plain_wall(rng, color, plain_width_m)
    return {"brick": brick_wall, "wood": wood_panels, "wallpaper": wallpaper}[style](rng, color)


def procedural_poster(rng: np.random.Generator, width_px: int = 240,
                      height_px: int = 320) -> np.ndarray:
    """An abstract print: coloured shapes and a line of text, unique to its seed."""
    img = np.empty((height_px, width_px, 3), np.float32)
    img[:] = rng.uniform(60, 250, size=3)
    for _ in range(int(rng.integers(10, 25))):
        color = tuple(float(c) for c in rng.uniform(0, 255, size=3))
        kind = rng.integers(3)
        x, y = int(rng.integers(0, width_px)), int(rng.integers(0, height_px))
        size = int(rng.integers(10, width_px // 3))
        if kind == 0:
            cv2.circle(img, (x, y), size, color, -1)
        elif kind == 1:
            cv2.rectangle(img, (x, y), (x + size, y + int(rng.integers(10, 80))), color, -1)
        else:
            pts = rng.integers(0, [width_px, height_px], size=(3, 2)).astype(np.int32)
            cv2.fillPoly(img, [pts], color)
    letters = "ABCDEFGHJKLMNPRSTUVWXYZ0123456789"
    text = "".join(rng.choice(list(letters), size=6))
    img = _to_u8(img)
    cv2.putText(img, text, (10, height_px - 20), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (20, 20, 20), 2)
    img = img.astype(np.float32) + _noise(rng, height_px, width_px, 0.8, 4.0)[..., None]
    cv2.rectangle(img, (0, 0), (width_px - 1, height_px - 1), (30, 30, 30), 6)
    return _to_u8(img)


def sample_poster(index: int, max_side: int = 320) -> np.ndarray:
    """A scikit-image sample image (bundled in the package), framed, as a poster."""
    import skimage.data

    path = Path(skimage.data.__file__).parent / _SKIMAGE_POSTERS[index % len(_SKIMAGE_POSTERS)]
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"scikit-image sample {path} is missing or unreadable")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    scale = max_side / max(img.shape[:2])
    img = cv2.resize(img, (round(img.shape[1] * scale), round(img.shape[0] * scale)),
                     interpolation=cv2.INTER_AREA)
    return cv2.copyMakeBorder(img, 8, 8, 8, 8, cv2.BORDER_CONSTANT, value=(25, 25, 25))


def num_sample_posters() -> int:
    return len(_SKIMAGE_POSTERS)


def furniture(kind: str, rng: np.random.Generator) -> np.ndarray:
    """Textures for furniture boxes: wood, fabric, metal cabinets, bookshelves, cardboard."""
    size = int(1.0 * PX_PER_M)
    if kind == "bookshelf":
        img = np.full((size, size, 3), 90.0, np.float32)
        for shelf_y in range(0, size, size // 4):
            x = 4
            while x < size - 4:
                bw = int(rng.integers(6, 18))
                color = rng.uniform(30, 230, size=3)
                top = shelf_y + int(rng.integers(4, 14))
                cv2.rectangle(img, (x, top), (x + bw - 2, shelf_y + size // 4 - 4),
                              tuple(float(c) for c in color), -1)
                x += bw
            img[shelf_y:shelf_y + 4] = 60.0
        return _to_u8(img + _noise(rng, size, size, 0.8, 3.0)[..., None])
    if kind == "cabinet":
        img = np.full((size, size), 0.7, np.float32) + _noise(rng, size, size, 2.0, 0.02)
        for y in range(0, size, size // 3):
            cv2.rectangle(img, (6, y + 6), (size - 6, y + size // 3 - 6), 0.5, 2)
            cv2.rectangle(img, (size // 2 - 20, y + 16), (size // 2 + 20, y + 24), 0.3, -1)
        return _colorized(img * 255, rng.uniform(150, 230, size=3))
    if kind == "fabric":
        img = 0.8 + _noise(rng, size, size, 1.0, 0.1)
        return _colorized(np.clip(img, 0, 1.2) * 255, rng.uniform(60, 200, size=3))
    if kind == "cardboard":
        img = 0.8 + _noise(rng, size, size, 4.0, 0.05)
        img[size // 2 - 6:size // 2 + 6, :] = 0.6  # tape
        return _colorized(img * 255, np.array([190.0, 150.0, 100.0]))
    return wood_panels(rng, rng.uniform(140, 210, size=3) * np.array([1.0, 0.8, 0.6]), 1.0)[:size]


# -- generator version 2: fixtures that make the walls of one room differ ---------------------


def window_view(rng: np.random.Generator, width_m: float, height_m: float) -> np.ndarray:
    """A window: a frame with mullions (the same in every window) around a view outside
    (sky, facades with their own window grids, trees) that is this window's own."""
    w, h = int(width_m * PX_PER_M), int(height_m * PX_PER_M)
    sky = np.linspace(rng.uniform(150, 200), rng.uniform(220, 250), h, dtype=np.float32)
    img = np.repeat(sky[:, None], w, axis=1)[..., None] * np.array([0.8, 0.9, 1.0], np.float32)
    horizon = int(h * rng.uniform(0.35, 0.65))
    x = 0
    while x < w:  # facades across the street
        bw, top = int(rng.integers(w // 8, w // 3)), int(rng.integers(h // 10, horizon))
        color = rng.uniform(70, 200, size=3)
        cv2.rectangle(img, (x, top), (x + bw, h), tuple(float(c) for c in color), -1)
        cell = int(rng.integers(14, 30))
        for wy in range(top + 6, h - 8, cell):
            for wx in range(x + 6, x + bw - 10, cell):
                cv2.rectangle(img, (wx, wy), (wx + cell // 2, wy + cell // 2),
                              tuple(float(c) * 0.45 for c in color), -1)
        x += bw + int(rng.integers(0, 12))
    for _ in range(int(rng.integers(0, 4))):  # trees
        cx, cy = int(rng.integers(0, w)), int(rng.integers(horizon, h))
        cv2.circle(img, (cx, cy), int(rng.integers(15, 45)),
                   tuple(float(c) for c in rng.uniform([30, 80, 30], [80, 140, 70])), -1)
    img += _noise(rng, h, w, 1.0, 3.0)[..., None]
    frame = (235.0, 235.0, 230.0)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), frame, 10)
    cv2.line(img, (w // 2, 0), (w // 2, h), frame, 8)
    cv2.line(img, (0, int(h * 0.3)), (w, int(h * 0.3)), frame, 6)
    return _to_u8(img)


def whiteboard(rng: np.random.Generator, width_m: float, height_m: float) -> np.ndarray:
    """A whiteboard in an aluminium frame with its own marker sketches and words."""
    w, h = int(width_m * PX_PER_M), int(height_m * PX_PER_M)
    img = np.full((h, w, 3), 244.0, np.float32) + _noise(rng, h, w, 6.0, 2.0)[..., None]
    inks = ((30.0, 30.0, 40.0), (40.0, 60.0, 170.0), (170.0, 40.0, 40.0), (30.0, 130.0, 60.0))
    for _ in range(int(rng.integers(4, 9))):
        ink = inks[int(rng.integers(len(inks)))]
        pts = np.cumsum(rng.normal(0, 25, size=(int(rng.integers(3, 8)), 2)), axis=0)
        pts += rng.uniform([0.1 * w, 0.1 * h], [0.9 * w, 0.9 * h])
        cv2.polylines(img, [pts.astype(np.int32)], bool(rng.random() < 0.3), ink, 3)
    letters = "ABCDEFGHKLMNPRSTUVWXYZ0123456789+=-"
    img = _to_u8(img)  # putText draws on 8-bit images only
    for _ in range(int(rng.integers(2, 6))):
        text = "".join(rng.choice(list(letters), size=int(rng.integers(3, 9))))
        org = (int(rng.integers(10, max(11, w - 200))), int(rng.integers(30, h - 10)))
        cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.7, 1.3)),
                    inks[int(rng.integers(len(inks)))], 2)
    cv2.rectangle(img, (0, 0), (w - 1, h - 1), (170, 172, 175), 8)
    return img


def radiator(rng: np.random.Generator, width_m: float = 1.0, height_m: float = 0.6) -> np.ndarray:
    """A panel radiator: vertical fins, the same everywhere in the building."""
    w, h = int(width_m * PX_PER_M), int(height_m * PX_PER_M)
    img = np.full((h, w), 0.88, np.float32) + _noise(rng, h, w, 1.0, 0.01)
    for x in range(0, w, 10):
        img[:, x:x + 3] = 0.62
    img[:8], img[-8:] = 0.7, 0.7
    return _colorized(img * 255, np.array([235.0, 235.0, 228.0]))


def ceiling_tiles_v2(rng: np.random.Generator, period_m: float = 2.4,
                     tile_m: float = 0.6) -> np.ndarray:
    """Version 2's ceiling: version 1's tiles and light panel, plus an air vent with
    concentric louvres and sprinkler heads in every period — more structure that repeats
    exactly every 2.4 m all over the building (InLoc's ceilings, the paper's Fig. 1)."""
    img = ceiling_tiles(rng, period_m, tile_m).astype(np.float32)
    tile = int(tile_m * PX_PER_M)
    size = img.shape[0]
    # fissured acoustic tiles: the same dark strokes in every tile, in contrast
    strokes = rng.integers(10, tile - 10, size=(14, 4))
    for ty in range(0, size, tile):
        for tx in range(0, size, tile):
            if (ty, tx) in ((tile, 0), (tile, tile), (2 * tile, 2 * tile)):
                continue  # the light panel's two tiles and the vent's
            for x0, y0, x1, y1 in strokes:
                x1, y1 = x0 + (x1 - x0) // 4, y0 + (y1 - y0) // 4
                cv2.line(img, (tx + int(x0), ty + int(y0)), (tx + int(x1), ty + int(y1)),
                         (150.0, 150.0, 148.0), 3)
    for k in range(0, size + 1, tile):  # darker T-bars
        img[max(0, k - 3):k + 3, :] = 110.0
        img[:, max(0, k - 3):k + 3] = 110.0
    # the light panel in high contrast, as a lit panel is against its frame and louvres
    py0, px0, py1, px1 = tile + 6, 6, 2 * tile - 6, 2 * tile - 6
    cv2.rectangle(img, (px0, py0), (px1, py1), (70.0, 70.0, 70.0), 9)
    for x in range(px0 + 20, px1 - 10, 24):
        img[py0 + 9:py1 - 9, x:x + 4] = 150.0
    y0, x0 = 2 * tile + 8, 2 * tile + 8
    side = tile - 16
    img[y0:y0 + side, x0:x0 + side] = 215.0
    for k in range(4, side // 2 - 4, 10):
        cv2.rectangle(img, (x0 + k, y0 + k), (x0 + side - 1 - k, y0 + side - 1 - k),
                      (110.0, 110.0, 108.0), 3)
    for cy, cx in ((tile // 2, 3 * tile + tile // 2), (3 * tile + tile // 2, tile // 2)):
        cv2.circle(img, (cx, cy), 9, (90.0, 90.0, 90.0), -1)
        cv2.circle(img, (cx, cy), 16, (160.0, 160.0, 160.0), 2)
    return _to_u8(img)
