"""Record every merging method's outputs on fixed inputs: the golden file of the one-engine refactor.

    python scripts/record_golden.py [--out tests/data/golden_methods.safetensors]

The model is the tiny upstream-layout VGGT of the parity vectors (tests/data/tiny_state_dict.safetensors,
4 layers, float32) on the "rect" and "b2" parity inputs, plus the same model on a 6-frame 4x6-patch
input, so that the plan cache, B > 1 and a non-square grid are all exercised. Methods (names are the
file's key prefixes): vanilla (no merging, all layers kept), vggt_star (no merging, lean layers),
ga_cache (MergeConfig with plans at layers 0 and 2), ga_default (MergeConfig()), every_layer, naive,
official, random (random matching), size_weighted (mask form) and paper (protect_first). The
cameras, a subsample of depth and world points, and of the aggregator's last layer are stored.

tests/test_golden.py recomputes them and requires equality within 1e-6 (absolute, on values of order
1): a refactor that moves code must not change what any method computes. Rerun this script only for
an intended change of behaviour, and say so in the commit.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"


def methods():
    from litevggt import MergeConfig

    return {
        "vanilla": None, "vggt_star": None,
        "ga_cache": MergeConfig(recompute_layers=(0, 2)),
        "ga_default": MergeConfig(),
        "every_layer": MergeConfig.every_layer(),
        "naive": MergeConfig.naive(seed=3),
        "official": MergeConfig.official(recompute_layers=(0, 2)),
        "random": MergeConfig(matching="random", seed=5),
        "size_weighted": MergeConfig(size_weighted=True, size_weighted_mode="mask", recompute_layers=(0, 2)),
        "paper": MergeConfig.paper(recompute_layers=(0, 2)),
    }


def inputs() -> dict[str, torch.Tensor]:
    """The fixed images: two parity cases and a 6-frame non-square scene (seeded)."""
    g = torch.Generator().manual_seed(0)
    base = torch.rand(1, 6, 3, 4 * 14, 6 * 14, generator=g)
    smooth = torch.nn.functional.avg_pool2d(base.flatten(0, 1), 5, 1, 2).view_as(base)  # some structure
    return {"rect": load_file(str(DATA / "case_rect_inputs.safetensors"))["images"],
            "b2": load_file(str(DATA / "case_b2_inputs.safetensors"))["images"],
            "six": (0.5 * base + 0.5 * smooth).clamp(0, 1)}


def build(merge):
    from litevggt import VGGT, VGGTConfig, load

    cfg = VGGTConfig.from_upstream(DATA / "tiny_config.json").replace(enable_track=False)
    sd = {k: v for k, v in load_file(str(DATA / "tiny_state_dict.safetensors")).items() if not k.startswith("track_head.")}
    model = load(sd, config=cfg, merge=merge).eval()
    assert isinstance(model, VGGT)
    return model


def outputs(model, images: torch.Tensor, keep_all: bool) -> dict[str, torch.Tensor]:
    with torch.inference_mode():
        pred = model(images, keep_all_layers=keep_all)
        layers, _ = model.aggregator(images if images.dim() == 5 else images[None], keep_all_layers=keep_all)
    # kept small (the file ships with the tests): every camera, every 3rd pixel of depth and points (rows and
    # columns), every 2nd token of the last aggregator layer; a change of any plan moves all of them
    out = {"pose_enc": pred["pose_enc"].float(), "depth": pred["depth"][:, :, ::3, ::3].float(),
           "world_points": pred["world_points"][:, :, ::3, ::3].float(), "last_layer": layers[-1][:, :, ::2].float()}
    return out


def record() -> dict[str, torch.Tensor]:
    res: dict[str, torch.Tensor] = {}
    ins = inputs()
    for name, merge in methods().items():
        model = build(merge)
        for case, images in ins.items():
            for key, value in outputs(model, images, keep_all=name == "vanilla").items():
                res[f"{name}/{case}/{key}"] = value.contiguous()
    for case, images in ins.items():
        res[f"input/{case}"] = images.contiguous()
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(DATA / "golden_methods.safetensors"))
    a = ap.parse_args()
    torch.set_num_threads(1)
    res = record()
    save_file(res, a.out, metadata={"torch": torch.__version__, "script": "scripts/record_golden.py"})
    print(f"wrote {a.out}: {len(res)} tensors, {Path(a.out).stat().st_size / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
