"""Benchmark harness for the paper's efficiency study (Table 6 and the latency figures).

All variants run in one process on the same random weights and the same images; peak memory is
measured per variant in a fresh subprocess on CPU (peak RSS growth during one forward) and with
``torch.cuda.max_memory_allocated`` on CUDA. Results go to JSON (and a PNG plot if matplotlib is
installed). Entry points: ``scripts/bench.py`` and ``litevggt bench``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
import torch.nn.functional as F

from .config import CameraHeadConfig, DinoConfig, DPTConfig, VGGTConfig
from .costs import AGGREGATOR_STAGES, MachineRates, forward_cost
from .lite import LiteVGGT, load
from .merge import MergeConfig
from .merge.attention_method import AttentionMethod
from .merge.avggt import AVGGTConfig
from .merge.come import CoMe, CoMeConfig, ConfidencePredictor
from .merge.httm import HTTMConfig
from .merge.methods import ATTENTION_METHODS
from .merge.sparse import BlockSparseConfig
from .lite import VGGT

_METHOD_CONFIGS = (*ATTENTION_METHODS.values(), CoMeConfig)  # the methods a bench variant may name

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------- presets
def cpu_preset() -> VGGTConfig:
    """A narrow 12-layer VGGT for 2-core CPUs: at 112x112 (8x8 patches, P = 69) and a few hundred
    frames, global attention over S*P tokens dominates as it does for VGGT-1B at 1000 frames on a
    GPU (attention ~ N^2 C against ~ N C^2 for everything else, so N/C plays the role of 1000 frames)."""
    C = 64
    return VGGTConfig(embed_dim=C, depth=12, num_heads=2, intermediate_layer_idx=(2, 5, 8, 11), enable_track=False,
                      dino=DinoConfig(embed_dim=C, depth=2, num_heads=2),
                      camera=CameraHeadConfig(trunk_depth=1, num_heads=2),
                      dpt=DPTConfig(features=16, out_channels=(16, 32, 64, 64)))


def cpu24_preset() -> VGGTConfig:
    """The CPU preset's width with VGGT-1B's depth (24 frame + 24 global blocks, taps 4, 11, 17, 23), run at
    224 px: the plan cache over 24 layers and 16x16 patch grids (P = 261) at CPU cost."""
    return cpu_preset().replace(depth=24, intermediate_layer_idx=(4, 11, 17, 23))


PRESETS: dict[str, tuple[Callable[[], VGGTConfig], tuple[int, int], tuple[int, ...]]] = {
    # name: (config, (H, W), default frame counts)
    "cpu": (cpu_preset, (112, 112), (64, 192, 384)),
    "cpu24": (cpu24_preset, (224, 224), (8, 24)),
    "tiny": (lambda: VGGTConfig.tiny(enable_track=False), (56, 56), (4, 8)),
    "vggt-1b": (lambda: VGGTConfig(enable_track=False), (392, 518), (100, 300, 1000)),
}


@dataclass(frozen=True)
class Variant:
    name: str
    keep_all_layers: bool = False
    merge: MergeConfig | None = None
    fp8: str = "off"
    attention: AttentionMethod | CoMeConfig | None = None  # a training-free method (issue 25)


def default_variants(fp8: str | None = None) -> list[Variant]:
    out = [
        Variant("vggt", keep_all_layers=True),
        Variant("vggt_star"),
        Variant("naive", merge=MergeConfig.naive()),
        Variant("ga_nocache", merge=MergeConfig.every_layer()),
        Variant("lite", merge=MergeConfig()),
    ]
    if fp8 and fp8 != "off":
        out.append(Variant("lite_fp8", merge=MergeConfig(), fp8=fp8))
    return out


def available_variants(fp8: str | None = None) -> list[Variant]:
    """The default variants and those run only on request (``--variants``): ``block_sparse`` (the
    authors' defaults; computed exactly, so on a CPU it measures the method's outputs, not its speed) and
    ``come`` (Co-Me with the authors' settings and a seeded untrained predictor: on random weights the
    ranking is arbitrary, the work is the same), ``lite_block_sparse`` (GA merging composed with block-sparse
    attention over the kept slots), ``avggt`` (AVGGT at sigma 4, its early layers scaled to the depth) and
    ``httm`` (HTTM's headline settings)."""
    return [*default_variants(fp8), Variant("block_sparse", attention=BlockSparseConfig()),
            Variant("come", attention=CoMeConfig()),
            Variant("lite_block_sparse", merge=MergeConfig(), attention=BlockSparseConfig()),
            Variant("avggt", attention=AVGGTConfig()), Variant("httm", attention=HTTMConfig())]


# ---------------------------------------------------------------------------------------- helpers
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def make_images(frames: int, hw: tuple[int, int], seed: int = 0, device: str | torch.device = "cpu") -> torch.Tensor:
    """Real-looking frames (the synthetic textured room) if available, else smooth seeded patterns."""
    H, W = hw
    try:
        from .data.synthetic import render_scene
        return render_scene(num_frames=frames, height=H, width=W, seed=seed).images.unsqueeze(0).to(device)
    except ImportError:
        g = torch.Generator().manual_seed(seed)
        y = torch.linspace(0, 1, H).view(1, 1, H, 1)
        x = torch.linspace(0, 1, W).view(1, 1, 1, W)
        ph = torch.rand(frames, 3, 1, 1, generator=g) * 6.28
        img = 0.5 + 0.25 * torch.sin(12 * x + 7 * y + ph) + 0.2 * torch.cos(20 * x * y - ph)
        return img.clamp(0, 1).unsqueeze(0).to(device)


def build_model(cfg: VGGTConfig, seed: int, device: torch.device) -> VGGT:
    """The random-weight base model every variant shares (`litevggt.load` with ``source=None``)."""
    return load(None, config=cfg, seed=seed, device=device).eval()


def _seeded_predictor(embed_dim: int, hidden_dim: int, seed: int = 0) -> ConfidencePredictor:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return ConfidencePredictor(embed_dim, hidden_dim)


def variant_model(base: VGGT, v: Variant) -> VGGT:
    if v.attention is not None:  # a model of its own (sharing the weights): the switch is made in place
        from .engine import set_global_attention

        method: AttentionMethod | CoMe = v.attention if isinstance(v.attention, AttentionMethod) else \
            CoMe(_seeded_predictor(base.config.embed_dim, v.attention.hidden_dim), v.attention).to(
                next(base.parameters()).device)
        return set_global_attention(LiteVGGT.from_vggt(base, merge=v.merge or MergeConfig.none()), method)
    model = LiteVGGT.from_vggt(base, merge=v.merge) if v.merge is not None else base
    if v.fp8 != "off":
        from .quant import apply_fp8
        if model is base:
            model = LiteVGGT.from_vggt(base, merge=MergeConfig.none())
        used = apply_fp8(model, v.fp8)
        if used == "off":
            raise ValueError(f"fp8={v.fp8!r} resolved to no FP8 backend on this device")
    return model


class StageTimer:
    """Forward hooks that time the aggregator's stages and the heads (one instrumented run)."""

    def __init__(self, model: VGGT, device: torch.device) -> None:
        self.device = device
        self.totals: dict[str, float] = {}
        self._start: dict[int, float] = {}
        self._handles = []
        agg = model.aggregator
        groups = {"patch_embed": [agg.patch_embed], "frame_attention": list(agg.frame_blocks),
                  "global_attention": list(agg.global_blocks),
                  "heads": [m for m in (model.camera_head, model.depth_head, model.point_head, model.track_head)
                            if m is not None]}
        for stage, mods in groups.items():
            for m in mods:
                self._handles.append(m.register_forward_pre_hook(self._pre))
                self._handles.append(m.register_forward_hook(self._post(stage)))

    def _pre(self, mod, args):
        _sync(self.device)
        self._start[id(mod)] = time.perf_counter()

    def _post(self, stage: str):
        def hook(mod, args, out):
            _sync(self.device)
            self.totals[stage] = self.totals.get(stage, 0.0) + time.perf_counter() - self._start.pop(id(mod))
        return hook

    def close(self) -> None:
        for h in self._handles:
            h.remove()


def _timed(fn: Callable[[], Any], device: torch.device, warmup: int, repeats: int) -> list[float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return times


def measure_rates(cfg: VGGTConfig, device: torch.device, dtype: torch.dtype, tokens: int = 8192) -> MachineRates:
    """Sustained matmul, attention and elementwise rates at the model's width."""
    C = cfg.embed_dim
    x = torch.randn(tokens, C, device=device, dtype=dtype)
    wt = torch.randn(C, 4 * C, device=device, dtype=dtype)
    t = min(_timed(lambda: x @ wt, device, 2, 5))
    matmul = 2 * tokens * C * 4 * C / t
    h = cfg.num_heads
    L = min(tokens, 4096)
    q = torch.randn(1, h, L, C // h, device=device, dtype=dtype)
    t = min(_timed(lambda: F.scaled_dot_product_attention(q, q, q), device, 2, 5))
    attn = 4 * L * L * C / t
    big = torch.randn(tokens * 8, C, device=device, dtype=dtype)
    t = min(_timed(lambda: F.layer_norm(big, (C,)), device, 2, 5))
    bw = 2 * big.numel() * big.element_size() / t
    return MachineRates(matmul, attn, bw)


# ---------------------------------------------------------------------------------------- memory (subprocess)
_CHILD = r"""
import json, resource, sys, torch
from litevggt.bench import _child_main
print("RESULT " + json.dumps(_child_main(json.loads(sys.argv[1]))))
"""


def _child_main(args: dict) -> dict:
    torch.set_num_threads(args["threads"])
    device = torch.device(args["device"])
    cfg = VGGTConfig.from_dict(args["config"])
    base = build_model(cfg, args["seed"], device)
    va = args["variant"]
    v = Variant(va["name"], va["keep_all_layers"], MergeConfig(**va["merge"]) if va["merge"] else None, va["fp8"],
                _attention_from_payload(va.get("attention")))
    model = variant_model(base, v)
    images = torch.load(args["images"], weights_only=True).to(device)
    before_kib = proc_status_kib("VmRSS")  # current RSS right before the forward
    with torch.inference_mode():
        model(images, keep_all_layers=v.keep_all_layers)
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over fork+exec from the (large) parent process.
    peak = proc_status_kib("VmHWM")
    return {"peak_rss_mib": peak / 1024, "rss_before_forward_mib": before_kib / 1024,
            "forward_growth_mib": (peak - before_kib) / 1024}


def proc_status_kib(field: str) -> int:
    """A memory field of /proc/self/status in KiB (Linux); falls back to ru_maxrss elsewhere."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _attention_payload(method: Any) -> dict | None:
    from dataclasses import asdict
    return None if method is None else {"kind": type(method).__name__, "fields": asdict(method)}


def _attention_from_payload(payload: dict | None) -> Any:
    """The method a child process runs: its config class by name, JSON lists back to tuples."""
    if not payload:
        return None
    classes = {c.__name__: c for c in _METHOD_CONFIGS}
    return classes[payload["kind"]](**{k: tuple(v) if isinstance(v, list) else v for k, v in payload["fields"].items()})


def measure_memory_subprocess(cfg: VGGTConfig, v: Variant, images_file: Path, seed: int, threads: int) -> dict:
    """Peak RSS growth of one forward in a fresh process (same weights: same seed; same images: a file)."""
    from dataclasses import asdict
    payload = {"config": cfg.to_dict(), "variant": {"name": v.name, "keep_all_layers": v.keep_all_layers,
                                                     "merge": asdict(v.merge) if v.merge else None, "fp8": v.fp8,
                                                     "attention": _attention_payload(v.attention)},
               "images": str(images_file), "seed": seed, "threads": threads, "device": "cpu"}
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(payload)], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"memory subprocess for {v.name} failed: {proc.stderr.strip().splitlines()[-1:]}")
    line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT "):])


# ---------------------------------------------------------------------------------------- main entry
def run_bench(preset: str = "cpu", frames: tuple[int, ...] | None = None, variants: list[Variant] | None = None,
              device: str = "cpu", dtype: str = "float32", warmup: int = 1, repeats: int = 3, seed: int = 0,
              memory: bool = True, out: str | Path = "benchmarks/bench_cpu.json", plot: bool = True,
              threads: int | None = None, time_budget_s: float | None = None) -> dict:
    """Run every variant at every frame count; return (and write) the results.

    Args:
        preset: ``cpu`` | ``tiny`` | ``vggt-1b``.
        frames: frame counts (the preset's default if None).
        dtype: ``float32`` | ``bfloat16`` | ``float16`` (autocast on CUDA; float32 only on CPU).
        time_budget_s: stop starting new frame counts once this much time has passed.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {sorted(PRESETS)}")
    make_cfg, hw, default_frames = PRESETS[preset]
    cfg = make_cfg()
    frames = tuple(frames or default_frames)
    dev = torch.device(device)
    if threads:
        torch.set_num_threads(threads)
    variants = variants or default_variants()
    amp = torch.autocast(dev.type, dtype=getattr(torch, dtype)) if dtype != "float32" else contextlib.nullcontext()
    base = build_model(cfg, seed, dev)
    rates = measure_rates(cfg, dev, torch.float32 if dtype == "float32" else getattr(torch, dtype))
    t_start = time.perf_counter()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    results: list[dict] = []
    for S in frames:
        if time_budget_s is not None and time.perf_counter() - t_start > time_budget_s:
            logger.warning("time budget reached; skipping %d frames and beyond", S)
            break
        images = make_images(S, hw, seed, dev)
        images_file = out.with_name(f".{out.stem}-images-{S}.pt")
        if memory and dev.type == "cpu":
            torch.save(images.cpu(), images_file)
        models: dict[str, VGGT] = {}
        for v in variants:
            try:
                models[v.name] = variant_model(base, v)
            except (ImportError, ValueError) as e:
                results.append({"frames": S, "variant": v.name, "skipped": str(e)})
        runnable = [v for v in variants if v.name in models]
        # Aggregator timings interleaved across variants (v1, v2, ..., v1, v2, ...) so that drift in a
        # shared machine's speed hits every variant alike; then per variant the forward and its breakdown.
        agg_times: dict[str, list[float]] = {v.name: [] for v in runnable}
        oom: dict[str, str] = {}
        with torch.inference_mode(), amp:
            for rep in range(warmup + repeats):
                for v in runnable:
                    if v.name in oom:
                        continue
                    try:
                        t = _timed(lambda: models[v.name].aggregator(images, keep_all_layers=v.keep_all_layers),
                                   dev, 0, 1)[0]
                    except torch.cuda.OutOfMemoryError as e:
                        oom[v.name] = f"out of memory: {str(e).splitlines()[0]}"
                        torch.cuda.empty_cache()
                        continue
                    if rep >= warmup:
                        agg_times[v.name].append(t)
        for v in runnable:
            model = models.pop(v.name)
            if v.name in oom:
                results.append({"frames": S, "variant": v.name, "skipped": oom[v.name]})
                logger.warning("%4d frames %-11s %s", S, v.name, oom[v.name])
                continue
            try:
                row = _bench_forward(model, v, images, dev, amp, repeats)
            except torch.cuda.OutOfMemoryError as e:
                results.append({"frames": S, "variant": v.name, "skipped": f"out of memory: {str(e).splitlines()[0]}"})
                logger.warning("%4d frames %-11s out of memory", S, v.name)
                del model
                torch.cuda.empty_cache()
                continue
            row["aggregator_runs_s"] = agg_times[v.name]
            row["aggregator_s"] = statistics.median(agg_times[v.name])
            row["aggregator_min_s"] = min(agg_times[v.name])
            cost = forward_cost(cfg, S, *hw, merge=v.merge, attention=v.attention)
            row.update(frames=S, variant=v.name, tokens_total=cost.tokens_total,
                       tokens_global=cost.tokens_global if v.merge else cost.tokens_total,
                       flops={k: c.flops for k, c in cost.stages.items()},
                       predicted_s={"aggregator": cost.time(rates, AGGREGATOR_STAGES), "forward": cost.time(rates)})
            if memory:
                if dev.type == "cpu":
                    row["memory"] = measure_memory_subprocess(cfg, v, images_file, seed, torch.get_num_threads())
                else:
                    row["memory"] = {"cuda_peak_mib": row.pop("cuda_peak_mib")}
            results.append(row)
            logger.info("%4d frames %-11s aggregator %.3fs forward %.3fs", S, v.name, row["aggregator_s"], row["forward_s"])
            del model
        images_file.unlink(missing_ok=True)
    record = {
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "cpu_count": os.cpu_count(), "threads": torch.get_num_threads(),
                    "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"},
        "torch": torch.__version__, "dtype": dtype, "preset": preset, "image_hw": list(hw),
        "config": cfg.to_dict(), "warmup": warmup, "repeats": repeats,
        "measured_rates": {"matmul_gflops": rates.matmul_flops / 1e9, "attn_gflops": rates.attn_flops / 1e9,
                           "bandwidth_gbs": rates.bandwidth / 1e9},
        "results": results,
        "summary": summarize(results),
    }
    from .io import atomic_write_json  # here, not at the top: the memory-measuring child imports this module

    atomic_write_json(out, record)
    if plot:
        try:
            plot_results(record, out.with_suffix(".png"))
        except ImportError as e:
            logger.warning("%s; no plot written (pip install 'litevggt[plot]')", e)
    return record


def _bench_forward(model: VGGT, v: Variant, images: torch.Tensor, dev: torch.device, amp, repeats: int) -> dict:
    """Whole forward: `repeats` runs (median); the stage breakdown comes from hooks, on all forward
    runs on CPU (their cost is negligible there) and on one extra run on CUDA (where each hook
    synchronises)."""
    keep = v.keep_all_layers
    with torch.inference_mode(), amp:
        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
            fwd_times = _timed(lambda: model(images, keep_all_layers=keep), dev, 0, repeats)
            peak = torch.cuda.max_memory_allocated(dev) / 2**20
        timer = StageTimer(model, dev)
        try:
            if dev.type == "cuda":
                model(images, keep_all_layers=keep)
            else:
                fwd_times = []
                for _ in range(repeats):
                    timer.totals.clear()
                    t0 = time.perf_counter()
                    model(images, keep_all_layers=keep)
                    fwd_times.append(time.perf_counter() - t0)
        finally:
            timer.close()
    stages = dict(timer.totals)
    stats = getattr(model, "last_merge_stats", None)
    plan_s = stats.plan_time_s if stats is not None else 0.0
    stages["merge_plan"] = plan_s
    stages["global_attention"] = stages.get("global_attention", 0.0) - plan_s
    row = {"forward_s": statistics.median(fwd_times), "forward_runs_s": fwd_times, "stages_s": stages,
           "plan_computations": stats.plan_computations if stats is not None else 0,
           "tokens_per_layer": dict(stats.tokens_per_layer) if stats is not None else None}
    if dev.type == "cuda":
        row["cuda_peak_mib"] = peak
    return row


def summarize(results: list[dict]) -> dict:
    """Ratios per frame count: LiteVGGT vs VGGT*, measured and predicted, plus the acceptance checks."""
    out: dict[str, Any] = {}
    by = {(r["frames"], r["variant"]): r for r in results if "skipped" not in r}
    for S in sorted({r["frames"] for r in results}):
        star, lite, nocache = by.get((S, "vggt_star")), by.get((S, "lite")), by.get((S, "ga_nocache"))
        full = by.get((S, "vggt"))
        if not (star and lite):
            continue
        s: dict[str, Any] = {
            "speedup_aggregator": star["aggregator_s"] / lite["aggregator_s"],
            "speedup_forward": star["forward_s"] / lite["forward_s"],
            "predicted_speedup_aggregator": star["predicted_s"]["aggregator"] / lite["predicted_s"]["aggregator"],
            "plan_fraction_of_lite_aggregator": lite["stages_s"]["merge_plan"] / lite["aggregator_s"],
            "kept_fraction": lite["tokens_global"] / lite["tokens_total"],
        }
        s["measured_over_predicted"] = s["speedup_aggregator"] / s["predicted_speedup_aggregator"]
        if full:  # upstream-style VGGT does the same compute as VGGT*: a cross-check of the noise
            s["speedup_aggregator_vs_vggt"] = full["aggregator_s"] / lite["aggregator_s"]
        if nocache:
            s["cache_saving"] = 1 - lite["aggregator_s"] / nocache["aggregator_s"]
        if "memory" in star and "memory" in lite:
            key = "forward_growth_mib" if "forward_growth_mib" in star["memory"] else "cuda_peak_mib"
            if star["memory"][key] > 0:
                s["memory_lite_over_star"] = lite["memory"][key] / star["memory"][key]
                if full and "memory" in full:
                    s["memory_full_over_star"] = full["memory"][key] / star["memory"][key]
        out[str(S)] = s
    return out


def plot_results(record: dict, path: Path) -> None:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise ImportError("plotting needs matplotlib") from e
    rows = [r for r in record["results"] if "skipped" not in r]
    names = list(dict.fromkeys(r["variant"] for r in rows))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for n in names:
        rs = sorted((r for r in rows if r["variant"] == n), key=lambda r: r["frames"])
        xs = [r["frames"] for r in rs]
        axes[0].plot(xs, [r["aggregator_s"] for r in rs], marker="o", label=n)
        mem = [r.get("memory", {}) for r in rs]
        key = "forward_growth_mib" if mem and "forward_growth_mib" in mem[0] else "cuda_peak_mib"
        if all(key in m for m in mem):
            axes[1].plot(xs, [m[key] for m in mem], marker="o", label=n)
    axes[0].set(xlabel="frames", ylabel="aggregator time (s)", title=f"time ({record['machine']['device']})",
                xscale="log", yscale="log")
    axes[1].set(xlabel="frames", ylabel="peak memory (MiB)", title="memory", xscale="log", yscale="log")
    for a in axes:
        a.legend()
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _at_least(low: float, kind: type = int) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'} >= {low}; "
                                             f"got {text!r}") from None
        if not v >= low:
            raise argparse.ArgumentTypeError(f"must be >= {low}; got {text}")
        return v

    return parse


def main(argv: list[str] | None = None) -> int:
    """``litevggt bench``: every flag checked before anything runs (one line, exit 2); an existing result file is
    never replaced without ``--overwrite``."""
    from .runtime import OneLineParser, UsageError, pick_device

    ap = OneLineParser(prog="litevggt bench", description="Speed and memory of VGGT, VGGT*, naive merging, "
                                 "GA merging with and without the plan cache, and FP8, side by side.")
    ap.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    ap.add_argument("--frames", type=_at_least(1), nargs="+", help="frame counts (each >= 1)")
    ap.add_argument("--device", default="auto", help="auto (CUDA, else MPS, else CPU), cpu, cuda, cuda:N or mps")
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"],
                    help="float32, or an autocast dtype (CUDA only)")
    ap.add_argument("--repeats", type=_at_least(1), default=3)
    ap.add_argument("--warmup", type=_at_least(0), default=1)
    ap.add_argument("--fp8", default=None, help="add a LiteVGGT+FP8 variant with this backend (te|torch|emulate)")
    ap.add_argument("--variants", nargs="+", help="subset of vggt vggt_star naive ga_nocache lite (lite_fp8 with --fp8), "
                                                  "or block_sparse, come, lite_block_sparse, avggt, httm (on request only)")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--threads", type=_at_least(1))
    ap.add_argument("--time-budget", type=_at_least(0.0, float), help="seconds after which no new frame count starts")
    ap.add_argument("--out", default=None, help="JSON path (default bench_<preset>_<device>.json in the current folder)")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    a = ap.parse_args(argv)
    try:
        base, _, index = a.device.partition(":")
        if base not in ("auto", "cpu", "cuda", "mps") or (index and (base != "cuda" or not index.isdigit())):
            raise UsageError(f"--device must be auto, cpu, cuda, cuda:N or mps; got {a.device!r}")
        device = pick_device(base)
        if index:
            if int(index) >= torch.cuda.device_count():
                raise UsageError(f"--device {a.device}: torch sees {torch.cuda.device_count()} CUDA device(s)")
            device = torch.device(a.device)
    except UsageError as e:
        ap.error(str(e))
    if a.dtype != "float32" and device.type != "cuda":
        ap.error(f"--dtype {a.dtype} needs CUDA (autocast); on {device.type} the benchmark runs in float32 only")
    out = Path(a.out or f"bench_{a.preset}_{device.type}.json")
    if out.exists() and not a.overwrite:
        ap.error(f"--out {str(out)!r} exists; pass --overwrite to replace it, or choose another --out")
    if out.exists() and not out.is_file():
        ap.error(f"--out {str(out)!r} is not a file")
    try:  # writable? find out now, not after the run
        out.parent.mkdir(parents=True, exist_ok=True)
        probe = out.with_name(f".{out.name}.probe-{os.getpid()}")
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        ap.error(f"cannot write --out {str(out)!r}: {e.strerror or e}")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    variants = default_variants(a.fp8)
    if a.variants:
        every = available_variants(a.fp8)
        unknown = set(a.variants) - {v.name for v in every}
        if unknown:
            ap.error(f"unknown variants {sorted(unknown)}; choose from {[v.name for v in every]}")
        variants = [v for v in every if v.name in a.variants]
    rec = run_bench(a.preset, a.frames, variants, str(device), a.dtype, a.warmup, a.repeats,
                    memory=not a.no_memory, out=str(out), threads=a.threads, time_budget_s=a.time_budget)
    print(json.dumps(rec["summary"], indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
