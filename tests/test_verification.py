"""Pose verification: DensePV on renders of the tiny building, and its failure modes."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.camera import Camera
from core.pose import Pose
from localizer.features import _orientation_channels
from pipeline.cli import main as cli
from verification.densepv import DensePV, dense_sift
from verification.model import DenseModelError, load_mesh
from verification.render import NEAR_M, Renderer, box_corners, boxes_in_view


@pytest.fixture(scope="module")
def densepv(mesh_renderer):
    """DensePV at 320 px and the renderer of the tiny building's mesh."""
    pv = DensePV(width=320)
    return lambda image, camera, pose: pv.score(image, camera, pose, mesh_renderer)


def test_ground_truth_beats_perturbed_poses(tiny_dataset, densepv):
    wins = 0
    names = [q for q in tiny_dataset.query_names() if q not in tiny_dataset.unmapped_queries]
    for name in names[:6]:
        image, camera, truth = (tiny_dataset.query_image(name), tiny_dataset.query_camera(name),
                                tiny_dataset.query_pose(name))
        at_truth = densepv(image, camera, truth)
        assert at_truth.score > 0 and at_truth.error_map is not None
        perturbed = [Pose(truth.R, truth.t + d) for d in np.eye(3) * 0.5] + [
            Pose(Rotation.from_euler(axis, 10, degrees=True).as_matrix() @ truth.R, truth.t)
            for axis in "xyz"]
        scores = [densepv(image, camera, p).score for p in perturbed]
        wins += at_truth.score > max(scores)
    assert wins == 6


def test_query_descriptors_computed_once_give_the_same_scores(tiny_dataset, mesh_renderer):
    pv = DensePV(width=160)
    name = tiny_dataset.query_names()[0]
    image, camera, truth = (tiny_dataset.query_image(name), tiny_dataset.query_camera(name),
                            tiny_dataset.query_pose(name))
    described = pv.query_descriptors(image, camera)
    for pose in (truth, Pose(truth.R, truth.t + 0.3)):
        alone = pv.score(image, camera, pose, mesh_renderer)
        reused = pv.score(image, camera, pose, mesh_renderer, described)
        assert alone.score == reused.score > 0
        np.testing.assert_array_equal(alone.error_map, reused.error_map)


def test_overlapped_scoring_of_a_query_gives_the_results_one_by_one(tiny_dataset,
                                                                     mesh_renderer):
    pv = DensePV(width=160)
    name = tiny_dataset.query_names()[1]
    image, camera, truth = (tiny_dataset.query_image(name), tiny_dataset.query_camera(name),
                            tiny_dataset.query_pose(name))
    away = Pose(truth.R, truth.t + [0.0, 0.0, 500.0])  # nothing of the building in view
    poses = [truth, None, Pose(truth.R, truth.t + 0.3), away, truth]
    alone = [pv.score(image, camera, p, mesh_renderer if p else None) for p in poses]
    together = pv.score_all(image, camera, ((p, mesh_renderer if p else None) for p in poses))
    assert [r.score for r in together] == [r.score for r in alone]
    assert [r.reason for r in together] == [r.reason for r in alone]
    for a, b in zip(alone, together, strict=True):
        np.testing.assert_array_equal(a.error_map, b.error_map)
    assert alone[0].score > alone[2].score > 0 and alone[1].score == alone[3].score == 0


def test_frustum_culling_draws_fewer_meshes_and_the_same_pixels(tiny_dataset, mesh_renderer):
    everything = Renderer(load_mesh(tiny_dataset.dense_model), cull=False)
    camera = tiny_dataset.query_camera(tiny_dataset.query_names()[0]).scaled(0.5)
    drawn = []
    try:
        for name in tiny_dataset.database_names()[::7] + tiny_dataset.query_names()[:4]:
            pose = tiny_dataset.database_pose(name) if name in tiny_dataset.database_names() \
                else tiny_dataset.query_pose(name)
            culled, full = mesh_renderer.render(camera, pose), everything.render(camera, pose)
            drawn.append(mesh_renderer.drawn)
            assert everything.drawn == len(mesh_renderer._meshes)
            np.testing.assert_array_equal(culled[0], full[0])
            np.testing.assert_array_equal(culled[1], full[1])
    finally:
        everything.close()
    assert max(drawn) < len(mesh_renderer._meshes) and min(drawn) > 0


