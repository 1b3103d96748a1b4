"""The core package: it imports no other trustloc package, the others use it for file I/O,
and its line-numbered reader numbers lines as an editor does."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from core.errors import DataError
from core.textfile import UniqueNames, all_lines, numbered_lines, parse_floats

from .conftest import within

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "localizer", "confidence", "verification", "pipeline")
IO_MODULES = {"atomic", "jsonfile", "store", "textfile"}


def _imports(package: str) -> set[str]:
    """Every absolute module a package's files import."""
    names = set()
    for path in (ROOT / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module)
            elif isinstance(node, ast.Import):
                names.update(alias.name for alias in node.names)
    return names


def test_core_imports_no_other_trustloc_package():
    imported = {name.split(".")[0] for name in _imports("core")}
    assert imported.isdisjoint(set(PACKAGES) - {"core"})


@pytest.mark.parametrize("package", ["confidence", "verification"])
def test_confidence_and_verification_take_file_io_from_core(package):
    from_localizer = {n for n in _imports(package) if n.split(".")[0] == "localizer"}
    assert not {n.split(".")[-1] for n in from_localizer} & IO_MODULES
    assert {n.split(".")[0] for n in _imports(package)} & {"core"}


lines_of_text = st.lists(st.one_of(
    st.just(""), st.just("   "), st.just("# a comment"),
    st.text(alphabet="ab 1.5\t", min_size=1, max_size=12)), max_size=20)


@given(lines_of_text, st.integers(0, 3))
def test_numbered_lines_against_enumerate(tmp_path_factory, lines, skip):
    path = tmp_path_factory.mktemp("text") / "list.txt"
    path.write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    expected = [(n, raw.strip()) for n, raw in enumerate(lines, start=1)
                if n > skip and raw.strip() and not raw.strip().startswith("#")]
    got = [(line.number, line.text) for line in numbered_lines(path, "a list", skip=skip)]
    assert got == expected
    every = all_lines(path, "a list")
    assert [line.number for line in every] == list(range(1, len(lines) + 1))


def test_errors_name_the_file_and_line(tmp_path):
    path = tmp_path / "cameras.txt"
    path.write_text("# header\na 1\n\nb 2\na 3\n", encoding="utf-8")
    names = UniqueNames()
    with pytest.raises(DataError, match=r"cameras.txt:5: a is listed again \(first on line 2\)"):
        for line in numbered_lines(path, "cameras"):
            names.add(line.tokens[0], line)
    with pytest.raises(DataError, match=r"cameras.txt:2: focal must be numbers"):
        line = next(numbered_lines(path, "cameras"))
        parse_floats(line.tokens, line.where, "focal")
    with pytest.raises(DataError, match=r"nothing.txt: the camera list is missing"):
        list(numbered_lines(tmp_path / "nothing.txt", "the camera list"))
    (tmp_path / "latin1.txt").write_bytes(b"caf\xe9 1\n")
    with pytest.raises(DataError, match=r"latin1.txt: cannot read the camera list"):
        list(numbered_lines(tmp_path / "latin1.txt", "the camera list"))
    assert [line.text for line in numbered_lines(tmp_path / "latin1.txt", "x",
                                                 errors="replace")] == ["caf\ufffd 1"]


@pytest.mark.parametrize("tokens", [["1", "nan"], ["1", "inf"], ["x"]])
def test_parse_floats_refuses_what_is_not_a_finite_number(tokens):
    with pytest.raises(DataError, match="f.txt:3: the focal"):
        parse_floats(tokens, "f.txt:3", "the focal")


def test_work_in_processes_yields_every_result_and_fails_when_workers_cannot_start():
    """`abs` of each item in two spawned workers; workers whose initializer fails (`int`
    of "x") are an error naming what is left, where multiprocessing's Pool started new ones
    forever."""
    from core.processes import WorkerDied, unordered_in_processes

    kind, value = within(60, lambda: sorted(unordered_in_processes(abs, [-1, -2, 3], 2)))
    assert (kind, value) == ("ok", [1, 2, 3])
    kind, err = within(60, lambda: list(unordered_in_processes(
        abs, [-1, -2, 3], 2, int, ("x",), "the test", "rerun it")))
    assert kind == "error" and isinstance(err, WorkerDied), err
    assert str(err).startswith("the test: a worker process ended abruptly")
    assert str(err).endswith("with 3 of 3 items unfinished; rerun it")


