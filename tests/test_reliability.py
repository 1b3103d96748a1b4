"""Reliability II, through the CLI: a run folder bound to its inputs, damaged files and models
refused with the file named, names in any script, clean interrupts. Every refusal is checked
for its exit code, its one line, and that nothing already written was lost."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from core.jsonfile import dumps, write_json
from core.pose import pose_error
from localizer.candidate import read_candidates, read_error, replace_candidates
from pipeline.cli import main as cli
from pipeline.datasets import load_dataset

from .conftest import with_database_of, within

ROOT = Path(__file__).resolve().parents[1]


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _one_line_error(capsys, *needles: str) -> str:
    """The command's stderr ends in exactly one `trustloc: error:` line holding `needles`,
    and prints no traceback."""
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("trustloc: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err[-2000:]
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _query_groups(h5: h5py.File) -> list[str]:
    """Every query of a candidates file (names with '/' are nested groups)."""
    found = []
    h5.visititems(lambda name, item: found.append(name)
                  if isinstance(item, h5py.Group) and "inputs" in item.attrs else None)
    return found


def _candidates(path: Path) -> dict[str, list[tuple]]:
    with h5py.File(path, "r") as h5:
        return {q: [(c.db_name, c.num_inliers, None if c.pose is None else
                     tuple(np.round(c.pose.matrix.ravel(), 9))) for c in read_candidates(h5, q)]
                for q in _query_groups(h5)}


def _snapshot(run: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}


def _query_folder(building: Path, folder: Path, images: dict[str, str]) -> Path:
    """A folder of query images, {name in the folder: the building's query it copies}, with
    their intrinsics listed."""
    data = load_dataset(building)
    for name, source in images.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(building / "queries" / "images" / source, folder / name)
    (folder / "queries_with_intrinsics.txt").write_text(
        "".join(data.query_camera(s).to_line(n) + "\n" for n, s in images.items()),
        encoding="utf-8")
    return folder


def _edit_line(path: Path, index: int, edit) -> str:
    lines = path.read_text(encoding="utf-8").splitlines()
    lines[index] = edit(lines[index])
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return lines[index]


# --- 1. a run folder bound to its inputs -------------------------------------------------

@pytest.mark.slow
def _index_file(run: Path) -> Path:
    """The retrieval index of a run of the default localizer conf."""
    from localizer import localize, stages

    return stages.index_file(run, localize.confs["default"])


def test_changed_database_is_refused_and_recompute_equals_a_fresh_run(
        tiny_building, tiny_run, tmp_path, capsys):
    """One pose changed and one image renamed to a non-ASCII name: the copied run is refused,
    naming both, with every file as it was; --recompute gives a fresh run's candidates."""
    data = _copy(tiny_building, tmp_path / "B2")
    moved = _edit_line(data / "database" / "poses.txt", 0,
                       lambda line: " ".join([*line.split()[:-1], "-1.6"]))
    old = load_dataset(tiny_building).database_names()[5]
    new = "café/ünï_日本.jpg"
    for folder, suffix in (("images", ".jpg"), ("depth", ".png")):
        src = data / "database" / folder / Path(old).with_suffix(suffix)
        dst = data / "database" / folder / Path(new).with_suffix(suffix)
        dst.parent.mkdir(parents=True, exist_ok=True)
        src.rename(dst)
    for listing in ("cameras.txt", "poses.txt"):
        path = data / "database" / listing
        path.write_text(path.read_text().replace(old, new), encoding="utf-8")
    run = _copy(tiny_run, tmp_path / "R2")
    before = _snapshot(run)
    assert cli(["-q", "localize", str(data), "--out", str(run)]) == 1
    line = _one_line_error(capsys, "database changed", "--recompute")
    assert f"{moved.split()[0]} (pose)" in line
    assert f"{old} (removed)" in line and f"{new} (added)" in line
    assert _snapshot(run) == before
    assert cli(["-q", "localize", str(data), "--out", str(run), "--recompute"]) == 0
    fresh = tmp_path / "fresh"
    assert cli(["-q", "localize", str(data), "--out", str(fresh)]) == 0
    assert _candidates(run / "candidates.h5") == _candidates(fresh / "candidates.h5")
    with h5py.File(_index_file(fresh), "r") as h5:
        assert new in [n.decode() for n in h5["names"][()]]


def test_another_building_into_a_copied_run_is_refused(tiny_building_v2, tiny_run, tmp_path,
                                                        capsys):
    other = tiny_building_v2  # the same size and seed, the other generator: another building
    run = _copy(tiny_run, tmp_path / "R")
    before = _snapshot(run)
    assert cli(["-q", "localize", str(other), "--out", str(run)]) == 1
    _one_line_error(capsys, "database changed", "more")
    assert _snapshot(run) == before  # results_inliers.txt is still the run's own


def test_query_of_the_same_name_but_another_image_is_refused(tiny_building, tiny_run,
                                                             tmp_path, capsys):
    a, b = load_dataset(tiny_building).query_names()[:2]
    folder = _query_folder(tiny_building, tmp_path / "queries", {a: b})
    run = _copy(tiny_run, tmp_path / "R")
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run),
                "--queries", str(folder)]) == 1
    _one_line_error(capsys, f"query {a} is not the image localized")
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run),
                "--queries", str(folder), "--recompute"]) == 0
    localized = _candidates(run / "candidates.h5")
    assert localized[a] == _candidates(tiny_run / "candidates.h5")[b]


