#!/usr/bin/env python
"""Does the model measure rotations, and does it need global attention to? (issue 24)

Fixed held-out scenes, rendered once per process (seeds disjoint from every training scene: training
scenes use ``2 * (seed * 2**32 + k)`` (+1 for validation) with a run seed >= 1, i.e. >= 8.6e9):

- ``wide``: varied rooms (:func:`litevggt.data.wide.random_varied_scene`) seen along wide-baseline paths
  (:func:`litevggt.data.wide.wide_trajectory`, relative rotations up to 180 deg), seeds 970000 + i;
- ``wide4``: the same scenes and paths seen by 4 frames (the sweep in 3 steps of up to 60 deg);
- ``paths``: the accuracy study's default rooms with the orbit / walk / handheld paths (seeds
  900000 + 1000 S + i), where depth is compared with the shipped model.

Variants of every model: ``full``; ``no_global`` (every global block's LayerScales zeroed: the identity);
``no_cross_view`` (no_global and the camera head's trunk attending within each frame only: no path
between frames at all). Baselines: identity poses, a constant depth per frame.

Metrics per scene (then mean and std over scenes): RRA / RTA at 5, 15, 30 deg, AUC@5 / @10 / @30 over all
pairs, mean rotation and translation-direction errors (all pairs, and against frame 0), depth AbsRel
(per-frame median scaling), world-point Chamfer after a Sim(3) fit on corresponding pixels (units of
the scene's mean GT depth).

    python scripts/rotation_eval.py --model micro --out benchmarks/rotation_micro      # one model
    python scripts/rotation_eval.py --run runs/pilot_a --out benchmarks/pilot_a        # every checkpoint
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch
from torch import nn

from litevggt import VGGT
from litevggt.config import VGGTConfig
from litevggt.data.synthetic import load_textures, pinhole_intrinsics, render_scene
from litevggt.data.wide import random_varied_scene, wide_trajectory
from litevggt.eval import metrics as M
from litevggt.utils.geometry import pose_encoding_to_extri_intri

WIDE_SEED = 970_000
PATHS_SEED = 900_000
PATH_KINDS = ("orbit", "walk", "handheld")
VARIANTS = ("full", "no_global", "no_cross_view")


# ---------------------------------------------------------------------------------------- scenes
def held_out_scenes(kind: str, n: int, frames: int = 16, hw=(84, 112)) -> List[Dict[str, Any]]:
    """``n`` fixed scenes of the set ``kind`` (``"wide"`` or ``"paths"``) as dicts of numpy / torch."""
    H, W = hw
    out = []
    tex = load_textures()
    for i in range(n):
        if kind in ("wide", "wide4"):
            seed = WIDE_SEED + i
            scene = random_varied_scene(seed)
            E = wide_trajectory(scene, frames, seed, dtype=torch.float64).float()
            K = pinhole_intrinsics(frames, H, W, 65.0)
            images, depth = scene.render(E, K, H, W, textures=tex)
            name = f"{kind}_{seed}"
        elif kind == "paths":
            seed = PATHS_SEED + 1000 * frames + i
            sc = render_scene(num_frames=frames, height=H, width=W, trajectory=PATH_KINDS[i % 3], seed=seed,
                              num_points=100)
            E, K, images, depth = sc.extrinsics, sc.intrinsics, sc.images, sc.depth
            name = f"{PATH_KINDS[i % 3]}_{seed}"
        else:
            raise ValueError(kind)
        d = depth.double().numpy()
        Ed, Kd = E.double().numpy(), K.double().numpy()
        valid = np.isfinite(d) & (d > 0)
        # world points of every pixel (integer pixel centres), in the frame of camera 0 (what VGGT predicts)
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        cam = np.stack([(u[None] - Kd[:, 0, 2, None, None]) * d / Kd[:, 0, 0, None, None],
                        (v[None] - Kd[:, 1, 2, None, None]) * d / Kd[:, 1, 1, None, None], d], -1)
        world = np.einsum("shwj,sjk->shwk", cam - Ed[:, None, None, :, 3], Ed[:, :, :3])
        out.append({"name": name, "images": images.float(), "E": Ed, "depth": d, "valid": valid, "world": world,
                    "unit": float(d[valid].mean())})
    return out


# ---------------------------------------------------------------------------------------- variants
class PerFrameTrunk(nn.Module):
    """The camera head's trunk run on each frame's token alone ([B, S, C] -> [B*S, 1, C])."""

    def __init__(self, trunk: nn.Module) -> None:
        super().__init__()
        self.inner = trunk

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        B, S, C = u.shape
        return self.inner(u.reshape(B * S, 1, C)).reshape(B, S, C)


def variant(model: VGGT, name: str) -> VGGT:
    if name == "full":
        return model
    m = copy.deepcopy(model)
    for blk in m.aggregator.global_blocks:
        blk.ls1.gamma.data.zero_()
        blk.ls2.gamma.data.zero_()
    if name == "no_cross_view":
        m.camera_head.trunk = PerFrameTrunk(m.camera_head.trunk)
    return m.eval()


# ---------------------------------------------------------------------------------------- scoring
def depth_absrel(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    errs = []
    for s in range(pred.shape[0]):
        v = valid[s] & np.isfinite(pred[s]) & (pred[s] > 0)
        scale = np.median(gt[s][v]) / np.median(pred[s][v])
        errs.append(np.mean(np.abs(pred[s][v] * scale - gt[s][v]) / gt[s][v]))
    return float(np.mean(errs))


def score_scene(model: VGGT, sc: Dict[str, Any]) -> Dict[str, float]:
    H, W = sc["images"].shape[-2:]
    with torch.inference_mode():
        pred = model(sc["images"])
    E, _ = pose_encoding_to_extri_intri(pred["pose_enc"].double(), (H, W))
    out = M.pose_accuracy(E[0].numpy(), sc["E"])
    out["absrel"] = depth_absrel(pred["depth"][0, ..., 0].double().numpy(), sc["depth"], sc["valid"])
    if "world_points" in pred:
        ch = M.aligned_chamfer(pred["world_points"][0].double().numpy(), sc["world"], sc["valid"], max_points=4000)
        out.update({f"pts_{k}": v / sc["unit"] for k, v in ch.items()})
    return out


def baseline_scene(sc: Dict[str, Any]) -> Dict[str, Dict[str, float]]:
    S = sc["E"].shape[0]
    ident = np.tile(np.eye(4)[:3], (S, 1, 1))
    const = np.ones_like(sc["depth"])
    b = M.pose_accuracy(ident, sc["E"])
    b["absrel"] = depth_absrel(const, sc["depth"], sc["valid"])
    return {"identity_poses_const_depth": b}


def aggregate(rows: List[Dict[str, float]]) -> Dict[str, Dict[str, float]]:
    keys = sorted({k for r in rows for k in r})
    res = {}
    for k in keys:
        vals = [r[k] for r in rows if k in r and math.isfinite(r[k])]
        if vals:
            res[k] = {"mean": statistics.fmean(vals), "std": statistics.pstdev(vals) if len(vals) > 1 else 0.0}
    return res


def evaluate(model: VGGT, sets: Dict[str, List[Dict[str, Any]]], variants=VARIANTS) -> Dict[str, Any]:
    model = model.eval()
    res: Dict[str, Any] = {}
    for set_name, scenes in sets.items():
        res[set_name] = {}
        for v in variants:
            m = variant(model, v)
            res[set_name][v] = aggregate([score_scene(m, sc) for sc in scenes])
    return res


def baselines(sets) -> Dict[str, Any]:
    return {s: aggregate([baseline_scene(sc)["identity_poses_const_depth"] for sc in scenes])
            for s, scenes in sets.items()}


def load(spec: str) -> VGGT:
    p = Path(spec)
    if p.is_dir() and (p / "model.safetensors").is_file():
        cfg = VGGTConfig.from_dict(json.loads((p / "model_config.json").read_text()))
        return VGGT.from_pretrained(str(p / "model.safetensors"), config=cfg).eval()
    return VGGT.from_pretrained(spec).eval()


def checkpoints(run: Path) -> List[Path]:
    return sorted((run / "checkpoints").glob("step_*"), key=lambda q: int(q.name.split("_")[1]))


def train_curve(run: Path) -> List[Dict[str, float]]:
    f = run / "metrics.csv"
    if not f.is_file():
        return []
    with open(f, newline="") as fh:
        return [{k: float(v) for k, v in r.items() if v not in ("", None)} for r in csv.DictReader(fh)]


def short(agg: Dict[str, Dict[str, float]], key: str, fmt: str = "{:.1f}") -> str:
    v = agg.get(key)
    return "" if v is None else (fmt.format(v["mean"]) + (f" ± {fmt.format(v['std'])}" if v["std"] else ""))


TABLE_KEYS = [("rot_err_first", "rot err vs frame 0 (deg)"), ("rot_err", "rot err, pairs"), ("tdir_err", "t-dir err"),
              ("rra@5", "RRA@5"), ("rra@15", "RRA@15"), ("rta@15", "RTA@15"), ("auc@5", "AUC@5"),
              ("auc@10", "AUC@10"), ("auc@30", "AUC@30"), ("absrel", "AbsRel"), ("pts_chamfer", "Chamfer")]


def markdown_table(res: Dict[str, Any], base: Dict[str, Any], label: str) -> str:
    lines = []
    for set_name, block in res.items():
        lines.append(f"\n**{label}, held-out `{set_name}` scenes** (mean ± std over scenes)\n")
        lines.append("| variant | " + " | ".join(c for _, c in TABLE_KEYS) + " |")
        lines.append("|---|" + "---:|" * len(TABLE_KEYS))
        rows = list(block.items()) + [("identity poses / constant depth", base.get(set_name, {}))]
        for name, agg in rows:
            lines.append(f"| {name} | " + " | ".join(short(agg, k, "{:.3f}" if k in ("absrel", "pts_chamfer") else "{:.1f}")
                                                     for k, _ in TABLE_KEYS) + " |")
    return "\n".join(lines) + "\n"


CURVE_KEYS = (("rot_err_first", "rot err vs frame 0"), ("auc@30", "AUC@30"), ("rra@15", "RRA@15"),
              ("tdir_err", "t-dir err"), ("absrel", "AbsRel"))


def curve_table(result: Dict[str, Any], set_name: str = "wide") -> str:
    """Per run and checkpoint: the metrics of the full model and with the global blocks off."""
    lines = [f"\n**Learning curves on the held-out `{set_name}` scenes** (full model / global blocks off / "
             "no cross-view path; mean over scenes)\n",
             "| run | step | train objective (mean of the 5 logged steps up to it) | " + " | ".join(c for _, c in CURVE_KEYS) + " |",
             "|---|---:|---:|" + "---:|" * len(CURVE_KEYS)]
    for name, run in result["runs"].items():
        for row in run["eval"]:
            blk = row.get(set_name)
            if blk is None:
                continue
            recent = [r["objective"] for r in run["train"] if r["step"] <= row["step"] and "objective" in r][-5:]
            loss = f"{statistics.fmean(recent):.2f}" if recent else ""
            cells = []
            for k, _ in CURVE_KEYS:
                fmt = "{:.3f}" if k == "absrel" else "{:.1f}"
                cells.append(" / ".join(fmt.format(blk[v][k]["mean"]) for v in VARIANTS if v in blk and k in blk[v]))
            lines.append(f"| {name} | {row['step']} | {loss} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_curves(result: Dict[str, Any], path: Path, set_name: str = "wide") -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot")
        return
    fig, axes = plt.subplots(1, 4, figsize=(18, 4))
    for i, (name, run) in enumerate(result["runs"].items()):
        color = f"C{i}"
        tr = [r for r in run["train"] if "loss_R" in r]
        if tr:
            y = np.convolve([r["loss_R"] for r in tr], np.ones(5) / 5, mode="valid")
            axes[0].plot([r["step"] for r in tr][4:], y, color=color, alpha=0.8, label=name)
        if run.get("identity_loss_R"):
            ir = run["identity_loss_R"]
            w = sum(0.6 ** k for k in range(4)) / 4  # on the logged scale (4 camera-head iterations, gamma 0.6)
            y = w * np.convolve([r["identity_loss_R"] for r in ir], np.ones(50) / 50, mode="valid")
            axes[0].plot([r["step"] for r in ir][49:], y, ":", color=color, lw=0.8, label=f"{name}: identity poses")
        ev = [r for r in run["eval"] if set_name in r]
        steps = [r["step"] for r in ev]
        for ax, key in zip(axes[1:], ("rot_err_first", "auc@30", "absrel")):
            for v, ls in zip(VARIANTS[:2], ("-", "--")):
                ax.plot(steps, [r[set_name][v][key]["mean"] for r in ev], ls, color=color, marker="o", ms=3,
                        label=f"{name} {v}")
    base = result["baselines"].get(set_name, {})
    for ax, key in zip(axes[1:], ("rot_err_first", "auc@30", "absrel")):
        if key in base:
            ax.axhline(base[key]["mean"], color="gray", lw=0.8, ls=":", label="identity poses / const depth")
    for ax, title in zip(axes, ("train loss_R (rotation part), moving mean of 5 logs", f"rotation error vs frame 0 (deg), {set_name}",
                                f"AUC@30, {set_name}", f"depth AbsRel, {set_name}")):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("step")
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", action="append", default=[], help="checkpoint name, file or folder (repeatable)")
    ap.add_argument("--run", action="append", default=[], help="training output: evaluate every checkpoint")
    ap.add_argument("--every", type=int, default=1, help="with --run: every k-th checkpoint (and the last)")
    ap.add_argument("--wide", type=int, default=6, help="held-out wide-baseline scenes")
    ap.add_argument("--wide4", type=int, default=6,
                    help="the same wide-baseline scenes seen by 4 frames (the path's sweep in 3 steps of up to 60 deg)")
    ap.add_argument("--paths", type=int, default=3, help="held-out orbit/walk/handheld scenes")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--curve-variants", nargs="+", default=list(VARIANTS), choices=VARIANTS,
                    help="with --run: the variants evaluated at every checkpoint (all at the last one)")
    ap.add_argument("--curve-sets", nargs="+", default=None, help="with --run: the sets used at every checkpoint "
                    "but the last (default: all)")
    ap.add_argument("--out", required=True, help="output prefix (.json, .md)")
    args = ap.parse_args(argv)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    sets = {}
    if args.wide:
        sets["wide"] = held_out_scenes("wide", args.wide, args.frames)
    if args.wide4:
        sets["wide4"] = held_out_scenes("wide4", args.wide4, 4)
    if args.paths:
        sets["paths"] = held_out_scenes("paths", args.paths, args.frames)
    base = baselines(sets)
    result: Dict[str, Any] = {"command": " ".join(sys.argv), "frames": args.frames, "image_hw": [84, 112],
                              "held_out": {"wide": f"random_varied_scene + wide_trajectory, seeds {WIDE_SEED} + i",
                                           "wide4": "the same scenes and paths with 4 frames",
                                           "paths": f"Scene.random + orbit/walk/handheld, seeds {PATHS_SEED} + 1000 S + i"},
                              "scenes": {k: [s["name"] for s in v] for k, v in sets.items()},
                              "baselines": base, "models": {}, "runs": {}}
    md = []
    for spec in args.model:
        r = evaluate(load(spec), sets)
        result["models"][spec] = r
        md.append(markdown_table(r, base, f"`{spec}`"))
        print(md[-1], flush=True)
    for run in args.run:
        run = Path(run)
        cks = checkpoints(run)
        pick = [c for i, c in enumerate(cks) if i % args.every == 0 or i == len(cks) - 1]
        curve = []
        for c in pick:
            step = int(c.name.split("_")[1])
            last = c == pick[-1]
            use = sets if last or not args.curve_sets else {k: v for k, v in sets.items() if k in args.curve_sets}
            r = evaluate(load(str(c)), use, VARIANTS if last else tuple(args.curve_variants))
            curve.append({"step": step, **r})
            w = r.get("wide", r.get("paths"))
            print(f"{run.name} step {step}: full rot0 {w['full']['rot_err_first']['mean']:.1f} auc30 "
                  f"{w['full']['auc@30']['mean']:.1f} | no_global rot0 {w['no_global']['rot_err_first']['mean']:.1f} "
                  f"auc30 {w['no_global']['auc@30']['mean']:.1f} ({time.perf_counter() - t0:.0f} s)", flush=True)
        result["runs"][run.name] = {"eval": curve, "train": train_curve(run)}
        if curve:
            md.append(markdown_table({k: v for k, v in curve[-1].items() if k != "step"}, base,
                                     f"`{run.name}` at step {curve[-1]['step']}"))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if result["runs"]:
        md.append(curve_table(result))
        plot_curves(result, Path(str(out) + ".png"))
    Path(str(out) + ".json").write_text(json.dumps(result, indent=1) + "\n")
    Path(str(out) + ".md").write_text("".join(md))
    print(f"wrote {out}.json / .md ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
