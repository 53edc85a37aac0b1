"""Numbers the docs quote equal the records they come from (benchmarks/*.json), so a rerun that changes a record
makes the stale sentence fail here instead of living on in the docs."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _text(path: str) -> str:
    return " ".join((ROOT / path).read_text(encoding="utf-8").split())  # line breaks as spaces


def test_demo_ba_numbers_in_results_md():
    rec = json.loads((ROOT / "benchmarks" / "demo_cpu.json").read_text())
    ba, before, after = rec["demo_ba"]["ba"], rec["demo"]["accuracy"], rec["demo_ba"]["accuracy"]
    expected = (f"uses {ba['tracks_used']} of {ba['tracks']} tracks, reprojection error "
                f"{ba['reproj_error_before_px']['mean']:.2f} -> {ba['reproj_error_after_px']['mean']:.2f} px, and the "
                f"relative rotation error against the exact ground truth drops from "
                f"{before['rotation_error_deg_mean']:.1f} to {after['rotation_error_deg_mean']:.1f} deg")
    assert expected in _text("docs/results.md")


@pytest.mark.parametrize("path", ["README.md"])
def test_demo_accuracy_in_the_readme(path):
    rec = json.loads((ROOT / "benchmarks" / "demo_cpu.json").read_text())["demo"]["accuracy"]
    text = _text(path)
    assert f"depth AbsRel {rec['depth_absrel']:.3f} against the exact ground truth" in text
    assert f"a constant depth per frame: {rec['constant_depth_absrel']:.3f}" in text
    m = re.search(r"relative rotation error (\d+) deg", text)
    assert m and int(m.group(1)) == round(rec["rotation_error_deg_mean"]), m


def test_preprocessing_speed_in_the_readme():
    rec = json.loads((ROOT / "benchmarks" / "preprocess_cpu.json").read_text())["variants"]
    text = _text("README.md")
    assert all(v["equal_to_upstream"] for k, v in rec.items() if not k.startswith("opencv"))
    assert f"{rec['ours_threads_2']['speedup_vs_upstream']:.1f}x upstream's serial loading" in text
    assert f"({rec['opencv_cubic']['speedup_vs_upstream']:.1f}x, up to {rec['opencv_cubic']['max_abs_diff_255']:.0f}/255" in text
