"""Datasets behind one interface, so the localizer never knows which one it runs on."""

from __future__ import annotations

from pathlib import Path

from .aachen import Aachen, is_aachen
from .base import (
    Dataset,
    DatasetError,
    SomeQueries,
    WithoutDatabaseImages,
    depth_to_world,
    read_image,
)
from .cambridge import Cambridge, is_cambridge
from .colmap import ColmapModel, is_colmap
from .inloc import InLoc, is_inloc
from .layout import LayoutDataset
from .sevenscenes import SevenScenes, is_sevenscenes

FORMATS = ("synthetic", "trustloc", "7scenes", "inloc", "cambridge", "aachen", "colmap")
DETECTORS = (("7scenes", is_sevenscenes), ("inloc", is_inloc), ("cambridge", is_cambridge),
             ("aachen", is_aachen), ("colmap", is_colmap))
LOADERS = {"synthetic": LayoutDataset, "trustloc": LayoutDataset, "7scenes": SevenScenes,
           "inloc": InLoc, "cambridge": Cambridge, "aachen": Aachen, "colmap": ColmapModel}


def load_dataset(path: str | Path, format: str | None = None) -> Dataset:  # noqa: A002
    """Open a dataset folder; its format is detected unless `format` names it."""
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: dataset folder does not exist")
    if format is not None and format not in LOADERS:
        raise DatasetError(f"unknown dataset format {format!r}; supported: {', '.join(FORMATS)}")
    if format is None and (path / "dataset.json").is_file():
        format = "trustloc"  # noqa: A001
    if format is None:
        format = next((name for name, found in DETECTORS if found(path)), None)  # noqa: A001
    if format in LOADERS:
        return LOADERS[format](path)
    raise DatasetError(
        f"{path}: cannot tell the dataset format (no dataset.json, no 7-Scenes split files, "
        "no InLoc database/cutouts and query/iphone7, no Cambridge dataset_train.txt and "
        "dataset_test.txt, no Aachen images/images_upright, 3D-models and queries/, no COLMAP "
        "images/, sparse/ and queries_with_intrinsics.txt); "
        f"supported formats: {', '.join(FORMATS)}")


def open_dataset(path: str | Path, format: str | None = None,  # noqa: A002
                 queries: str | Path | None = None,
                 exclude_database: list[str] | None = None,
                 only: list[str] | None = None) -> Dataset:
    """The dataset a run localizes: `path` in its format, less the database images the user
    excluded, with the images of the folder `queries` as queries when given, and of its
    queries `only` those named, when given."""
    from .queryfolder import QueryFolder

    data = load_dataset(path, format)
    if exclude_database:
        data = WithoutDatabaseImages(data, list(exclude_database))
    if queries is not None:
        data = QueryFolder(data, queries)
    if only is not None:
        data = SomeQueries(data, list(only))
    return data


__all__ = ["Aachen", "Cambridge", "ColmapModel", "Dataset", "DatasetError", "InLoc",
           "LayoutDataset", "SevenScenes", "depth_to_world", "load_dataset", "open_dataset",
           "read_image"]
