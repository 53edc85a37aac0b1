"""Preprocessing equals upstream VGGT's ``load_and_preprocess_images`` bit for bit (``torch.equal``).

The reference tensors in ``tests/data/preprocess_upstream/`` were computed by upstream's code
(facebookresearch/vggt 44b3afb, ``vggt/utils/load_fn.py``) on the image files beside them, in both modes
(see that folder's README). Every path into the model is checked against them: the Python API on files,
on decoded arrays and tensors, the command line's ``reconstruct`` (an image folder, a list file, a video)
and the evaluation readers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file

from litevggt.utils import load_and_preprocess_images, load_image, preprocess_images

DATA = Path(__file__).parent / "data" / "preprocess_upstream"
INDEX = json.loads((DATA / "index.json").read_text())["cases"]
CASES = sorted(INDEX)
MODES = ("crop", "pad")


def upstream(case: str, mode: str) -> torch.Tensor:
    """Upstream's float output ``[S, 3, H, W]`` (stored as exact uint8 = value * 255)."""
    return load_file(DATA / case / "upstream.safetensors")[mode].float() / 255.0


def files(case: str) -> list[Path]:
    return [DATA / case / f for f in INDEX[case]["files"]]


def describe(ours: torch.Tensor, ref: torch.Tensor) -> str:
    if ours.shape != ref.shape:
        return f"shape {tuple(ours.shape)} != upstream's {tuple(ref.shape)}"
    d = (ours - ref).abs()
    return f"max |diff| {d.max().item() * 255:.2f}/255 in {(d > 0).float().mean().item():.2%} of the values"


def test_the_reference_covers_what_the_issue_names():
    """Landscape JPEGs, a portrait, an enlarged image, RGBA, greyscale and mixed sizes; no EXIF orientation."""
    modes = {c: Image.open(files(c)[0]).mode for c in CASES}
    assert {"RGBA", "L", "RGB"} <= set(modes.values())
    sizes = {c: [Image.open(f).size for f in files(c)] for c in CASES}
    assert any(w < h for c in CASES for w, h in sizes[c])  # a portrait
    assert any(w < 518 for c in CASES for w, h in sizes[c])  # an enlarged image
    assert any(len(set(s)) > 1 for s in sizes.values())  # mixed sizes
    assert all(Image.open(f).getexif().get(0x0112) is None for c in CASES for f in files(c))


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", CASES)
def test_files_equal_upstream(case, mode):
    ours = load_and_preprocess_images(files(case), mode=mode)
    ref = upstream(case, mode)
    assert ours.dtype == ref.dtype == torch.float32
    assert torch.equal(ours, ref), describe(ours, ref)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", CASES)
def test_decoded_arrays_equal_upstream(case, mode):
    """uint8 arrays (numpy [H, W, 3], torch [3, H, W]) of the decoded files give upstream's tensor too."""
    arrays = [load_image(f) for f in files(case)]
    ref = upstream(case, mode)
    assert torch.equal(preprocess_images(arrays, mode=mode), ref)
    tensors = [torch.from_numpy(a.copy()).permute(2, 0, 1) for a in arrays]
    assert torch.equal(preprocess_images(tensors, mode=mode), ref)


def test_float_input_contract():
    """Float input in [0, 1] is rounded to 8 bit first: an 8-bit image as ``x / 255`` gives upstream's tensor."""
    arrays = [load_image(f) for f in files("landscape_jpg")]
    ref = upstream("landscape_jpg", "crop")
    for dtype in (np.float32, np.float64):
        assert torch.equal(preprocess_images([a.astype(dtype) / 255 for a in arrays]), ref)
    floats = [torch.from_numpy(a.copy()).permute(2, 0, 1).float() / 255 for a in arrays]
    assert torch.equal(preprocess_images(floats), ref)
    # values between the 8-bit levels round to the nearest level
    off = [(a.astype(np.float64) + 0.4 * np.sign(127.5 - a)) / 255 for a in arrays]
    assert torch.equal(preprocess_images(off), ref)
    with pytest.raises(ValueError, match=r"float with values in \[0, 255\].*must be in \[0, 1\]"):
        preprocess_images([arrays[0].astype(np.float32)])
    bad = arrays[0].astype(np.float32) / 255
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        preprocess_images([bad])


@pytest.mark.parametrize("workers", [1, 3])
def test_thread_count_does_not_change_the_pixels(workers):
    paths = files("landscape_jpg") + files("mixed_sizes") + files("gray_jpg")
    ref = load_and_preprocess_images(paths, num_workers=1)
    assert torch.equal(load_and_preprocess_images(paths, num_workers=workers), ref)
    with pytest.raises(ValueError, match="num_workers"):
        load_and_preprocess_images(paths, num_workers=0)


def test_orientation_tag_1_is_upstream(tmp_path):
    """An explicit orientation tag of 1 (upright) changes nothing: upstream's tensor."""
    src = Image.open(files("landscape_jpg")[0])
    exif = Image.Exif()
    exif[0x0112] = 1
    tagged = tmp_path / "tagged.png"
    Image.fromarray(np.asarray(src)).save(tagged, exif=exif.tobytes())
    assert Image.open(tagged).getexif().get(0x0112) == 1
    assert torch.equal(load_and_preprocess_images([tagged]), upstream("landscape_jpg", "crop")[:1])