def test_stale_results_do_not_outlive_their_run(tiny_building, tiny_run, tiny_model, tmp_path):
    run = _copy(tiny_run, tmp_path / "R")
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run),
                "--model", str(tiny_model)]) == 0
    assert (run / "queries.jsonl").is_file() and (run / "results.txt").is_file()
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run)]) == 0
    for stale in ("queries.jsonl", "results.txt", "results_all.txt", "results_pv.txt"):
        assert not (run / stale).exists(), stale
    assert (run / "results_inliers.txt").read_bytes() == \
        (tiny_run / "results_inliers.txt").read_bytes()


def test_train_refuses_a_run_whose_dataset_changed_since(tiny_building, tiny_run, tmp_path,
                                                         capsys):
    data = _copy(tiny_building, tmp_path / "B")
    run = _copy(tiny_run, tmp_path / "R")
    info = json.loads((run / "run.json").read_text())
    (run / "run.json").write_text(json.dumps({**info, "dataset": str(data)}))
    query = load_dataset(data).query_names()[3]
    image = data / "queries" / "images" / query
    cv2.imwrite(str(image), 255 - cv2.imread(str(image)))
    assert cli(["-q", "train", str(run), "--out", str(tmp_path / "m.json")]) == 1
    _one_line_error(capsys, f"query {query} is not the image")
    assert not (tmp_path / "m.json").exists()


# --- 2. truncated images --------------------------------------------------------------------

def _truncate(path: Path, keep: int = 5000) -> None:
    path.write_bytes(path.read_bytes()[:keep])


@pytest.mark.slow
def test_truncated_database_image_is_named_and_can_be_excluded(tiny_building, tmp_path,
                                                               capsys):
    data = _copy(tiny_building, tmp_path / "B")
    name = load_dataset(data).database_names()[7]
    _truncate(data / "database" / "images" / name)
    assert cli(["-q", "localize", str(data), "--out", str(tmp_path / "R")]) == 1
    _one_line_error(capsys, name, "truncated", f"--exclude-database {name}")
    assert cli(["-q", "localize", str(data), "--out", str(tmp_path / "R"),
                "--exclude-database", name]) == 0
    with h5py.File(_index_file(tmp_path / "R"), "r") as h5:
        names = [n.decode() for n in h5["names"][()]]
    assert name not in names and len(names) == len(load_dataset(data).database_names()) - 1
    assert cli(["-q", "train", str(tmp_path / "R"), "--out", str(tmp_path / "m.json")]) == 0


def test_truncated_query_fails_alone_and_is_retried_once_fixed(tiny_building, tiny_run,
                                                               tmp_path, capsys):
    good, source = load_dataset(tiny_building).query_names()[:2]
    folder = _query_folder(tiny_building, tmp_path / "queries",
                           {good: good, "broken.jpg": source})
    whole = (folder / "broken.jpg").read_bytes()
    _truncate(folder / "broken.jpg")
    run = _copy(tiny_run, tmp_path / "R")
    args = ["-q", "localize", str(tiny_building), "--out", str(run), "--queries", str(folder)]
    assert cli(args) == 1
    _one_line_error(capsys, "1 of 2 queries failed", str(folder / "broken.jpg"), "truncated")
    with h5py.File(run / "candidates.h5", "r") as h5:
        assert "truncated" in read_error(h5, "broken.jpg")
    results = (run / "results_inliers.txt").read_text()
    assert results.startswith(good + " ") and "broken.jpg" not in results
    reference = _candidates(tiny_run / "candidates.h5")
    got = _candidates(run / "candidates.h5")
    assert got["broken.jpg"] == [] and got[good] == reference[good]
    # the site of a run without ground truth, one of whose queries failed, names the failure
    assert cli(["-q", "inspect", str(run), "--out", str(tmp_path / "site")]) == 0
    pages = {p.read_text(encoding="utf-8") for p in (tmp_path / "site" / "q").glob("*.html")}
    broken = [p for p in pages if '<h1 id="query-name">broken.jpg</h1>' in p]
    assert len(pages) == 2 and len(broken) == 1 and "could not be read" in broken[0]
    (folder / "broken.jpg").write_bytes(whole)
    assert cli(args) == 0  # the failed query is tried again, not refused as changed
    assert _candidates(run / "candidates.h5")["broken.jpg"] == reference[source]


# --- 3. damaged models ------------------------------------------------------------------------

DAMAGE = {
    "zero scale": lambda m: m["scaler"].__setitem__("scale", [0.0] * len(m["weights"])),
    "nan weight": lambda m: m["weights"].__setitem__(0, float("nan")),
    "nan bias": lambda m: m.__setitem__("bias", float("nan")),
    "huge weights": lambda m: m.__setitem__("weights", [1e308] * len(m["weights"])),
    "other kind": lambda m: m.__setitem__("kind", "sklearn.svm"),
    "short gate curve": lambda m: m["training"]["gate_curve"]["gamma"].pop(),
    "scale as text": lambda m: m["scaler"].__setitem__("scale", "big"),
}


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damaged_model_is_refused_before_any_work(tiny_building, tiny_model, tmp_path, capsys,
                                                  damage):
    model = json.loads(tiny_model.read_text())
    DAMAGE[damage](model)
    path = tmp_path / "damaged.json"
    path.write_text(json.dumps(model))  # json writes NaN as a bare NaN, as a hand edit would
    assert cli(["-q", "localize", str(tiny_building), "--out", str(tmp_path / "R"),
                "--model", str(path)]) == 1
    _one_line_error(capsys, str(path))
    assert not (tmp_path / "R").exists()


