"""The colour check (`--pv-conf colour`): colour agreement of a candidate's database RGB-D
with the query, against a sample-by-sample reference and on the tiny building's run."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.camera import Camera
from core.pose import Pose, pose_error
from localizer.candidate import read_candidates
from pipeline.cli import main as cli
from verification import verify
from verification.colour import ColourPV, chroma


def _chroma_of(rgb: np.ndarray) -> np.ndarray:
    rgb = rgb.astype(np.float64) + 1
    return rgb / rgb.sum()


def _reference(image: np.ndarray, camera: Camera, pose: Pose, xyz: np.ndarray,
               rgb: np.ndarray, max_gap: float, min_samples: int) -> float:
    """The share, one sample at a time: its pixel at the pose (rounded), if in front and in
    the image, agrees when its chroma is within `max_gap` (L1) of that pixel's."""
    seen = agree = 0
    for point, colour in zip(xyz, rgb, strict=True):
        x, y, z = pose.R @ point + pose.t
        if z <= 0.1:
            continue
        u, v = camera.project(np.array([[x, y, z]]))[0]
        col, row = int(np.rint(u)), int(np.rint(v))
        if not (0 <= col < camera.width and 0 <= row < camera.height):
            continue
        seen += 1
        q, d = _chroma_of(image[row, col]), _chroma_of(colour)
        agree += abs(q[0] - d[0]) + abs(q[1] - d[1]) < max_gap
    return 0.0 if seen < min_samples else agree / seen


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 60))
def test_colour_agreement_matches_a_sample_by_sample_reference(seed, samples):
    rng = np.random.default_rng(seed)
    camera = Camera("PINHOLE", 40, 30, np.array([30.0, 30.0, 20.0, 15.0]))
    image = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    image[:, :20] = image[0, 0]  # a flat half: samples that agree exactly
    pose = Pose(Rotation.from_rotvec(rng.normal(scale=0.2, size=3)).as_matrix(),
                rng.normal(scale=0.3, size=3))
    xyz = np.column_stack([rng.uniform(-2, 2, samples), rng.uniform(-1.5, 1.5, samples),
                           rng.uniform(0.05, 4, samples)])
    xyz[::3] *= -1  # behind the camera, where a sample in front would land in the image
    xyz[1::3, 2] /= 50  # closer than 0.1 m, ignored, most of them where the image is
    xyz[1::3, :2] /= 2000
    xyz = pose.inverse().transform(xyz)
    rgb = rng.integers(0, 256, (samples, 3), dtype=np.uint8)
    rgb[: samples // 2] = image[0, 0]
    pv = ColourPV(max_gap=0.03, min_samples=5)
    got = pv.score(image, camera, pose, (xyz, chroma(rgb))).score
    expected = _reference(image, camera, pose, xyz, rgb, 0.03, 5)
    # a projection within 1e-9 px of a half pixel may round either way: then only near
    assert got == pytest.approx(expected, abs=1.5 / max(samples, 1))


def test_right_poses_agree_and_the_check_chooses_better_than_the_inlier_count(
        tiny_dataset, tiny_run, tmp_path):
    """On the tiny building's run: right candidates (within 1 m, 10°) agree on most of their
    samples, the unmapped queries' most-inliers candidates on few, and the candidate with the
    best agreement is right for more queries than the one with the most inliers."""
    names = tiny_dataset.query_names()
    with h5py.File(tiny_run / "candidates.h5", "r") as h5:
        candidates = {q: read_candidates(h5, q) for q in names}
    scores, _ = verify.read_scores(verify.main(tiny_dataset, candidates, tmp_path,
                                               conf="colour"), names)

    def right(query, c) -> bool:
        t, r = pose_error(c.pose, tiny_dataset.query_pose(query))
        return t <= 1.0 and r <= 10.0

    posed = {q: [c for c in cs if c.pose is not None] for q, cs in candidates.items()}
    agreeing = [scores[q][c.rank] for q, cs in posed.items() for c in cs if right(q, c)]
    assert len(agreeing) > 20 and np.median(agreeing) > 0.8
    unmapped = [scores[q][max(posed[q], key=lambda c: c.num_inliers).rank]
                for q in tiny_dataset.unmapped_queries if posed[q]]
    assert unmapped and np.median(unmapped) < 0.3
    by_colour = sum(right(q, max(cs, key=lambda c: (scores[q][c.rank], c.num_inliers)))
                    for q, cs in posed.items() if cs)
    by_inliers = sum(right(q, max(cs, key=lambda c: c.num_inliers))
                     for q, cs in posed.items() if cs)
    assert by_colour > by_inliers


@pytest.fixture(scope="module")
def colour_run(tiny_building, tiny_run, tmp_path_factory):
    """`tiny_run` verified by the colour check (tests copy it, never change it)."""
    import shutil

    run = shutil.copytree(tiny_run, tmp_path_factory.mktemp("colour") / "run")
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run), "--pv",
                "--pv-conf", "colour"]) == 0
    return run


