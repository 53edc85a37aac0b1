"""Image loading, listing and preprocessing; every fixture is written into tmp_path by the test."""

import logging
import os

import cv2
import numpy as np
import pytest
import torch

from litevggt.utils import (
    list_images,
    load_and_preprocess_images,
    load_image,
    preprocess_images,
)
from litevggt.utils.images import image_hw
from conftest import optional_import

LOGGER = "litevggt.utils.images"


def _smooth(h, w, seed=0):
    """A smooth uint8 RGB test image [h, w, 3]."""
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    rgb = np.stack((0.5 + 0.4 * np.sin(6 * x + seed), 0.5 + 0.4 * np.cos(5 * y), 0.3 + 0.5 * x * y), -1)
    return (rgb * 255).round().astype(np.uint8)


def _write(path, rgb_or_raw, bgr=True):
    img = rgb_or_raw[..., ::-1] if (bgr and rgb_or_raw.ndim == 3 and rgb_or_raw.shape[2] == 3) else rgb_or_raw
    assert cv2.imwrite(str(path), np.ascontiguousarray(img))
    return path


# ------------------------------------------------------------------------------------------------
# preprocess: sizes
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "hw, expected",
    [((300, 400), (392, 518)), ((400, 300), (518, 518)), ((100, 100), (518, 518)), ((1080, 1920), (294, 518))],
)
def test_crop_sizes(hw, expected):
    x, (info,) = preprocess_images([_smooth(*hw)], mode="crop", return_info=True)
    assert x.shape == (1, 3) + expected and x.dtype == torch.float32
    assert info.output_hw == expected and info.original_hw == hw and info.pad_top == info.pad_left == 0


def test_crop_portrait_is_centre_crop():
    # 400x300 -> resized 686x518, rows [84, 602) kept
    x, (info,) = preprocess_images([_smooth(400, 300)], mode="crop", return_info=True)
    assert info.resized_hw == (686, 518) and info.crop_top == 84 and info.content_hw == (518, 518)


@pytest.mark.parametrize("hw, content", [((300, 400), (392, 518)), ((400, 300), (518, 392)), ((100, 100), (518, 518))])
def test_pad_sizes_and_white_padding(hw, content):
    black = np.zeros(hw + (3,), np.uint8)
    x, (info,) = preprocess_images([black], mode="pad", return_info=True)
    assert x.shape == (1, 3, 518, 518)
    top, left = (518 - content[0]) // 2, (518 - content[1]) // 2
    assert (info.pad_top, info.pad_left, info.content_hw) == (top, left, content)
    inside = torch.zeros(518, 518, dtype=torch.bool)
    inside[top : top + content[0], left : left + content[1]] = True
    assert (x[0][:, inside] == 0).all()
    assert (x[0][:, ~inside] == 1.0).all()


def test_python_round_half_to_even():
    # h * 56 / w / 14 = 2.5 -> 2 (not 3) patches; 3.5 -> 4
    assert preprocess_images([_smooth(5, 8)], target_size=56).shape[-2:] == (28, 56)
    assert preprocess_images([_smooth(7, 8)], target_size=56).shape[-2:] == (56, 56)
    # pad mode, portrait: the width is the short side
    assert preprocess_images([_smooth(8, 5)], mode="pad", target_size=56).shape[-2:] == (56, 56)


def test_mixed_sizes_are_padded_white_centred_with_a_warning(caplog):
    imgs = [np.zeros((300, 400, 3), np.uint8), np.zeros((400, 300, 3), np.uint8)]
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        x, infos = preprocess_images(imgs, mode="crop", return_info=True)
    assert x.shape == (2, 3, 518, 518)
    assert any("different sizes" in r.getMessage() for r in caplog.records)
    # the 392x518 landscape image sits at rows [63, 455)
    assert infos[0].pad_top == 63 and infos[0].content_hw == (392, 518)
    assert (x[0, :, :63] == 1).all() and (x[0, :, 455:] == 1).all() and (x[0, :, 63:455] == 0).all()
    assert (x[1] == 0).all() and infos[1].pad_top == 0


def test_same_sizes_no_warning(caplog):
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        preprocess_images([_smooth(30, 40), _smooth(30, 40, 1)], target_size=56)
    assert not caplog.records