def _forget_kept_state(renderer: Renderer) -> None:
    """Drop what the renderer keeps between frames (uniform values, programs per primitive,
    the mesh order, the context's state, the nodes' poses, the camera node), so the next frame
    sets and builds everything anew."""
    gl = renderer._renderer._renderer
    for program in gl._program_cache._program_cache.values():
        program.__dict__.pop("_trustloc_values", None)
    gl.__dict__.pop("_trustloc_programs", None)
    gl.__dict__.pop("_trustloc_context", None)
    renderer.scene.__dict__.pop("_trustloc_sorted", None)
    renderer.scene.__dict__.pop("_trustloc_poses", None)
    renderer.scene.remove_node(renderer._camera_node)
    renderer._camera_node = None


def _zoomed(camera: Camera, factor: float) -> Camera:
    (fx, fy), (cx, cy) = camera.focal_lengths, camera.principal_point
    return Camera("PINHOLE", camera.width, camera.height, (fx * factor, fy * factor, cx, cy))


def test_state_kept_between_frames_gives_the_pixels_of_setting_it_anew(tiny_dataset):
    """Frames of varied poses, shading (flat, lit, depth only) and focal lengths drawn one
    after another equal the same frames drawn with nothing kept from the frame before (a
    new image size makes a new GL context: once, half-way)."""
    names = tiny_dataset.database_names()[::7]
    camera = tiny_dataset.query_camera(tiny_dataset.query_names()[0]).scaled(0.25)
    frames = [(tiny_dataset.database_pose(n),
               camera.scaled(2.0) if i >= len(names) // 2 else
               _zoomed(camera, 1.0 + 0.1 * (i % 2)),
               {"flat": i % 3 == 0, "depth_only": i % 3 == 2}) for i, n in enumerate(names)]
    with Renderer(load_mesh(tiny_dataset.dense_model)) as kept, \
            Renderer(load_mesh(tiny_dataset.dense_model)) as anew:
        for pose, cam, flags in frames:
            if anew._camera_node is not None:
                _forget_kept_state(anew)
            color, depth = kept.render(cam, pose, **flags)
            reference_color, reference_depth = anew.render(cam, pose, **flags)
            assert (color is None) == flags["depth_only"] and (depth > 0).any()
            np.testing.assert_array_equal(depth, reference_depth)
            if color is not None:
                np.testing.assert_array_equal(color, reference_color)


def test_meshes_added_and_removed_between_frames_are_drawn_as_in_a_new_renderer(tiny_dataset):
    """What the renderer keeps between frames follows the scene's meshes: a box added in
    view appears (as in a renderer built with it), and is gone again once removed."""
    import trimesh

    name = tiny_dataset.query_names()[0]
    pose, camera = tiny_dataset.query_pose(name), tiny_dataset.query_camera(name).scaled(0.25)
    box = trimesh.creation.box((0.3, 0.3, 0.3))
    box.apply_translation(pose.center + 1.5 * pose.R[2])  # 1.5 m in front of the camera
    mesh = load_mesh(tiny_dataset.dense_model)
    with Renderer(mesh) as kept, Renderer(mesh + [box.copy()]) as with_box:
        before = kept.render(camera, pose, flat=True)
        kept.add_meshes([box.copy()])
        added = kept.render(camera, pose, flat=True)
        kept.clear_extra()
        removed = kept.render(camera, pose, flat=True)
        reference = with_box.render(camera, pose, flat=True)
    np.testing.assert_array_equal(added[1], reference[1])
    np.testing.assert_array_equal(added[0], reference[0])
    assert (added[1] != before[1]).any()
    np.testing.assert_array_equal(removed[0], before[0])
    np.testing.assert_array_equal(removed[1], before[1])


def _flat_colour_triangles(triangles: np.ndarray, colours: list[int]):
    """A textured trimesh of `triangles` (T×3×3, world), triangle k in colour `colours[k]`
    of a 4-texel texture (red, green, blue, white): all its UVs at that texel's centre."""
    import trimesh
    from PIL import Image

    texture = Image.fromarray(np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255],
                                         [255, 255, 255]]], np.uint8))
    uv = np.repeat([[(0.125 + 0.25 * c, 0.5)] for c in colours], 3, axis=1).reshape(-1, 2)
    mesh = trimesh.Trimesh(np.asarray(triangles, float).reshape(-1, 3),
                           np.arange(3 * len(triangles)).reshape(-1, 3), process=False)
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, image=texture)
    return mesh