def _die_while_sending(item: int) -> int:
    """Item 0: die as the OOM killer would while the result is half sent (a message's
    header and its first bytes in the results pipe, written on the pipe of
    concurrent.futures' worker loop, the caller); the others take a while."""
    import os
    import signal
    import struct
    import sys
    import time

    if item != 0:
        time.sleep(0.5)
        return item
    results = sys._getframe(1).f_locals["result_queue"]
    os.write(results._writer.fileno(), struct.pack("!i", 1 << 20) + b"x" * 1000)
    os.kill(os.getpid(), signal.SIGKILL)
    return item


def test_a_worker_that_dies_while_sending_its_result_fails_the_work():
    """CPython's pool then waits for the rest of the message for ever (reproduced on 3.11:
    the PV stage's test hung once in a full suite); here it breaks within seconds."""
    from core.processes import WorkerDied, unordered_in_processes

    kind, err = within(60, lambda: list(unordered_in_processes(
        _die_while_sending, [0, 1, 2], 2, what="the test")))
    assert kind == "error" and isinstance(err, WorkerDied), err
    assert str(err).startswith("the test: a worker process ended abruptly")


class _Box:
    """A result that can be watched with a weak reference."""

    def __init__(self, value: int) -> None:
        self.value = value


def _boxed(value: int) -> _Box:
    return _Box(value)


def test_work_in_processes_lets_go_of_each_result_once_yielded():
    """Only the result being handed over is held: every earlier one is garbage once the
    caller drops it (holding every future held every result, 0.4 GB of PV's renders)."""
    import gc
    import weakref

    from core.processes import unordered_in_processes

    def consume():
        seen, alive = [], []
        for box in unordered_in_processes(_boxed, list(range(12)), 2):
            seen.append(box.value)
            gc.collect()
            alive.append(sum(ref() is not None for ref in refs))
            refs.append(weakref.ref(box))
            del box
        return sorted(seen), max(alive)

    refs: list = []
    kind, value = within(60, consume)
    assert (kind, value) == ("ok", (list(range(12)), 0))


_FAULTS_PER_IMAGE = """
import resource, sys
from core import heap
from localizer.features import SiftExtractor
from pipeline.datasets import load_dataset
if sys.argv[1] == "held":
    heap.hold_freed_memory()
dataset = load_dataset(sys.argv[2])
images = [dataset.query_image(q) for q in dataset.query_names()[:4]]
sift = SiftExtractor()
for image in images:  # the heap grows to what the images need
    sift(image)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for image in images:
    sift(image)
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / len(images))
"""


def _heap_script(script: str, *args: str) -> float:
    """The number a heap measurement prints last, run in a fresh process (whose heap is its
    own); skipped where the C library is not glibc."""
    import subprocess
    import sys

    from core import heap

    if heap._libc() is None:
        pytest.skip("not glibc: its thresholds are not set")
    run = subprocess.run([sys.executable, "-c", script, *args],
                         cwd=Path(__file__).resolve().parents[1], capture_output=True,
                         text=True, check=True)
    return float(run.stdout.split()[-1])


def test_a_held_heap_does_not_fault_sifts_memory_in_again_for_every_image(tiny_building):
    # the live localizer's features in the main thread: 17,000 page faults an image of the
    # demo building without (60–70 ms of kernel time), a few with
    def faults(mode: str) -> float:
        return _heap_script(_FAULTS_PER_IMAGE, mode, str(tiny_building))

    plain = faults("plain")  # ~600–3,700 here: glibc's thresholds follow the heap's history
    if plain < 200:
        pytest.skip(f"this C library keeps SIFT's memory by itself ({plain:.0f} faults)")
    assert faults("held") < 0.1 * plain


_HELD_THEN_GIVEN_BACK = """
import os
import numpy as np
from core import heap
def resident():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
with heap.held():
    blocks = [np.ones(1 << 18, np.float32) for _ in range(48)]  # 48 MB from the heap
    del blocks
    held = resident()
print((held - resident()) / 2**20)
"""


def test_a_stage_loops_held_memory_is_given_back_when_it_ends():
    # what a stage's loop held between its images must not raise the peak of the code
    # after it (the index build, the journal's merge)
    if not Path("/proc/self/statm").is_file():
        pytest.skip("no /proc to read the resident memory from")
    assert _heap_script(_HELD_THEN_GIVEN_BACK) > 32  # MB given back on leaving
