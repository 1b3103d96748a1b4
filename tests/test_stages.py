"""The localizer's stages one by one on the tiny building: each stage's file, its reuse, and
several confs side by side in one run folder."""

from __future__ import annotations

import functools
import itertools
import os

import h5py
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from core.errors import DataError
from core.pose import is_correct
from core.store import ShardedH5, write_shard
from localizer import localize, match_features, pairs_from_retrieval, stages
from localizer.candidate import read_candidates
from localizer.matching import mutual_nn, mutual_nn_ratio

from .conftest import with_database_of
from .test_localizer import _unit_rows

QUERIES = 2


def _candidates(path):
    with h5py.File(path, "r") as h5:
        return {q: [(c.db_name, c.num_inliers, None if c.pose is None else c.pose.matrix.tolist())
                    for c in read_candidates(h5, q)] for q in h5}


def test_each_stage_file_and_a_second_run_reads_them(tiny_dataset, tiny_run, tmp_path, spies):
    queries = tiny_dataset.query_names()[:QUERIES]
    run = with_database_of(tiny_run, tmp_path / "run")
    localize.main(tiny_dataset, run, queries=queries)
    conf = localize.confs["default"]
    # features keyed by image name, as the session's run computed them
    with ShardedH5(stages.query_features(run, "sift")) as mine, \
            ShardedH5(stages.query_features(tiny_run, "sift")) as theirs:
        assert mine.names() == queries
        for q in queries:
            assert mine[q]["descriptors"].dtype == np.float32
            np.testing.assert_array_equal(mine[q]["keypoints"][()], theirs[q]["keypoints"][()])
    # the pairs file: `query db`, each query's top k in the candidates' rank order
    pairs = pairs_from_retrieval.read_pairs(stages.pairs_file(run, conf))
    candidates = _candidates(run / "candidates.h5")
    assert sorted(pairs) == queries
    for q in queries:
        assert pairs[q] == [db for db, _, _ in candidates[q]] and len(pairs[q]) == 10
    # matches keyed by pair: the matcher on the two stored descriptor sets
    with ShardedH5(stages.matches_store(run, conf)) as matches, \
            ShardedH5(stages.query_features(run, "sift")) as qf, \
            ShardedH5(stages.database_features(run, "sift")) as dbf, \
            h5py.File(run / "candidates.h5", "r") as h5:
        for q in queries:
            by_db = match_features.read_matches(matches[q])
            assert list(by_db) == pairs[q]
            for cand in read_candidates(h5, q):
                expected = mutual_nn_ratio(qf[q]["descriptors"][()],
                                           dbf[cand.db_name]["descriptors"][()].astype(
                                               np.float32), 0.8)
                np.testing.assert_array_equal(by_db[cand.db_name], expected)
                assert cand.num_matches == len(expected)
    # a second run computes nothing and gives the same candidates
    assert sorted(spies["PoseEstimator"]) == queries
    spies.clear()
    localize.main(tiny_dataset, run, queries=queries)
    assert spies == {}
    assert _candidates(run / "candidates.h5") == candidates
    # the pose stage alone, rerun from the other stages' files, gives the same candidates
    stages.candidates_journal(run, "default").rename(tmp_path / "old-journal")
    localize.main(tiny_dataset, run, queries=queries)
    assert list(spies) == ["PoseEstimator"]
    assert _candidates(run / "candidates.h5") == candidates


def test_database_features_in_threads_are_the_ones_extracted_one_at_a_time(
        tiny_dataset, tiny_run, tmp_path, monkeypatch):
    from localizer import extract_features

    assert extract_features.FEATURE_THREADS > 1  # what made the session's run
    monkeypatch.setattr(extract_features, "FEATURE_THREADS", 1)
    folder = extract_features.extract_database(tiny_dataset, tmp_path, "sift")
    with ShardedH5(folder) as serial, \
            ShardedH5(stages.database_features(tiny_run, "sift")) as threaded:
        assert serial.names() == threaded.names() == tiny_dataset.database_names()
        for name in tiny_dataset.database_names():
            for key in ("keypoints", "descriptors", "points3d"):
                np.testing.assert_array_equal(serial[name][key][()], threaded[name][key][()])


