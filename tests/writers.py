"""Write another dataset (the synthetic building) in the real benchmarks' own layouts, for the
loaders' tests: Cambridge Landmarks, a COLMAP model, Aachen Day-Night."""

from __future__ import annotations

from pathlib import Path

import cv2
import pycolmap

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


def _images(dataset, queries=None):
    """(name, image, camera, pose, is_db) of the database and the queries."""
    for name in dataset.database_names():
        yield (name, dataset.database_image(name), dataset.database_camera(name),
               dataset.database_pose(name), True)
    for name in queries or dataset.query_names():
        yield (name, dataset.query_image(name), dataset.query_camera(name),
               dataset.query_pose(name), False)


def _save(path: Path, image) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def write_colmap(dataset, root: Path, binary: bool = True) -> dict[str, str]:
    """images/ + sparse/0 (every image registered, queries included) + the query list;
    returns {name in the model: source name}."""
    reconstruction = pycolmap.Reconstruction()
    renamed, query_lines = {}, []
    for index, (source, image, camera, pose, is_db) in enumerate(_images(dataset), start=1):
        name = source if is_db else f"query/{source}"
        _save(root / "images" / name, image)
        colmap_camera = camera.to_pycolmap()
        colmap_camera.camera_id = index
        reconstruction.add_camera_with_trivial_rig(colmap_camera)
        reconstruction.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=index, image_id=index), pose.to_rigid3d())
        if not is_db:
            query_lines.append(camera.to_line(name))
        renamed[name] = source
    model = root / "sparse" / "0"
    model.mkdir(parents=True)
    (reconstruction.write_binary if binary else reconstruction.write_text)(str(model))
    (root / "queries_with_intrinsics.txt").write_text("\n".join(query_lines) + "\n")
    return renamed


def write_aachen(dataset, root: Path, intrinsics: bool = True) -> dict[str, str]:
    """images/images_upright/{db,query/day/milestone}, the NVM of the database, its
    intrinsics (optional) and the day query list; returns {Aachen name: source name}."""
    renamed, nvm, cameras, queries = {}, [], [], []
    for index, (source, image, camera, pose, is_db) in enumerate(_images(dataset)):
        name = f"db/{index}.jpg" if is_db else f"query/day/milestone/{index}.jpg"
        _save(root / "images" / "images_upright" / name, image)
        renamed[name] = source
        if is_db:
            c, q = pose.center, pose.qvec
            nvm.append(f"{name} {camera.params[0]!r} " +
                       " ".join(repr(float(v)) for v in (*q, *c)) + " 0 0")
            cameras.append(camera.to_line(name))
        else:
            queries.append(camera.to_line(name))
    models = root / "3D-models"
    models.mkdir(parents=True)
    (models / "aachen_cvpr2018_db.nvm").write_text(
        f"NVM_V3\n\n{len(nvm)}\n" + "\n".join(nvm) + "\n\n0\n")
    if intrinsics:
        (models / "database_intrinsics.txt").write_text("\n".join(cameras) + "\n")
    (root / "queries").mkdir()
    (root / "queries" / "day_time_queries_with_intrinsics.txt").write_text(
        "\n".join(queries) + "\n")
    return renamed


def write_inloc(dataset, root: Path, renderer, p_after_of) -> dict[str, object]:
    """InLoc's layout from a synthetic building whose cutouts are InLoc's (60° field of view,
    yaws around scan positions): cutouts with XYZcut in the scan's frame, alignments holding
    `p_after_of(floor, scan)`, one `.ptx.mat` scan per scan position made of its cutouts'
    coloured points, and the queries re-rendered with the iPhone 7 intrinsics InLoc assumes.
    Returns the queries' ground truth by InLoc name (InLoc itself publishes none)."""
    import numpy as np
    from scipy.io import savemat

    from pipeline.datasets.inloc import query_camera_for

    scans: dict[tuple[str, str], list] = {}
    for name in dataset.database_names():
        floor, scan, image = name.split("/")
        scan_from_floor = np.linalg.inv(p_after_of(floor, scan))
        target = root / "database" / "cutouts" / floor / scan / f"BLD_{image}"
        rgb = dataset.database_image(name)
        _save(target, rgb)
        world = dataset.database_xyz(name)
        xyz = world @ scan_from_floor[:3, :3].T + scan_from_floor[:3, 3]
        savemat(f"{target}.mat", {"XYZcut": xyz.astype(np.float32)})
        scans.setdefault((floor, scan), []).append((xyz.reshape(-1, 3), rgb.reshape(-1, 3)))
    for (floor, scan), parts in scans.items():
        xyz = np.concatenate([p[0] for p in parts])
        rgb = np.concatenate([p[1] for p in parts])
        keep = np.isfinite(xyz).all(axis=1)
        keep[1::2] = False  # every second point: still several per pixel at PV's resolution
        xyz, rgb = xyz[keep].astype(np.float32), rgb[keep]
        cells = np.empty((1, 7), dtype=object)
        for k in range(3):
            cells[0, k] = xyz[:, k:k + 1]
            cells[0, k + 4] = rgb[:, k:k + 1]
        cells[0, 3] = np.zeros((len(xyz), 1), np.uint8)
        path = root / "database" / "scans" / floor / f"BLD_scan_{scan}.ptx.mat"
        path.parent.mkdir(parents=True, exist_ok=True)
        savemat(path, {"A": cells})
        align = root / "database" / "alignments" / floor / "transformations" / (
            f"BLD_trans_{scan}.txt")
        align.parent.mkdir(parents=True, exist_ok=True)
        header = ["scan alignment", "", "", "", "", "", "P_after ="]
        rows = [" ".join(map(repr, r)) for r in p_after_of(floor, scan).tolist()]
        align.write_text("\n".join(header + rows) + "\n")
    truth = {}
    for index, name in enumerate(dataset.query_names()):
        source = dataset.query_camera(name)
        camera = query_camera_for(source.width, source.height)
        color, _ = renderer.render(camera, dataset.query_pose(name))
        query = f"IMG_{index:04d}.JPG"
        _save(root / "query" / "iphone7" / query, color)
        truth[query] = dataset.query_pose(name)
    return truth


def write_refposes(path: Path, truth: dict, floors: tuple[str, ...] = ("DUC1", "DUC2"),
                   rows: int = 3) -> None:
    """InLoc's `DUC_refposes_all.mat`: struct arrays `<floor>_RefList` with fields
    `queryname` and `P` = [R | t] (3×4, or 4×4 with `rows=4`), the queries split between
    the floors."""
    import numpy as np
    from scipy.io import savemat

    names = sorted(truth)
    lists = {}
    for k, floor in enumerate(floors):
        mine = names[k::len(floors)]
        records = np.zeros((1, len(mine)), dtype=[("queryname", object), ("P", object)])
        for i, name in enumerate(mine):
            records[0, i] = (name, truth[name].matrix[:rows])
        lists[f"{floor}_RefList"] = records
    path.parent.mkdir(parents=True, exist_ok=True)
    savemat(path, lists)
