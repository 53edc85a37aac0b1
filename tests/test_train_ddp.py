"""Data-parallel training without torchrun: two gloo processes (torch.multiprocessing, a shared init file)
over the same global batch end with the parameters of one process with twice the image budget."""

from __future__ import annotations

import csv

import pytest
import torch
import torch.distributed as dist
from safetensors.torch import load_file

from litevggt.train import DataConfig, OptimConfig, SourceConfig, TrainConfig, Trainer, run_local_group

pytestmark = [pytest.mark.skipif(not dist.is_available() or not dist.is_gloo_available(), reason="needs gloo"),
              pytest.mark.slow]  # multi-process


def config(images_per_batch: int) -> TrainConfig:
    # valid_range off: a quantile over one process's pixels is not the quantile over the global batch, so
    # only then is the mean of the two processes' losses the loss of the global batch.
    return TrainConfig(
        model="tiny", steps=2, seed=0, freeze=("point_head.*", "track_head.*"),
        data=DataConfig(sources=(SourceConfig(num_scenes=4, cache=8),), image_size=56, frames=(2, 2),
                        images_per_batch=images_per_batch, aspects=(0.75, 1.0), val_frames=2),
        optim=OptimConfig(lr_start=1e-4, lr_peak=1e-4, lr_end=1e-4, warmup=0.0),
        loss={"camera": {"weight": 5.0}, "depth": {"weight": 1.0, "gradient_loss_fn": "grad"}, "point": None},
        log_every=1, checkpoint_every=100)


def rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_two_gloo_processes_match_one_process(tmp_path):
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run_local_group(config(2), tmp_path / "ddp", world_size=2, threads_per_process=1, tensorboard=False)
        Trainer(config(4), tmp_path / "one", device="cpu", tensorboard=False).run()
    finally:
        torch.set_num_threads(old)
    a = load_file(str(tmp_path / "ddp/checkpoints/step_0000002/model.safetensors"))
    b = load_file(str(tmp_path / "one/checkpoints/step_0000002/model.safetensors"))
    init = Trainer(config(4), tmp_path / "init", device="cpu", tensorboard=False).model.state_dict()
    assert a.keys() == b.keys()
    moved = [k for k in a if not torch.equal(a[k], init[k])]
    assert len(moved) > 100  # the run trained
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-6, msg=k)
    ra, rb = rows(tmp_path / "ddp/metrics.csv"), rows(tmp_path / "one/metrics.csv")
    assert [r["images"] for r in ra] == [r["images"] for r in rb] == ["4", "4"]  # the global batch, rank 0 alone logs
    for x, y in zip(ra, rb):
        assert float(x["objective"]) == pytest.approx(float(y["objective"]), rel=1e-5)
    assert sorted(p.name for p in (tmp_path / "ddp/checkpoints").iterdir()) == ["LATEST", "step_0000002"]