def test_orientation_is_applied_where_upstream_ignores_it(tmp_path):
    """The one deliberate difference: a rotated-for-display file comes out upright (upstream: sideways)."""
    src = np.asarray(Image.open(files("landscape_jpg")[0]))  # [480, 640, 3], upright
    stored = np.ascontiguousarray(np.rot90(src, 1))  # stored rotated by 90 degrees counter-clockwise
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display"
    path = tmp_path / "phone.png"
    Image.fromarray(stored).save(path, exif=exif.tobytes())
    assert torch.equal(load_and_preprocess_images([path]), upstream("landscape_jpg", "crop")[:1])


# ---------------------------------------------------------------------------------------- the command line
class Feed:
    """Records what ``reconstruct`` feeds the model: the images of every forward."""

    def __init__(self, monkeypatch):
        import litevggt.cli as cli

        self.inputs: list[torch.Tensor] = []
        build = cli.build_model

        def recording(*a, **k):
            model = build(*a, **k)
            model.register_forward_pre_hook(lambda module, args: self.inputs.append(args[0].detach().cpu().clone()))
            return model

        monkeypatch.setattr(cli, "build_model", recording)

    def single(self) -> torch.Tensor:
        """The one forward's images as ``[S, 3, H, W]`` (the model takes them with or without a batch axis)."""
        assert len(self.inputs) == 1, f"{len(self.inputs)} forwards"
        x = self.inputs[0]
        assert x.ndim == 4 or (x.ndim == 5 and x.shape[0] == 1), tuple(x.shape)
        return x if x.ndim == 4 else x[0]


def _reconstruct(source, out: Path, capsys, *flags: str) -> None:
    from conftest import run_cli

    code, _, err = run_cli(["--quiet", "reconstruct", str(source), "--out", str(out), "--config", "tiny",
                            "--resolution", "518", "--sparse-points-per-frame", "64", *flags], capsys)
    assert code == 0, err


def _copy(case: str, folder: Path) -> Path:
    folder.mkdir()
    for f in files(case):
        (folder / f.name).write_bytes(f.read_bytes())
    return folder


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", CASES)
def test_reconstruct_feeds_the_model_upstreams_tensor(case, mode, tmp_path, capsys, monkeypatch):
    """An image folder of each case: the model's input is upstream's tensor, exactly."""
    feed = Feed(monkeypatch)
    flags = ["--preprocess", mode] + (["--pad-mixed"] if case == "mixed_sizes" else [])
    _reconstruct(_copy(case, tmp_path / case), tmp_path / "out", capsys, *flags)
    fed, ref = feed.single(), upstream(case, mode)
    assert torch.equal(fed, ref), describe(fed, ref)
    if mode == "pad":  # the white borders give no points: the dense cloud is the content's confident pixels
        out = tmp_path / "out"
        summary = json.loads((out / "summary.json").read_text())
        conf = np.stack([np.load(out / "conf" / f"{f.stem}.npy") for f in files(case)])  # [S, H, W]
        content = np.zeros(conf.shape, dtype=bool)
        for i, f in enumerate(files(case)):
            w, h = Image.open(f).size  # upstream's pad-mode sizes: the longer side 518, the other rounded
            nh, nw = (round(h * (518 / w) / 14) * 14, 518) if w >= h else (518, round(w * (518 / h) / 14) * 14)
            top, left = (518 - nh) // 2, (518 - nw) // 2
            content[i, top : top + nh, left : left + nw] = True
        assert ref.permute(0, 2, 3, 1)[torch.from_numpy(~content)].eq(1).all()  # outside: upstream's white
        kept = conf[content] >= np.percentile(conf[content], summary["points"]["conf_threshold"])
        assert summary["points"]["dense"] == int(kept.sum())


def test_reconstruct_list_file_keeps_its_order(tmp_path, capsys, monkeypatch):
    feed = Feed(monkeypatch)
    a, b = files("landscape_jpg")
    listing = tmp_path / "frames.txt"
    listing.write_text(f"{b}\n{a}\n")
    _reconstruct(listing, tmp_path / "out", capsys)
    assert torch.equal(feed.single(), upstream("landscape_jpg", "crop").flip(0))


def test_reconstruct_video_frames_are_preprocessed_as_upstream(tmp_path, capsys, monkeypatch):
    """Video frames (decoded by OpenCV, as upstream's demo does, then kept losslessly) get upstream's preprocessing."""
    import cv2

    video = tmp_path / "walk.avi"
    frames = [np.asarray(Image.open(f).convert("RGB")) for f in files("landscape_jpg")]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, frames[0].shape[1::-1])
    if not writer.isOpened():
        pytest.skip(reason="this OpenCV build cannot write MJPG video (needed to make the test clip)")
    for f in frames:
        writer.write(np.ascontiguousarray(f[:, :, ::-1]))
    writer.release()
    cap = cv2.VideoCapture(str(video))
    decoded = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        decoded.append(np.ascontiguousarray(frame[:, :, ::-1]))  # BGR -> RGB
    cap.release()
    assert len(decoded) == 2
    feed = Feed(monkeypatch)
    _reconstruct(video, tmp_path / "out", capsys)
    assert torch.equal(feed.single(), preprocess_images(decoded))


def test_evaluation_reader_feeds_upstreams_tensor():
    """The evaluation datasets' image loader (litevggt.eval.datasets) is the same function."""
    from litevggt.eval import datasets

    class Scene:
        image_paths = files("landscape_jpg")

    images, infos = datasets.load_scene_images(Scene(), 518)
    assert torch.equal(images, upstream("landscape_jpg", "crop")) and len(infos) == 2