# ------------------------------------------------------------------------------------------------
# preprocess: values and inputs
# ------------------------------------------------------------------------------------------------
def test_values_in_unit_range_and_uint8_grid():
    rng = np.random.default_rng(0)
    noisy = (rng.random((37, 50, 3)) > 0.5).astype(np.uint8) * 255  # overshoots in bicubic
    x = preprocess_images([noisy], target_size=112)
    assert x.min() >= 0 and x.max() <= 1
    assert torch.equal((x * 255).round() / 255, x)
    assert torch.equal(preprocess_images([noisy.astype(np.float32) / 255], target_size=112), x)


def test_torch_and_numpy_inputs_agree():
    img = _smooth(30, 44)
    a = preprocess_images([img], target_size=56)
    b = preprocess_images([torch.from_numpy(img).permute(2, 0, 1)], target_size=56)
    c = preprocess_images([torch.from_numpy(img).permute(2, 0, 1).float() / 255], target_size=56)
    assert torch.equal(a, b) and torch.equal(a, c)


def test_resize_is_pillow_bicubic():
    """A 3.75x downscale to an odd-width grid: Pillow's BICUBIC on the uint8 RGB image, / 255 (upstream's)."""
    from PIL import Image

    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur((rng.random((300, 421, 3)) * 255).astype(np.uint8), (0, 0), 1.0)
    x = preprocess_images([img], target_size=126)  # 84x126
    ref = np.asarray(Image.fromarray(img).resize((126, 84), Image.Resampling.BICUBIC)).astype(np.float32) / 255
    assert x.shape == (1, 3, 84, 126) and np.array_equal(x[0].permute(1, 2, 0).numpy(), ref)


def test_sizes_use_upstreams_float_arithmetic():
    """``round(h * (t / w) / p)``, not ``round(h * t / w / p)``: the two differ on some sizes (found by search)."""
    from litevggt.utils.images import resized_hw

    found = [(h, w) for w in range(200, 4000, 7) for h in range(1, w) if
             round(h * (518 / w) / 14) != round(h * 518 / w / 14)][:3]
    assert found, "no size where the two orders of operations round differently"
    for h, w in found:
        assert resized_hw((h, w), "crop", 518, 14)[0] == max(14, round(h * (518 / w) / 14) * 14)


def test_info_maps_points_back_to_original():
    _, infos = preprocess_images([_smooth(400, 300), _smooth(300, 400)], mode="pad", target_size=112, return_info=True)
    for info in infos:
        pts = np.array([[0.0, 0.0], [17.5, 33.25], [info.original_hw[1] - 1.0, info.original_hw[0] - 1.0]])
        back = info.processed_to_original(info.original_to_processed(pts))
        np.testing.assert_allclose(back, pts, atol=1e-9)
        # the original image's centre lands at the centre of the content box
        c = info.original_to_processed(np.array([(info.original_hw[1] - 1) / 2, (info.original_hw[0] - 1) / 2]))
        expected = [info.pad_left + (info.content_hw[1] - 1) / 2, info.pad_top + (info.content_hw[0] - 1) / 2]
        np.testing.assert_allclose(c, expected, atol=1e-9)
    t = infos[0].processed_to_original(torch.tensor([[1.0, 2.0]]))
    assert isinstance(t, torch.Tensor) and t.shape == (1, 2)


def test_preprocess_errors():
    img = _smooth(20, 30)
    with pytest.raises(ValueError, match="target_size must be a multiple of patch_size=14; got 500"):
        preprocess_images([img], target_size=500)
    with pytest.raises(ValueError, match="target_size must be a multiple"):
        load_and_preprocess_images(["does-not-matter.png"], target_size=50)
    with pytest.raises(ValueError, match="mode must be one of"):
        preprocess_images([img], mode="resize")
    with pytest.raises(TypeError, match="resample"):  # one resampler: upstream's (Pillow BICUBIC)
        preprocess_images([img], resample="cv2")
    with pytest.raises(ValueError, match="patch_size must be a positive int"):
        preprocess_images([img], patch_size=0)
    with pytest.raises(ValueError, match="at least one image"):
        preprocess_images([])
    with pytest.raises(TypeError, match="sequence"):
        preprocess_images(img)
    with pytest.raises(ValueError, match=r"images\[1\] as a numpy array must be \[H, W, 3\]"):
        preprocess_images([img, img[..., :2]])
    with pytest.raises(ValueError, match=r"images\[0\] as a torch tensor must be \[3, H, W\]"):
        preprocess_images([torch.zeros(20, 30, 3)])
    with pytest.raises(ValueError, match="dtype"):
        preprocess_images([img.astype(np.int32)])
    with pytest.raises(TypeError, match="single path"):
        load_and_preprocess_images("folder/")
    with pytest.raises(ValueError, match="at least one path"):
        load_and_preprocess_images([])


