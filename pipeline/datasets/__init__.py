"""Datasets behind one interface, so the localizer never knows which one it runs on."""

from __future__ import annotations

from pathlib import Path

from .base import Dataset, DatasetError, depth_to_world, read_image
from .cambridge import Cambridge, is_cambridge
from .inloc import InLoc, is_inloc
from .layout import LayoutDataset
from .sevenscenes import SevenScenes, is_sevenscenes

FORMATS = ("synthetic", "trustloc", "7scenes", "inloc", "cambridge")


def load_dataset(path: str | Path, format: str | None = None) -> Dataset:  # noqa: A002
    """Open a dataset folder; its format is detected unless `format` names it."""
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path}: dataset folder does not exist")
    if format is None and (path / "dataset.json").is_file():
        format = "trustloc"  # noqa: A001
    elif format is None and is_sevenscenes(path):
        format = "7scenes"  # noqa: A001
    elif format is None and is_inloc(path):
        format = "inloc"  # noqa: A001
    elif format is None and is_cambridge(path):
        format = "cambridge"  # noqa: A001
    if format in ("synthetic", "trustloc"):
        return LayoutDataset(path)
    if format == "7scenes":
        return SevenScenes(path)
    if format == "inloc":
        return InLoc(path)
    if format == "cambridge":
        return Cambridge(path)
    raise DatasetError(
        f"{path}: cannot tell the dataset format (no dataset.json, no 7-Scenes split files, "
        "no InLoc database/cutouts and query/iphone7, no Cambridge dataset_train.txt and "
        "dataset_test.txt); "
        f"supported formats: {', '.join(FORMATS)}")


__all__ = ["Cambridge", "Dataset", "DatasetError", "InLoc", "LayoutDataset", "SevenScenes",
           "depth_to_world", "load_dataset", "read_image"]
