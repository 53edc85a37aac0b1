#!/usr/bin/env python
"""Merge the learning curves of several ``scripts/rotation_eval.py --run`` outputs into one JSON, a
Markdown table and a plot (the runs must share the held-out sets).

    python scripts/rotation_curves.py benchmarks/a.json benchmarks/b.json --out benchmarks/micro_rotation_pilots
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import rotation_eval as R  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--note", default="", help="text put above the tables")
    ap.add_argument("--identity", action="append", default=[], metavar="RUN=FILE",
                    help="scripts/identity_rotation_loss.py output for RUN's batches (repeatable)")
    args = ap.parse_args(argv)
    merged = None
    for p in args.inputs:
        r = json.loads(Path(p).read_text())
        if merged is None:
            merged = dict(r, runs={}, models={}, command=[])
        if r["scenes"] != merged["scenes"]:
            raise SystemExit(f"{p}: other held-out scenes than {args.inputs[0]}")
        merged["runs"].update(r["runs"])
        merged["models"].update(r["models"])
        merged["command"].append(r["command"])
    for spec in args.identity:
        run, f = spec.split("=", 1)
        if run in merged["runs"]:
            merged["runs"][run]["identity_loss_R"] = json.loads(Path(f).read_text())["rows"]
    out = Path(args.out)
    md = [args.note + "\n" if args.note else ""]
    w = sum(0.6 ** k for k in range(4)) / 4  # the trainer's loss_R: 4 camera-head iterations, gamma 0.6
    ratio_lines = []
    for name, run in merged["runs"].items():
        ident = {r["step"]: r["identity_loss_R"] for r in run.get("identity_loss_R", [])}
        logged = [r for r in run["train"] if int(r["step"]) in ident and "loss_R" in r]
        if not logged:
            continue
        cells = []
        for lo in range(0, int(logged[-1]["step"]), 200):
            rr = [r for r in logged if lo < r["step"] <= lo + 200]
            if rr:
                m = sum(r["loss_R"] for r in rr) / sum(w * ident[int(r["step"])] for r in rr)
                cells.append(f"{lo + 1}-{int(rr[-1]['step'])}: {m:.2f}")
        ratio_lines.append(f"| {name} | " + ", ".join(cells) + " |")
    if ratio_lines:
        md.append("\n**Training rotation loss against identity poses on the same batches** (logged `loss_R` / "
                  "(0.544 x the identity predictor's), per 200 steps; 1.00 = no better than predicting no rotation)\n\n"
                  "| run | ratio |\n|---|---|\n" + "\n".join(ratio_lines) + "\n")
    for s in merged["scenes"]:
        if s != "paths":
            md.append(R.curve_table(merged, s))
    for name, run in merged["runs"].items():
        if run["eval"]:
            last = run["eval"][-1]
            md.append(R.markdown_table({k: v for k, v in last.items() if k != "step"}, merged["baselines"],
                                       f"`{name}` at step {last['step']}"))
    Path(str(out) + ".json").write_text(json.dumps(merged, indent=1) + "\n")
    Path(str(out) + ".md").write_text("".join(md))
    R.plot_curves(merged, Path(str(out) + ".png"))
    R.plot_curves(merged, Path(str(out) + "_wide4.png"), set_name="wide4")
    print(f"wrote {out}.json / .md / .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