# --- 4. gate arguments, and JSON without NaN ---------------------------------------------------

@pytest.mark.parametrize("args", [["--gate", "1.5"], ["--gate", "-1"], ["--gate", "nan"],
                                  ["--target-precision", "0"], ["--target-precision", "2"],
                                  ["--target-precision", "nan"]])
def test_gate_out_of_range_is_a_usage_error(tiny_building, tiny_model, tmp_path, capsys,
                                            args):
    assert cli(["-q", "localize", str(tiny_building), "--out", str(tmp_path / "R"),
                "--model", str(tiny_model), *args]) == 2
    _one_line_error(capsys, args[0])
    assert not (tmp_path / "R").exists()


def test_evaluate_checks_the_target_precision_the_same_way(tiny_run, tiny_model, tmp_path,
                                                           capsys):
    assert cli(["-q", "evaluate", str(tiny_run), "--model", str(tiny_model), "--out",
                str(tmp_path / "E"), "--target-precision", "nan"]) == 2
    _one_line_error(capsys, "--target-precision must be a number in (0, 1]")


def _nested(inner):
    return st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner,
                                                          max_size=3)


@given(st.recursive(st.floats() | st.integers() | st.text(max_size=3) | st.none(), _nested,
                    max_leaves=8))
def test_written_json_is_always_valid_json(value):
    def strict(constant):
        raise AssertionError(f"{constant} written")

    decoded = json.loads(dumps(value), parse_constant=strict)
    flat = json.dumps(value, allow_nan=True)
    assert ("NaN" in flat or "Infinity" in flat) or decoded == json.loads(flat)


def test_queries_jsonl_is_strict_json(tiny_building, tiny_run, tiny_model, tmp_path):
    run = _copy(tiny_run, tmp_path / "R")
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run), "--model",
                str(tiny_model), "--target-precision", "1.0"]) == 0
    for line in (run / "queries.jsonl").read_text(encoding="utf-8").splitlines():
        record = json.loads(line, parse_constant=lambda c: pytest.fail(f"{c} in jsonl"))
        assert record["gamma0"] is None or math.isfinite(record["gamma0"])


# --- 5. depth -----------------------------------------------------------------------------------

@pytest.mark.parametrize("scale", [float("nan"), -0.001, 0.0, "x"])
def test_bad_depth_scale_is_named(tiny_building, tmp_path, capsys, scale):
    data = tmp_path / "B"
    shutil.copytree(tiny_building, data, ignore=shutil.ignore_patterns("images", "depth"))
    info = json.loads((data / "dataset.json").read_text())
    (data / "dataset.json").write_text(json.dumps({**info, "depth_scale": scale}))
    assert cli(["-q", "localize", str(data), "--out", str(tmp_path / "R")]) == 1
    _one_line_error(capsys, "dataset.json", "depth_scale")


def test_eight_bit_depth_png_is_refused(tiny_building, tmp_path, capsys):
    data = _copy(tiny_building, tmp_path / "B")
    name = load_dataset(data).database_names()[0]
    depth = data / "database" / "depth" / Path(name).with_suffix(".png")
    raw = cv2.imread(str(depth), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(depth), (raw // 256).astype(np.uint8))
    assert cli(["-q", "localize", str(data), "--out", str(tmp_path / "R")]) == 1
    _one_line_error(capsys, str(depth), "16-bit", "uint8")


# --- 6. evaluate's output folder -----------------------------------------------------------

def test_evaluate_does_not_write_into_the_run_or_among_other_files(tiny_run, tiny_model,
                                                                   tmp_path, capsys):
    run = _copy(tiny_run, tmp_path / "R")
    before = (run / "metrics.json").read_bytes()
    assert cli(["-q", "evaluate", str(run), "--model", str(tiny_model), "--out",
                str(run)]) == 1
    _one_line_error(capsys, "is a localization run")
    assert (run / "metrics.json").read_bytes() == before
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert cli(["-q", "evaluate", str(run), "--model", str(tiny_model), "--out",
                str(busy)]) == 1
    _one_line_error(capsys, "notes.txt")
    assert sorted(p.name for p in busy.iterdir()) == ["notes.txt"]
    assert cli(["-q", "evaluate", str(run), "--model", str(tiny_model), "--out", str(busy),
                "--overwrite"]) == 0
    assert (busy / "notes.txt").read_text() == "mine" and (busy / "metrics.json").is_file()


# --- 7. names in any script -----------------------------------------------------------------

def test_query_names_in_any_script_end_to_end(tiny_building, tiny_run, tiny_model, tmp_path):
    source = load_dataset(tiny_building).query_names()[1]
    name = "sub/é日本語.jpg"
    folder = _query_folder(tiny_building, tmp_path / "queries", {name: source})
    run = _copy(tiny_run, tmp_path / "R")
    env = {**os.environ, "LC_ALL": "C", "LANG": "C"}
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "-q", "localize",
                           str(tiny_building), "--out", str(run), "--queries", str(folder),
                           "--model", str(tiny_model)], cwd=ROOT, env=env,
                          capture_output=True)
    assert done.returncode == 0, done.stderr.decode(errors="replace")[-2000:]
    assert (run / "results_all.txt").read_text(encoding="utf-8").startswith(name + " ")
    record = json.loads((run / "queries.jsonl").read_text(encoding="utf-8"))
    assert record["query"] == name
    assert _candidates(run / "candidates.h5")[name] == \
        _candidates(tiny_run / "candidates.h5")[source]