def test_localize_with_the_colour_check_and_a_dataset_without_depth(
        tiny_building, tiny_run, colour_run, aachen_scene, tmp_path, capsys):
    """`localize --pv --pv-conf colour` writes PV's choice without a dense model's render; a
    model trained on its scores is refused with DensePV's; on a dataset without database
    depth (an SfM map) it is refused before any work."""
    import shutil

    run = shutil.copytree(colour_run, tmp_path / "run")
    assert (run / "results_pv.txt").read_text().strip()
    info = json.loads((run / "run.json").read_text())
    assert (info["pv_mode"], info["pv_conf"]) == ("full", "colour")
    model = tmp_path / "colour.json"  # its PV feature is the colour check's share
    assert cli(["-q", "train", str(run), "--out", str(model), "--features", "full+pv"]) == 0
    again = ["-q", "localize", str(tiny_building), "--out", str(run), "--pv", "--model",
             str(model)]
    capsys.readouterr()
    assert cli(again) == 2  # DensePV's scores on another scale: refused before any work
    assert "learnt from --pv-conf colour scores; run with --pv-conf colour, not default" in \
        capsys.readouterr().err
    assert cli(again + ["--pv-conf", "colour"]) == 0
    dense = shutil.copytree(tiny_run, tmp_path / "dense")  # verified by DensePV
    assert cli(["-q", "localize", str(tiny_building), "--out", str(dense), "--pv"]) == 0
    for command in (["evaluate", str(dense), "--model", str(model), "--out",
                     str(tmp_path / "eval")],
                    ["inspect", str(dense), "--model", str(model), "--out",
                     str(tmp_path / "site")]):
        capsys.readouterr()
        assert cli(["-q", *command]) == 2, command
        assert "learnt from --pv-conf colour scores" in capsys.readouterr().err, command
    sfm = tmp_path / "sfm"
    assert cli(["-q", "localize", str(aachen_scene[0]), "--out", str(sfm), "--pv",
                "--pv-conf", "colour"]) != 0
    err = capsys.readouterr().err
    assert "--pv-conf colour needs the database images' depth" in err
    assert not sfm.exists() or not any(sfm.glob("features-*"))


def test_a_grey_query_is_scored_as_three_equal_channels():
    """A grey query (or database image) has no colour: the check scores it as three equal
    channels — grey samples agree with it, coloured ones do not — instead of failing."""
    camera = Camera("PINHOLE", 40, 30, np.array([30.0, 30.0, 20.0, 15.0]))
    grey = np.full((30, 40), 90, np.uint8)
    xyz = np.column_stack([np.linspace(-1, 1, 40), np.zeros(40), np.full(40, 2.0)])
    colours = np.zeros((40, 3), np.uint8)
    colours[:, :] = 200  # grey samples
    colours[:10] = (200, 40, 40)  # a quarter of them red
    pv = ColourPV(min_samples=5)
    (result,) = pv.score_all(grey, camera, [(Pose(np.eye(3), np.zeros(3)),
                                             (xyz, chroma(colours)))])
    assert result.score == pytest.approx(0.75)


def _green_share(rgb: np.ndarray) -> float | None:
    rgb = rgb.astype(int)
    green = ((rgb[..., 1] > 150) & (rgb[..., 0] < 110)).sum()
    red = ((rgb[..., 0] > 150) & (rgb[..., 1] < 110)).sum()
    return green / (green + red) if green + red else None


def test_the_inspection_site_shows_the_colour_check_of_a_colour_run(colour_run, tmp_path):
    """`inspect --pv` of a run verified by the colour check draws the check's samples (green
    where they agree, red where not) instead of DensePV's renders; the share of green in a
    candidate's drawing follows the run's colour score of it."""
    from pipeline.inspection import _ColourImages
    from pipeline.inspection import main as inspect
    from pipeline.runs import open_run, pv_scores, read_run_candidates

    inspect(colour_run, tmp_path / "site", pv=True, limit=3)
    images = tmp_path / "site" / "img"
    assert not list(images.rglob("*_render.jpg")) and not list(images.rglob("*_pv_error.png"))
    assert list(images.rglob("*_colour.jpg"))
    page = next((tmp_path / "site" / "q").glob("*.html")).read_text()
    assert "The colour check" in page and "_colour.jpg" in page
    dataset, _ = open_run(colour_run)
    names = dataset.query_names()[:8]
    candidates, scores = read_run_candidates(colour_run, names), pv_scores(colour_run, names)
    drawing = _ColourImages(dataset, "colour")
    pairs = []
    for name in names:
        posed = [c for c in candidates[name] if c.pose is not None]
        for c, (image, score) in zip(posed, drawing(name, dataset.query_image(name), posed),
                                     strict=True):
            assert score == pytest.approx(scores[name][c.rank])
            share = _green_share(image["colour"])
            if share is not None:
                pairs.append((score, share))
    score, share = np.array(pairs).T
    assert min(score) < 0.3 and max(score) > 0.8
    # dots drawn over each other (samples that land close) blur it a little
    assert np.median(np.abs(share - score)) < 0.05 and np.corrcoef(share, score)[0, 1] > 0.9


def test_benchmark_with_the_colour_check(tiny_building, colour_run, tmp_path):
    """`benchmark --pv --pv-conf colour` (on a copy of the colour run, which it resumes):
    the report names the check in its PV row, the metrics record it, and the site of the
    held-out queries draws the check's samples, no DensePV render."""
    import shutil

    out = tmp_path / "bench"
    shutil.copytree(colour_run, out / "run")
    assert cli(["-q", "benchmark", str(tiny_building), "--out", str(out), "--pv",
                "--pv-conf", "colour"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["pv_conf"] == "colour"
    assert "| with PV `colour` (PV vs γ with PV) |" in (out / "report.md").read_text()
    site = out / "site" / "img"
    assert list(site.rglob("*_colour.jpg")) and not list(site.rglob("*_render.jpg"))
