"""A folder of query images (no ground truth) localized against another dataset's map.

Intrinsics come from `DIR/queries_with_intrinsics.txt` (`name MODEL w h params`); an image
missing there falls back to its EXIF focal length (35 mm equivalent, or focal length with
the sensor width), with a SIMPLE_PINHOLE camera centred on the image — and the fallback is
reported. An image with neither is an error naming it.
"""

from __future__ import annotations

import logging
from pathlib import Path

from PIL import Image

from core.camera import Camera

from .base import Dataset, DatasetError, MapWithQueries, read_image
from .layout import read_cameras

logger = logging.getLogger("pipeline")

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff"}
EXIF_FOCAL_35MM = 41989  # FocalLengthIn35mmFilm
EXIF_IFD = 0x8769


def exif_camera(path: Path) -> Camera | None:
    """A SIMPLE_PINHOLE camera from the image's EXIF 35 mm-equivalent focal length."""
    try:
        with Image.open(path) as img:
            width, height = img.size
            exif = img.getexif()
            focal_35 = exif.get_ifd(EXIF_IFD).get(EXIF_FOCAL_35MM) or exif.get(EXIF_FOCAL_35MM)
    except OSError as err:
        raise DatasetError(f"{path}: cannot read the image: {err}") from None
    if not focal_35:
        return None
    focal = float(focal_35) / 36.0 * max(width, height)  # 36 mm: the 35 mm frame's width
    return Camera("SIMPLE_PINHOLE", width, height, (focal, width / 2, height / 2))


class QueryFolder(MapWithQueries):
    """`map`'s database with the images of `folder` as queries."""

    def __init__(self, map_dataset: Dataset, folder: str | Path) -> None:
        super().__init__(map_dataset)
        self.folder = Path(folder)
        self.name = f"{self.map.name}+{self.folder.name}"
        if not self.folder.is_dir():
            raise DatasetError(f"{self.folder}: query folder does not exist")
        images = sorted(p.relative_to(self.folder).as_posix() for p in self.folder.rglob("*")
                        if p.suffix.lower() in IMAGE_SUFFIXES)
        if not images:
            raise DatasetError(f"{self.folder}: no query images ({', '.join(IMAGE_SUFFIXES)})")
        listed = self.folder / "queries_with_intrinsics.txt"
        self._cameras = read_cameras(listed) if listed.is_file() else {}
        fallback = []
        for name in images:
            if name in self._cameras:
                continue
            camera = exif_camera(self.folder / name)
            if camera is None:
                raise DatasetError(
                    f"{self.folder / name}: no intrinsics: list it in {listed} "
                    "('name MODEL w h params') or give it an EXIF focal length")
            self._cameras[name] = camera
            fallback.append(name)
        if fallback:
            logger.warning("%d queries use their EXIF focal length (no entry in %s): %s",
                           len(fallback), listed.name, ", ".join(fallback[:5])
                           + (" ..." if len(fallback) > 5 else ""))
        self._names = images

    def query_names(self) -> list[str]:
        return list(self._names)

    def query_camera(self, name: str) -> Camera:
        return self._cameras[name]

    def query_image(self, name: str):
        return read_image(self.folder / name, self._cameras[name])

    def query_files(self, name: str) -> list[Path]:
        return [self.folder / name]