# ------------------------------------------------------------------------------------------------
# load_image
# ------------------------------------------------------------------------------------------------
def test_load_image_rgb_order_and_formats(tmp_path):
    red = np.zeros((6, 8, 3), np.uint8)
    red[..., 0] = 255
    for ext in ("png", "bmp", "tiff", "webp"):
        out = load_image(_write(tmp_path / f"red.{ext}", red))
        assert out.dtype == np.uint8 and out.shape == (6, 8, 3)
        if ext != "webp":
            assert np.array_equal(out, red), ext
        else:
            assert out[..., 0].min() > 200 and out[..., 1:].max() < 60


def test_load_image_grayscale_and_16bit(tmp_path):
    gray = np.arange(48, dtype=np.uint8).reshape(6, 8) * 5
    out = load_image(_write(tmp_path / "g.png", gray))
    assert out.shape == (6, 8, 3) and all(np.array_equal(out[..., c], gray) for c in range(3))
    deep = (np.arange(48, dtype=np.uint16).reshape(6, 8) * 1365)
    rgb16 = np.stack((deep, 65535 - deep, np.full_like(deep, 257 * 7)), -1)
    out = load_image(_write(tmp_path / "d.png", rgb16))
    assert out.dtype == np.uint8
    assert np.array_equal(out, (rgb16 >> 8).astype(np.uint8))  # Pillow's own 16 -> 8 bit reduction, as upstream
    gray16 = deep[:, :, None]
    out = load_image(_write(tmp_path / "g16.png", gray16[:, :, 0]))  # upstream would saturate (all but 0 white)
    assert np.array_equal(out, np.repeat(np.round(gray16 / 257.0).astype(np.uint8), 3, axis=2))


def test_load_image_alpha_composited_on_white(tmp_path):
    bgra = np.zeros((2, 3, 4), np.uint8)
    bgra[..., 2] = 200  # red in BGR order
    bgra[0, :, 3] = 0  # fully transparent -> white
    bgra[1, 0, 3] = 255  # opaque -> the colour
    bgra[1, 1:, 3] = 128  # half -> mix
    out = load_image(_write(tmp_path / "a.png", bgra, bgr=False))
    assert (out[0] == 255).all()
    assert out[1, 0].tolist() == [200, 0, 0]
    a = 128 / 255
    assert np.abs(out[1, 1].astype(float) - [200 * a + 255 * (1 - a), 255 * (1 - a), 255 * (1 - a)]).max() <= 1
    # gray + alpha
    la = np.stack((np.full((2, 2), 10, np.uint16) * 257, np.array([[0, 65535], [0, 65535]], np.uint16)), -1)
    la4 = np.concatenate((np.repeat(la[..., :1], 3, -1), la[..., 1:]), -1)  # cv2 writes 2-channel as BGRA
    out = load_image(_write(tmp_path / "la.png", la4, bgr=False))
    assert out[:, 0].tolist() == [[255] * 3] * 2 and out[:, 1].tolist() == [[10] * 3] * 2


def test_load_image_exif_orientation_all_values_png(tmp_path):
    Image = optional_import("PIL.Image", "Pillow writes the EXIF-tagged fixtures")
    ImageOps = optional_import("PIL.ImageOps", "Pillow writes the EXIF-tagged fixtures")
    base = _smooth(5, 7)
    for orientation in range(1, 9):
        exif = Image.Exif()
        exif[0x0112] = orientation
        path = tmp_path / f"o{orientation}.png"
        Image.fromarray(base).save(path, exif=exif.tobytes())
        ref = np.asarray(ImageOps.exif_transpose(Image.open(path)).convert("RGB"))
        out = load_image(path)
        assert out.shape == ref.shape and np.array_equal(out, ref), orientation
        # explicit: cv2.IMREAD_UNCHANGED itself returns the stored (unrotated) pixels
        assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape[:2] == (5, 7)