def test_query_features_with_jobs_are_extracted_in_threads_of_this_process(
        tiny_dataset, tiny_run, tmp_path, monkeypatch):
    """`--jobs 2`: two extractors made here, in two threads (not in worker processes, which
    would not see this patch), and the features those of the serial run."""
    import threading

    from localizer import extract_features

    made = []
    original = extract_features.QueryExtractor.__init__

    def spy(self, *args, **kwargs):
        made.append(threading.get_ident())
        original(self, *args, **kwargs)

    monkeypatch.setattr(extract_features.QueryExtractor, "__init__", spy)
    queries = tiny_dataset.query_names()[:6]
    folder = extract_features.extract_queries(tiny_dataset, tmp_path, "sift", queries, jobs=2)
    assert len(made) == 2 and len(set(made)) == 2
    with ShardedH5(folder) as threaded, \
            ShardedH5(stages.query_features(tiny_run, "sift")) as serial:
        assert sorted(threaded.names()) == sorted(queries)
        for name in queries:
            for key in ("keypoints", "descriptors"):
                np.testing.assert_array_equal(threaded[name][key][()], serial[name][key][()])


class _SlowWorker:
    """A per-query worker whose queries take unequal times, so that threads finish out of
    order; records the thread it ran each query in, and whether it was closed."""

    made: list = []

    def __init__(self) -> None:
        self.closed, self.done = False, []
        _SlowWorker.made.append(self)

    def __call__(self, query: str) -> tuple[str, int]:
        import threading
        import time

        if query == "fail":
            raise ValueError("query fail: unreadable")
        time.sleep(0.002 * (int(query) % 5))
        self.done.append(query)
        return query, threading.get_ident()

    def close(self) -> None:
        self.closed = True


def test_worker_threads_yield_in_order_with_a_worker_each_and_close_them(monkeypatch):
    monkeypatch.setattr(_SlowWorker, "made", [])
    todo = [str(i) for i in range(40)]
    results = list(stages.run_batches(_SlowWorker, todo, threads=3))
    assert [q for q, _ in results] == todo and [r[0] for _, r in results] == todo
    assert 1 < len(_SlowWorker.made) <= 3 and all(w.closed for w in _SlowWorker.made)
    assert len({thread for _, (_, thread) in results}) == len(_SlowWorker.made)
    # a failing query raises where its result comes, its workers closed, the rest not run
    monkeypatch.setattr(_SlowWorker, "made", [])
    with pytest.raises(ValueError, match="query fail"):
        list(stages.run_batches(_SlowWorker, [*todo[:5], "fail", *todo[5:]], threads=2))
    assert all(w.closed for w in _SlowWorker.made)
    assert sum(len(w.done) for w in _SlowWorker.made) <= 5 + 2 * 2


class _LoggingWorker:
    """A worker that writes when it is made and closed, and answers with its process and
    its own id (in loky's processes, where the test cannot look)."""

    made = itertools.count()  # per process: an address may be a later worker's again

    def __init__(self, log) -> None:
        self.log, self.id = log, f"{os.getpid()}:{next(self.made)}"
        self._write("made")

    def _write(self, event: str) -> None:
        if not os.path.isdir(os.path.dirname(self.log)):
            return  # a worker a process kept from a test whose folder is gone, closed late
        with open(self.log, "a", encoding="utf-8") as f:
            f.write(f"{event} {self.id}\n")

    def __call__(self, query: str) -> tuple[str, str]:
        return query, self.id

    def close(self) -> None:
        self._write("closed")


def test_processes_keep_one_worker_for_a_run_and_close_it_when_the_next_begins(tmp_path):
    log = tmp_path / "workers.log"
    first = [str(i) for i in range(6 * stages.QUERY_BATCH)]
    second = [f"b{i}" for i in range(6 * stages.QUERY_BATCH)]
    make = functools.partial(_LoggingWorker, log)
    results = dict(stages.run_batches(make, first, jobs=2))
    assert sorted(results) == sorted(first)
    by_process = {}
    for _, worker in results.values():
        by_process.setdefault(worker.split(":")[0], set()).add(worker)
    assert all(len(workers) == 1 for workers in by_process.values())  # one a process
    again = dict(stages.run_batches(make, second, jobs=2))
    assert sorted(again) == sorted(second)
    assert not {w for _, w in again.values()} & {w for _, w in results.values()}
    events = [line.split() for line in log.read_text().splitlines()]
    for process in {w.split(":")[0] for _, w in [*results.values(), *again.values()]}:
        mine = [(event, worker) for event, worker in events if worker.startswith(process + ":")]
        # a process's workers: each made once, and closed before the process makes the next
        made = [worker for event, worker in mine if event == "made"]
        assert len(made) == len(set(made))
        for earlier, later in zip(made, made[1:], strict=False):
            assert mine.index(("closed", earlier)) < mine.index(("made", later))
    # batches run in this process (as joblib may, nested in a worker): kept for the run only
    log.write_text("")
    first = stages._run_batch(make, ["q1"], "here-1")[0][1][1]
    assert stages._run_batch(make, ["q2"], "here-1")[0][1][1] == first
    stages._release("here-2")
    assert "closed" not in log.read_text()
    stages._release("here-1")
    assert log.read_text().splitlines() == [f"made {first}", f"closed {first}"]


