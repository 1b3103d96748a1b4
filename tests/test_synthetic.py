"""The synthetic building: geometry that agrees with its renders, aliasing, determinism."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import time

import numpy as np
import open3d as o3d
import pytest

from core.pose import Pose
from pipeline.datasets import load_dataset
from pipeline.synthetic import generate
from verification.model import load_mesh

from .conftest import WALK_STRIDE


def triangle_soup(meshes: list):
    """All meshes' vertices (float32) and faces (uint32) concatenated, for ray casting."""

    vertices, faces, offset = [], [], 0
    for mesh in meshes:
        vertices.append(np.asarray(mesh.vertices, dtype=np.float32))
        faces.append(np.asarray(mesh.faces, dtype=np.uint32) + offset)
        offset += len(mesh.vertices)
    return np.concatenate(vertices), np.concatenate(faces)



def _raycaster(dataset):
    vertices, faces = triangle_soup(load_mesh(dataset.dense_model))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(faces))
    return scene


def _raycast_depth(scene, camera, pose: Pose) -> np.ndarray:
    """z-depth through every pixel centre (COLMAP convention), by open3d, not pyrender."""
    cols, rows = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    rays_cam = np.concatenate([camera.unproject(np.stack([cols.ravel(), rows.ravel()], 1)),
                               np.ones((cols.size, 1))], axis=1)
    dirs = rays_cam @ pose.R  # world directions (R^T d)
    origins = np.broadcast_to(pose.center, dirs.shape)
    rays = o3d.core.Tensor(np.concatenate([origins, dirs], 1).astype(np.float32))
    t_hit = scene.cast_rays(rays)["t_hit"].numpy()  # in units of |dir|, and dir has z = 1
    return t_hit.reshape(camera.height, camera.width)


def test_tiny_has_the_promised_contents(tiny_building, tiny_dataset):
    info = json.loads((tiny_building / "dataset.json").read_text())
    names = tiny_dataset.database_names()
    assert info["num_database"] == len(names) >= 60
    assert info["num_queries"] == len(tiny_dataset.query_names()) == 16
    assert tiny_dataset.dense_model is not None
    # about a tenth of the queries are in the unmapped wing, and listed
    unmapped = tiny_dataset.unmapped_queries
    assert len(unmapped) == round(0.1 * 16)
    for name in unmapped:
        assert not info["queries"][name]["mapped"]
        assert "wing" in info["queries"][name]["space"]
    # the queries use another focal length than the database
    assert (tiny_dataset.query_camera(tiny_dataset.query_names()[0]).focal_lengths
            != tiny_dataset.database_camera(names[0]).focal_lengths)
    # every database image reads at its camera's size
    image = tiny_dataset.database_image(names[0])
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8


def test_building_has_real_metric_scale(tiny_building):
    plan = json.loads((tiny_building / "model" / "building.json").read_text())
    rooms = [s for s in plan["spaces"] if s["kind"] == "room"]
    for room in rooms:
        extent = max(room["x1"] - room["x0"], room["y1"] - room["y0"])
        assert 4.0 <= extent <= 10.0
    floors = {s["floor"] for s in plan["spaces"]}
    assert floors == {0, 1}
    assert any(not s["mapped"] for s in plan["spaces"])


def test_database_depth_lands_on_the_mesh(tiny_dataset):
    scene = _raycaster(tiny_dataset)
    rng = np.random.default_rng(0)
    names = tiny_dataset.database_names()
    for name in rng.choice(names, size=6, replace=False):
        xyz = tiny_dataset.database_xyz(name).reshape(-1, 3)
        valid = np.isfinite(xyz).all(axis=1)
        assert valid.mean() > 0.95  # indoor views see surfaces almost everywhere
        points = xyz[valid][rng.choice(valid.sum(), size=2000, replace=False)]
        dist = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
        # depth is stored in millimetres: distances are sub-millimetre but for edge pixels
        assert np.median(dist) < 0.002
        assert np.quantile(dist, 0.95) < 0.01, name


