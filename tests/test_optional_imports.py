"""An optional dependency that cannot be imported skips its tests with the reason, never errors (issue 21).

open3d raised ``ImportError: libusb-1.0.so.0: cannot open shared object file`` on a machine without that
system library, and ``pytest.importorskip`` (pytest >= 9) skips only on ModuleNotFoundError, so the metric
cross-check errored. ``conftest.optional_import`` skips on any ImportError (and OSError); the whole suite
passes with every optional dependency of the test extra blocked (tests/import_blocker.py; see README's
development section), and .ci/run installs the system libraries the extras need.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import optional_import
from import_blocker import BlockedImport

TESTS = Path(__file__).resolve().parent


def _block(monkeypatch, name, error=None):
    """``import name`` (and its submodules) raises ``error`` (default: the blocker's ImportError)."""
    for m in list(sys.modules):
        if m == name or m.startswith(name + "."):
            monkeypatch.delitem(sys.modules, m)
    finder = BlockedImport([name])
    if error is not None:
        def find_spec(fullname, path=None, target=None):
            if fullname == name or fullname.startswith(name + "."):
                raise error
            return None
        finder.find_spec = find_spec
    monkeypatch.setattr(sys, "meta_path", [finder] + sys.meta_path)


def test_a_module_that_fails_to_load_skips_with_the_error(monkeypatch):
    _block(monkeypatch, "open3d", ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory"))
    with pytest.raises(pytest.skip.Exception) as info:
        optional_import("open3d", "the cross-check needs it")
    assert str(info.value) == ("open3d cannot be imported (the cross-check needs it): ImportError: "
                               "libusb-1.0.so.0: cannot open shared object file: No such file or directory")


def test_a_missing_module_and_an_oserror_skip_too(monkeypatch):
    with pytest.raises(pytest.skip.Exception, match=r"^no_such_module_xyz cannot be imported \(why\): "
                                                    r"ModuleNotFoundError: No module named 'no_such_module_xyz'$"):
        optional_import("no_such_module_xyz", "why")
    _block(monkeypatch, "trimesh", OSError("libGL.so.1: cannot open shared object file"))
    with pytest.raises(pytest.skip.Exception, match=r"trimesh cannot be imported \(glb\): OSError: libGL\.so\.1"):
        optional_import("trimesh", "glb")


def test_an_importable_module_is_returned():
    import json
    assert optional_import("json", "always there") is json


def test_the_open3d_cross_check_skips_without_libusb(monkeypatch):
    """The test that errored on the bare machine, run as then: open3d installed, its system library missing."""
    import test_eval_metrics
    _block(monkeypatch, "open3d", ImportError("libusb-1.0.so.0: cannot open shared object file: No such file or directory"))
    with pytest.raises(pytest.skip.Exception, match=r"^open3d cannot be imported .*libusb-1\.0\.so\.0: cannot open"):
        test_eval_metrics.test_cross_check_against_open3d()


def test_blocked_dependencies_skip_with_the_reason_in_a_pytest_run(tmp_path):
    """A real run with the test extra's optional modules failing to import: skipped with reasons, no error."""
    selection = ["test_eval_metrics.py::test_cross_check_against_open3d", "test_eval_metrics.py::test_cross_check_against_evo",
                 "test_glb.py", "test_eval_metrics.py::test_identical_clouds_give_zero"]
    env = dict(os.environ, LITEVGGT_BLOCK_IMPORTS="open3d,evo,trimesh,scipy",
               PYTHONPATH=os.pathsep.join([str(TESTS)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "import_blocker", "-p", "no:cacheprovider",
                        *[str(TESTS / s) for s in selection]], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=600)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-3000:]
    assert "failed" not in out.splitlines()[-1] and "error" not in out.splitlines()[-1], out[-3000:]
    for module in ("open3d", "evo.core.metrics", "trimesh", "scipy.spatial"):
        assert f"{module} cannot be imported (" in out, (module, out[-3000:])
    assert "libblocked.so.0: cannot open shared object file (simulated by tests/import_blocker.py)" in out