def test_query_name_with_white_space_is_refused_before_any_work(tiny_building, tmp_path,
                                                                 capsys):
    folder = tmp_path / "queries"
    folder.mkdir()
    image = cv2.imread(str(next((tiny_building / "queries" / "images").iterdir())))
    exif = Image.Exif()
    exif[41989] = 28  # FocalLengthIn35mmFilm: the EXIF fallback gives it a camera
    Image.fromarray(image[:, :, ::-1]).save(folder / "my photo.jpg", exif=exif)
    run = tmp_path / "R"
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run),
                "--queries", str(folder)]) == 1
    _one_line_error(capsys, "my photo.jpg", "white space")
    assert not run.exists()


# --- 8. malformed JSON files -------------------------------------------------------------------

json_values = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=4),
                        st.lists(st.integers(), max_size=2),
                        st.dictionaries(st.sampled_from(["format", "layout_version",
                                                         "dense_model", "depth_scale", "x"]),
                                        st.none() | st.integers() | st.text(max_size=3),
                                        max_size=3))


@settings(max_examples=40, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(value=json_values, which=st.sampled_from(["dataset.json", "run.json",
                                                 "localizer_conf.json", "model"]))
def test_malformed_json_gives_one_line_naming_the_file(tiny_building, tiny_run, tiny_model,
                                                        tmp_path_factory, capsys, value, which):
    """Any JSON value (or not JSON at all) in a file a command reads: exit 1 or success,
    never a traceback; an error names the file."""
    tmp = tmp_path_factory.mktemp("fuzz")
    text = json.dumps(value) if value is not None or which != "run.json" else "{"
    if which == "dataset.json":
        data = tmp / "B"
        shutil.copytree(tiny_building, data, ignore=shutil.ignore_patterns("images", "depth"))
        target, args = data / "dataset.json", ["localize", str(data), "--out", str(tmp / "R")]
    elif which == "model":
        target = tmp / "model.json"
        args = ["localize", str(tiny_building), "--out", str(tmp / "R"), "--model",
                str(target)]
    else:
        run = tmp / "R"
        shutil.copytree(tiny_run, run, ignore=shutil.ignore_patterns("features-*", "*.journal"))
        target = run / which
        args = (["train", str(run), "--out", str(tmp / "m.json")] if which == "run.json"
                else ["localize", str(tiny_building), "--out", str(run)])
    target.write_text(text)
    capsys.readouterr()
    code = cli(["-q", *args])
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err, err[-1500:]
    assert str(target) in err.splitlines()[-1]


def test_dense_model_of_the_wrong_type_is_named(tiny_building, tmp_path, capsys):
    data = tmp_path / "B"
    shutil.copytree(tiny_building, data, ignore=shutil.ignore_patterns("images", "depth"))
    info = json.loads((data / "dataset.json").read_text())
    (data / "dataset.json").write_text(json.dumps({**info, "dense_model": 5}))
    assert cli(["-q", "localize", str(data), "--out", str(tmp_path / "R"), "--pv"]) == 1
    _one_line_error(capsys, "dataset.json", "dense_model")


# --- 9. damaged shards --------------------------------------------------------------------------

@pytest.mark.parametrize("store", ["features-sift-database", "features-sift-queries",
                                   "candidates-default.journal"])
@pytest.mark.parametrize("damage", ["empty", "truncated"])
def test_damaged_shard_is_set_aside_and_recomputed(tiny_building, tiny_run, tmp_path, store,
                                                   damage):
    run = _copy(tiny_run, tmp_path / "R")
    shard = sorted((run / store).glob("shard-*.h5"))[0]
    shard.write_bytes(b"" if damage == "empty" else shard.read_bytes()[:300])
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run)]) == 0
    assert (run / store / f"damaged-{shard.name}").is_file()
    assert _candidates(run / "candidates.h5") == _candidates(tiny_run / "candidates.h5")


# --- 10. COLMAP text models of pose lines ---------------------------------------------------

@pytest.mark.parametrize("layout", ["pose lines only", "empty POINTS2D lines", "no points3D"])
def test_colmap_text_model_without_observations(tiny_dataset, tmp_path, layout):
    from .writers import write_colmap

    renamed = write_colmap(tiny_dataset, tmp_path / "scene", binary=False)
    model = tmp_path / "scene" / "sparse" / "0"
    lines = [line for line in (model / "images.txt").read_text().splitlines()
             if not line.startswith("#")]
    poses = [line for line in lines if len(line.split()) == 10]
    assert len(poses) == len(renamed)
    body = {"pose lines only": poses, "no points3D": poses,
            "empty POINTS2D lines": [x for p in poses for x in (p, "")]}[layout]
    (model / "images.txt").write_text("# a header\n" + "\n".join(body) + "\n")
    if layout == "no points3D":
        (model / "points3D.txt").write_text("")
    data = load_dataset(tmp_path / "scene")
    assert len(data.database_names()) + len(data.query_names()) == len(renamed)
    for name in data.database_names():
        np.testing.assert_allclose(data.database_pose(name).matrix,
                                   tiny_dataset.database_pose(renamed[name]).matrix, atol=1e-9)
    for name in data.query_names():
        np.testing.assert_allclose(data.query_pose(name).matrix,
                                   tiny_dataset.query_pose(renamed[name]).matrix, atol=1e-9)