class _CountedFactory:
    """A worker factory that writes a line each time it is unpickled (in loky's processes,
    where the test cannot look)."""

    def __init__(self, log) -> None:
        self.log = log

    def __reduce__(self):
        return _loaded_factory, (self.log,)

    def __call__(self) -> _LoggingWorker:
        return _LoggingWorker(self.log)


def _loaded_factory(log) -> _CountedFactory:
    with open(log, "a", encoding="utf-8") as f:
        f.write(f"loaded {os.getpid()}\n")
    return _CountedFactory(log)


def test_processes_load_a_runs_worker_factory_once_each_not_once_a_batch(tmp_path):
    # the pose stage's factory holds the dataset: unpickled for every batch, it cost the
    # worker ~9 ms and the dispatching thread ~14 ms a batch on the demo building
    log = tmp_path / "factory.log"
    todo = [str(i) for i in range(8 * stages.QUERY_BATCH)]
    results = dict(stages.run_batches(_CountedFactory(log), todo, jobs=2))
    assert sorted(results) == sorted(todo)
    loads = [line.split()[1] for line in log.read_text().splitlines()
             if line.startswith("loaded")]
    processes = {worker.split(":")[0] for _, worker in results.values()}
    assert sorted(loads) == sorted(processes)  # one load in each process that worked


def test_job_batches_end_in_single_queries_so_no_worker_waits_on_a_last_batch():
    todo = [str(i) for i in range(30)]
    batches = stages.job_batches(todo, 2)
    assert [q for b in batches for q in b] == todo
    tail = 2 * stages.QUERY_BATCH
    assert all(len(b) == 1 for b in batches[-tail:])
    assert all(len(b) == stages.QUERY_BATCH for b in batches[:-tail][:-1])
    assert stages.job_batches(todo[:3], 2) == [["0"], ["1"], ["2"]]
    assert stages.job_batches([], 2) == []


def test_two_confs_side_by_side_share_only_their_common_stages(tiny_dataset, tiny_run, tmp_path,
                                                               spies):
    """`vlad` shares `default`'s features and index but not its pairs, matches or
    candidates; `fast` (other features) shares nothing; switching back recomputes nothing."""
    queries = tiny_dataset.query_names()[:QUERIES]
    run = with_database_of(tiny_run, tmp_path / "run")
    localize.main(tiny_dataset, run, queries=queries)
    default = _candidates(run / "candidates.h5")
    spies.clear()
    localize.main(tiny_dataset, run, conf="vlad", queries=queries)
    assert "QueryExtractor" not in spies and sorted(spies["Retriever"]) == queries
    vlad = _candidates(run / "candidates.h5")
    assert vlad != default
    with h5py.File(run / "candidates.h5", "r") as h5:  # VLAD's own order, not the rerank's
        scores = [c.retrieval_score for c in read_candidates(h5, queries[0])]
    assert scores == sorted(scores, reverse=True)
    spies.clear()
    localize.main(tiny_dataset, run, conf="fast", queries=queries)
    assert sorted(spies["QueryExtractor"]) == queries
    assert stages.database_features(run, "sift-1k").is_dir()
    spies.clear()
    localize.main(tiny_dataset, run, conf="default", queries=queries)
    assert spies == {} and _candidates(run / "candidates.h5") == default
    names = sorted(p.name for p in run.iterdir())
    assert [n for n in names if n.startswith("candidates-")] == [
        "candidates-default.journal", "candidates-fast.journal", "candidates-vlad.journal"]
    assert len([n for n in names if n.startswith("pairs-") and n.endswith(".txt")]) == 3