def test_depth_maps_are_stored_deflated(tiny_building):
    """16-bit millimetres, written with zlib's default strategy: in all, a quarter or less
    of OpenCV's default (run-length) encoding of the same values (a sixteenth here; a
    nearly constant map may come out a little larger alone)."""
    import cv2

    stored = run_length = 0
    for path in sorted((tiny_building / "database" / "depth").rglob("*.png")):
        mm = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        assert mm.dtype == np.uint16 and mm.max() > 0
        stored += path.stat().st_size
        run_length += len(cv2.imencode(".png", mm)[1])
    assert stored < run_length / 4


def test_mesh_projects_where_the_renderer_drew_it(tiny_dataset, mesh_renderer):
    """open3d's ray cast through COLMAP pixel centres agrees with pyrender's depth."""
    scene = _raycaster(tiny_dataset)
    for name in tiny_dataset.query_names()[:4]:
        camera, pose = tiny_dataset.query_camera(name), tiny_dataset.query_pose(name)
        _, rendered = mesh_renderer.render(camera, pose, depth_only=True)
        cast = _raycast_depth(scene, camera, pose)
        both = (rendered > 0) & np.isfinite(cast)
        assert both.mean() > 0.9
        close = np.abs(rendered[both] - cast[both]) < 0.01
        assert close.mean() > 0.97, name


def test_mesh_points_project_onto_rendered_depth(tiny_dataset, mesh_renderer):
    """Points on the mesh, projected with a camera's pose, land where the renderer drew them."""
    vertices, faces = triangle_soup(load_mesh(tiny_dataset.dense_model))
    rng = np.random.default_rng(1)
    all_tri = vertices[faces].astype(np.float64)
    area = np.linalg.norm(np.cross(all_tri[:, 1] - all_tri[:, 0],
                                   all_tri[:, 2] - all_tri[:, 0]), axis=1)
    tri = all_tri[rng.choice(len(faces), size=40000, p=area / area.sum())]  # uniform on area
    bary = rng.dirichlet(np.ones(3), size=len(tri))
    points = np.einsum("nk,nkd->nd", bary, tri)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    total_visible = 0
    for name in tiny_dataset.query_names()[:4]:
        camera, pose = tiny_dataset.query_camera(name), tiny_dataset.query_pose(name)
        _, depth = mesh_renderer.render(camera, pose, depth_only=True)
        cam = pose.transform(points)
        uv = camera.project(cam)
        rays = points - pose.center
        facing = np.abs(np.sum(rays * normals, 1)) > 0.3 * np.linalg.norm(rays, axis=1)
        # (a surface seen edge-on covers less than a pixel: the pixel shows what lies behind)
        inside = facing & np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (
            uv[:, 0] < camera.width) & (uv[:, 1] < camera.height)
        cols, rows = np.floor(uv[inside]).astype(int).T
        z, drawn = cam[inside, 2], depth[rows, cols]
        visible = np.abs(drawn - z) < 0.01 * z
        # a point may hide behind something nearer, but nothing may be drawn behind it
        drawn_behind = (drawn == 0) | (drawn > 1.01 * z)
        total_visible += visible.sum()
        assert drawn_behind.sum() <= 0.01 * len(drawn_behind), name
    assert total_visible > 100  # (a query facing a near wall sees few of the samples)


def test_repeated_posters_are_the_same_pixels_in_different_places(tiny_building,
                                                                   mesh_renderer):
    from core.camera import Camera

    plan = json.loads((tiny_building / "model" / "building.json").read_text())
    by_texture: dict[str, list[dict]] = {}
    for poster in plan["posters"]:
        by_texture.setdefault(poster["texture"], []).append(poster)
    repeated = [p for p in by_texture.values() if len(p) > 1]
    assert repeated, "no poster appears twice"
    camera = Camera.pinhole(200, 200, 300.0)
    for posters in repeated[:3]:
        views = []
        for poster in posters[:2]:
            center, normal = np.array(poster["center"]), np.array(poster["normal"])
            forward = -normal
            right = np.cross(forward, [0.0, 0.0, 1.0])
            world_from_cam = np.stack([right, [0.0, 0.0, -1.0], forward], axis=1)
            pose = Pose.from_center(world_from_cam.T, center + normal * 1.2)
            color, _ = mesh_renderer.render(camera, pose, flat=True)
            views.append(color[60:140, 60:140].astype(float))
        assert np.linalg.norm(np.subtract(posters[0]["center"], posters[1]["center"])) > 1.0
        assert np.abs(views[0] - views[1]).mean() < 3.0
        assert views[0].std() > 10  # and they are posters, not plain wall