def test_colmap_images_txt_with_a_bad_line_is_named(tiny_dataset, tmp_path, capsys):
    from .writers import write_colmap

    write_colmap(tiny_dataset, tmp_path / "scene", binary=False)
    images = tmp_path / "scene" / "sparse" / "0" / "images.txt"
    images.write_text(images.read_text() + "7 0.5 0.5 x\n")
    assert cli(["-q", "localize", str(tmp_path / "scene"), "--out", str(tmp_path / "R")]) == 1
    _one_line_error(capsys, "images.txt:")


# --- 11. corrupt dense model -----------------------------------------------------------------

def test_corrupt_mesh_is_refused_before_any_work(tiny_building, tmp_path, capsys):
    data = _copy(tiny_building, tmp_path / "B")
    (data / "model" / "mesh.glb").write_bytes(b"glTF" + bytes(40))
    run = tmp_path / "R"
    assert cli(["-q", "localize", str(data), "--out", str(run), "--pv"]) == 1
    _one_line_error(capsys, "mesh.glb")
    assert not run.exists()


# --- 12. interrupts ---------------------------------------------------------------------------

# the CLI, whose threads' Python tracebacks SIGUSR1 writes to stderr
CLI_DUMPING_ON_SIGUSR1 = (
    "import faulthandler, runpy, signal, sys; "
    "faulthandler.register(signal.SIGUSR1, all_threads=True); "
    "sys.argv[0] = 'trustloc'; runpy.run_module('pipeline.cli', run_name='__main__')")


def _stderr_or_its_threads(proc: subprocess.Popen, timeout: float) -> str:
    """The process's stderr once it ends; a failure with every thread's traceback where it
    has not ended within `timeout` seconds."""
    try:
        return proc.communicate(timeout=timeout)[1]
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(2)
        proc.kill()
        pytest.fail(f"still running {timeout} s after the signal:\n{proc.communicate()[1]}")


@pytest.mark.slow
def test_interrupt_prints_one_line_and_the_rerun_resumes(aachen_scene, aachen_run, tmp_path):
    """SIGINT during database features, SIGTERM during the queries: one line each, exit 130
    and 143, and the last rerun ends with an uninterrupted run's candidates (on the small
    Aachen-layout scene: the signals' handling is the same for every dataset)."""
    run = tmp_path / "R"
    args = [sys.executable, "-c", CLI_DUMPING_ON_SIGUSR1, "-q", "localize", str(aachen_scene[0]),
            "--out", str(run)]
    for signum, code, store, word in ((signal.SIGINT, 130, "features-sift-database",
                                       "interrupted"),
                                      (signal.SIGTERM, 143, "candidates-default.journal",
                                       "terminated")):
        proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while not list((run / store).glob("shard-*.h5")) and time.monotonic() < deadline:
            time.sleep(0.05)  # interrupt once the stage has a shard on disk
        proc.send_signal(signum)
        err = _stderr_or_its_threads(proc, timeout=120)
        assert proc.returncode == code, err[-2000:]
        assert err.strip().splitlines() == [
            f"trustloc: {word}; rerun the same command to resume"], err[-2000:]
        # it stopped there, not at the end (else the next signal lands as Python starts)
        assert not (run / "candidates.h5").exists()
    assert subprocess.run(args, cwd=ROOT).returncode == 0
    assert _candidates(run / "candidates.h5") == _candidates(aachen_run / "candidates.h5")


def test_a_signal_lost_in_a_finalizer_still_ends_the_run_with_its_code(tmp_path, capsys,
                                                                       monkeypatch):
    """SIGTERM handled while Python runs a finalizer (its exception cannot propagate from
    there): no 'Exception ignored' noise, and the run still ends with the one line and 143."""
    from pipeline import cli as cli_module

    class Finalized:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(100_000):  # the handler runs here, inside the finalizer
                pass

    def run(args):
        Finalized()  # collected at once

    monkeypatch.setattr(cli_module, "_run", run)
    previous = signal.getsignal(signal.SIGTERM)
    try:
        assert cli(["-q", "dataset", "synthetic", str(tmp_path / "x")]) == 143
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert capsys.readouterr().err.strip().splitlines() == [
        "trustloc: terminated; rerun the same command to resume"]


def test_a_signal_while_the_command_line_is_read_gets_the_one_line(monkeypatch, capsys):
    """SIGTERM while the parser is built (it imports each stage's module): the one line and
    143, not a traceback and exit 1 (12 of 30 SIGTERMs sent in a cached run's first 2.5 s)."""
    from pipeline import cli as cli_module

    build = cli_module.build_parser

    def slow_build():
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(100_000):  # the handler runs here
            pass
        return build()

    monkeypatch.setattr(cli_module, "build_parser", slow_build)
    assert cli(["-q", "dataset", "synthetic", "x"]) == 143
    assert capsys.readouterr().err.strip().splitlines() == [
        "trustloc: terminated; rerun the same command to resume"]


