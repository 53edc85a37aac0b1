#!/usr/bin/env python
"""Regenerate notebooks/*.ipynb (stored without outputs; CI executes them with the shipped micro model)."""
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parents[1] / "notebooks"


def nb(cells):
    book = nbf.v4.new_notebook()
    book.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    book.cells = [nbf.v4.new_markdown_cell(c[3:]) if c.startswith("md:") else nbf.v4.new_code_cell(c) for c in cells]
    return book


QUICKSTART = [
    """md:# litevggt quickstart

Load a model, patch it with LiteVGGT's geometry-aware cached token merging, and compare it with
vanilla VGGT: time, tokens entering global attention, and output deviation.

This notebook runs anywhere with the **micro model shipped with the package** (a 4M-parameter VGGT
trained on the synthetic generator's rooms at 112 px: its geometry is real, and the ground truth of
the rendered room is exact, so every number below is an error against the truth). With the real
checkpoint, set `CKPT = "facebook/VGGT-1B"` (downloaded with `huggingface_hub`, a core dependency; needs internet)
or a path to `model.pt`. The notebook needs `pip install 'litevggt[notebooks]'`; the last section uses the
optional `[ba]`, `[glb]` and `[viewer]` extras where they are installed and says so where they are not.""",
    """import time
import numpy as np
import torch
import matplotlib.pyplot as plt
import litevggt
from litevggt.data.synthetic import render_scene
torch.set_grad_enabled(False)  # inference only: the caller decides the grad mode

CKPT = "micro"  # or "facebook/VGGT-1B", or "/path/to/model.pt"
device = "cuda" if torch.cuda.is_available() else "cpu"
vggt = litevggt.VGGT.from_pretrained(CKPT)
W = vggt.config.img_size  # 112 for micro, 518 for VGGT-1B
H, S = W * 3 // 4 // 14 * 14, 16
vggt = vggt.to(device).eval()""",
    """md:## Input: a rendered, photo-textured room (exact ground truth available)""",
    """scene = render_scene(num_frames=S, height=H, width=W, trajectory="orbit", seed=0)
images = scene.images.to(device)  # [S, 3, H, W] in [0, 1]
fig, axes = plt.subplots(1, 4, figsize=(12, 3))
for ax, i in zip(axes, range(0, S, max(1, S // 4))):
    ax.imshow(images[i].permute(1, 2, 0).cpu()); ax.set_title(scene.names[i]); ax.axis("off")""",
    """md:## Vanilla VGGT versus LiteVGGT (the same weights, shared, not copied)""",
    """lite = litevggt.LiteVGGT.from_vggt(vggt)  # the paper's MergeConfig()
print(lite.merge_config)

def timed(model):
    t0 = time.perf_counter(); out = model(images); return out, time.perf_counter() - t0

timed(vggt), timed(lite)  # warm-up
times = {"vanilla": [], "lite": []}
for _ in range(5):  # interleaved repeats: one slow moment of a shared machine does not decide the ratio
    ref, t = timed(vggt); times["vanilla"].append(t)
    out, t = timed(lite); times["lite"].append(t)
t_ref, t_lite = np.median(times["vanilla"]), np.median(times["lite"])
stats = lite.last_merge_stats
print(f"median of 5 interleaved runs: vanilla {t_ref:.3f}s  lite {t_lite:.3f}s  speedup {t_ref / t_lite:.2f}x "
      f"(each run's ratio: {', '.join(f'{a / b:.2f}' for a, b in zip(times['vanilla'], times['lite']))})")
print(f"tokens entering global attention: {stats.tokens_per_layer[0]} of {stats.total_tokens} "
      f"({100 * stats.kept_fraction(0):.0f}%), plans built at layers {stats.plan_layers}")""",
    """md:## Against the exact ground truth""",
    """def absrel(pred_depth):
    d, gt = pred_depth[0, ..., 0].double().cpu().numpy(), scene.depth.double().numpy()
    errs = []
    for i in range(S):  # per-frame median scaling (depth is up to scale)
        v = gt[i] > 0
        errs.append(np.mean(np.abs(d[i][v] * np.median(gt[i][v]) / np.median(d[i][v]) - gt[i][v]) / gt[i][v]))
    return float(np.mean(errs))

const = float(np.mean([np.mean(np.abs(np.median(g[g > 0]) - g[g > 0]) / g[g > 0]) for g in scene.depth.numpy()]))
print(f"depth AbsRel: vanilla {absrel(ref['depth']):.3f}, LiteVGGT {absrel(out['depth']):.3f} "
      f"(a constant depth per frame: {const:.3f})")""",
    """def rel(a, b):
    return float((a - b).norm() / b.norm())

for key in ("depth", "world_points", "pose_enc"):
    print(f"{key:13s} relative deviation {rel(out[key], ref[key]):.4f}")
fig, axes = plt.subplots(1, 3, figsize=(12, 3))
axes[0].imshow(ref["depth"][0, 0, ..., 0].cpu()); axes[0].set_title("vanilla depth")
axes[1].imshow(out["depth"][0, 0, ..., 0].cpu()); axes[1].set_title("LiteVGGT depth")
axes[2].imshow((out["depth"] - ref["depth"])[0, 0, ..., 0].abs().cpu()); axes[2].set_title("|difference|")
for a in axes: a.axis("off")""",
    """md:## Patching a model in place, and undoing it

`litevggt.patch` works on any module with the VGGT aggregator's structure, including upstream's
classes; `unpatch` restores bit-identical vanilla outputs.""",
    """litevggt.patch(vggt, litevggt.MergeConfig.naive())
with litevggt.merging_disabled(vggt):
    same = torch.equal(vggt(images)["depth"], ref["depth"])
litevggt.unpatch(vggt)
print("merging_disabled equals vanilla:", same, "| after unpatch:", torch.equal(vggt(images)["depth"], ref["depth"]))""",
    """md:## Look at the result: bundle adjustment, a GLB scene, the viewer

`litevggt reconstruct` writes the result set (COLMAP model, `points.ply`, depth maps); `--ba` refines
the cameras with tracks and pycolmap, `--glb` adds `scene.glb` (points and camera frustums, y up),
and `litevggt view DIR` serves the folder in the browser (confidence slider, frustums with their
images, frame selector). Each needs its extra (`pip install 'litevggt[ba,glb,viewer]'`); the cells below
use the ones installed here. From a terminal: `litevggt reconstruct frames/ --out rec --ba --glb && litevggt view rec`.""",
    """import json, tempfile
from importlib.util import find_spec
from pathlib import Path
from litevggt.cli import main as litevggt_cli
from litevggt.data.synthetic import write_image_folder

have = {"ba": find_spec("pycolmap") is not None, "glb": find_spec("trimesh") is not None,
        "viewer": find_spec("viser") is not None}
print("extras installed:", {k: v for k, v in have.items()}, "(pip install 'litevggt[ba,glb,viewer]' for the rest)")
work = Path(tempfile.mkdtemp())
write_image_folder(scene, work / "frames")
flags = ["--ba"] * have["ba"] + ["--glb"] * have["glb"]
code = litevggt_cli(["--quiet", "reconstruct", str(work / "frames" / "frame_*.png"), "--out", str(work / "rec"),
                     "--ckpt", CKPT, *flags])
if code != 0:
    raise RuntimeError(f"litevggt reconstruct exited with {code} (its error is printed above)")
summary = json.loads((work / "rec" / "summary.json").read_text())
print(f"exit {code}: {summary['points']['dense']} points, files: {len(summary['files'])}")
ba = summary["ba"]
if ba is not None:
    print(f"bundle adjustment: {ba['tracks_used']} tracks, reprojection error "
          f"{ba['reproj_error_before_px']['mean']:.2f} -> {ba['reproj_error_after_px']['mean']:.2f} px")""",
    """if have["glb"]:
    import trimesh
    glb = trimesh.load(work / "rec" / "scene.glb")  # what Blender or any glTF viewer opens
    print({name: type(g).__name__ for name, g in list(glb.geometry.items())[:3]}, "...", len(glb.geometry), "geometries")
else:
    print("no GLB: pip install 'litevggt[glb]'")""",
    """if have["viewer"]:
    from litevggt.viewer import serve
    viewer = serve(work / "rec", port=8080)  # open the printed address in a browser
    print(viewer.url, "shows", viewer.shown_points(), "points of", len(viewer.data.points))
    viewer.stop()  # keep it running instead to look around
else:
    print("no viewer: pip install 'litevggt[viewer]'")""",
]