def test_load_image_exif_orientation_jpeg(tmp_path):
    Image = optional_import("PIL.Image", "Pillow writes the EXIF-tagged fixture")
    ImageOps = optional_import("PIL.ImageOps", "Pillow writes the EXIF-tagged fixture")
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise for display
    path = tmp_path / "rot.jpg"
    Image.fromarray(_smooth(16, 24)).save(path, exif=exif.tobytes(), quality=95)
    out = load_image(path)
    assert out.shape == (24, 16, 3)
    assert image_hw(path) == (24, 16)
    ref = np.asarray(ImageOps.exif_transpose(Image.open(path)).convert("RGB"))
    assert np.array_equal(out, ref)
    # and the same as OpenCV's own EXIF handling in IMREAD_COLOR
    cv = cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1].astype(int)
    assert np.abs(out.astype(int) - cv).max() <= 2


def test_load_image_errors(tmp_path):
    missing = tmp_path / "missing.png"
    with pytest.raises(ValueError, match=r"missing\.png.*does not exist"):
        load_image(missing)
    with pytest.raises(ValueError, match="is a directory"):
        load_image(tmp_path)
    empty = tmp_path / "empty.jpg"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty\.jpg.*empty file"):
        load_image(empty)
    corrupt = tmp_path / "corrupt.png"
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 4)
    with pytest.raises(ValueError, match=r"corrupt\.png.*could not be decoded"):
        load_image(corrupt)
    text = tmp_path / "notes.txt"
    text.write_text("hello\n")
    with pytest.raises(ValueError, match=r"notes\.txt.*could not be decoded"):
        load_image(text)
    with pytest.raises(TypeError, match="path must be"):
        load_image(3)


def test_load_and_preprocess_images(tmp_path):
    paths = [_write(tmp_path / "a.png", _smooth(30, 40)), _write(tmp_path / "b.png", _smooth(30, 40, 2))]
    x = load_and_preprocess_images(paths, target_size=56)
    assert x.shape == (2, 3, 42, 56)
    assert torch.equal(x, preprocess_images([load_image(p) for p in paths], target_size=56))
    x2, infos = load_and_preprocess_images([str(p) for p in paths], mode="pad", target_size=56, return_info=True)
    assert x2.shape == (2, 3, 56, 56) and infos[0].original_hw == (30, 40)


# ------------------------------------------------------------------------------------------------
# list_images
# ------------------------------------------------------------------------------------------------
def _touch_images(folder, names):
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        (folder / n).write_bytes(b"x")  # listing never decodes


def test_list_folder_natural_sort_and_skips(tmp_path, caplog):
    _touch_images(tmp_path, ["img10.png", "img2.png", "img1.JPG", "b.webp", "notes.txt", "cam.tif"])
    (tmp_path / "sub").mkdir()
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        out = list_images(tmp_path)
    assert [p.name for p in out] == ["b.webp", "cam.tif", "img1.JPG", "img2.png", "img10.png"]
    messages = " ".join(r.getMessage() for r in caplog.records)
    assert "notes.txt" in messages and "sub" not in messages


def test_list_glob(tmp_path, caplog):
    _touch_images(tmp_path / "a", ["f2.jpg", "f10.jpg", "f1.jpeg", "x.json"])
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        out = list_images(str(tmp_path / "a" / "f*"))
    assert [p.name for p in out] == ["f1.jpeg", "f2.jpg", "f10.jpg"]
    assert not caplog.records
    out = list_images(str(tmp_path / "**" / "*.jpg"))
    assert [p.name for p in out] == ["f2.jpg", "f10.jpg"]
    with pytest.raises(ValueError, match="glob pattern that matches no image"):
        list_images(str(tmp_path / "*.png"))


def test_list_text_file(tmp_path):
    _touch_images(tmp_path / "imgs", ["z.png", "a.png"])
    absolute = tmp_path / "imgs" / "a.png"
    lst = tmp_path / "list.txt"
    lst.write_text(f"# frames in capture order\nimgs/z.png\n\n   \n{absolute}\n")
    assert list_images(lst) == [tmp_path / "imgs" / "z.png", absolute]
    lst.write_text("imgs/z.png\nimgs/missing.png\n")
    with pytest.raises(ValueError, match=r"missing file.*missing\.png"):
        list_images(lst)
    lst.write_text("# nothing\n\n")
    with pytest.raises(ValueError, match="no image paths"):
        list_images(lst)
    binary = tmp_path / "blob.bin"
    binary.write_bytes(b"\xff\xfe\x00\x81" * 8)
    with pytest.raises(ValueError, match="blob.bin.*neither a folder"):
        list_images(binary)