def test_a_signal_lost_in_a_finalizer_is_raised_soon_after(monkeypatch, capsys):
    """SIGINT handled inside a finalizer mid-run is sent again and stops the run within a
    moment, not when the run would have ended, and the handlers before are restored."""
    from pipeline import cli as cli_module

    class Finalized:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(100_000):  # the handler runs here, inside the finalizer
                pass

    steps = []

    def run(args):
        Finalized()
        for _ in range(500):  # 5 s of work, in steps
            steps.append(time.sleep(0.01))

    monkeypatch.setattr(cli_module, "_run", run)
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    assert cli(["-q", "dataset", "synthetic", "x"]) == 130
    assert len(steps) < 100, len(steps)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    assert capsys.readouterr().err.strip().splitlines() == [
        "trustloc: interrupted; rerun the same command to resume"]


def test_a_signal_inside_an_h5py_call_is_raised_once_it_returns(tmp_path, monkeypatch,
                                                                  capsys):
    """SIGTERM handled while h5py runs Python code under HDF5 (a visit's callback) is raised
    once h5py has returned: h5py finishes its call, and the run ends with the one line and
    143 (raised inside, it came out of HDF5's attribute iteration as a SystemError)."""
    from pipeline import cli as cli_module

    with h5py.File(tmp_path / "s.h5", "w") as h5:
        for i in range(20):
            h5.create_group(f"g{i}")
    visited, after = [], []

    def visit(name, obj):
        if not visited:
            os.kill(os.getpid(), signal.SIGTERM)
        visited.append(name)
        for _ in range(100_000):  # the handler runs here, h5py's visit below it
            pass

    def run(args):
        with h5py.File(tmp_path / "s.h5", "r") as h5:
            h5.visititems(visit)
        for _ in range(500):
            after.append(time.sleep(0.01))

    monkeypatch.setattr(cli_module, "_run", run)
    assert cli(["-q", "dataset", "synthetic", "x"]) == 143
    assert len(visited) == 20 and len(after) < 100, (len(visited), len(after))
    assert capsys.readouterr().err.strip().splitlines() == [
        "trustloc: terminated; rerun the same command to resume"]


# --- 13. minor ------------------------------------------------------------------------------

@pytest.mark.parametrize("listing", ["database/poses.txt", "database/cameras.txt"])
def test_duplicate_line_names_both_lines(tiny_building, tmp_path, capsys, listing):
    data = tmp_path / "B"
    shutil.copytree(tiny_building, data, ignore=shutil.ignore_patterns("images", "depth"))
    path = data / listing
    lines = path.read_text().splitlines()
    path.write_text("\n".join([*lines, lines[2]]) + "\n")
    assert cli(["-q", "localize", str(data), "--out", str(tmp_path / "R")]) == 1
    _one_line_error(capsys, f"{listing}:{len(lines) + 1}", "first on line 3")


def test_empty_query_list_is_said_as_such(tiny_building, tmp_path, capsys):
    data = tmp_path / "B"
    shutil.copytree(tiny_building, data, ignore=shutil.ignore_patterns("images", "depth"))
    (data / "queries" / "queries_with_intrinsics.txt").write_text("# none\n")
    assert cli(["-q", "localize", str(data), "--out", str(tmp_path / "R")]) == 1
    _one_line_error(capsys, "no query images")


def test_model_from_another_run_warns_on_the_test_split(tiny_run, tiny_model, tmp_path,
                                                        caplog):
    run = _copy(tiny_run, tmp_path / "R")
    assert cli(["-q", "evaluate", str(run), "--model", str(tiny_model), "--out",
                str(tmp_path / "E")]) == 0
    assert any("was trained on" in r.getMessage() and "--split all" in r.getMessage()
               for r in caplog.records)


@pytest.mark.slow
def test_large_query_is_downscaled_to_the_database_size(tiny_building, tiny_run, tmp_path,
                                                        caplog):
    """A query 4× the database's resolution localizes as the original does (poses in its own
    pixels), and the downscale is said once."""
    data = load_dataset(tiny_building)
    folder = tmp_path / "queries"
    folder.mkdir()
    names = [q for q, cands in _best(tiny_run).items()
             if pose_error(cands.pose, data.query_pose(q))[0] < 0.1][:2]
    assert len(names) == 2
    lines = []
    for name in names:
        image = cv2.imread(str(tiny_building / "queries" / "images" / name))
        big = cv2.resize(image, None, fx=4, fy=4, interpolation=cv2.INTER_CUBIC)
        cv2.imwrite(str(folder / name), big, [cv2.IMWRITE_JPEG_QUALITY, 95])
        lines.append(data.query_camera(name).scaled(4).to_line(name))
    (folder / "queries_with_intrinsics.txt").write_text("\n".join(lines) + "\n")
    caplog.set_level("INFO", logger="localizer")
    run = with_database_of(tiny_run, tmp_path / "R")
    assert cli(["localize", str(tiny_building), "--out", str(run), "--queries",
                str(folder)]) == 0
    said = [r for r in caplog.records if "downscaled" in r.getMessage()]
    assert len(said) == 1
    for name, best in _best(run).items():
        t_err, r_err = pose_error(best.pose, data.query_pose(name))
        assert t_err < 0.25 and r_err < 5.0, (name, t_err, r_err)


