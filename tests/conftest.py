"""Shared fixtures: the upstream parity vectors (tests/data, copied from shared/vggt/vectors)."""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

DATA = Path(__file__).parent / "data"
CASES = ("sq", "rect", "b2", "single", "chunk")

torch.set_num_threads(max(1, min(torch.get_num_threads(), 4)))


def optional_import(name: str, why: str):
    """Import an optional dependency, or skip the test (or the module, at module level) saying why.

    Unlike ``pytest.importorskip`` (pytest >= 9 skips only on ModuleNotFoundError), a module that is
    installed but cannot be loaded also skips: e.g. open3d without the system's libusb-1.0.so.0 raises
    ``ImportError: libusb-1.0.so.0: cannot open shared object file``, and a library loaded with ctypes
    raises OSError. The skip reason names the module, what it is needed for and the error.
    """
    try:
        return importlib.import_module(name)
    except (ImportError, OSError) as e:
        pytest.skip(f"{name} cannot be imported ({why}): {type(e).__name__}: {e}", allow_module_level=True)


@pytest.fixture
def needs_scipy():
    """For tests whose code runs litevggt.eval's point-cloud metrics (scipy's cKDTree; scipy is in the
    test and eval extras): skipped with the reason where scipy cannot be imported."""
    optional_import("scipy.spatial", "litevggt.eval's point-cloud metrics use scipy's cKDTree")


def load_case(name: str) -> tuple[dict, dict, dict]:
    return (load_file(str(DATA / f"case_{name}_inputs.safetensors")),
            load_file(str(DATA / f"case_{name}_aggregator.safetensors")),
            load_file(str(DATA / f"case_{name}_outputs.safetensors")))


@pytest.fixture(scope="session")
def tiny_state_dict() -> dict[str, torch.Tensor]:
    return load_file(str(DATA / "tiny_state_dict.safetensors"))


@pytest.fixture(scope="session")
def tiny_config():
    from litevggt import VGGTConfig
    return VGGTConfig.from_upstream(DATA / "tiny_config.json")


@pytest.fixture(scope="session")
def tiny_model(tiny_config, tiny_state_dict):
    from litevggt import VGGT
    return VGGT.from_pretrained(tiny_state_dict, config=tiny_config).eval()


# ---------------------------------------------------------------------------------------- shared by the CLI tests
@pytest.fixture(scope="session")
def scene_dir(tmp_path_factory):
    """Four rendered frames of the synthetic room (112 x 140), with its ground-truth files beside them."""
    from litevggt.data.synthetic import render_scene, write_image_folder
    d = tmp_path_factory.mktemp("scene")
    write_image_folder(render_scene(num_frames=4, height=112, width=140, seed=0), d)
    return d


def run_cli(args, capsys):
    """``litevggt ARGS`` in this process: (exit code, stdout, stderr)."""
    from litevggt.cli import main
    code = main(args)
    cap = capsys.readouterr()
    return code, cap.out, cap.err


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module (training tests: tiny steps are much slower and noisier with more)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


# ---------------------------------------------------------------------------------------- devices (issue 22)
def _mps_available() -> bool:
    mps = getattr(torch.backends, "mps", None)
    return mps is not None and mps.is_available()


def _device_param(name: str, available: bool, reason: str):
    """One case of the ``device`` fixture: skipped with ``reason`` where the device is missing, and skipped
    where ``LITEVGGT_TEST_DEVICES`` (comma-separated, e.g. ``cuda``) is set and does not name it: the GPU
    check leaves out the CPU cases on a GPU machine (CI has run them), to fit its time window."""
    marks = [pytest.mark.skipif(not available, reason=reason)]
    chosen = os.environ.get("LITEVGGT_TEST_DEVICES", "").strip()
    if chosen and name not in {d.strip() for d in chosen.split(",")}:
        marks.append(pytest.mark.skip(reason=f"{name} not in LITEVGGT_TEST_DEVICES={chosen}"))
    return pytest.param(name, id=name, marks=marks)


# CPU always; CUDA and MPS where this torch sees them, else SKIPPED with the reason (pytest -rs lists it).
DEVICES = (
    _device_param("cpu", True, ""),
    _device_param("cuda", torch.cuda.is_available(), "needs a CUDA GPU (torch.cuda.is_available() is False)"),
    _device_param("mps", _mps_available(), "needs Apple MPS (torch.backends.mps.is_available() is False)"),
)


class strict_fp32:
    """TF32 off for CUDA matmuls and cuDNN convolutions inside the block, restored after.

    PyTorch's defaults keep cuDNN's TF32 on (10-bit mantissa, ~1e-3 relative error per conv), so a float32
    comparison on CUDA without this checks TF32, not float32. A no-op where there is no CUDA.
    """

    def __enter__(self):
        self._old = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False
        return self

    def __exit__(self, *exc):
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = self._old
        return False


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    """The device a device-independent claim is checked on (``pytest -m device`` selects these tests).

    Float32 means float32: TF32 is off on CUDA for the test (restored after); tests of reduced precision
    ask for it explicitly (autocast) and state their own tolerance.
    """
    with strict_fp32():
        yield torch.device(request.param)


def needs_float64(device) -> None:
    """Skip on MPS, which has no float64, a test whose claim is made in float64."""
    if torch.device(device).type == "mps":
        pytest.skip("MPS has no float64; this claim is checked in float64")


def to_device(obj, device):
    """Tensors in (nested) dicts / lists / tuples moved to ``device``; anything else as it is."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_device(v, device) for v in obj)
    return obj


@pytest.hookimpl(tryfirst=True)  # before -m deselects
def pytest_collection_modifyitems(config, items):
    """Every test that takes the ``device`` fixture carries the ``device`` marker (``pytest -m device``)."""
    for item in items:
        if "device" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.device)