def test_list_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty.*no image files"):
        list_images(tmp_path / "empty")
    with pytest.raises(ValueError, match=r"nope.*does not exist"):
        list_images(tmp_path / "nope")
    with pytest.raises(TypeError, match="source must be"):
        list_images(["a.png"])
    single = tmp_path / "one.png"
    single.write_bytes(b"x")
    assert list_images(single) == [single]


# ------------------------------------------------------------------------------------------------
# what a newcomer meets (issue 32)
# ------------------------------------------------------------------------------------------------
def test_list_file_with_a_utf8_bom(tmp_path):
    _touch_images(tmp_path, ["a.png", "b.png"])
    lst = tmp_path / "list.txt"
    lst.write_bytes("\ufeffa.png\nb.png\n".encode("utf-8"))  # as Notepad saves it
    assert list_images(lst) == [tmp_path / "a.png", tmp_path / "b.png"]


def test_a_file_listed_twice_is_named(tmp_path, caplog):
    _touch_images(tmp_path, ["a.png", "b.png"])
    lst = tmp_path / "list.txt"
    lst.write_text("a.png\nb.png\n./a.png\n")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        out = list_images(lst)
    assert len(out) == 3 and "listed more than once" in caplog.text and "a.png (2 times)" in caplog.text


def test_brackets_of_an_existing_folder_are_literal(tmp_path, caplog):
    _touch_images(tmp_path / "set [1]", ["x.jpg"])
    _touch_images(tmp_path / "set 1", ["y.jpg"])
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        out = list_images(str(tmp_path / "set [1]" / "*.jpg"))
    assert out == [tmp_path / "set [1]" / "x.jpg"]
    assert "brackets are read literally" in caplog.text and "y.jpg" in caplog.text
    assert list_images(str(tmp_path / "set [12]" / "*.jpg")) == [tmp_path / "set 1" / "y.jpg"]  # a real pattern


def test_fifos_and_device_links_are_named_not_read(tmp_path, caplog):
    _touch_images(tmp_path, ["a.png"])
    os.mkfifo(tmp_path / "pipe.png")
    (tmp_path / "zero.png").symlink_to("/dev/zero")
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert list_images(tmp_path) == [tmp_path / "a.png"]
    assert "not a regular file" in caplog.text and "pipe.png" in caplog.text and "zero.png" in caplog.text


def test_a_huge_image_names_the_pixel_limit(tmp_path):
    """A valid PNG header of 40000 x 40000: Pillow's decompression-bomb limit, named (not 'corrupt')."""
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 40000, 40000, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(b"\0" * 100)) + chunk(b"IEND", b"")
    (tmp_path / "huge.png").write_bytes(png)
    with pytest.raises(ValueError, match=r"huge\.png.*decompression-bomb limit.*MAX_IMAGE_PIXELS"):
        load_image(tmp_path / "huge.png")


def test_other_alpha_modes_are_composited_onto_white(tmp_path):
    """Grey + alpha and a palette's transparent colour come out white, as RGBA does (upstream drops these alphas)."""
    from PIL import Image

    la = np.zeros((2, 3, 2), np.uint8)
    la[..., 0] = 40
    la[0, :, 1] = 0  # transparent
    la[1, :, 1] = 255  # opaque grey 40
    Image.fromarray(la, "LA").save(tmp_path / "la.png")
    out = load_image(tmp_path / "la.png")
    assert (out[0] == 255).all() and (out[1] == 40).all()
    pal = Image.new("P", (3, 2))
    pal.putpalette([0, 0, 0, 200, 10, 10] + [0] * 762)
    pal.putdata([0, 0, 0, 1, 1, 1])
    pal.save(tmp_path / "p.png", transparency=0)  # palette entry 0 (black) is transparent
    out = load_image(tmp_path / "p.png")
    assert (out[0] == 255).all() and out[1].tolist() == [[200, 10, 10]] * 3