def _digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def _synthetic_in_a_new_process(out, *args: str, code: str = ""):
    """`trustloc -v dataset synthetic OUT --size tiny --seed 7 ARGS` in a fresh process (one
    thread, no GL context yet: one that may fork its second renderer), after `code`."""
    run = ("import sys\n" + code + "\nfrom pipeline.cli import main\n"
           "sys.exit(main(sys.argv[1:]))")
    return subprocess.run([sys.executable, "-c", run, "-v", "dataset", "synthetic", str(out),
                           "--size", "tiny", "--seed", "7", *args],
                          capture_output=True, text=True)


def test_same_seed_same_bytes(tmp_path, tiny_building_v2):
    """The same seed gives the same bytes, also drawn by two processes (the fixture, made in
    this multi-threaded process, was drawn by one)."""
    start = time.perf_counter()
    made = _synthetic_in_a_new_process(tmp_path / "again", "--jobs", "2")
    elapsed = time.perf_counter() - start
    assert made.returncode == 0, made.stderr[-2000:]
    assert "rendering in two processes" in made.stderr
    assert _digest(tmp_path / "again") == _digest(tiny_building_v2)
    # "tiny is made in seconds": a loose bound that catches pathologies (e.g. shaders
    # recompiled every frame, which made it 15x slower); speed itself is in bench_render.py
    assert elapsed < 120


@pytest.mark.slow
def test_a_failing_second_renderer_fails_the_dataset_and_leaves_nothing(tmp_path):
    """The forked renderer's error (it draws the queries) is the command's, with its
    traceback; nothing of the dataset stays behind, the second renderer's result file
    neither."""
    boom = ("from pipeline.synthetic import generate\n"
            "def boom(*args, **kwargs):\n    raise OSError('no space left for the queries')\n"
            "generate._render_queries = boom")
    failed = _synthetic_in_a_new_process(tmp_path / "out", code=boom)
    assert failed.returncode != 0
    assert "the second renderer failed" in failed.stderr
    assert "no space left for the queries" in failed.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_process_that_has_drawn_does_not_fork_a_renderer():
    """A GL context once made, `can_fork` says no (and a test process, with its threads, never
    forks): the serial path draws the same bytes, as `test_same_seed_same_bytes` shows."""
    import trimesh

    from core.camera import Camera
    from verification import render

    before = render.contexts_made()
    with render.Renderer([trimesh.creation.box()]) as renderer:
        renderer.render(Camera.pinhole(32, 24, 30.0), generate.pose_from_angles([3, 0, 0], 180, 0))
    assert render.contexts_made() == before + 1
    assert not generate.can_fork()


