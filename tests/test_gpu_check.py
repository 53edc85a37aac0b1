"""scripts/gpu_check.sh's ``tests`` section (issue 22): runs ``pytest -m device`` first and writes
OUTDIR/summary.json, whose counts and failures agree with the JUnit XML beside it; a failing correctness
test is the verdict, printed before anything else the check prints. On this machine the CPU fallback:
the CUDA / MPS cases are skipped with their reason."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "gpu_check.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None or shutil.which("timeout") is None,
                                reason="needs bash and coreutils' timeout")


def _run(out: Path, **env) -> subprocess.CompletedProcess:
    full = {**os.environ, "SECTIONS": "tests", "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
            **env}
    full.pop("LITEVGGT_TEST_DEVICES", None)
    return subprocess.run(["bash", str(SCRIPT), str(out)], capture_output=True, text=True, env=full, timeout=400)


def _xml_counts(path: Path) -> dict:
    suite = ET.parse(path).getroot()
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    n = {k: int(suite.get(k)) for k in ("tests", "failures", "errors", "skipped")}
    return {"total": n["tests"], "failed": n["failures"], "errors": n["errors"], "skipped": n["skipped"],
            "passed": n["tests"] - n["failures"] - n["errors"] - n["skipped"]}


@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU fallback (with CUDA the script runs the CUDA cases)")
def test_tests_section_on_the_cpu_writes_the_summary(tmp_path):
    """A small real selection (two merge-math claims): CPU cases pass, CUDA and MPS cases skip with the reason."""
    out = tmp_path / "out"
    r = _run(out, DEVICE_TESTS_K="test_match_breaks_ties or test_attention_bias",
             PYTEST_ADDOPTS="tests/test_merge_math.py")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    tests = summary["tests"]
    assert {k: tests[k] for k in ("total", "passed", "failed", "errors", "skipped")} == _xml_counts(out / "device_tests.xml")
    assert (tests["passed"], tests["skipped"], tests["failed"], tests["errors"]) == (2, 4, 0, 0)
    assert tests["status"] == "passed" and tests["failures"] == [] and not tests["timed_out"]
    assert summary["verdict"].startswith("device tests passed: 2 passed, 4 skipped of 6")
    assert summary["torch"] and summary["device"].startswith("cpu") and summary["sections"] == {}
    log = (out / "device_tests.log").read_text()
    assert "needs a CUDA GPU (torch.cuda.is_available() is False)" in log  # -ra lists every skip with its reason
    assert "needs Apple MPS" in log
    assert "device tests passed" in r.stdout


_FAKE = '''
import pytest

pytestmark = pytest.mark.device


def test_passes():
    pass


def test_fails():
    assert 1 + 1 == 3, "arithmetic is off"


@pytest.fixture
def broken():
    raise RuntimeError("fixture exploded")


def test_errors(broken):
    pass


@pytest.mark.skip(reason="needs a CUDA GPU (fake)")
def test_skips():
    pass


@pytest.mark.parametrize("n", [1, 2])
def test_param(n):
    assert n == 1, f"n is {n}"
'''


def test_failures_come_first_with_ids_and_messages(tmp_path):
    """Failures and errors: the verdict says so, the summary lists each failing id with its message, the
    counts equal the JUnit XML's, and the output shows the verdict before anything but the environment."""
    fake = tmp_path / "fake" / "test_fake_device.py"
    fake.parent.mkdir()
    fake.write_text(_FAKE)
    (fake.parent / "test_fake_import.py").write_text("import litevggt_no_such_module\n")  # a collection error
    out = tmp_path / "out"
    r = _run(out, PYTEST_ADDOPTS=f"{fake.parent} -p no:randomly")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]  # a failing test is reported, not fatal
    summary = json.loads((out / "summary.json").read_text())
    tests = summary["tests"]
    assert {k: tests[k] for k in ("total", "passed", "failed", "errors", "skipped")} == _xml_counts(out / "device_tests.xml")
    # the module that cannot be imported is one error; the other module's tests still ran
    assert (tests["total"], tests["passed"], tests["failed"], tests["errors"], tests["skipped"]) == (7, 2, 2, 2, 1)
    assert list(summary)[0] == "verdict" and summary["verdict"].startswith("DEVICE TESTS FAILED: 2 failed, 2 errors")
    # a collection error's JUnit name is the module's dotted path, relative to the rootdir in a way that depends
    # on where the clone and the temporary folder are (e.g. "pytest-of-root.pytest-65.<test>.fake.test_fake_import")
    by_id = {(f["id"].split("::")[-1] if "::" in f["id"] else f["id"].split(".")[-1]): f for f in tests["failures"]}
    assert set(by_id) == {"test_fails", "test_errors", "test_param[2]", "test_fake_import"}, by_id
    assert by_id["test_fake_import"]["kind"] == "error" and "litevggt_no_such_module" in by_id["test_fake_import"]["message"]
    assert by_id["test_fails"]["kind"] == "failure" and "arithmetic is off" in by_id["test_fails"]["message"]
    assert by_id["test_errors"]["kind"] == "error" and "fixture exploded" in by_id["test_errors"]["message"]
    assert "n is 2" in by_id["test_param[2]"]["message"]
    lines = r.stdout.splitlines()
    env_lines = len((out / "env.txt").read_text().splitlines())
    assert lines[env_lines].startswith("pytest -m device:") and "2 failed" in lines[env_lines]
    assert "DEVICE TESTS FAILED" in lines[env_lines + 1]
    assert any("FAILURE:" in ln and "test_fails" in ln for ln in lines[env_lines + 2:env_lines + 6])


@pytest.mark.slow
def test_a_timeout_is_reported_with_the_tests_that_ran(tmp_path):
    """The limit stops pytest with SIGINT: the XML of what ran is still written and the verdict says timed out."""
    fake = tmp_path / "fake" / "test_slow_device.py"
    fake.parent.mkdir()
    fake.write_text("import time\nimport pytest\n\npytestmark = pytest.mark.device\n\n\ndef test_quick():\n    pass\n\n\n"
                    "def test_slow():\n    time.sleep(60)\n")
    out = tmp_path / "out"
    r = _run(out, PYTEST_ADDOPTS=str(fake), DEVICE_TESTS_TIMEOUT="8")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    tests = json.loads((out / "summary.json").read_text())["tests"]
    assert tests["timed_out"] and tests["status"] == "failed" and tests["passed"] >= 1
    assert "timed out" in json.loads((out / "summary.json").read_text())["verdict"]
