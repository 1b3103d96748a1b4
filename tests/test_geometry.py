"""Camera and pose conversions, pose errors and results files, against references."""

from __future__ import annotations

import math

import numpy as np
import pycolmap
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from core.camera import Camera, CameraError
from core.pose import (
    Pose,
    PoseError,
    ResultsFileError,
    is_correct,
    pose_error,
    project_to_so3,
    read_poses,
    rotation_angle_deg,
    threshold_key,
    write_poses,
)

finite = st.floats(-50, 50, allow_nan=False, allow_infinity=False)
unit_quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 0.1)
poses = st.builds(lambda q, t: Pose.from_qt(q, t), unit_quats, st.lists(finite, min_size=3,
                                                                        max_size=3))
cameras = st.one_of(
    st.builds(lambda w, h, f, fy, cx, cy: Camera("PINHOLE", w, h, (f, fy, cx, cy)),
              st.integers(1, 4000), st.integers(1, 4000), st.floats(10, 5000),
              st.floats(10, 5000), st.floats(-100, 4000), st.floats(-100, 4000)),
    st.builds(lambda w, h, f, cx, cy: Camera("SIMPLE_PINHOLE", w, h, (f, cx, cy)),
              st.integers(1, 4000), st.integers(1, 4000), st.floats(10, 5000),
              st.floats(0, 4000), st.floats(0, 4000)),
    st.builds(lambda w, h, f, k: Camera("SIMPLE_RADIAL", w, h, (f, w / 2, h / 2, k)),
              st.integers(16, 4000), st.integers(16, 4000), st.floats(100, 5000),
              st.floats(-0.1, 0.1)),
)


@given(poses)
def test_quaternion_and_matrix_round_trip(pose):
    again = Pose.from_qt(pose.qvec, pose.t)
    np.testing.assert_allclose(again.matrix, pose.matrix, atol=1e-9)
    np.testing.assert_allclose(Pose.from_matrix(pose.matrix).matrix, pose.matrix, atol=1e-12)
    assert pose.qvec[0] >= 0 and math.isclose(np.linalg.norm(pose.qvec), 1.0)


@given(poses)
def test_rigid3d_round_trip_and_agreement(pose):
    rigid = pose.to_rigid3d()
    np.testing.assert_allclose(Pose.from_rigid3d(rigid).matrix, pose.matrix, atol=1e-9)
    point = np.array([0.3, -1.2, 2.5])
    np.testing.assert_allclose(rigid * point, pose.transform(point), atol=1e-9)


@given(poses)
def test_center_inverse_and_gl_pose(pose):
    np.testing.assert_allclose(pose.transform(pose.center), 0.0, atol=1e-8)
    np.testing.assert_allclose((pose * pose.inverse()).matrix, np.eye(4), atol=1e-9)
    gl = pose.gl_pose()
    np.testing.assert_allclose(gl[:3, 3], pose.center, atol=1e-8)
    # the GL camera looks down its −Z: that is the OpenCV camera's +Z in world coordinates
    np.testing.assert_allclose(-gl[:3, 2], pose.R[2], atol=1e-9)
    np.testing.assert_allclose(Pose.from_gl_pose(gl).matrix, pose.matrix, atol=1e-8)


@given(poses)
def test_error_to_itself_is_zero(pose):
    t_err, r_err = pose_error(pose, pose)
    assert t_err < 1e-9 and r_err < 1e-5
    assert is_correct(pose, pose, 1e-6, 1e-4)


@given(st.floats(0, 180), st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(
    lambda a: np.linalg.norm(a) > 0.1))
def test_known_rotation_gives_its_angle(angle, axis):
    axis = np.asarray(axis) / np.linalg.norm(axis)
    rotation = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix()
    assert rotation_angle_deg(rotation) == pytest.approx(angle, abs=1e-6)
    truth = Pose(np.eye(3), np.zeros(3))
    estimate = Pose(rotation, np.zeros(3))
    assert pose_error(estimate, truth)[1] == pytest.approx(angle, abs=1e-6)


def test_translation_error_is_between_centres_not_translations():
    rotation = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    truth = Pose.from_center(rotation, [1.0, 2.0, 3.0])
    estimate = Pose.from_center(rotation, [1.0, 2.0, 4.5])
    assert pose_error(estimate, truth) == pytest.approx((1.5, 0.0), abs=1e-9)
    assert is_correct(estimate, truth, 1.5, 10) and not is_correct(estimate, truth, 1.49, 10)
    assert pose_error(None, truth) == (math.inf, math.inf)


def test_threshold_keys_follow_design():
    assert threshold_key(1, 10) == "1.0m_10deg"
    assert threshold_key(0.25, 10) == "0.25m_10deg"
    assert threshold_key(0.05, 5) == "0.05m_5deg"


@given(cameras)
def test_camera_round_trips(camera):
    assert Camera.from_pycolmap(camera.to_pycolmap()) == camera
    tokens = camera.to_line("img.jpg").split()
    assert tokens[0] == "img.jpg" and Camera.from_tokens(tokens[1:]) == camera
    np.testing.assert_allclose(camera.to_pycolmap().calibration_matrix(), camera.K)


