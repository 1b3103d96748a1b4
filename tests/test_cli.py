"""The `trustloc` command line: exit codes and messages."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from pipeline.cli import main


def test_dataset_synthetic_writes_a_dataset(tmp_path):
    out = tmp_path / "b"
    assert main(["-q", "dataset", "synthetic", str(out), "--size", "tiny", "--seed", "2"]) == 0
    info = json.loads((out / "dataset.json").read_text())
    assert info["size"] == "tiny" and info["seed"] == 2


def test_busy_output_folder_is_a_data_error(tmp_path, capsys):
    (tmp_path / "x.txt").write_text("keep")
    code = main(["dataset", "synthetic", str(tmp_path), "--size", "tiny"])
    assert code == 1
    assert "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "x.txt").read_text() == "keep"


def test_unknown_size_lists_the_valid_ones():
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", "dataset", "synthetic",
                             "/tmp/never", "--size", "huge"], capture_output=True, text=True)
    assert result.returncode == 2
    assert "tiny" in result.stderr and "large" in result.stderr


def test_unknown_gl_platform_is_named():
    from verification.render import RenderError, import_pyrender

    with pytest.raises(RenderError, match="osmesa, egl"):
        import_pyrender("vulkan")


def test_missing_osmesa_names_the_debian_package():
    """Simulate a machine without libOSMesa: the error says what to install."""
    code = """
import ctypes
original = ctypes.CDLL.__init__
def refuse(self, name, *args, **kwargs):
    if name and "OSMesa" in str(name):
        raise OSError(f"{name}: cannot open shared object file")
    original(self, name, *args, **kwargs)
ctypes.CDLL.__init__ = refuse
from verification.render import import_pyrender
import_pyrender("osmesa")
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode != 0
    assert "RenderError" in result.stderr and "apt-get install libosmesa6" in result.stderr