def test_refuses_to_overwrite_unless_asked(tmp_path):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="--overwrite"):
        generate.main(out, size="tiny", seed=1)
    assert (out / "keep.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="tiny, small, default, large"):
        generate.main(tmp_path / "x", size="huge")


def test_loader_reports_bad_files(tiny_building, tmp_path):
    import shutil

    from pipeline.datasets import DatasetError

    broken = tmp_path / "broken"
    shutil.copytree(tiny_building, broken)
    dataset = load_dataset(broken)
    name = dataset.database_names()[0]
    (broken / "database" / "images" / name).write_bytes(b"not a jpeg")
    with pytest.raises(DatasetError, match="cannot decode"):
        dataset.database_image(name)
    (broken / "database" / "depth" / name.replace(".jpg", ".png")).unlink()
    with pytest.raises(DatasetError, match="depth map .* is missing"):
        dataset.database_xyz(name)
    with open(broken / "database" / "cameras.txt", "a") as handle:
        handle.write("extra.jpg PINHOLE 320 two 1 1 1 1\n")
    with pytest.raises(DatasetError, match=r"cameras.txt:\d+: not a number"):
        load_dataset(broken)


# -- generator versions ---------------------------------------------------------------------

# sha256 of version 1's text files for tiny seed 7, as the generator wrote them before version
# 2 existed: version 1 must stay byte for byte what every number measured on it was made from
V1_TINY_SEED7 = {
    "database/cameras.txt": "c52bdbdc5628dd96acb4c008f86b7db0340022054ae282bb5749b521711bf8aa",
    "dataset.json": "135b167bb7b268c9785f1f498eeebeb45796944f01d3ede36ecc5c8977c9aeb0",
    "model/building.json": "3f01ffcac32daa06222c9d4c11cd863c4347f004b63eec6d415393023deba7f0",
    "queries/queries_with_intrinsics.txt":
        "a161ff75f63935167759c5c6a989f69656e3bb6d4011124d6aa4fc0f1faf5f05",
}
# The poses' last bits depend on the CPU: numpy computes sin/cos and small products with the
# SIMD code the CPU offers (an AVX-512 machine wrote the digests above, an AVX2 one writes
# other last digits; `NPY_DISABLE_CPU_FEATURES=X86_V3` changes them too). Their pins are of
# the values rounded to 9 decimals.
V1_TINY_SEED7_POSES = {
    "database/poses.txt": "bd657d47aaa7be41dc1063dcb545dd5c749cf0fadbb2adbdabf9bf1be35196e4",
    "queries/poses_gt.txt": "e36d82d54de642d1283d847ffc3261a0acfc203902928479d4925d97170f960f",
}


def _rounded_digest(path) -> str:
    """sha256 of a poses file (`name` then numbers per line) with the numbers rounded to 9
    decimals (and −0 written as 0)."""
    lines = []
    for line in path.read_text().splitlines():
        name, *numbers = line.split()
        lines.append(" ".join([name] + [f"{round(float(x), 9) + 0.0:.9f}" for x in numbers]))
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def test_version_1_is_what_it_always_was(tmp_path, tiny_building, tiny_building_v2):
    """The session's tiny building (version 1, seed 7, made by `generate.main` as a user
    would) has the plan and poses it always had; that a seed gives the same bytes again,
    images included, is `test_same_seed_same_bytes`'s (on version 2, through the same
    renderer)."""
    out = tiny_building
    for name, digest in V1_TINY_SEED7.items():
        assert hashlib.sha256((out / name).read_bytes()).hexdigest() == digest, name
    for name, digest in V1_TINY_SEED7_POSES.items():
        assert _rounded_digest(out / name) == digest, name
    assert json.loads((out / "dataset.json").read_text())["generator_version"] == "1"
    info = json.loads((tiny_building_v2 / "dataset.json").read_text())
    assert info["generator_version"] == "2"
    with pytest.raises(ValueError, match="valid versions: 1, 2"):
        generate.main(tmp_path / "v3", size="tiny", version="3")


def _plan(version: str, seed: int = 4):
    """A default-size plan; seed 4 has standard offices on both floors (each room is one
    with probability 0.4, so some seeds have them on one floor only)."""
    from pipeline.synthetic.plan import PlanSettings, PlanSettingsV2, make_plan, make_plan_v2

    if version == "1":
        return make_plan(seed, PlanSettings(rooms_per_side=3))
    return make_plan_v2(seed, PlanSettingsV2(rooms_per_side=3))


def _floor_plan(building, doors, floor: int) -> set:
    """A floor's rooms (rectangles) and doors (spans), rounded to centimetres."""
    rooms = {(s.kind, round(s.x0, 2), round(s.x1, 2), round(s.y0, 2), round(s.y1, 2))
             for s in building.spaces if s.floor == floor and s.mapped}
    mapped = {s.name for s in building.spaces if s.mapped}
    spans = {(d["axis"], round(d["s0"], 2), round(d["a"], 2)) for d in doors
             if d["floor"] == floor and set(d["spaces"]) <= mapped}
    return rooms | spans


def test_version_2_floors_have_their_own_plans():
    v1, v1_doors = _plan("1")
    assert _floor_plan(v1, v1_doors, 0) == _floor_plan(v1, v1_doors, 1)  # the twins of v1
    v2, doors = _plan("2")
    plan0, plan1 = _floor_plan(v2, doors, 0), _floor_plan(v2, doors, 1)
    rooms = [s for s in v2.spaces if s.kind == "room" and s.mapped]
    assert {s.floor for s in rooms} == {0, 1} and len(rooms) == 12
    # no room of floor 1 has the footprint of a room of floor 0, and no door is in the same place
    assert len(plan0 & plan1) <= 1  # at most the corridor, which starts at x = 0 on both floors
    furniture = {f: {(b.kind, round(b.center[0], 1), round(b.center[1], 1))
                     for b in v2.map_furniture if v2.space(b.space).floor == f} for f in (0, 1)}
    assert not furniture[0] & furniture[1]
    # similar, not identical: the standard offices (one carpet, one wall style, one furniture
    # kit) are on both floors, each with the kit arranged its own way
    by_carpet: dict[str, list] = {}
    for room in rooms:
        by_carpet.setdefault(room.floor_texture, []).append(room)
    standard = max(by_carpet.values(), key=len)
    assert {s.floor for s in standard} == {0, 1}
    assert len({(s.wall_style, s.wall_color) for s in standard}) == 1

    def kit(room):
        boxes = [b for b in v2.map_furniture if b.space == room.name]
        return (sorted((b.kind, b.texture) for b in boxes),
                sorted((b.kind, round(b.center[0] - room.x0, 1), round(b.center[1] - room.y0, 1))
                       for b in boxes))

    kits = [kit(s) for s in standard]
    assert all(k[0] == kits[0][0] for k in kits)
    assert len({tuple(k[1]) for k in kits}) == len(kits)


def _wall_signature(building, space, side: str) -> tuple:
    """What a wall shows: its texture, its openings, and what hangs on it."""
    on_wall = sorted(p.texture for p in building.posters if p.space == space.name
                     and p.name.rsplit("_", 1)[-1].startswith(side))
    return (space.side_textures.get(side, space.wall_texture),
            bool(space.openings.get(side)), tuple(on_wall))


def test_version_2_rooms_look_different_from_each_side():
    building, _ = _plan("2")
    rooms = [s for s in building.spaces if s.kind == "room"]
    for room in rooms:
        signatures = [_wall_signature(building, room, side) for side in ("x0", "x1", "y0", "y1")]
        assert len(set(signatures)) == 4, room.name
        kinds = {p.name.split("_")[-2] for p in building.posters if p.space == room.name}
        assert {"window", "radiator"} <= kinds, room.name
    # the windows show each their own view; radiators are one object repeated
    windows = [p.texture for p in building.posters if "_window_" in p.name]
    assert len(set(windows)) == len(windows) == len(rooms)
    assert {p.texture for p in building.posters if "_radiator_" in p.name} == {"radiator"}
    # version 1's rooms: every side that has no door looks the same
    v1, _ = _plan("1")
    same = sum(len({_wall_signature(v1, r, s)[:2] for s in ("x0", "x1", "y0", "y1")}) <= 2
               for r in v1.spaces if r.kind == "room")
    assert same == sum(r.kind == "room" for r in v1.spaces)


def test_version_2_model_renders_what_the_database_images_show(tiny_building_v2):
    """The exported model (its textures stored as JPEG) renders the database images' pixels
    (what pose verification compares queries with), and its depth the stored depth."""
    from verification.render import Renderer

    data = load_dataset(tiny_building_v2)
    with Renderer(load_mesh(data.dense_model)) as renderer:
        for name in data.database_names()[::23][:4]:
            camera, pose = data.database_camera(name), data.database_pose(name)
            color, depth = renderer.render(camera, pose)
            image = data.database_image(name).astype(float)
            assert np.abs(color.astype(float) - image).mean() < 4.0, name
            assert image.std() > 10  # a view with content, not a blank frame
            stored = (data.database_xyz(name) - pose.center) @ pose.R.T  # camera frame
            both = (depth > 0) & np.isfinite(stored[..., 2])
            assert both.mean() > 0.9
            assert np.median(np.abs(depth[both] - stored[..., 2][both])) < 0.002, name


@pytest.mark.parametrize(("size", "seed", "version"), [("tiny", 7, "1"), ("small", 2, "2")])
def test_the_walk_is_continuous_and_stays_in_free_space(size, seed, version):
    """Every step of the walk against brute force: at most 0.1 m and 4° within a leg, at eye
    height, clear of the walls (inside a space or a door's opening) and of the query-time
    furniture by a body's margin; floor 0 then floor 1, through the unmapped wing; the same
    stream gives the same walk."""
    from pipeline.synthetic import walk
    from pipeline.synthetic.building import FLOOR_HEIGHT
    from pipeline.synthetic.plan import PlanSettings, PlanSettingsV2, make_plan, make_plan_v2
    from pipeline.synthetic.presets import SIZES

    rng = np.random.default_rng(seed)
    make, settings = (make_plan, PlanSettings) if version == "1" else (make_plan_v2,
                                                                       PlanSettingsV2)
    building, doors = make(int(rng.integers(2**31)),
                           settings(rooms_per_side=SIZES[size].rooms_per_side))
    frames = walk.plan_walk(building, doors, np.random.default_rng([seed, 1]))
    again = walk.plan_walk(building, doors, np.random.default_rng([seed, 1]))
    assert [f.view[0].tolist() for f in frames] == [f.view[0].tolist() for f in again]
    legs = [f.leg for f in frames]
    assert legs == sorted(legs) and set(legs) == {0, 1} and len(frames) > 200
    slack = walk.GRID_M / 2 + 1e-9  # a cell's centre may lie half a cell inside the margin
    for a, b in zip(frames, frames[1:], strict=False):
        if a.leg != b.leg:
            continue
        assert np.linalg.norm(b.view[0][:2] - a.view[0][:2]) <= walk.WALK_STEP_M + 1e-9
        assert abs((b.view[1] - a.view[1] + 180) % 360 - 180) <= walk.WALK_TURN_DEG + 1e-9
    for f in frames:
        x, y, z = f.view[0]
        assert abs(z - f.leg * FLOOR_HEIGHT - walk.EYE_HEIGHT) <= 0.021
        margin = walk.BODY_MARGIN_M - slack
        in_space = any(s.floor == f.leg and s.contains(x, y, margin) for s in building.spaces)
        in_door = any(d["floor"] == f.leg and d["s0"] + 0.25 - slack <= (x if d["axis"] == "x"
                      else y) <= d["s1"] - 0.25 + slack for d in doors
                      if d["a"] - 0.6 <= (y if d["axis"] == "x" else x) <= d["b"] + 0.6)
        assert in_space or in_door, (x, y)
        for box in building.query_furniture:
            if building.space(box.space).floor == f.leg:
                assert not box.footprint_overlaps(x, y, margin), (box.name, x, y)
    spaces = {f.space: f.mapped for f in frames}
    assert not all(spaces.values()) and sum(not f.mapped for f in frames) < len(frames) / 2
    assert {building.space(s).floor for s in spaces} == {0, 1}


def test_the_trajectory_dataset(tiny_walk, tiny_building, mesh_renderer):
    """`--trajectory`: the database and model are the building's own bytes; the queries are
    the walk's frames, listed in time order in queries/sequence.txt, each with a depth map
    that is the true depth with a structured-light sensor's noise (σ = 1.425e-3 z²) and
    nothing beyond its range."""
    for part in ("database", "model"):
        assert _digest(tiny_walk / part) == _digest(tiny_building / part)
    data = load_dataset(tiny_walk)
    names = (tiny_walk / "queries" / "sequence.txt").read_text().split()
    assert names == data.query_names() == [f"walk/frame_{k:04d}.jpg" for k in range(len(names))]
    info = json.loads((tiny_walk / "dataset.json").read_text())
    assert info["trajectory"]["step_m"] == pytest.approx(0.1 * WALK_STRIDE)
    assert 0 < len(info["unmapped_queries"]) < len(names) / 2
    assert data.has_query_depth and not load_dataset(tiny_building).has_query_depth
    ratios = []
    for name in names[::15]:
        camera, pose = data.query_camera(name), data.query_pose(name)
        depth = data.query_depth(name)
        _, exact = mesh_renderer.render(camera, pose)
        assert np.nanmax(depth) <= generate.KINECT_RANGE_M[1] + 0.1
        both = np.isfinite(depth) & (exact > 0)
        ratios.append(np.abs(depth[both] - exact[both]) / (1.425e-3 * exact[both] ** 2))
    # the half-normal's median is 0.674 σ; furniture the map does not have only adds outliers
    assert 0.55 < np.median(np.concatenate(ratios)) < 0.85