def _quad(x0: float, x1: float, y0: float, y1: float, z: float) -> np.ndarray:
    corners = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    return corners[[[0, 1, 2], [0, 2, 3]]]


def test_depth_prepass_gives_the_pixels_of_one_pass_where_surfaces_tie():
    """Lit frames drawn depth first (then shaded with depth test EQUAL) equal one pass with
    LESS, also where surfaces tie in depth (the same triangles twice): between two meshes
    the one drawn first shows (map_00000's red over map_00001's green), within one mesh its
    first triangle (blue over white); and a far wall hidden behind them."""
    tie = [_flat_colour_triangles(_quad(-1.0, 0.5, -0.8, 0.8, 3.0), [0, 0]),
           _flat_colour_triangles(_quad(-1.0, 0.5, -0.8, 0.8, 3.0), [1, 1]),
           _flat_colour_triangles(np.concatenate([_quad(-0.3, 0.3, 0.2, 0.6, 2.5)[:1],
                                                  _quad(-0.3, 0.3, 0.2, 0.6, 2.5)[:1]]),
                                  [2, 3]),
           _flat_colour_triangles(_quad(-6.0, 6.0, -6.0, 6.0, 8.0), [3, 3])]
    camera = Camera("PINHOLE", 160, 120, (100.0, 100.0, 80.0, 60.0))
    rotations = Rotation.from_euler("xyz", [[0, 0, 0], [3, -4, 1], [-2, 5, 10]], degrees=True)
    with Renderer(tie) as two, Renderer(tie, prepass=False) as one:
        frames = []
        for rotation in rotations.as_matrix():
            pose = Pose(rotation, np.zeros(3))
            color, depth = two.render(camera, pose)
            reference_color, reference_depth = one.render(camera, pose)
            assert (two.passes, one.passes) == (2, 1)
            np.testing.assert_array_equal(depth, reference_depth)
            np.testing.assert_array_equal(color, reference_color)
            frames.append(color.astype(int))
    red_over_green = frames[0][40:60, 50:65]  # x in [-0.9, -0.45] m, y < 0 m at z = 3
    blue_over_white = frames[0][70:74, 86:90]  # inside the triangle (68..92, 68..84 px)
    assert (red_over_green[..., 0] > red_over_green[..., 1] + 60).all()  # lit: whiter
    assert (blue_over_white[..., 2] > blue_over_white[..., 0] + 60).all()


def test_depth_prepass_is_used_for_lit_frames_of_the_building_only(tiny_dataset):
    """The tiny building's lit frames are drawn in two passes with one pass's pixels; flat
    and depth-only frames keep pyrender's single pass."""
    camera = tiny_dataset.query_camera(tiny_dataset.query_names()[0]).scaled(0.5)
    mesh = load_mesh(tiny_dataset.dense_model)
    with Renderer(mesh) as two, Renderer(mesh, prepass=False) as one:
        for name in tiny_dataset.database_names()[::9]:
            pose = tiny_dataset.database_pose(name)
            for flags, passes in (({}, 2), ({"flat": True}, 1)):
                color, depth = two.render(camera, pose, **flags)
                assert two.passes == passes
                reference_color, reference_depth = one.render(camera, pose, **flags)
                np.testing.assert_array_equal(depth, reference_depth)
                np.testing.assert_array_equal(color, reference_color)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_boxes_in_view_never_culls_a_box_with_a_point_in_the_image(seed):
    """Brute force: sample points in each box; one that projects into the image in front of
    the near plane means the box must be kept."""
    rng = np.random.default_rng(seed)
    camera = Camera("PINHOLE", 64, 48, (rng.uniform(30, 90), rng.uniform(30, 90),
                                         rng.uniform(20, 44), rng.uniform(14, 34)))
    pose = Pose(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, 2, 3))
    low = rng.normal(0, 3, (40, 3))
    bounds = np.stack([low, low + rng.exponential(1.0, (40, 3))], axis=1)
    kept = boxes_in_view(box_corners(bounds), camera, pose)
    points = bounds[:, :1] + rng.random((40, 400, 3)) * (bounds[:, 1:] - bounds[:, :1])
    cam = points @ pose.R.T + pose.t
    (fx, fy), (cx, cy) = camera.focal_lengths, camera.principal_point
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = fx * cam[..., 0] / cam[..., 2] + cx, fy * cam[..., 1] / cam[..., 2] + cy
    seen = ((cam[..., 2] > NEAR_M) & (u >= 0) & (u <= camera.width) & (v >= 0)
            & (v <= camera.height)).any(axis=1)
    assert not np.any(seen & ~kept)