def test_a_pairs_file_line_of_another_form_is_named(tmp_path):
    path = tmp_path / "pairs.txt"
    path.write_text("q1.jpg db1.jpg\n# comment\nq1.jpg db2.jpg extra\n")
    with pytest.raises(DataError, match=r"pairs.txt, line 3: expected `query db`"):
        pairs_from_retrieval.read_pairs(path)
    path.write_text("q1.jpg db1.jpg\nq2.jpg db1.jpg\nq1.jpg db2.jpg\n")
    assert pairs_from_retrieval.read_pairs(path) == {"q1.jpg": ["db1.jpg", "db2.jpg"],
                                                      "q2.jpg": ["db1.jpg"]}


_WRITES = st.lists(st.lists(st.tuples(st.sampled_from("abcd"), st.sampled_from([None, "d1", "d2"]),
                                      st.booleans()), min_size=1, max_size=3,
                             unique_by=lambda w: w[0]), min_size=1, max_size=6)


def _fill_entry(group, inputs, failed) -> None:
    """A store entry of nothing but its inputs digest (None: none) and failure mark."""
    if inputs is not None:
        group.attrs["inputs"] = inputs
    if failed:
        group.attrs["error"] = "unreadable image"


@settings(max_examples=25, deadline=None)
@given(writes=_WRITES)
def test_a_stores_inputs_are_the_attributes_of_the_last_shard_holding_each_name(
        tmp_path_factory, writes):
    """`ShardedH5.inputs` (cached per shard file, across stores of a process) against the
    attributes read from the shard itself, after each write: a name written again wins,
    a shard read before and a store opened again are served from the cache."""
    folder = tmp_path_factory.mktemp("store") / "store"

    for k, shard in enumerate(writes):
        write_shard(folder, {name: functools.partial(_fill_entry, inputs=inputs, failed=failed)
                             for name, inputs, failed in shard})
        with ShardedH5(folder) as store:
            for name in store.names():
                attrs = store[name].attrs
                assert store.inputs(name) == (attrs.get("inputs"), "error" in attrs)
            last = {name: (inputs, failed) for s in writes[:k + 1]
                    for name, inputs, failed in s}
            assert {name: store.inputs(name) for name in store.names()} == last


class _CountingH5py:
    """h5py for `core.store`, its `File` openings recorded by file name."""

    def __init__(self) -> None:
        self.opened: list[str] = []

    def __getattr__(self, name):
        return getattr(h5py, name)

    def File(self, path, *args, **kwargs):  # noqa: N802 (h5py's name)
        self.opened.append(os.path.basename(path))
        return h5py.File(path, *args, **kwargs)


_STORE_OPS = st.lists(st.one_of(
    st.tuples(st.just("write"), st.lists(st.tuples(st.sampled_from("abcde"),
                                                   st.none() | st.sampled_from(["d1", "d2"]),
                                                   st.booleans()),
                                         min_size=1, max_size=3, unique_by=lambda w: w[0])),
    st.tuples(st.just("discard"), st.sampled_from("abcde")),
    st.tuples(st.just("garble"), st.sampled_from([b"", b"{", b"[]", b'{"shards": 3}',
                                                  b'{"shards": {"shard-000000.h5": 1}}'])),
    st.tuples(st.just("remove"),)), min_size=1, max_size=10)


@settings(max_examples=40, deadline=None)
@given(ops=_STORE_OPS)
# the index of a discarded last shard taken again by the next: a stale entry of that name
@example(ops=[("write", [("a", "d1", False)]), ("write", [("b", "d1", False)]),
              ("discard", "b"), ("write", [("c", "d2", True)])])
def test_a_store_opened_afresh_takes_from_its_contents_file_what_its_shards_hold(
        tmp_path_factory, ops):
    """A store opened by a fresh process (this process's cache of shards emptied) against
    the shards read one by one, after shards written, a name discarded (its shard rewritten,
    an index taken again), the contents file garbled or removed: the same names and inputs;
    and opened afresh once more, not one shard file opened for them."""
    import core.store

    folder = tmp_path_factory.mktemp("store") / "store"

    def read_one_by_one() -> dict:
        held = {}
        for shard in sorted(folder.glob("shard-*.h5")):
            with h5py.File(shard, "r") as h5:
                for name in (n.decode() for n in h5["names"][()]):
                    held[name] = (h5[name].attrs.get("inputs"), "error" in h5[name].attrs)
        return held

    def opened_afresh() -> dict:
        core.store._SHARDS.clear()
        with ShardedH5(folder) as store:
            return {name: store.inputs(name) for name in store.names()}

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(core.store, "SAVE_CONTENTS_AFTER", 1)
        for op in ops:
            if op[0] == "write":
                write_shard(folder, {name: functools.partial(_fill_entry, inputs=inputs,
                                                             failed=failed)
                                     for name, inputs, failed in op[1]})
            elif op[0] == "discard" and folder.is_dir():
                core.store.discard(folder, [op[1]])
            elif op[0] == "garble" and folder.is_dir():
                (folder / core.store.CONTENTS_FILE).write_bytes(op[1])
            elif op[0] == "remove":
                (folder / core.store.CONTENTS_FILE).unlink(missing_ok=True)
            assert opened_afresh() == read_one_by_one()
            counting = _CountingH5py()
            patch.setattr(core.store, "h5py", counting)
            assert opened_afresh() == read_one_by_one()
            patch.setattr(core.store, "h5py", h5py)
            assert counting.opened == []


