#!/usr/bin/env python
"""Print the Markdown tables of a benchmark JSON written by scripts/bench.py (for docs/performance.md)."""
import json
import sys


def main(path: str) -> None:
    r = json.load(open(path))
    m = r["machine"]
    print(f"Machine: {m['processor']} ({m['cpu_count']} cores, {m['threads']} threads), device {m['device']}, "
          f"torch {r['torch']}, {r['dtype']}, preset `{r['preset']}` at {r['image_hw'][0]}x{r['image_hw'][1]}; "
          f"command: `{r['command']}`\n")
    print("| frames | variant | tokens in global attn | aggregator s | forward s | plan s | peak RSS growth MiB |")
    print("|---:|---|---:|---:|---:|---:|---:|")
    for x in r["results"]:
        if "skipped" in x:
            print(f"| {x['frames']} | {x['variant']} | skipped: {x['skipped']} | | | | |")
            continue
        mem = x.get("memory", {})
        mem = mem.get("forward_growth_mib", mem.get("cuda_peak_mib", float("nan")))
        print(f"| {x['frames']} | {x['variant']} | {x['tokens_global']} / {x['tokens_total']} | {x['aggregator_s']:.3f} | "
              f"{x['forward_s']:.3f} | {x['stages_s']['merge_plan']:.3f} | {mem:.0f} |")
    print("\n| frames | LiteVGGT vs VGGT* (aggregator) | vs VGGT (same compute as VGGT*) | predicted by the cost model | measured / predicted | "
          "plan share of LiteVGGT aggregator | cache saving vs every-layer plans | memory LiteVGGT / VGGT* | memory keep-all / VGGT* |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for S, s in r["summary"].items():
        print(f"| {S} | {s['speedup_aggregator']:.2f}x | {s.get('speedup_aggregator_vs_vggt', float('nan')):.2f}x | "
              f"{s['predicted_speedup_aggregator']:.2f}x | "
              f"{s['measured_over_predicted']:.2f} | {100 * s['plan_fraction_of_lite_aggregator']:.0f}% | "
              f"{100 * s.get('cache_saving', float('nan')):.0f}% | {s.get('memory_lite_over_star', float('nan')):.2f} | "
              f"{s.get('memory_full_over_star', float('nan')):.2f} |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "benchmarks/bench_cpu.json")