@given(cameras, st.lists(st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5),
                                   st.floats(0.5, 20)), min_size=1, max_size=20))
def test_projection_agrees_with_pycolmap_and_inverts(camera, points):
    points = np.array(points)
    pixels = camera.project(points)
    reference = camera.to_pycolmap().img_from_cam(points)
    np.testing.assert_allclose(pixels, reference, rtol=1e-7, atol=1e-6)
    rays = camera.unproject(pixels)
    np.testing.assert_allclose(rays, points[:, :2] / points[:, 2:], atol=1e-6)


def test_camera_scaling_follows_colmap():
    camera = Camera.pinhole(640, 480, 500.0)
    half = camera.scaled(0.5)
    assert (half.width, half.height) == (320, 240)
    assert half.params == (250.0, 250.0, 160.0, 120.0)


@pytest.mark.parametrize("model,params", [("PINHOLE", (1, 2, 3)), ("FISHEYE", (1, 2, 3)),
                                          ("PINHOLE", (0, 500, 320, 240)),
                                          ("SIMPLE_PINHOLE", (math.nan, 1, 1))])
def test_bad_cameras_are_rejected(model, params):
    with pytest.raises(CameraError):
        Camera(model, 640, 480, params)


def test_rotation_projection_tolerance():
    drifted = Rotation.from_euler("xyz", [10, 20, 30], degrees=True).as_matrix() * 0.9998
    assert abs(np.linalg.det(project_to_so3(drifted)) - 1) < 1e-12
    with pytest.raises(PoseError, match="not orthonormal"):
        project_to_so3(np.eye(3) * 1.2)
    with pytest.raises(PoseError, match="reflection"):
        project_to_so3(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(PoseError):
        Pose(np.eye(3), [0, math.inf, 0])


@settings(max_examples=25)
@given(st.dictionaries(st.from_regex(r"[A-Za-z0-9_/.\-]{1,20}", fullmatch=True), poses,
                       max_size=10))
def test_results_file_round_trip(tmp_path_factory, mapping):
    path = tmp_path_factory.mktemp("poses") / "results.txt"
    write_poses(path, mapping)
    back = read_poses(path)
    assert sorted(back) == sorted(mapping)
    for name, pose in mapping.items():
        np.testing.assert_allclose(back[name].matrix, pose.matrix, atol=1e-12)


def test_results_file_bad_lines_name_file_and_line(tmp_path):
    path = tmp_path / "results.txt"
    path.write_text("a.jpg 1 0 0 0 0 0 0\nb.jpg 1 0 0 0 0 0\n")
    with pytest.raises(ResultsFileError, match=r"results.txt:2: expected"):
        read_poses(path)
    path.write_text("a.jpg 1 0 0 zero 0 0 0\n")
    with pytest.raises(ResultsFileError, match=r"results.txt:1:"):
        read_poses(path)
    path.write_text("a.jpg 0 0 0 0 0 0 0\n")
    with pytest.raises(ResultsFileError, match=r"results.txt:1: quaternion"):
        read_poses(path)


def test_pycolmap_quaternion_convention_is_xyzw():
    pose = Pose.from_qt([math.cos(0.3), math.sin(0.3), 0, 0], [0, 0, 0])
    xyzw = pose.to_rigid3d().rotation.quat
    np.testing.assert_allclose(xyzw, [math.sin(0.3), 0, 0, math.cos(0.3)], atol=1e-12)
    assert isinstance(pose.to_rigid3d(), pycolmap.Rigid3d)


@given(st.integers(1, 40), st.integers(1, 40), st.floats(20, 2000), st.floats(-0.1, 0.1),
       st.booleans(), poses, st.integers(0, 2**32 - 1))
def test_depth_points_at_some_pixels_are_the_whole_maps_bit_for_bit(w, h, f, k, radial, pose,
                                                                     seed):
    """What the localizer lifts its keypoints from (`DepthPoints`, computed at the pixels
    asked for) is exactly `depth_to_world`'s full map there, missing depth (0, NaN) included,
    for index arrays of any shape."""
    from pipeline.datasets import depth_to_world
    from pipeline.datasets.base import DepthPoints

    rng = np.random.default_rng(seed)
    camera = (Camera("SIMPLE_RADIAL", w, h, (f, w / 2, h / 2, k)) if radial
              else Camera("PINHOLE", w, h, (f, 1.1 * f, w / 3, h / 3)))
    depth = rng.uniform(0.1, 20.0, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.2] = 0.0
    depth[rng.random((h, w)) < 0.1] = np.nan
    full = depth_to_world(depth, camera, pose)
    lazy = DepthPoints(depth, camera, pose)
    assert lazy.shape == full.shape
    rows, cols = rng.integers(0, h, (5, 3)), rng.integers(0, w, (5, 3))
    for index in ((rows, cols), (rows.ravel(), cols.ravel())):
        assert lazy[index].shape == full[index].shape
        assert lazy[index].tobytes() == full[index].tobytes()