def test_a_store_whose_contents_file_cannot_be_written_opens_all_the_same(tmp_path,
                                                                          monkeypatch):
    """A folder its contents file cannot be written to (read-only media; as root, a test
    cannot make one, so the write fails here as it would there): the store opens afresh
    with every name, and leaves no file behind."""
    import core.store

    folder = tmp_path / "store"
    for k in range(core.store.SAVE_CONTENTS_AFTER + 2):
        write_shard(folder, {f"q{k}": lambda group, k=k: group.attrs.update(inputs=f"d{k}")})

    def read_only(path, *args, **kwargs):
        raise PermissionError(13, "Read-only file system", str(path))

    monkeypatch.setattr(core.store, "write_json", read_only)
    core.store._SHARDS.clear()
    with ShardedH5(folder) as store:
        assert {n: store.inputs(n) for n in store.names()} == {
            f"q{k}": (f"d{k}", False) for k in range(core.store.SAVE_CONTENTS_AFTER + 2)}
    assert not (folder / core.store.CONTENTS_FILE).exists()


def test_a_store_keeps_at_most_its_bound_of_shard_files_open(tmp_path, monkeypatch):
    """Reading every name of a store of more shards than MAX_OPEN_SHARDS (here 4, of 10)
    again and again: every value read right, at most 4 files open at once (the process's
    open file descriptors counted), all closed with the store."""
    import core.store

    monkeypatch.setattr(core.store, "MAX_OPEN_SHARDS", 4)
    folder = tmp_path / "store"
    for k in range(10):
        write_shard(folder, {f"q{k}": lambda group, k=k: group.create_dataset("v", data=[k])})

    def open_files() -> int:
        return sum(1 for fd in os.listdir("/proc/self/fd")
                   if os.path.realpath(f"/proc/self/fd/{fd}").startswith(str(folder)))

    with ShardedH5(folder) as store:
        for k in [*range(10), 3, 9, 0, *range(10)]:
            assert store[f"q{k}"]["v"][()].tolist() == [k]
            assert open_files() <= 4
        assert open_files() == 4
    assert open_files() == 0


_SHARD_OPS = st.lists(st.one_of(st.just(("ours",)), st.just(("other",)), st.just(("rmtree",)),
                                st.tuples(st.just("unlink"), st.integers(0, 20))),
                      min_size=1, max_size=12)


@settings(max_examples=40, deadline=None)
@given(ops=_SHARD_OPS)
def test_a_new_shard_always_comes_after_every_shard_in_its_folder(tmp_path_factory, ops):
    """`write_shard`'s index (kept from this process's last write to the folder) against
    listing the folder: one past its highest shard, whatever else wrote a shard (a file made
    here without `write_shard`), removed one or removed the folder in between."""
    import shutil

    folder = tmp_path_factory.mktemp("store") / "store"

    def listed() -> list[int]:
        return sorted(int(p.stem.split("-")[1]) for p in folder.glob("shard-*.h5"))

    for k, op in enumerate(ops):
        shards = listed() if folder.is_dir() else []
        expected = shards[-1] + 1 if shards else 0
        if op[0] == "ours":
            path = write_shard(folder, {f"n{k}": lambda group: None})
            assert path.name == f"shard-{expected:06d}.h5"
            with ShardedH5(folder) as store:
                assert store.shard_of(f"n{k}") == path
        elif op[0] == "other":
            folder.mkdir(parents=True, exist_ok=True)
            with h5py.File(folder / f"shard-{expected:06d}.h5", "w") as h5:
                h5.create_dataset("names", data=np.array([f"o{k}".encode()]))
        elif op[0] == "unlink" and shards:
            (folder / f"shard-{shards[op[1] % len(shards)]:06d}.h5").unlink()
        elif op[0] == "rmtree":
            shutil.rmtree(folder, ignore_errors=True)


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_mutual_nn_matches_brute_force(data):
    """InLoc's matcher: every pair that is each other's nearest neighbour, no ratio test
    (ties: the first row and the first column, as an argmax takes them)."""
    a = data.draw(_unit_rows(data.draw(st.integers(1, 12))))
    b = data.draw(_unit_rows(data.draw(st.integers(1, 12))))
    sim = a.astype(np.float32) @ b.astype(np.float32).T
    expected = []
    for i in range(len(a)):
        j = int(np.argmax(sim[i]))
        if int(np.argmax(sim[:, j])) == i:
            expected.append((i, j))
    assert [tuple(m) for m in mutual_nn(a, b)] == expected