def test_render_at_a_database_pose_reproduces_the_image(tiny_dataset, mesh_renderer):
    for name in tiny_dataset.database_names()[:5]:
        camera, pose = tiny_dataset.database_camera(name), tiny_dataset.database_pose(name)
        color, depth = mesh_renderer.render(camera, pose)
        image = tiny_dataset.database_image(name).astype(float)
        valid = depth > 0
        assert valid.mean() > 0.95
        # the database image is a JPEG of the same render: only compression differs
        assert np.abs(color.astype(float) - image)[valid].mean() < 3.0


def test_no_pose_and_nothing_in_view_score_zero_with_a_reason(tiny_dataset, densepv):
    name = tiny_dataset.query_names()[0]
    image, camera = tiny_dataset.query_image(name), tiny_dataset.query_camera(name)
    none = densepv(image, camera, None)
    assert none.score == 0.0 and "pose" in none.reason
    away = Pose.from_center(np.diag([1.0, -1.0, -1.0]), [500.0, 500.0, 500.0])  # looks up
    nothing = densepv(image, camera, away)
    assert nothing.score == 0.0 and "not in view" in nothing.reason


def test_dense_sift_is_rootsift_and_shift_equivariant():
    rng = np.random.default_rng(0)
    gray = rng.normal(size=(80, 100)).astype(np.float32)
    grid = np.array([[30, 30], [40, 36]])
    desc = dense_sift(gray, grid)
    assert desc.shape == (2, 128) and np.allclose(np.linalg.norm(desc, axis=1), 1.0)
    shifted = np.roll(gray, (4, 8), axis=(0, 1))
    np.testing.assert_allclose(dense_sift(shifted, grid + [8, 4]), desc, atol=1e-5)


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_dense_sift_matches_a_pixel_by_pixel_reference(seed):
    """vl_dsift's definition summed pixel by pixel: each gradient's magnitude split between
    its two nearest of 8 orientations, weighted by the triangular spatial kernel of each of
    the 4×4 bins (points away from the border, where replicated borders play no part)."""
    import cv2

    from localizer.features import root_sift

    rng = np.random.default_rng(seed)
    gray = cv2.GaussianBlur(rng.random((48, 56)).astype(np.float32), (0, 0), 1.5) * 10
    bin_size = 4
    grid = rng.integers(2 * bin_size + 1, [56 - 2 * bin_size - 1, 48 - 2 * bin_size - 1],
                        size=(6, 2))
    g = cv2.GaussianBlur(gray, (0, 0), bin_size / 6.0)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=1), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=1)
    magnitude = np.hypot(gx, gy).astype(np.float64)
    angle = np.mod(np.arctan2(gy, gx).astype(np.float64), 2 * np.pi) * 8 / (2 * np.pi)
    vs, us = np.mgrid[: gray.shape[0], : gray.shape[1]]
    reference = np.zeros((len(grid), 4, 4, 8))
    for n, (x, y) in enumerate(grid):
        for a in range(4):
            for b in range(4):
                bx, by = x + (b - 1.5) * bin_size, y + (a - 1.5) * bin_size
                spatial = (np.clip(1 - np.abs(us - bx) / bin_size, 0, None)
                           * np.clip(1 - np.abs(vs - by) / bin_size, 0, None))
                for k in range(8):
                    share = np.clip(1 - np.abs((angle - k + 4) % 8 - 4), 0, None)
                    reference[n, a, b, k] = (spatial * magnitude * share).sum()
    reference = reference.reshape(len(grid), 128)
    reference /= np.linalg.norm(reference, axis=1, keepdims=True)
    reference = root_sift(np.minimum(reference, 0.2))
    # compared squared (the L1-normalised histograms): RootSIFT's square root turns a float32
    # rounding of 1e-11 (an angle rounded onto a bin's boundary) into 4e-6 (seed 170)
    exact = dense_sift(gray, grid, bin_size)
    np.testing.assert_allclose(exact ** 2, reference ** 2, atol=1e-7)
    # PV's fast arctangent moves a histogram by a few millionths
    fast = dense_sift(gray, grid, bin_size, fast=True)
    np.testing.assert_allclose(fast ** 2, reference ** 2, atol=2e-5)
    assert not np.array_equal(fast, exact)


