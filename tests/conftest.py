"""Shared fixtures: the upstream parity vectors (tests/data, copied from shared/vggt/vectors)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

DATA = Path(__file__).parent / "data"
CASES = ("sq", "rect", "b2", "single", "chunk")

torch.set_num_threads(max(1, min(torch.get_num_threads(), 4)))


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