def _best(run: Path) -> dict:
    """Each query's most-inliers candidate with a pose."""
    with h5py.File(run / "candidates.h5", "r") as h5:
        return {q: max(posed, key=lambda c: c.num_inliers) for q in _query_groups(h5)
                if (posed := [c for c in read_candidates(h5, q) if c.pose is not None])}


def test_write_json_replaces_non_finite_numbers(tmp_path):
    write_json(tmp_path / "x.json", {"a": float("inf"), "b": [1.0, float("nan")]})
    assert json.loads((tmp_path / "x.json").read_text()) == {"a": None, "b": [1.0, None]}


def test_pv_scores_are_bound_to_the_candidates_they_score(tiny_dataset, tiny_run, tmp_path):
    """A query re-localized (other candidates) or a PV conf changed: its cached PV scores are
    stale and recomputed; unchanged queries are skipped."""
    from verification import verify

    with h5py.File(tiny_run / "candidates.h5", "r") as h5:
        names = tiny_dataset.query_names()[:2]
        candidates = {q: read_candidates(h5, q) for q in names}
    journal = tmp_path / verify.PV_JOURNAL

    def shards() -> int:
        return len(list(journal.glob("shard-*.h5")))

    verify.main(tiny_dataset, candidates, tmp_path, conf="fast")
    assert shards() == 2
    verify.main(tiny_dataset, candidates, tmp_path, conf="fast")
    assert shards() == 2  # nothing changed: nothing recomputed
    changed = {**candidates, names[0]: candidates[names[0]][3:]}
    scores, _ = verify.read_scores(verify.main(tiny_dataset, changed, tmp_path, conf="fast"),
                                   names)
    assert shards() == 3 and sorted(scores[names[0]]) == [c.rank for c in changed[names[0]]]
    verify.main(tiny_dataset, changed, tmp_path, conf="default")
    assert shards() == 5


def test_pv_in_two_processes_scores_as_one_does(tiny_dataset, tiny_run, tmp_path, capfd):
    """`jobs=2`: spawned workers that each open the dense model once give every query the
    scores the serial stage gives, one journal shard per query, and end quietly (no stack
    trace of a terminated worker, no complaint of PyOpenGL at the interpreter's shutdown)."""
    from verification import verify

    with h5py.File(tiny_run / "candidates.h5", "r") as h5:
        names = tiny_dataset.query_names()[:4]
        candidates = {q: read_candidates(h5, q) for q in names}
    serial = verify.read_scores(verify.main(tiny_dataset, candidates, tmp_path / "serial",
                                            conf="fast"), names)[0]
    parallel = verify.read_scores(verify.main(tiny_dataset, candidates, tmp_path / "par",
                                              conf="fast", jobs=2), names)[0]
    assert parallel == serial and any(s > 0 for q in names for s in serial[q].values())
    assert len(list((tmp_path / "par" / verify.PV_JOURNAL).glob("shard-*.h5"))) == 4
    err = capfd.readouterr().err
    assert not any(noise in err for noise in ("SIGTERM", "stack trace", "Unable to import",
                                              "dict_keys")), err[-2000:]


def test_a_pv_worker_killed_fails_the_stage_and_a_rerun_resumes(tiny_dataset, tiny_run,
                                                                 tmp_path, monkeypatch):
    """A PV worker SIGKILLed (as the OOM killer does) after the first query is written: the
    stage raises WorkerDied within seconds (multiprocessing's Pool waited forever for the
    query it had lost), the finished queries stay in the journal, and a rerun verifies the
    rest with the serial stage's scores. Run in a thread so that a hang fails the test."""
    import signal

    import core.processes
    import core.store
    from verification import verify

    with h5py.File(tiny_run / "candidates.h5", "r") as h5:
        names = tiny_dataset.query_names()[:6]
        candidates = {q: read_candidates(h5, q) for q in names}
    pools, real_pool = [], core.processes.ProcessPoolExecutor
    real_write = core.store.write_shard
    monkeypatch.setattr(core.processes, "ProcessPoolExecutor",
                        lambda *a, **k: pools.append(real_pool(*a, **k)) or pools[-1])

    def write_then_kill(*args, **kwargs):
        real_write(*args, **kwargs)
        for process in list(pools[0]._processes.values()):
            os.kill(process.pid, signal.SIGKILL)

    monkeypatch.setattr(core.store, "write_shard", write_then_kill)
    kind, err = within(120, lambda: verify.main(tiny_dataset, candidates, tmp_path / "par",
                                                conf="fast", jobs=2))
    assert kind == "error" and isinstance(err, core.processes.WorkerDied), err
    assert "rerun to resume" in str(err)
    journal = tmp_path / "par" / verify.PV_JOURNAL
    kept = len(list(journal.glob("shard-*.h5")))
    assert 1 <= kept < len(names)
    monkeypatch.setattr(core.store, "write_shard", real_write)
    resumed = verify.read_scores(verify.main(tiny_dataset, candidates, tmp_path / "par",
                                             conf="fast", jobs=2), names)[0]
    assert len(list(journal.glob("shard-*.h5"))) == len(names)  # the rest, not all again
    serial = verify.read_scores(verify.main(tiny_dataset, candidates, tmp_path / "serial",
                                            conf="fast"), names)[0]
    assert resumed == serial