@pytest.mark.parametrize("seed", [0, 1])
def test_orientation_channels_match_a_pixel_by_pixel_reference(seed):
    rng = np.random.default_rng(seed)
    floor = rng.integers(0, 9, 300).astype(np.float32)  # 8: an orientation of exactly 8
    lower, upper = rng.random(300).astype(np.float32), rng.random(300).astype(np.float32)
    reference = np.zeros((8, 300), np.float32)
    for pixel, (f, lo, up) in enumerate(zip(floor.astype(int), lower, upper, strict=True)):
        reference[f % 8, pixel] = lo
        reference[(f + 1) % 8, pixel] = up
    np.testing.assert_array_equal(_orientation_channels(lower, upper, floor), reference)


@settings(max_examples=15, deadline=None)
@given(placements=st.lists(st.tuples(st.integers(0, 2), st.floats(-3, 3), st.floats(0, 6.3)),
                           min_size=1, max_size=6))
def test_a_models_meshes_are_its_scenes_dumped_instances(tmp_path_factory, placements):
    """`load_mesh` moves a geometry placed once in place instead of copying it: the same
    meshes, in the same order, as trimesh's `Scene.dump` (each instance copied and moved),
    also for a geometry placed several times."""
    import trimesh

    shapes = [trimesh.creation.box(), trimesh.creation.icosphere(1), trimesh.creation.annulus(
        0.5, 1.0, 0.2)]
    scene = trimesh.Scene()
    for k, (shape, shift, angle) in enumerate(placements):
        move = trimesh.transformations.rotation_matrix(angle, [0, 0, 1])
        move[:3, 3] = [shift, 0.5 * k, 0.0]
        if f"shape{shape}" not in scene.geometry:
            scene.add_geometry(shapes[shape], geom_name=f"shape{shape}")
        scene.graph.update(frame_to=f"node{k}", frame_from=scene.graph.base_frame, matrix=move,
                           geometry=f"shape{shape}")  # an instance of a geometry
    path = tmp_path_factory.mktemp("model") / "mesh.glb"
    path.write_bytes(scene.export(file_type="glb"))
    reference = trimesh.load(path, force="scene").dump()
    meshes = load_mesh(path)
    assert [m.metadata["node"] for m in meshes] == [m.metadata["node"] for m in reference]
    for mesh, dumped in zip(meshes, reference, strict=True):
        np.testing.assert_array_equal(mesh.vertices, dumped.vertices)
        np.testing.assert_array_equal(mesh.faces, dumped.faces)


def test_missing_dense_model_is_named_with_how_to_build_it(tmp_path, tiny_building, capsys):
    with pytest.raises(DenseModelError, match="missing.*trustloc dataset synthetic"):
        load_mesh(tmp_path / "mesh.glb")
    (tmp_path / "broken.glb").write_bytes(b"glTF nonsense")
    with pytest.raises(DenseModelError, match="broken.glb"):
        load_mesh(tmp_path / "broken.glb")
    no_model = tmp_path / "no_model"
    shutil.copytree(tiny_building, no_model)
    (no_model / "model" / "mesh.glb").unlink()
    run = tmp_path / "run"
    assert cli(["localize", str(no_model), "--out", str(run), "--pv"]) == 1
    assert "no dense model" in capsys.readouterr().err
    assert not run.exists()  # refused before any work


@pytest.mark.slow
def test_localize_with_pv_writes_pv_results(tiny_building, tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)  # localized already: the rerun adds the PV stage
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run), "--pv",
                "--pv-conf", "fast"]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert "pv" in metrics["accuracy"] and "pv" in metrics["timing_s_per_query"]
    assert metrics["accuracy"]["oracle"]["1.0m_10deg"] >= metrics["accuracy"]["pv"]["1.0m_10deg"]
    assert (run / "results_pv.txt").read_text().strip()
    model = tmp_path / "model.json"
    assert cli(["-q", "train", str(run), "--out", str(model), "--features", "full+pv"]) == 0
    assert cli(["-q", "evaluate", str(run), "--model", str(model), "--out",
                str(tmp_path / "eval")]) == 0
    evaluation = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert set(evaluation["pv_feature"]["extended"]) == {"inliers", "full", "full+pv"}
    assert set(evaluation["accuracy_test"]["pv"]) == {"pv", "confidence+pv"}
    assert (tmp_path / "eval" / "pv_feature.png").stat().st_size > 1000
