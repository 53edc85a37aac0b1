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
