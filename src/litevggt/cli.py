"""The ``litevggt`` command line: reconstruct, demo, info, bench.

Exit codes: 0 success, 2 bad usage or input (one clear line, no traceback; ``--debug`` shows it),
1 any other failure.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

logger = logging.getLogger("litevggt")

VIDEO_EXTS = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v"}
DEFAULT_CKPT = "facebook/VGGT-1B"


class UserError(Exception):
    """A mistake in the command line or its inputs: reported in one line with exit code 2."""


# ---------------------------------------------------------------------------------------- inputs
def resolve_frames(source: str, stride: int, max_frames: int | None, work: Path) -> list[Path]:
    """Image paths for INPUT (folder, glob, list file or video), after --stride and --max-frames."""
    from .utils.images import list_images

    path = Path(source)
    if path.is_file() and path.suffix.lower() in VIDEO_EXTS:
        paths = extract_video_frames(path, stride, max_frames, work)
        stride = 1
    else:
        paths = list_images(source)
    if stride < 1:
        raise UserError(f"--stride must be >= 1; got {stride}")
    picked = paths[::stride]
    if stride > 1:
        logger.info("--stride %d: using %d of %d frames", stride, len(picked), len(paths))
    if max_frames is not None and len(picked) > max_frames:
        logger.warning("--max-frames %d: skipping the last %d frames (%s ... %s)", max_frames,
                       len(picked) - max_frames, picked[max_frames].name, picked[-1].name)
        picked = picked[:max_frames]
    return picked


def extract_video_frames(video: Path, stride: int, max_frames: int | None, work: Path) -> list[Path]:
    import cv2

    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise UserError(f"cannot open video {str(video)!r} with OpenCV")
    out, i = [], 0
    work.mkdir(parents=True, exist_ok=True)
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if i % stride == 0:
                p = work / f"frame_{i:06d}.png"
                cv2.imwrite(str(p), frame)
                out.append(p)
                if max_frames is not None and len(out) >= max_frames:
                    logger.warning("--max-frames %d reached; the rest of the video is not used", max_frames)
                    break
            i += 1
    finally:
        cap.release()
    if not out:
        raise UserError(f"video {str(video)!r} has no readable frames")
    logger.info("sampled %d frames from %s (every %d)", len(out), video.name, stride)
    return out


def check_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {str(out)!r} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise UserError(f"output folder {str(out)!r} is not empty; pass --overwrite to replace its results")


def pick_device(name: str):
    import torch

    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda asked for, but torch sees no CUDA device")
    if name == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise UserError("--device mps asked for, but MPS is not available")
    return torch.device(name)


def load_config(spec: str | None, have_ckpt: bool):
    from .config import VGGTConfig

    if spec is None:
        return VGGTConfig() if have_ckpt else VGGTConfig.tiny()
    if spec in ("vggt-1b", "tiny"):
        return VGGTConfig.preset(spec)
    p = Path(spec)
    if not p.exists():
        raise UserError(f"--config {spec!r} is neither a preset (vggt-1b, tiny) nor a JSON file")
    data = json.loads(p.read_text())
    return VGGTConfig.from_upstream(data) if "modules" in data else VGGTConfig.from_dict(data)


def available_memory(device) -> int | None:
    import torch

    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


# ---------------------------------------------------------------------------------------- reconstruct
def reconstruct(args: argparse.Namespace) -> dict:
    import torch

    from . import __version__
    from .checkpoint import CheckpointError
    from .costs import activation_bytes
    from .lite import LiteVGGT
    from .merge import MergeConfig
    from .models.vggt import autocast_for
    from .utils.geometry import pose_encoding_to_extri_intri
    from .utils.images import load_and_preprocess_images_with_info

    from tqdm import tqdm

    out = Path(args.out)
    check_out_dir(out, args.overwrite)
    timing: dict[str, float] = {}
    bar = tqdm(total=4, desc="reconstruct", unit="stage", leave=False,
               disable=True if getattr(args, "quiet", False) else None)  # None: only on a terminal
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="litevggt-") as tmp:
        paths = resolve_frames(args.input, args.stride, args.max_frames, Path(tmp) / "video")
        if args.resolution % 14:
            raise UserError(f"--resolution must be a multiple of 14; got {args.resolution}")
        images, infos = load_and_preprocess_images_with_info(paths, mode="crop", target_size=args.resolution)
    distinct = sorted({tuple(i.resized_hw) for i in infos})
    if len(distinct) > 1 and not args.pad_mixed:
        raise UserError(f"the {len(paths)} images have {len(distinct)} different sizes after resizing "
                        f"({', '.join(f'{h}x{w}' for h, w in distinct[:4])}); pass --pad-mixed to pad them to one "
                        "size (white borders, as upstream) or use images from one camera")
    timing["load_s"] = time.perf_counter() - t0
    bar.set_postfix_str(f"loaded {len(paths)} images")
    bar.update()
    device = pick_device(args.device)
    have_ckpt = args.ckpt is not None
    cfg = load_config(args.config, have_ckpt)
    if args.no_points_head:
        cfg = cfg.replace(enable_point=False)
    cfg = cfg.replace(enable_track=False)
    S, _, H, W = images.shape
    need = activation_bytes(cfg, S, H, W, None if args.merge == "none" else MergeConfig())
    need += _param_bytes(cfg)
    free = available_memory(device)
    if free is not None and need > free:
        raise UserError(f"estimated peak memory {need / 2**30:.1f} GiB for {S} frames at {H}x{W} exceeds the "
                        f"{free / 2**30:.1f} GiB free on {device}; use --max-frames, --stride, a lower --resolution "
                        "or --merge ga")
    t0 = time.perf_counter()
    merge = {"ga": MergeConfig(), "naive": MergeConfig.naive(), "none": MergeConfig.none()}[args.merge]
    if have_ckpt:
        try:
            model = LiteVGGT.from_vggt(args.ckpt, merge=merge, config=cfg)
        except CheckpointError as e:
            raise UserError(str(e)) from e
        except ImportError as e:
            raise UserError(str(e)) from e
    else:
        logger.warning("no --ckpt: using RANDOM weights (%s config); the geometry is meaningless. Get the real "
                       "model with --ckpt %s (needs internet or a downloaded model.pt: "
                       "https://huggingface.co/%s/resolve/main/model.pt)", args.config or "tiny", DEFAULT_CKPT, DEFAULT_CKPT)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            model = LiteVGGT(cfg, merge)
    model = model.to(device).eval()
    fp8_used = "off"
    if args.fp8 != "off":
        try:
            from .quant import apply_fp8
        except ImportError as e:
            raise UserError(f"--fp8 {args.fp8}: FP8 support is not available in this build ({e})") from e
        try:
            fp8_used = apply_fp8(model, args.fp8)
        except (ImportError, ValueError) as e:
            raise UserError(f"--fp8 {args.fp8}: {e}") from e
    timing["model_s"] = time.perf_counter() - t0
    bar.set_postfix_str("model ready")
    bar.update()
    t0 = time.perf_counter()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    with autocast_for(device):
        pred = model(images.to(device))
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    timing["inference_s"] = time.perf_counter() - t0
    bar.set_postfix_str("inference done")
    bar.update()
    stats = model.last_merge_stats
    t0 = time.perf_counter()
    # float64 so that the rotations are orthonormal to ~1e-15 (COLMAP stores quaternions)
    extr, intr = pose_encoding_to_extri_intri(pred["pose_enc"].double().cpu(), (H, W))
    result = {
        "images": images.permute(0, 2, 3, 1).numpy(),  # [S, H, W, 3]
        "extrinsics": extr[0].cpu().double().numpy(), "intrinsics": intr[0].cpu().double().numpy(),
        "depth": pred["depth"][0, ..., 0].float().cpu().numpy(), "depth_conf": pred["depth_conf"][0].float().cpu().numpy(),
    }
    names = [p.name for p in paths]
    write_outputs(out, result, names, (H, W), args.conf_threshold, args.overwrite)
    timing["export_s"] = time.perf_counter() - t0
    bar.update()
    bar.close()
    summary = {
        "litevggt_version": __version__, "torch_version": torch.__version__,
        "input": {"source": str(args.input), "frames": S, "names": names, "image_hw": [H, W]},
        "model": {"checkpoint": args.ckpt, "random_weights": not have_ckpt, "config": args.config or
                  ("vggt-1b" if have_ckpt else "tiny"), "device": str(device)},
        "merge": {"method": merge.method, "config": {k: v for k, v in merge.__dict__.items()}},
        "fp8": fp8_used,
        "timing_s": timing,
        "peak_memory_mib": _peak_memory_mib(device),
        "tokens": stats.to_dict() if stats is not None else None,
    }
    _atomic_json(out / "summary.json", summary)
    return summary


def _param_bytes(cfg) -> int:
    import torch

    from .models.vggt import VGGT
    with torch.device("meta"):
        m = VGGT(cfg)
    return 4 * sum(p.numel() for p in m.parameters())


def _peak_memory_mib(device) -> float:
    import resource

    import torch
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _atomic_json(path: Path, data: Any) -> None:
    from .io import atomic_write

    with atomic_write(path, "w") as f:
        f.write(json.dumps(data, indent=1, default=str))


def write_outputs(out: Path, r: dict, names: list[str], hw: tuple[int, int], conf_threshold: float, overwrite: bool) -> None:
    """points.ply, sparse/0 (COLMAP text), cameras.json and depth/ into `out`, each file atomically."""
    import numpy as np

    from .io import points_from_depth, write_cameras_json, write_colmap_model, write_depth, write_ply

    out.mkdir(parents=True, exist_ok=True)
    colors_src = (np.clip(r["images"], 0, 1) * 255).round().astype(np.uint8)
    pts, cols = points_from_depth(r["depth"], r["extrinsics"], r["intrinsics"], colors_src, conf=r["depth_conf"],
                                  conf_threshold=conf_threshold)
    write_ply(out / "points.ply", pts, cols)
    write_colmap_model(out / "sparse" / "0", r["extrinsics"], r["intrinsics"], hw, names, pts, cols)
    write_cameras_json(out / "cameras.json", r["extrinsics"], r["intrinsics"], names, hw)
    write_depth(out, names, r["depth"], r["depth_conf"])  # depth/NAME.npy + .png, conf/NAME.npy


# ---------------------------------------------------------------------------------------- demo / info
def demo(args: argparse.Namespace) -> dict:
    from .data.synthetic import render_scene, write_image_folder

    out = Path(args.out)
    check_out_dir(out, args.overwrite)
    scene_dir = Path(tempfile.mkdtemp(prefix="litevggt-demo-"))
    try:
        logger.info("rendering the bundled default scene (%d frames, textured room)", args.frames)
        scene = render_scene(num_frames=args.frames, height=args.resolution * 3 // 4 // 14 * 14,
                             width=args.resolution, trajectory="orbit", seed=0)
        write_image_folder(scene, scene_dir)
        ns = argparse.Namespace(**vars(args))
        ns.input = str(scene_dir / "frame_*.png")  # only the frames, not the ground-truth files beside them
        for k, v in dict(stride=1, max_frames=None, merge="ga", fp8="off", no_points_head=False, pad_mixed=False).items():
            if not hasattr(ns, k):
                setattr(ns, k, v)
        return reconstruct(ns)
    finally:
        shutil.rmtree(scene_dir, ignore_errors=True)


def info(args: argparse.Namespace) -> dict:
    from .checkpoint import check_compatible, filter_checkpoint, read_checkpoint, CheckpointError
    from .config import VGGTConfig
    from .models.vggt import VGGT
    import torch

    raw = read_checkpoint(args.ckpt)
    sd, report = filter_checkpoint(raw)
    n_params = sum(v.numel() for v in sd.values() if hasattr(v, "numel"))
    res: dict[str, Any] = {"checkpoint": str(args.ckpt), "entries": len(raw), "parameters": n_params,
                           "layout": report.layout, "notes": report.notes()}
    cam = sd.get("aggregator.camera_token")
    res["embed_dim"] = int(cam.shape[-1]) if cam is not None else None
    res["depth"] = len({k.split(".")[2] for k in sd if k.startswith("aggregator.frame_blocks.")})
    res["heads"] = sorted({k.split(".")[0] for k in sd if k.endswith("_head") or "_head." in k})
    matched = None
    for name in ("vggt-1b", "tiny"):
        cfg = VGGTConfig.preset(name)
        with torch.device("meta"):
            m = VGGT(cfg)
        try:
            missing, unexpected = check_compatible(m, sd, strict=False)
        except CheckpointError:
            continue
        res["architecture"] = name
        res["missing_keys"], res["unexpected_keys"] = missing, unexpected
        matched = name
        break
    if matched is None:
        res["architecture"] = "unknown (matches neither the vggt-1b nor the tiny preset)"
    print(json.dumps(res, indent=1))
    return res


# ---------------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="litevggt", description="Fast VGGT reconstruction with LiteVGGT token merging.")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    ap.add_argument("--quiet", action="store_true", help="no progress output")
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--out", required=True, help="output folder")
        p.add_argument("--ckpt", help=f"checkpoint path or Hugging Face repo id (e.g. {DEFAULT_CKPT}); "
                       "without it a random-weight model is used")
        p.add_argument("--config", help="vggt-1b | tiny | a VGGTConfig JSON | an upstream tiny_config.json")
        p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda", "mps"])
        p.add_argument("--conf-threshold", type=float, default=50.0,
                       help="drop this percentile of lowest-confidence depth pixels from the point cloud")
        p.add_argument("--resolution", type=int, default=518, help="image width fed to the model (multiple of 14)")
        p.add_argument("--overwrite", action="store_true")

    r = sub.add_parser("reconstruct", help="reconstruct a scene from images or a video")
    r.add_argument("input", help="folder of images, a glob, a text file listing images, or a video")
    common(r)
    r.add_argument("--merge", default="ga", choices=["ga", "naive", "none"])
    r.add_argument("--fp8", default="off", choices=["auto", "te", "torch", "emulate", "off"])
    r.add_argument("--max-frames", type=int)
    r.add_argument("--stride", type=int, default=1)
    r.add_argument("--no-points-head", action="store_true", help="skip the point head (points come from depth)")
    r.add_argument("--pad-mixed", action="store_true", help="pad images of different aspect ratios to one size")
    d = sub.add_parser("demo", help="reconstruct the bundled default scene")
    common(d)
    d.add_argument("--frames", type=int, default=8)
    d.set_defaults(out="demo_out")
    for a in d._actions:
        if a.dest == "out":
            a.required = False
    i = sub.add_parser("info", help="describe a checkpoint")
    i.add_argument("ckpt")
    sub.add_parser("bench", help="speed/memory benchmark (see litevggt bench --help)", add_help=False)
    sub.add_parser("eval", help="the paper's evaluations on a dataset folder (see litevggt eval --help)", add_help=False)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        from .bench import main as bench_main
        return bench_main(argv[1:])
    if argv and argv[0] == "eval":
        from .eval.runner import main as eval_main
        return eval_main(argv[1:])
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0) if e.code in (0, None) else 2
    logging.basicConfig(level=logging.DEBUG if args.verbose else (logging.WARNING if args.quiet else logging.INFO),
                        format="%(levelname)s: %(message)s" if args.verbose else "%(message)s")
    try:
        if args.command == "reconstruct":
            s = reconstruct(args)
        elif args.command == "demo":
            s = demo(args)
        else:
            info(args)
            return 0
        if not args.quiet:
            t = s["timing_s"]
            print(f"wrote {args.out}: {s['input']['frames']} frames, inference {t['inference_s']:.2f}s, "
                  f"points.ply, sparse/0, cameras.json, depth/, summary.json")
        return 0
    except KeyboardInterrupt:
        print("litevggt: interrupted; no partial result files were left behind", file=sys.stderr)
        return 1
    except (UserError, ValueError, TypeError, FileNotFoundError, ImportError) as e:
        if args.debug:
            raise
        print(f"litevggt: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001
        if args.debug:
            raise
        print(f"litevggt: unexpected failure: {type(e).__name__}: {e} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1
