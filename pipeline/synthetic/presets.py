"""The generator's versions and size presets: what the CLI lists, without importing the
generator itself (trimesh and the renderer take a second to import)."""

from __future__ import annotations

from dataclasses import dataclass

GENERATOR_VERSIONS = ("1", "2")
GENERATOR_VERSION = "2"  # the default; frozen once calibrated (see the README)


@dataclass(frozen=True)
class SizePreset:
    rooms_per_side: int
    yaws: int
    pitches: tuple[float, ...]
    scan_spacing: float
    num_queries: int
    width: int = 640
    height: int = 480


SIZES: dict[str, SizePreset] = {
    # ~96 database images at 320x240, 16 queries: renders in seconds, for unit tests
    "tiny": SizePreset(1, 8, (0.0,), 3.5, 16, 320, 240),
    # ~190 database images, 80 queries: quick end-to-end checks
    "small": SizePreset(2, 12, (0.0,), 4.0, 80),
    # ~400 database images, 200 queries: the demo
    "default": SizePreset(3, 12, (0.0,), 4.0, 200),
    # ~1500 database images (InLoc's 12 yaws x 3 pitches), 360 queries: the benchmark
    "large": SizePreset(4, 12, (-25.0, 0.0, 25.0), 4.0, 360),
}
