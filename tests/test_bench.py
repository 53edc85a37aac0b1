"""The benchmark harness and the cost model (correctness only; speed is measured by scripts/)."""

import json
import subprocess
from pathlib import Path

import pytest

from litevggt import MergeConfig, VGGTConfig
from litevggt.bench import run_bench
from litevggt.costs import MachineRates, forward_cost
from litevggt.merge import count_kept
from litevggt.merge.sparse import BlockSparseConfig


@pytest.mark.slow  # a benchmark run
def test_bench_tiny_writes_json_with_every_variant(tmp_path):
    out = tmp_path / "b.json"
    rec = run_bench("tiny", frames=(3,), repeats=1, warmup=0, memory=True, plot=False, out=out)
    data = json.loads(out.read_text())
    names = {r["variant"] for r in data["results"]}
    assert names == {"vggt", "vggt_star", "naive", "ga_nocache", "lite"}
    lite = next(r for r in data["results"] if r["variant"] == "lite")
    assert lite["tokens_global"] == count_kept(3, 5, (4, 4), MergeConfig()) < lite["tokens_total"]
    assert lite["plan_computations"] == 1 and lite["stages_s"]["merge_plan"] > 0
    nocache = next(r for r in data["results"] if r["variant"] == "ga_nocache")
    assert nocache["plan_computations"] == 4
    assert {"peak_rss_mib", "forward_growth_mib"} <= set(lite["memory"])
    assert "3" in rec["summary"] and "predicted_speedup_aggregator" in rec["summary"]["3"]
    assert data["machine"]["threads"] >= 1 and data["command"]


@pytest.mark.slow  # a benchmark run
def test_bench_runs_the_peers_methods_on_request(tmp_path):
    """block-sparse, AVGGT and HTTM through the bench, the memory measured in a child process (which
    rebuilds each method from its JSON form)."""
    from litevggt.bench import available_variants

    out = tmp_path / "b.json"
    names = ("vggt_star", "block_sparse", "avggt", "httm")
    variants = [v for v in available_variants() if v.name in names]
    run_bench("tiny", frames=(3,), variants=variants, repeats=1, warmup=0, memory=True, plot=False, out=out)
    rows = {r["variant"]: r for r in json.loads(out.read_text())["results"]}
    assert set(rows) == set(names)
    for name in names[1:]:
        assert rows[name]["flops"]["global_attention"] <= rows["vggt_star"]["flops"]["global_attention"]
        assert {"peak_rss_mib", "forward_growth_mib"} <= set(rows[name]["memory"])


def test_a_bench_child_rebuilds_every_method_from_json():
    from litevggt.bench import _attention_from_payload, _attention_payload
    from litevggt.merge.avggt import AVGGTConfig
    from litevggt.merge.come import CoMeConfig
    from litevggt.merge.httm import HTTMConfig

    for method in (BlockSparseConfig(start_layer=2), AVGGTConfig.sigma(9), HTTMConfig(kv_merge=0.5), CoMeConfig()):
        assert _attention_from_payload(json.loads(json.dumps(_attention_payload(method)))) == method
    assert _attention_from_payload(None) is None


def test_cost_model_of_block_sparse_attention():
    """Keeping every key block costs dense attention plus the pooled scores; a sparser floor costs less;
    the layers before start_layer are dense."""
    cfg = VGGTConfig()
    dense = forward_cost(cfg, 100, 392, 518).stages["global_attention"]
    keep_all = forward_cost(cfg, 100, 392, 518, attention=BlockSparseConfig(sparse_ratio=0.0, cdf_threshold=None))
    sparse = forward_cost(cfg, 100, 392, 518, attention=BlockSparseConfig(sparse_ratio=0.8, cdf_threshold=None))
    late = forward_cost(cfg, 100, 392, 518, attention=BlockSparseConfig(sparse_ratio=0.8, cdf_threshold=None,
                                                                      start_layer=12))
    N, Lp, C = 100 * 1041, 100 * 28 * 37, 1024
    scores = 24 * 2 * C * -(-Lp // 128) * -(-Lp // 64)
    assert keep_all.stages["global_attention"].attn_flops == pytest.approx(dense.attn_flops + scores)
    assert keep_all.stages["global_attention"].attn_flops == pytest.approx(24 * 4 * N * N * C + scores)
    assert sparse.stages["global_attention"].attn_flops < 0.3 * dense.attn_flops
    g_late = late.stages["global_attention"].attn_flops
    assert sparse.stages["global_attention"].attn_flops < g_late < dense.attn_flops
    assert sparse.stages["global_attention"].matmul_flops == dense.matmul_flops  # qkv, proj and MLP unchanged


def test_bench_rejects_unknown_preset(tmp_path):
    with pytest.raises(ValueError, match="unknown preset"):
        run_bench("huge", out=tmp_path / "x.json")


def test_cost_model_counts_merged_tokens_and_plans():
    cfg = VGGTConfig()
    vanilla = forward_cost(cfg, 100, 392, 518)
    lite = forward_cost(cfg, 100, 392, 518, MergeConfig())
    nocache = forward_cost(cfg, 100, 392, 518, MergeConfig.every_layer())
    assert vanilla.tokens_global == 100 * 1041
    assert lite.tokens_global == count_kept(100, 5, (28, 37), MergeConfig())
    g_v, g_l = vanilla.stages["global_attention"], lite.stages["global_attention"]
    ratio = (lite.tokens_global / vanilla.tokens_global) ** 2
    assert g_l.attn_flops == pytest.approx(g_v.attn_flops * ratio)
    assert nocache.stages["merge_plan"].flops == pytest.approx(6 * lite.stages["merge_plan"].flops)
    assert vanilla.stages["frame_attention"].flops == lite.stages["frame_attention"].flops
    rates = MachineRates()
    assert lite.time(rates) < nocache.time(rates) < vanilla.time(rates)


def test_gpu_check_script_is_valid_bash():
    script = Path(__file__).parents[1] / "scripts" / "gpu_check.sh"
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0


@pytest.mark.slow  # a benchmark run
def test_method_comparison_writes_one_table_with_every_method(tmp_path):
    """scripts/compare_methods.py on the smallest sizes: every built method gets a speed, a kept-work fraction
    and a deviation; vanilla is the reference (ratio 1, deviation 0); the merging methods keep fewer global
    FLOPs; the unbuilt ones are listed with their claim; accuracy rows come from the accuracy records."""
    import importlib.util
    import json
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("compare_methods", Path(__file__).parents[1] / "scripts" /
                                                  "compare_methods.py")
    cm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cm)
    out = tmp_path / "cmp"
    bench_dir = Path(__file__).parents[1] / "benchmarks"
    assert cm.main(["--frames", "4", "--frames24", "2", "--repeats", "1", "--seeds", "0", "--deviation-frames", "4",
                    "--bench-dir", str(bench_dir), "--out", str(out)]) == 0
    rec = json.loads(out.with_suffix(".json").read_text())
    for preset, frames in (("cpu", "4"), ("cpu24", "2")):
        rows = rec["speed"][preset]["frames"][frames]
        assert set(rows) == set(cm.METHODS)
        assert rows["vanilla"]["speedup"] == 1.0 and rows["vanilla"]["global_flops_fraction"] == 1.0
        for name in ("fastvggt", "litevggt", "litevggt_official"):
            assert 0 < rows[name]["global_flops_fraction"] < 1, (preset, name)
        assert 0 < rows["block_sparse"]["global_flops_fraction"] <= 1
    dev = rec["deviation"]["methods"]
    assert dev["vanilla"] == {"depth": 0.0, "pose_enc": 0.0}
    assert all(dev[n]["depth"] > 0 for n in ("fastvggt", "litevggt", "litevggt_official"))
    md = out.with_suffix(".md").read_text()
    assert all(m[0] in md for m in cm.METHODS.values()) and all(n in md for n in cm.NOT_YET)
    acc = rec["accuracy"]
    assert acc["vanilla_rows_agree"] and "absrel_frame" in acc["methods"]["litevggt"]


