"""Re-save the keys tests/test_official_plans.py needs from ../shared/official_litevggt/ (the vectors
made by running the official LiteVGGT code unmodified; see README.md here).

    python tests/data/official_litevggt/make_subset.py /work/shared/official_litevggt

The bf16 normalised images are stored as the uint8 pixels that give them exactly (checked here):
``normalize_images(u / 255)`` in float32 reproduces every stored bf16 value.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from litevggt.merge.official import normalize_images

# case -> (GA-map inputs stored, plan layers stored); the rest is left out to keep the files small.
CASES = {"case_S4_224x224": (False, (0, 6, 15, 20)), "case_S3_168x224": (True, (0, 15)),
         "case_S3_224x210": (True, (0, 20))}
GA_INPUTS = ("dino_patch_tokens", "ga_Pmat", "ga_var_map", "ga_grad_map_tok", "ga_info_fp32")
LAYER_KEYS = ("metric", "metric_norm", "protected_idx", "dst_idx_flat", "merged_src_flat", "merged_dst_flat",
              "attn_slot_token_flat", "unmerge_slot_of_token", "role")


def pixels_of(normed: torch.Tensor) -> torch.Tensor:
    """[S, 3, H, W] bf16 -> [S, 3, H, W] uint8 with normalize_images(u / 255) == normed."""
    levels = torch.arange(256, dtype=torch.float32)  # [256]
    table = normalize_images(levels.view(1, 1, 256).expand(3, 1, 256) / 255).view(3, 256).float()  # [3, 256]
    out = torch.empty(normed.shape, dtype=torch.uint8)
    for c in range(3):
        v = normed[:, c].float().reshape(-1, 1)  # [M, 1]
        hit = v == table[c].view(1, 256)  # [M, 256]
        if not bool(hit.any(dim=1).all()):
            raise ValueError(f"channel {c}: some values are no normalised uint8 level")
        out[:, c] = hit.to(torch.uint8).argmax(dim=1).to(torch.uint8).view(out[:, c].shape)
    if not torch.equal(normalize_images(out.float() / 255), normed):
        raise ValueError("uint8 round trip differs")
    return out


def main(src: str) -> None:
    here = Path(__file__).parent
    for case, (ga_inputs, layers) in CASES.items():
        d = load_file(str(Path(src) / f"{case}.safetensors"))
        keep = {"ga_map": d["ga_map"].contiguous()}
        if ga_inputs:
            keep.update({k: d[k].contiguous() for k in GA_INPUTS})
            keep["images_u8"] = pixels_of(d["images_normed"])
        for layer in layers:
            for k in LAYER_KEYS:
                keep[f"L{layer}_{k}"] = d[f"L{layer}_{k}"].contiguous()
        save_file(keep, str(here / f"{case}.safetensors"))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "../shared/official_litevggt")