def test_inloc_conf_matches_dense_features_on_the_default_pairs(tiny_dataset, tiny_run,
                                                                tmp_path, spies):
    """`inloc` reuses `default`'s pairs (no retrieval of its own), matches dense RootSIFT by
    mutual nearest neighbours alone (the brute-force matcher on the stored descriptors), and
    gives right poses with many inliers where `default` does (three such queries)."""
    queries = [tiny_dataset.query_names()[i] for i in (1, 4, 5)]
    run = with_database_of(tiny_run, tmp_path / "run")
    localize.main(tiny_dataset, run, queries=queries)
    spies.clear()
    localize.main(tiny_dataset, run, conf="inloc", queries=queries)
    assert "Retriever" not in spies and sorted(spies["Matcher"]) == queries
    conf = localize.confs["inloc"]
    assert stages.pairs_file(run, conf) == stages.pairs_file(run, localize.confs["default"])
    with ShardedH5(stages.matches_store(run, conf)) as matches, \
            ShardedH5(stages.query_features(run, "dense")) as qf, \
            ShardedH5(stages.database_features(run, "dense")) as dbf:
        q = queries[0]
        by_db = match_features.read_matches(matches[q])
        for db, found in list(by_db.items())[:3]:
            expected = mutual_nn(qf[q]["descriptors"][()],
                                 dbf[db]["descriptors"][()].astype(np.float32))
            np.testing.assert_array_equal(found, expected)
    with h5py.File(run / "candidates.h5", "r") as h5:
        for q in queries:  # some candidate right, from many inliers among many matches
            right = [c for c in read_candidates(h5, q) if c.pose is not None
                     and is_correct(c.pose, tiny_dataset.query_pose(q), 0.25, 5.0)]
            assert right and max(c.num_inliers for c in right) >= 30, q


def test_dense_extractor_samples_a_grid_in_full_image_pixels():
    import cv2

    from localizer.features import DenseExtractor

    rng = np.random.default_rng(0)
    image = cv2.GaussianBlur(rng.uniform(0, 255, (480, 640)).astype(np.float32), (0, 0), 2)
    image = np.clip(image, 0, 255).astype(np.uint8)
    kp, desc, energy = DenseExtractor(width=320, step=6, bin_size=4)(image)
    assert len(kp) == len(desc) == len(energy) > 1000
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    assert np.all(np.diff(energy) <= 0)  # strongest first
    # grid points (8 + 6 i) of the half-size image, pixel centres in full-size COLMAP pixels
    small = kp / 2.0 - 0.5
    np.testing.assert_allclose((small - 8) % 6, 0.0, atol=1e-4)
    blank = np.full((480, 640), 128, np.uint8)
    assert len(DenseExtractor()(blank)[0]) == 0


@pytest.mark.slow
def test_each_stage_alone_from_its_command_line_gives_the_pipelines_candidates(
        tiny_building, tiny_run, tmp_path):
    """`python -m localizer.<stage>` one after the other, as hloc's modules run, and the
    orchestrator after them (which then finds every stage done) give the session run's
    candidates."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    run = with_database_of(tiny_run, tmp_path / "run")
    for module, args in (("extract_features", [str(tiny_building)]),
                         ("pairs_from_retrieval", [str(tiny_building)]),
                         ("match_features", []), ("localize", [str(tiny_building)])):
        done = subprocess.run([sys.executable, "-m", f"localizer.{module}", *args, "--out",
                               str(run)], cwd=root, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-1500:]
        assert done.stdout.strip().startswith(str(run)), done.stdout
    assert _candidates(run / "candidates.h5") == _candidates(tiny_run / "candidates.h5")
