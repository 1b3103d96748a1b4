"""Write another dataset in Cambridge Landmarks' own layout (for the loader's tests)."""

from __future__ import annotations

from pathlib import Path

import cv2

HEADER = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"


def _line(name: str, pose) -> str:
    c, q = pose.center, pose.qvec
    return f"{name} " + " ".join(repr(float(v)) for v in (*c, *q))


def write_cambridge(dataset, root: Path, queries: list[str] | None = None) -> dict[str, str]:
    """Database images → seq1/, queries → seq2/ as PNG; returns {cambridge name: source name}.
    The NVM lists every image as .jpg (as the real one does) with its focal and k = 0."""
    root.mkdir(parents=True, exist_ok=True)
    renamed, train, test, nvm = {}, [], [], []
    sources = [("seq1", n, True) for n in dataset.database_names()]
    sources += [("seq2", n, False) for n in (queries or dataset.query_names())]
    for index, (seq, source, is_db) in enumerate(sources):
        name = f"{seq}/frame{index:05d}.png"
        image = dataset.database_image(source) if is_db else dataset.query_image(source)
        camera = dataset.database_camera(source) if is_db else dataset.query_camera(source)
        pose = dataset.database_pose(source) if is_db else dataset.query_pose(source)
        (root / seq).mkdir(exist_ok=True)
        cv2.imwrite(str(root / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        (train if is_db else test).append(_line(name, pose))
        c, q = pose.center, pose.qvec
        nvm.append(f"{name[:-4]}.jpg {camera.params[0]!r} " +
                   " ".join(repr(float(v)) for v in (*q, *c)) + " 0 0")
        renamed[name] = source
    (root / "dataset_train.txt").write_text(HEADER + "\n".join(train) + "\n")
    (root / "dataset_test.txt").write_text(HEADER + "\n".join(test) + "\n")
    (root / "reconstruction.nvm").write_text(
        f"NVM_V3\n\n{len(nvm)}\n" + "\n".join(nvm) + "\n\n0\n")
    return renamed