INSIDE = [
    """md:# Inside the method: GA map, partition, matching, and plan stability

The paper's Figures 5-9 on our own inputs: the gradient and variance maps and the fused
geometry-aware (GA) map, the three-way partition overlaid on the images, which destinations absorb
which sources, and how stable the merge plan is across layers (why caching it every 6 layers is
cheap). With the shipped micro model (trained on synthetic rooms), so the token variance and the
matching reflect learned features.""",
    """import torch
import numpy as np
import matplotlib.pyplot as plt
import litevggt
from litevggt.data.synthetic import render_scene
from litevggt.merge import MergeConfig, gradient_map, variance_map, normalize_per_frame, ga_map, build_partition, match
from litevggt.merge.plan import TokenRole
torch.set_grad_enabled(False)  # inference only: the caller decides the grad mode

model = litevggt.VGGT.from_pretrained("micro").eval()
cfg = model.config
S, H, W = 6, 84, 112
scene = render_scene(num_frames=S, height=H, width=W, trajectory="walk", seed=1)
images = scene.images.unsqueeze(0)  # [1, S, 3, H, W]
p, T = cfg.patch_size, cfg.patch_start_idx
h, w = H // p, W // p""",
    """md:## Capture each global block's normalised input (the matching metric)""",
    """metrics = {}
hooks = [blk.register_forward_pre_hook(lambda m, a, i=i: metrics.__setitem__(i, m.norm1(a[0]).detach()))
         for i, blk in enumerate(model.aggregator.global_blocks)]
model(images)
for hk in hooks: hk.remove()
print({i: tuple(v.shape) for i, v in metrics.items()})  # [B, S*P, C]""",
    """md:## Gradient map, variance map and the fused GA map""",
    """mc = MergeConfig()
grad = normalize_per_frame(gradient_map(images, p))
patch = metrics[0].view(1, S, -1, cfg.embed_dim)[:, :, T:]
var = normalize_per_frame(variance_map(patch, mc.var_window, grid=(h, w)))
ga = ga_map(images, patch, mc, patch_size=p)
fig, axes = plt.subplots(4, S, figsize=(2.2 * S, 7))
for s in range(S):
    axes[0, s].imshow(images[0, s].permute(1, 2, 0)); axes[1, s].imshow(grad[0, s]); axes[2, s].imshow(var[0, s]); axes[3, s].imshow(ga[0, s])
for r, name in enumerate(["image", "gradient", "variance", "GA map"]):
    axes[r, 0].set_ylabel(name)
for a in axes.flat: a.set_xticks([]); a.set_yticks([])""",
    """md:## The partition: protected (GA) tokens, destinations, sources""",
    """part = build_partition(ga, T, mc)
role = part.role.view(1, S, -1)[:, :, T:].view(S, h, w)      # patch tokens only
colors = np.zeros((S, h, w, 3))
colors[(role == TokenRole.SOURCE).numpy()] = (0.85, 0.85, 0.85)
colors[(role == TokenRole.DESTINATION).numpy()] = (0.1, 0.4, 0.9)
colors[(role == TokenRole.KEPT).numpy()] = (0.9, 0.2, 0.1)
fig, axes = plt.subplots(1, S, figsize=(2.2 * S, 2))
for s in range(S):
    axes[s].imshow(images[0, s].permute(1, 2, 0)); axes[s].imshow(colors[s], alpha=0.55, extent=(0, W, H, 0)); axes[s].axis("off")
counts = {r.name: int((part.role == r).sum()) for r in TokenRole}
print("red = protected, blue = destination, grey = source;", counts)""",
    """md:## Which destinations absorb which sources""",
    """plan = match(part, metrics[0], mc)
stats = plan.stats().as_dict()
print({k: stats[k] for k in ("kept_fraction", "mean_cluster_size", "max_cluster_size", "frac_sources_to_first_frame")})
P = T + h * w
src = (part.role[0] == TokenRole.SOURCE).nonzero().squeeze(1)
dst_pos = part.kept_idx[0][plan.assign[0, src]]
src_frame, dst_frame = src // P, dst_pos // P
hist = torch.zeros(S, S, dtype=torch.long)
hist.index_put_((src_frame, dst_frame), torch.ones_like(src_frame), accumulate=True)
plt.imshow(hist, cmap="viridis"); plt.xlabel("destination frame"); plt.ylabel("source frame"); plt.colorbar(); plt.title("sources per (frame, frame)")""",
    """md:## Stability of the plan across layers

Fraction of sources whose destination at layer l equals the one chosen at layer 0: with high
stability, reusing the plan for 6 layers costs little accuracy and saves the similarity search.""",
    """assign0 = plan.assign
same = []
for l in sorted(metrics):
    same.append(float((match(part, metrics[l], mc).assign == assign0)[0, src].float().mean()))
plt.plot(sorted(metrics), same, marker="o"); plt.ylim(0, 1.05); plt.xlabel("global layer"); plt.ylabel("same destination as layer 0")
print([round(x, 3) for x in same])""",
]


def main() -> None:
    HERE.mkdir(exist_ok=True)
    nbf.write(nb(QUICKSTART), HERE / "quickstart.ipynb")
    nbf.write(nb(INSIDE), HERE / "inside_the_method.ipynb")
    print("wrote", sorted(p.name for p in HERE.glob("*.ipynb")))


if __name__ == "__main__":
    main()