def _bench_cli(argv, capsys):
    from litevggt.cli import main

    try:
        code = main(["bench", *argv])
    except SystemExit as e:  # bench's parser exits
        code = e.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize("argv, what", [
    (["--frames", "0"], "--frames"), (["--frames", "-3"], "--frames"), (["--repeats", "0"], "--repeats"),
    (["--threads", "-1"], "--threads"), (["--warmup", "-1"], "--warmup"), (["--time-budget", "-2"], "--time-budget"),
    (["--device", "banana"], "--device"), (["--device", "cuda:x"], "--device"),
])
def test_bench_flags_are_checked_before_anything_runs(argv, what, tmp_path, capsys, monkeypatch):
    import litevggt.bench as bench

    monkeypatch.setattr(bench, "run_bench", lambda *a, **k: pytest.fail("ran although a flag was bad"))
    code, err = _bench_cli([*argv, "--out", str(tmp_path / "b.json")], capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and what in lines[0] and "Traceback" not in err, err


def test_bench_refuses_what_this_machine_cannot_do(tmp_path, capsys, monkeypatch):
    import torch

    import litevggt.bench as bench

    monkeypatch.setattr(bench, "run_bench", lambda *a, **k: pytest.fail("ran although the request cannot be met"))
    if not torch.cuda.is_available():
        code, err = _bench_cli(["--device", "cuda", "--out", str(tmp_path / "b.json")], capsys)
        assert code == 2 and "no CUDA device" in err, err
        code, err = _bench_cli(["--device", "cpu", "--dtype", "float16", "--out", str(tmp_path / "b.json")], capsys)
        assert code == 2 and "float32 only" in err, err
    code, err = _bench_cli(["--device", "cpu", "--out", "/proc/litevggt-no/b.json"], capsys)
    assert code == 2 and "cannot write --out" in err, err


def test_bench_never_replaces_a_file_without_overwrite(tmp_path, capsys, monkeypatch):
    import litevggt.bench as bench

    ran = []
    monkeypatch.setattr(bench, "run_bench", lambda *a, **k: ran.append(k["out"]) or {"summary": {}})
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bench_tiny_cpu.json").write_text("an earlier result")
    code, err = _bench_cli(["--preset", "tiny", "--device", "cpu"], capsys)  # the default --out exists
    assert code == 2 and "--overwrite" in err and (tmp_path / "bench_tiny_cpu.json").read_text() == "an earlier result"
    assert not ran
    assert _bench_cli(["--preset", "tiny", "--device", "cpu", "--overwrite"], capsys)[0] == 0
    assert ran == ["bench_tiny_cpu.json"]


def test_api_devices_this_machine_lacks_are_named():
    import torch

    import litevggt

    if torch.cuda.is_available():
        pytest.skip(reason="this machine has CUDA: the refusal is for machines without it")
    with pytest.raises(ValueError, match="torch sees no CUDA device"):
        litevggt.load(None, config=litevggt.VGGTConfig.tiny(), device="cuda")
    with pytest.raises(ValueError, match="autocast_for's device 'cuda': torch sees no CUDA device"):
        litevggt.autocast_for("cuda")
    with pytest.raises(ValueError, match="must be a torch device"):
        litevggt.autocast_for("banana")
    with litevggt.autocast_for("cpu"):
        pass
