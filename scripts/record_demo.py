#!/usr/bin/env python
"""Record what `litevggt demo` and `litevggt demo --ba` measure (the numbers the README and docs/results.md quote):
depth AbsRel and relative rotation error against the rendered scene's exact ground truth, and bundle adjustment's
tracks and reprojection errors. Writes JSON; tests/test_docs_numbers.py checks the docs against it.

    python scripts/record_demo.py                 # two demo runs, about a minute on 2 cores (needs [ba])
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

import torch

import litevggt
from litevggt.cli import main


def run(flags: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "demo"
        code = main(["--quiet", "demo", "--out", str(out), *flags])
        if code != 0:
            raise SystemExit(f"litevggt demo {' '.join(flags)} exited with {code}")
        summary = json.loads((out / "summary.json").read_text())
        # demo_accuracy is in the returned summary, not the file: recompute from the result as the demo does
        from litevggt.cli import demo_accuracy
        from litevggt.data.synthetic import render_scene

        res = summary["input"]["image_hw"]
        scene = render_scene(num_frames=summary["input"]["frames"], height=res[0], width=res[1], trajectory="orbit", seed=0)
        return {"accuracy": demo_accuracy(out, scene), "ba": summary["ba"], "frames": summary["input"]["frames"]}


def main_() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="benchmarks/demo_cpu.json")
    a = ap.parse_args()
    record = {"what": "litevggt demo (the shipped micro model, 8 rendered frames) without and with --ba",
              "machine": {"platform": platform.platform(), "python": sys.version.split()[0], "torch": torch.__version__,
                          "litevggt": litevggt.__version__},
              "demo": run([]), "demo_ba": run(["--ba"])}
    Path(a.out).write_text(json.dumps(record, indent=1) + "\n")
    d, b = record["demo"], record["demo_ba"]
    print(f"demo: AbsRel {d['accuracy']['depth_absrel']:.3f}, rotation {d['accuracy']['rotation_error_deg_mean']:.1f} deg; "
          f"--ba: {b['ba']['tracks_used']} of {b['ba']['tracks']} tracks, {b['ba']['reproj_error_before_px']['mean']:.2f} -> "
          f"{b['ba']['reproj_error_after_px']['mean']:.2f} px, rotation {b['accuracy']['rotation_error_deg_mean']:.1f} deg")


if __name__ == "__main__":
    main_()
