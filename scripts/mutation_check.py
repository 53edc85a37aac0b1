#!/usr/bin/env python
"""Mutation check of the merging method and the peers' methods: each mutant must make their tests fail.

A fixed list of mutations of `litevggt/merge/` (the plan pipeline, merged attention, the adapter), each a
one-line change that alters what the method computes (reused layers running full attention, the plan
built from something other than the block's normalised input, off-by-one cells, a flipped comparison,
...). For each: apply it to a copy of the source tree, run the fast merge tests
(tests/test_merge_reference.py, tests/test_merge_math.py, tests/test_lite.py, and the peers' methods'
tests/test_come.py, tests/test_block_sparse.py, tests/test_avggt.py, tests/test_httm.py, and every method's layout
sweeps tests/test_method_layouts.py) with `-x`, restore. A mutant whose tests pass "survives" and is reported.
Writes JSON.

    python scripts/mutation_check.py                      # about 3-6 minutes on 2 cores
    python scripts/mutation_check.py --out benchmarks/mutation.json

(A full mutmut run over merge/ would take hours on 2 cores; this is the CI-sized check.)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ["tests/test_merge_reference.py", "tests/test_merge_math.py", "tests/test_lite.py", "tests/test_come.py",
         "tests/test_block_sparse.py", "tests/test_avggt.py", "tests/test_httm.py", "tests/test_method_layouts.py"]

# (file under src/litevggt, exact text, replacement, what it breaks)
MUTANTS = [
    ("engine/runner.py", "if plans is None or not plans.cfg.merges_at(layer):",
     "if plans is None or not plans.cfg.merges_at(layer) or layer % 2 == 1:",
     "reused layers run full attention"),
    ("engine/runner.py", "metric = self._normed(block, x.view(B, S * P, C)) if",
     "metric = self._normed(block, x.view(B, S * P, C).flip(-1)) if", "plan built from the wrong input"),
    ("engine/runner.py", "metric = self._normed(block, x.view(B, S * P, C)) if",
     "metric = x.view(B, S * P, C) if", "plan built from the un-normalised input"),
    ("merge/plan.py", "and (self.current is None or self.cfg.recompute_at(layer)))", "and self.current is None)",
     "plans never recomputed"),
    ("merge/plan.py", "and (self.current is None or self.cfg.recompute_at(layer)))", "and True)",
     "plan rebuilt at every layer"),
    ("merge/plan.py", "patch_role[:, 0] = dst  # the whole first frame", "patch_role[:, 0] = src",
     "first frame merged away"),
    ("merge/plan.py", "best[:, start:start + c] = sim.max(dim=-1).indices", "best[:, start:start + c] = sim.min(dim=-1).indices",
     "least similar destination"),
    ("merge/plan.py", "top = torch.sort(flat, dim=1, descending=True, stable=True).indices[:, :k]  # [B*S, k]\n            protected",
     "top = torch.sort(flat, dim=1, descending=False, stable=True).indices[:, :k]  # [B*S, k]\n            protected",
     "protects the lowest GA scores (anchors-first order, the default)"),
    ("merge/plan.py", "local = key_c.argmin(dim=-1, keepdim=True)", "local = key_c.argmax(dim=-1, keepdim=True)",
     "anchor is the highest score of a cell"),
    ("merge/attention.py", "return unmerge_rows(table, layout, 0, L, L)", "return unmerge_rows(table, layout, 0, L, L) * 1.001",
     "unmerge scaled"),
    ("merge/attention.py", "rows = torch.stack([q, k, v], dim=2)", "rows = torch.stack([q, q, v], dim=2)",
     "keys merged from queries"),
    ("merge/config.py", "return self.enabled and layer >= self.start_layer", "return self.enabled and layer > self.start_layer",
     "first merged layer skipped"),
    # the peers' methods (issue 25)
    ("merge/sparse.py", "order = prob.sort(dim=-1, descending=True)", "order = prob.sort(dim=-1, descending=False)",
     "block-sparse keeps the least similar key blocks"),
    ("merge/sparse.py", "special = [(plan.kept_idx[b, :n] % tokens_per_frame) < num_special",
     "special = [(plan.kept_idx[b, :n] % tokens_per_frame) <= num_special",
     "composed GA + block-sparse: a patch slot taken for a special one"),
    ("merge/sparse.py", "lo, hi = f0 * HW // qb, -(-f1 * HW // qb)", "lo, hi = f0 * HW // qb, f1 * HW // qb",
     "sharded block-sparse: a rank drops its last, partial query block"),
    ("merge/come.py", "dim=1, stable=True).indices  # low first", "dim=1, stable=True, descending=True).indices",
     "Co-Me merges the most confident groups"),
    ("merge/come.py", "return self.sizes.to(dtype).log()", "return self.sizes.to(dtype).log() * 0",
     "Co-Me without its log-size attention bias"),
    ("merge/come.py", "else plan.merge(pos.float()).long()", "else plan.merge(pos.float()).round().long()",
     "Co-Me rounds merged positions instead of truncating"),
    ("merge/come.py", "return x + block.ls2(plan.split(block.mlp(plan.merge(block.norm2(x)))))",
     "return x + block.ls2(block.mlp(block.norm2(x)))", "Co-Me's MLP never merges"),
    ("merge/avggt.py", "for r in range(0, Hp, sh) for c in range(0, Wp, sw)}",
     "for r in range(0, Hp, sh) for c in range(Wp)}", "AVGGT keeps whole rows, not window corners"),
    ("merge/avggt.py", "whole = max(0, min(int(cfg.keep_first_frame), frames.stop) - frames.start)",
     "whole = max(0, min(int(cfg.keep_first_frame), frames.stop) - frames.start + 1)",
     "AVGGT keeps the second frame whole too"),
    ("merge/avggt.py", "masked_fill(kept[a:b], float(\"-inf\"))", "masked_fill(kept[a:b] & False, float(\"-inf\"))",
     "AVGGT counts a kept own key twice"),
    ("merge/avggt.py", "ce = torch.where(add, c * torch.exp(own - ref)", "ce = torch.where(add | True, c * torch.exp(own - ref)",
     "AVGGT's fused path counts a kept own key twice"),
    ("merge/avggt.py", "mean = k.index_select(2, dropped).mean(2, keepdim=True)", "mean = k.index_select(2, kept).mean(2, keepdim=True)",
     "AVGGT's mean key over the kept keys"),
    ("merge/avggt.py", "return frame_attention if layer < self._early() else self",
     "return frame_attention if layer <= self._early() else self", "AVGGT: one early layer too many"),
    ("merge/httm.py", "n = int(used.sum(-1).max())", "n = int(used.sum(-1).min())",
     "sharded HTTM: a rank attends only as many merged queries as its least busy head"),
    ("merge/httm.py", "s, best[:, :, a:b] = sim.max(-1)", "s, best[:, :, a:b] = sim.min(-1)",
     "HTTM: least similar destination"),
    ("merge/httm.py", "is_dst = valid & ((rank * n_dst[:, None]) % n.clamp_min(1) < n_dst[:, None])",
     "is_dst = valid & ((rank * n_dst[:, None]) % n.clamp_min(1) <= n_dst[:, None])", "HTTM: too many destinations"),
    ("merge/httm.py", "ns, nt = min(cfg.spatial_block, HW), min(cfg.temporal_frames, num_frames)",
     "ns, nt = min(cfg.spatial_block, HW), 1", "HTTM without temporal blocks"),
    ("merge/httm.py", "order = torch.sort(dev.reshape(B, h * N), dim=-1, descending=True",
     "order = torch.sort(dev.reshape(B, h * N), dim=-1, descending=False", "HTTM filters the closest queries"),
    ("merge/httm.py", "_means(k, *mk).to(k.dtype), _means(v, *mk).to(v.dtype)",
     "_means(k, *mk).to(k.dtype), _means(v, *mq)[:, :, : mk.num_slots].to(v.dtype)",
     "HTTM's values follow the query merges"),
    # every layout (issue 31)
    ("merge/httm.py", "keep = max(n - round(ratio * n), 1) if n else 0", "keep = n - round(ratio * n)",
     "HTTM: a small block's kept count rounds to zero (its tokens take another block's or a special token's slot)"),
    ("merge/httm.py", "return keep, min(math.ceil(dst_fraction * n), keep)",
     "return keep, max(min(math.ceil(dst_fraction * n), keep - 1), 1)", "HTTM: a destination fewer than the block keeps"),
    ("merge/httm.py", "keep, n_dst = _block_counts(n, ratio, self.dst_fraction)\n                match",
     "keep, n_dst = n - round(ratio * n), _block_counts(n, ratio, self.dst_fraction)[1]\n                match",
     "HTTM's cost: no merged token for a small block"),
    ("merge/httm.py", "Mq = kept_q + min(math.floor(self.query_outliers * patches), merged_q)",
     "Mq = kept_q + math.floor(self.query_outliers * patches)", "HTTM's cost counts outliers no merged query holds"),
    ("merge/httm.py", "merged_q += n - keep + (n > keep)", "merged_q += n - keep",
     "HTTM's cost: a block's merged queries without their destination"),
    ("merge/sparse.py", "sel = block_selection(qp, kp, cfg, min_blocks=0 if sp_idx.numel() else 1)",
     "sel = block_selection(qp, kp, cfg, min_blocks=0)", "block-sparse without special tokens: a query block attends nothing"),
    ("merge/plan.py", "        k = min(k, HW - cells)\n    key = _ANCHOR_KEYS", "        k = k\n    key = _ANCHOR_KEYS",
     "anchors first: more protected tokens than a small frame holds beside its anchors"),
    ("merge/avggt.py", "if dropped.numel():\n        mean =", "if dropped.numel() > 1:\n        mean =",
     "AVGGT: no mean pair for a scene that drops one key"),
]

# Upstream's preprocessing and the cameras for the original photos (issue 31): killed by their own tests (the
# merge tests above never load an image file). (file, exact text, replacement, what it breaks). Not listed: the crop
# and padding offsets rounded the other way (equivalent mutants: sizes are multiples of the patch size, so the
# differences halved are even whenever the patch size is).
PREPROCESS_TESTS = ["tests/test_preprocess_upstream.py", "tests/test_utils_images.py", "tests/test_cameras_original.py"]
PREPROCESS_MUTANTS = [
    ("utils/images.py", "round(h0 * (target_size / w0) / patch_size)", "round(h0 * target_size / w0 / patch_size)",
     "sizes by another order of the float operations than upstream's"),
    ("utils/images.py", '.resize((w, h), Image.Resampling.BICUBIC))  # [h, w, 3]',
     '.resize((w, h), Image.Resampling.BILINEAR))  # [h, w, 3]', "bilinear instead of upstream's bicubic"),
    ("utils/images.py", 'if img.mode == "RGBA":  # upstream', 'if False:  # upstream', "RGBA not composited onto white"),
    ("utils/images.py", "target_size - new_h - pad_top), value=1.0", "target_size - new_h - pad_top), value=0.0",
     "pad mode pads with black"),
    ("utils/images.py", "return np.round(arr * 255.0).astype(np.uint8)", "return (arr * 255.0).astype(np.uint8)",
     "float input truncated, not rounded, to 8 bit"),
    ("utils/images.py", "if _orientation(img) != 1:", "if False:", "EXIF orientation ignored"),
    ("utils/images.py", "np.round(arr / 257.0)", "np.round(arr / 256.0)", "16-bit greyscale scaled by 256"),
    ("utils/images.py", "y = (xy[..., 1] + oy + 0.5) / sy - 0.5", "y = (xy[..., 1] + oy) / sy",
     "processed -> original pixels without the pixel-centre convention"),
    ("utils/images.py", "out[0, 2] = (K[0, 2] + self.crop_left - self.pad_left + 0.5) / sx - 0.5",
     "out[0, 2] = (K[0, 2] + self.crop_left - self.pad_left) / sx",
     "written intrinsics without the pixel-centre convention"),
    ("cli.py", "depth[i][~content] = np.nan", "depth[i][~content] = depth[i][~content]", "pad mode's borders give points"),
]


def run_mutant(src_root: Path, rel: str, old: str, new: str, tests: list[str] | None = None) -> dict:
    path = src_root / "src" / "litevggt" / rel
    text = path.read_text()
    if old not in text:
        return {"status": "not applicable (text not found)"}
    path.write_text(text.replace(old, new, 1))
    t0 = time.perf_counter()
    env = dict(os.environ, PYTHONPATH=str(src_root / "src"), PYTHONDONTWRITEBYTECODE="1")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *(tests or TESTS)],
                       cwd=src_root, env=env, capture_output=True, text=True)
    path.write_text(text)
    killed = r.returncode != 0
    last = [ln for ln in r.stdout.strip().splitlines() if ln.strip()][-1:] or [""]
    return {"status": "killed" if killed else "SURVIVED", "seconds": round(time.perf_counter() - t0, 1),
            "tests": last[0]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/mutation.json")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "tree"
        shutil.copytree(ROOT / "src", copy / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
        shutil.copytree(ROOT / "tests", copy / "tests", ignore=shutil.ignore_patterns("__pycache__"))
        shutil.copy(ROOT / "pyproject.toml", copy / "pyproject.toml")
        control = run_mutant(copy, "merge/config.py", "import math", "import math")  # unmodified tree
        if control["status"] != "SURVIVED":
            raise SystemExit(f"the merge tests fail on the unmodified tree ({control['tests']}): fix them first")
        print(f"control   (unmodified tree)    {control['tests']}", flush=True)
        results = []
        for rel, old, new, what in MUTANTS:
            res = {"file": rel, "mutation": what, **run_mutant(copy, rel, old, new)}
            print(f"{res['status']:9s} {rel:20s} {what}  ({res.get('tests', '')})", flush=True)
            results.append(res)
        pre_control = run_mutant(copy, "utils/images.py", "import glob", "import glob", PREPROCESS_TESTS)
        if pre_control["status"] != "SURVIVED":
            raise SystemExit(f"the preprocessing tests fail on the unmodified tree ({pre_control['tests']})")
        for rel, old, new, what in PREPROCESS_MUTANTS:
            res = {"file": rel, "mutation": what, "tests_run": "preprocessing",
                   **run_mutant(copy, rel, old, new, PREPROCESS_TESTS)}
            print(f"{res['status']:9s} {rel:20s} {what}  ({res.get('tests', '')})", flush=True)
            results.append(res)
    survived = [r for r in results if r["status"] == "SURVIVED"]
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"tests": TESTS, "preprocess_tests": PREPROCESS_TESTS, "control": control,
                                          "mutants": results,
                                          "survived": len(survived)}, indent=1) + "\n")
    print(f"{len(results) - len(survived)} of {len(results)} mutants killed; {len(survived)} survived")
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main())