def test_a_run_without_ground_truth_is_a_data_error_for_train(tiny_building, tiny_run,
                                                             tmp_path, capsys):
    """Data errors exit 1 whatever module raises them (here `train` on photos without ground
    truth), usage errors 2."""
    source = load_dataset(tiny_building).query_names()[0]
    folder = _query_folder(tiny_building, tmp_path / "photos", {"photo.jpg": source})
    run = _copy(tiny_run, tmp_path / "R")
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run), "--queries",
                str(folder)]) == 0
    assert cli(["-q", "train", str(run), "--out", str(tmp_path / "m.json")]) == 1
    _one_line_error(capsys, "no ground truth to train on")
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run), "--gate", "0.5"]) == 2
    _one_line_error(capsys, "need --model")


def test_run_candidates_are_read_once_per_version_of_the_file(tiny_run, tmp_path, monkeypatch):
    """The stages of a benchmark share one read of candidates.h5; a file written again (here
    with one query's candidates cut to the first three) is read again, not served stale."""
    from pipeline import runs

    def summary(cands):
        return [(c.db_name, c.rank, c.num_inliers, c.inliers_query.tobytes()) for c in cands]

    run = _copy(tiny_run, tmp_path / "R")
    names = load_dataset(json.loads((run / "run.json").read_text())["dataset"]).query_names()
    opened = []
    real_file = h5py.File
    monkeypatch.setattr(runs.h5py, "File", lambda *a, **k: opened.append(a) or real_file(*a, **k))
    first = runs.read_run_candidates(run, names)
    again = runs.read_run_candidates(run, names[:3])
    assert len(opened) == 1 and all(summary(again[q]) == summary(first[q]) for q in names[:3])
    path = run / "candidates.h5"
    with real_file(path, "r") as old, real_file(tmp_path / "new.h5", "w") as new:
        for q in old:
            old.copy(old[q], new, q)
        replace_candidates(new, names[0], read_candidates(new, names[0])[:3])
    os.replace(tmp_path / "new.h5", path)
    changed = runs.read_run_candidates(run, names)
    assert len(opened) == 2 and len(changed[names[0]]) == 3 < len(first[names[0]])
    assert summary(changed[names[1]]) == summary(first[names[1]])


def test_a_rerun_that_computes_nothing_leaves_candidates_h5_as_it_was(tiny_building, tiny_run,
                                                                       tmp_path):
    """`localize` again over a finished run computes nothing and does not write
    candidates.h5 again (same file, so the read cache stays valid); a journal that gained a
    shard since (a run killed between the journal and the merge) is merged again."""
    from core.store import merge, write_shard

    run = _copy(tiny_run, tmp_path / "R")
    path = run / "candidates.h5"
    before = path.stat()
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run)]) == 0
    after = path.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    journal = next(run.glob("candidates-*.journal"))
    with h5py.File(path, "r") as h5:
        query = sorted(k for k in h5 if isinstance(h5[k], h5py.Group))[0]
        first = read_candidates(h5, query)
    write_shard(journal, {query: lambda group: [c.write(group.create_group(str(c.rank)))
                                                for c in first[:2]]})
    merge(journal, path)
    assert path.stat().st_ino != after.st_ino
    with h5py.File(path, "r") as h5:
        assert [c.rank for c in read_candidates(h5, query)] == [c.rank for c in first[:2]]


def test_a_run_of_the_layout_before_packing_resumes_and_reads_the_same(tiny_building,
                                                                      tiny_run, tmp_path):
    """A run whose pose-stage journal holds candidates in the layout before they were packed
    (a subgroup per candidate) resumes: `localize` recomputes only the queries whose shards
    are gone, packed, and candidates.h5 then holds both layouts and reads as the original."""
    from core.store import decode_names

    run = _copy(tiny_run, tmp_path / "R")
    shards = sorted(next(run.glob("candidates-*.journal")).glob("shard-*.h5"))
    for shard in shards:
        with h5py.File(shard, "r+") as h5:
            for query in decode_names(h5["names"][()]):
                cands, attrs = read_candidates(h5, query), dict(h5[query].attrs)
                rows = {int(r["rank"]): r for r in h5[query]["candidates"][()]} if cands else {}
                del h5[query]
                group = h5.create_group(query)
                group.attrs.update(attrs)
                for c in cands:
                    c.write(group.create_group(str(c.rank)))
                    if c.pose is not None:  # the stored numbers, not the pose's round trip
                        group[str(c.rank)].attrs.update({"qvec": rows[c.rank]["qvec"],
                                                         "tvec": rows[c.rank]["tvec"]})
    for shard in shards[-2:]:
        shard.unlink()
    assert cli(["-q", "localize", str(tiny_building), "--out", str(run)]) == 0
    with h5py.File(tiny_run / "candidates.h5", "r") as old, \
            h5py.File(run / "candidates.h5", "r") as resumed:
        queries = _query_groups(old)
        assert sorted(_query_groups(resumed)) == sorted(queries)
        packed = ["candidates" in resumed[q] for q in queries if len(resumed[q])]
        assert any(packed) and not all(packed)
        for query in queries:
            assert [c.stored_fields() for c in read_candidates(resumed, query)] == [
                c.stored_fields() for c in read_candidates(old, query)], query
