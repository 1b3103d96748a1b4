"""InLoc's dense model: the scans' coloured points projected with a z-buffer, for PV.

The tiny building is written in InLoc's layout (its cutouts are InLoc's: 60° field of view,
yaws around scan positions), with one `.ptx.mat` scan per scan position made of its cutouts'
coloured points and a different alignment per scan, so a wrong scan or alignment shows."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from scipy.io import savemat
from scipy.spatial.transform import Rotation

from core.pose import Pose, pose_error, read_poses
from pipeline.cli import main as cli
from pipeline.datasets import load_dataset
from verification import verify
from verification.densepv import DensePV, confs
from verification.model import DenseModelError
from verification.pointcloud import PointCloudRenderer, read_ptx_mat

from .writers import write_inloc, write_refposes


def p_after_of(floor: str, scan: str) -> np.ndarray:
    k = int(scan) + 10 * int(floor[1:])
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_euler("xyz", [2, -1, 25 * k], degrees=True).as_matrix()
    matrix[:3, 3] = [3.0 * k, -2.0, 0.5 + 0.1 * k]
    return matrix


@pytest.fixture(scope="module")
def inloc_scene(tiny_dataset, mesh_renderer, tmp_path_factory):
    root = tmp_path_factory.mktemp("inloc-pv") / "InLoc"
    truth = write_inloc(tiny_dataset, root, mesh_renderer, p_after_of)
    write_refposes(root / "DUC_refposes_all.mat", truth)
    return root, truth


def test_scan_projection_reproduces_a_cutout(inloc_scene):
    root, _ = inloc_scene
    data = load_dataset(root)
    name = data.database_names()[7]
    renderer = PointCloudRenderer(*read_ptx_mat(*data.scan_for(name)))
    camera = data.database_camera(name).scaled(0.5)
    color, depth = renderer.render(camera, data.database_pose(name))
    valid = depth > 0
    assert valid.mean() > 0.95
    image = data.database_image(name)
    small = image[::2, ::2].astype(float)  # nearest pixels of the half-size grid
    assert np.median(np.abs(color[valid].astype(float) - small[valid])) < 12
    truth = data.database_pose(name).transform(data.database_xyz(name)[1::2, 1::2])[..., 2]
    both = valid & np.isfinite(truth)
    assert np.median(np.abs(depth[both] - truth[both])) < 0.02


def test_pv_on_the_scan_prefers_the_true_pose(inloc_scene):
    root, truth = inloc_scene
    data = load_dataset(root)
    """Among the queries that see a good part of their nearest scan (not those of the
    unmapped wing), the true pose outscores poses turned by 10° or moved by 0.5 m."""
    pv = DensePV(**confs["fast"])
    seen = wins = 0
    for query in sorted(truth):
        pose = truth[query]
        db = min(data.database_names(),
                 key=lambda n: np.linalg.norm(data.database_pose(n).center - pose.center))
        renderer = PointCloudRenderer(*read_ptx_mat(*data.scan_for(db)))
        image, camera = data.query_image(query), data.query_camera(query)
        at_truth = pv.score(image, camera, pose, renderer)
        if at_truth.valid_fraction < 0.3:
            continue
        turned = Pose(Rotation.from_euler("y", 10, degrees=True).as_matrix() @ pose.R, pose.t)
        moved = Pose.from_center(pose.R, pose.center + [0.5, 0.0, 0.0])
        seen += 1
        wins += all(at_truth.score > pv.score(image, camera, p, renderer).score
                    for p in (turned, moved))
    assert seen >= 5 and wins >= seen - 1


@pytest.mark.slow
def test_localize_with_pv_on_inloc_renders_the_scans(inloc_scene, tmp_path, monkeypatch):
    root, truth = inloc_scene
    run = tmp_path / "run"
    reads = []

    def counted(path, p_after=None):
        reads.append(path)
        return read_ptx_mat(path, p_after)

    monkeypatch.setattr(verify, "read_ptx_mat", counted)
    assert cli(["-q", "localize", str(root), "--out", str(run), "--pv", "--pv-conf",
                "fast"]) == 0
    assert reads and len(reads) == len(set(reads))  # the small scans all stay in memory

    def correct(path):
        poses = read_poses(path)
        errors = [pose_error(poses.get(q), truth[q]) for q in truth]
        return sum(t < 0.25 and r < 10 for t, r in errors)

    by_pv, by_inliers = correct(run / "results_pv.txt"), correct(run / "results_inliers.txt")
    assert by_pv >= len(truth) / 2 and by_pv >= by_inliers
    # the reference poses were read as ground truth: the metrics say the same
    accuracy = json.loads((run / "metrics.json").read_text())["accuracy"]
    assert accuracy["pv"]["0.25m_10deg"] == pytest.approx(by_pv / len(truth))
    assert accuracy["inliers"]["0.25m_10deg"] == pytest.approx(by_inliers / len(truth))
    assert read_poses(run / "submission.txt").keys() == read_poses(run / "results_pv.txt").keys()


def test_scan_model_renders_a_query_scan_by_scan_within_its_memory(inloc_scene):
    """Candidates are rendered grouped by scan (each scan read once per query, however they
    interleave), and past the memory budget only the scan in use stays loaded."""
    root, _ = inloc_scene
    data = load_dataset(root)
    by_scan = {}
    for name in data.database_names():
        by_scan.setdefault(data.scan_for(name)[0], []).append(name)
    (a1, a2), (b1, _) = list(by_scan.values())[0][:2], list(by_scan.values())[1][:2]
    cands = [type("C", (), {"db_name": n})() for n in (a1, b1, a2, b1)]
    model = verify.ScanModel(data, max_bytes=1)
    assert model.render_order(cands) == [0, 2, 1, 3]
    first = model.renderer_for(a1)
    assert model.renderer_for(a2) is first and len(model._loaded) == 1
    model.renderer_for(b1)
    assert list(model._loaded) == [data.scan_for(b1)[0]]  # a1's scan left: over the budget
    roomy = verify.ScanModel(data)
    for name in (a1, b1, a2):
        roomy.renderer_for(name)
    assert len(roomy._loaded) == 2


def test_inloc_without_scans_refuses_pv_before_any_work(tmp_path, capsys):
    root = tmp_path / "InLoc"
    (root / "database" / "cutouts" / "DUC1" / "000").mkdir(parents=True)
    (root / "database" / "cutouts" / "DUC1" / "000" / "DUC_cutout_000_0_0.jpg").write_bytes(b"")
    (root / "query" / "iphone7").mkdir(parents=True)
    run = tmp_path / "run"
    assert cli(["-q", "localize", str(root), "--out", str(run), "--pv"]) == 1
    assert "database/scans/<FLOOR>/<bldg>_scan_<scan>.ptx.mat" in capsys.readouterr().err
    assert not list(run.glob("features-*"))


def _cells(n=5):
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-3, 3, (n, 3))
    xyz[0] = 0.0  # a PTX "no return"
    rgb = rng.integers(0, 255, (n, 3))
    return xyz, rgb, [xyz[:, 0], xyz[:, 1], xyz[:, 2], np.ones(n), rgb[:, 0], rgb[:, 1],
                      rgb[:, 2]]


def test_ptx_mat_v5_and_v73_read_the_same(tmp_path):
    xyz, rgb, columns = _cells()
    cells = np.empty((1, 7), dtype=object)
    for k, column in enumerate(columns):
        cells[0, k] = column[:, None]
    savemat(tmp_path / "v5.ptx.mat", {"A": cells})
    with h5py.File(tmp_path / "v73.ptx.mat", "w") as h5:  # MATLAB's HDF5 layout of a cell
        refs = [h5.create_dataset(f"#refs#/{k}", data=column[None]).ref
                for k, column in enumerate(columns)]
        h5.create_dataset("A", data=np.array(refs, dtype=h5py.ref_dtype)[:, None])
    p_after = p_after_of("F0", "003")
    for name in ("v5.ptx.mat", "v73.ptx.mat"):
        points, colors = read_ptx_mat(tmp_path / name, p_after)
        np.testing.assert_allclose(points, xyz[1:] @ p_after[:3, :3].T + p_after[:3, 3],
                                   atol=1e-5)
        np.testing.assert_array_equal(colors, rgb[1:])


def test_bad_scans_are_named(tmp_path):
    with pytest.raises(DenseModelError, match=r"nothing.ptx.mat: scan is missing"):
        read_ptx_mat(tmp_path / "nothing.ptx.mat")
    (tmp_path / "junk.ptx.mat").write_bytes(b"MATLAB 5.0 MAT-file, but not really")
    with pytest.raises(DenseModelError, match=r"junk.ptx.mat: cannot read the scan"):
        read_ptx_mat(tmp_path / "junk.ptx.mat")
    cells = np.empty((1, 3), dtype=object)
    for k in range(3):
        cells[0, k] = np.zeros((4, 1))
    savemat(tmp_path / "short.ptx.mat", {"A": cells})
    with pytest.raises(DenseModelError, match=r"short.ptx.mat: the cell A has 3 cells"):
        read_ptx_mat(tmp_path / "short.ptx.mat")


def test_point_splat_keeps_the_nearest_point():
    from core.camera import Camera

    camera = Camera.pinhole(4, 4, 2.0)
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.0], [0.0, 0.0, 3.0], [0.0, 0.0, -1.0]])
    colors = np.array([[10, 10, 10], [20, 20, 20], [30, 30, 30], [40, 40, 40]])
    color, depth = PointCloudRenderer(points, colors).render(camera, Pose.identity())
    assert depth[2, 2] == 1.0 and (color[2, 2] == 20).all()
    assert (depth > 0).sum() == 1  # the point behind the camera is not drawn


@pytest.mark.parametrize("rows", [3, 4])
def test_reference_poses_are_read(inloc_scene, tmp_path, rows):
    from pipeline.datasets.inloc import read_refposes

    _, truth = inloc_scene
    path = tmp_path / "Refposes" / "DUC_refposes_all.mat"
    write_refposes(path, truth, rows=rows)
    poses = read_refposes(path)
    assert poses.keys() == truth.keys()
    for name, pose in poses.items():
        np.testing.assert_allclose(pose.matrix, truth[name].matrix, atol=1e-12)


def test_bad_reference_poses_are_named(tmp_path):
    from pipeline.datasets import DatasetError
    from pipeline.datasets.inloc import read_refposes

    bad = np.zeros((1, 1), dtype=[("queryname", object), ("P", object)])
    bad[0, 0] = ("IMG_0001.JPG", np.ones((2, 4)))
    savemat(tmp_path / "a.mat", {"DUC1_RefList": bad})
    with pytest.raises(DatasetError, match=r"a.mat: DUC1_RefList\(1\): P must be a finite"):
        read_refposes(tmp_path / "a.mat")
    savemat(tmp_path / "b.mat", {"something": np.ones(3)})
    with pytest.raises(DatasetError, match=r"b.mat: no \*_RefList"):
        read_refposes(tmp_path / "b.mat")
    (tmp_path / "c.mat").write_bytes(b"junk")
    with pytest.raises(DatasetError, match=r"c.mat: cannot read the reference poses"):
        read_refposes(tmp_path / "c.mat")
