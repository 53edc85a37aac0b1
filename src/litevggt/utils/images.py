"""Image loading, listing and VGGT preprocessing (SPEC 9.1): upstream VGGT's pixels, bit for bit.

- `load_image` decodes one file into ``uint8 [H, W, 3]`` RGB with Pillow, as upstream's
  ``vggt.utils.load_fn.load_and_preprocess_images`` does (RGBA composited onto white, then
  ``convert("RGB")``), with EXIF orientation applied.
- `preprocess_images` turns images of any size into ``[N, 3, H, W]`` float32 in [0, 1] with
  H and W multiples of the patch size ("crop" or "pad" mode), resized with Pillow's BICUBIC filter as
  upstream does; with ``return_info=True`` also the per-image `PreprocessInfo` that maps processed
  pixels back to the original image. `load_and_preprocess_images` does the same from image files
  (decoding and resizing in a few threads: Pillow releases the GIL, and the pixels do not depend on the
  thread count).
- `list_images` expands a folder, a glob pattern or a text file of paths; `natural_key`
  is its sort order and `IMAGE_EXTENSIONS` the files it takes (the evaluation readers use both).

Equal to upstream (``facebookresearch/vggt`` ``load_and_preprocess_images``, checked with ``torch.equal``
against its outputs on JPEG, PNG, RGBA, greyscale, enlarged and mixed-size files in both modes,
``tests/test_preprocess_upstream.py``) for every file upstream reads correctly. The differences, each
where upstream's result is wrong for the user:

- **EXIF orientation is applied** (``PIL.ImageOps.exif_transpose``); upstream ignores it, so phone photos
  come out sideways there. A file without an orientation tag (or with tag 1) gives upstream's tensor.
- Alpha other than RGBA (grey + alpha, palette or RGB/grey with a transparent colour) is composited onto
  white too; upstream composites only RGBA and drops the other alpha channels, showing whatever colour the
  transparent pixels store.
- 16-bit greyscale and 32-bit integer images are scaled to 8 bit (``round(v / 257)``) and float images
  (mode ``F``) taken as [0, 1]; upstream's ``convert("RGB")`` saturates them (every value above 255 is
  white). 16-bit RGB PNGs are reduced to 8 bit by Pillow itself, as upstream.
- A side that would round to zero patches is one patch (upstream's resize fails there).
"""

from __future__ import annotations

import glob
import logging
import os
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageOps, UnidentifiedImageError

logger = logging.getLogger(__name__)

PathLike = Union[str, os.PathLike]
ImageLike = Union[np.ndarray, torch.Tensor]

IMAGE_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"})
_MODES = ("crop", "pad")
#: Pillow modes with an alpha channel besides RGBA (composited onto white after ``convert("RGBA")``).
_OTHER_ALPHA = frozenset({"LA", "La", "PA", "RGBa"})
#: Pillow modes of more than 8 bits per pixel that ``convert("RGB")`` would saturate.
_DEEP_INT = frozenset({"I", "I;16", "I;16B", "I;16L", "I;16N"})

__all__ = [
    "IMAGE_EXTENSIONS",
    "PreprocessInfo",
    "image_hw",
    "is_image_file",
    "load_image",
    "list_images",
    "natural_key",
    "preprocess_images",
    "load_and_preprocess_images",
]


# ------------------------------------------------------------------------------------------------
# loading
# ------------------------------------------------------------------------------------------------
def _check_file(path: PathLike) -> str:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a str or os.PathLike; got {type(path).__name__}")
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"image {path!r} does not exist")
    if os.path.isdir(path):
        raise ValueError(f"image {path!r} is a directory, not an image file")
    try:
        if os.path.getsize(path) == 0:
            raise ValueError(f"image {path!r} is an empty file")
    except OSError as exc:
        raise ValueError(f"image {path!r} could not be read: {exc.strerror or exc}") from None
    return path


def _open(path: str) -> Image.Image:
    """``Image.open`` with its failures as ValueErrors naming the file (decoding is lazy: see `_decode`)."""
    try:
        return Image.open(path)
    except Image.DecompressionBombError as exc:
        raise ValueError(
            f"image {path!r} is larger than Pillow's decompression-bomb limit ({exc}); "
            "resize it, or raise PIL.Image.MAX_IMAGE_PIXELS if you trust the file"
        ) from None
    except UnidentifiedImageError:
        raise ValueError(f"image {path!r} could not be decoded: not a supported image format, or the file is corrupt") from None
    except OSError as exc:
        raise ValueError(f"image {path!r} could not be read: {exc.strerror or exc}") from None


def _orientation(img: Image.Image) -> int:
    """The EXIF orientation tag (1..8) of an opened image; 1 when absent or malformed."""
    try:
        value = img.getexif().get(0x0112, 1)
    except Exception:  # a malformed EXIF block is no orientation, as in exif_transpose
        return 1
    return value if isinstance(value, int) and 1 <= value <= 8 else 1


def image_hw(path: PathLike) -> Tuple[int, int]:
    """``(H, W)`` of an image file as `load_image` returns it (EXIF orientation applied), from its
    header only: the pixels are not decoded."""
    path = _check_file(path)
    with _open(path) as img:
        w, h = img.size
        return (w, h) if _orientation(img) in (5, 6, 7, 8) else (h, w)


def _to_rgb(img: Image.Image) -> Image.Image:
    """Upstream's conversion (RGBA onto white, then ``convert("RGB")``), and the cases it gets wrong
    (module docstring) done right."""
    mode = img.mode
    if mode in _DEEP_INT:
        arr = np.asarray(img.convert("I"), dtype=np.float64)  # [H, W], 0..65535
        img = Image.fromarray(np.clip(np.round(arr / 257.0), 0, 255).astype(np.uint8), "L")
    elif mode == "F":
        arr = np.nan_to_num(np.asarray(img, dtype=np.float64))  # [H, W]
        img = Image.fromarray(np.clip(np.round(arr * 255.0), 0, 255).astype(np.uint8), "L")
    elif mode in _OTHER_ALPHA or (mode in ("P", "L", "RGB") and "transparency" in img.info):
        img = img.convert("RGBA")
    if img.mode == "RGBA":  # upstream: alpha_composite onto an opaque white background
        img = Image.alpha_composite(Image.new("RGBA", img.size, (255, 255, 255, 255)), img)
    return img.convert("RGB")


def _decode(path: str) -> Image.Image:
    """The upright RGB image of a file (decoded; the file is closed)."""
    with _open(path) as img:
        try:
            img.load()
            if _orientation(img) != 1:
                img = ImageOps.exif_transpose(img)
            return _to_rgb(img)
        except Image.DecompressionBombError as exc:
            raise ValueError(f"image {path!r} is larger than Pillow's decompression-bomb limit ({exc})") from None
        except (OSError, SyntaxError, ValueError) as exc:  # truncated or broken data (Pillow's own errors)
            raise ValueError(f"image {path!r} could not be decoded: the file is corrupt or truncated ({exc})") from None


def load_image(path: PathLike) -> np.ndarray:
    """Load an image file as ``uint8 [H, W, 3]`` RGB, decoded as upstream VGGT decodes it.

    - decoded with Pillow (``Image.open``), as upstream;
    - RGBA is composited onto **white** (``Image.alpha_composite``), then ``convert("RGB")``, as upstream
      (greyscale is replicated to three channels, palettes expanded, CMYK converted);
    - the EXIF orientation tag is applied (``PIL.ImageOps.exif_transpose``): upstream ignores it;
    - other alpha channels are composited onto white, and 16-bit greyscale is scaled to 8 bit, where
      upstream's ``convert("RGB")`` drops or saturates them (module docstring).

    Args:
        path: image file (jpg, png, bmp, tiff, webp, or anything else Pillow decodes).

    Returns:
        ``uint8 [H, W, 3]`` RGB array.

    Raises:
        ValueError: the file is missing, unreadable, empty, not an image, corrupt or truncated, or above
            Pillow's decompression-bomb pixel limit.
        TypeError: ``path`` is not a path.
    """
    return np.asarray(_decode(_check_file(path)))


# ------------------------------------------------------------------------------------------------
# listing
# ------------------------------------------------------------------------------------------------
def natural_key(text: str) -> Tuple:
    """Sort key in which digit runs compare as numbers and letters ignore case: "img2" < "IMG3" < "img10"
    (names equal but for case keep a fixed order: the plain string breaks the tie)."""
    parts = re.split(r"(\d+)", text)
    return tuple(int(p) if i % 2 else p.casefold() for i, p in enumerate(parts)), text


def is_image_file(path: PathLike) -> bool:
    """Whether ``path`` has one of `IMAGE_EXTENSIONS` (any case); the file itself is not opened."""
    return Path(path).suffix.lower() in IMAGE_EXTENSIONS


def _warn_skipped(source: str, skipped: List[Path]) -> None:
    if skipped:
        names = ", ".join(p.name for p in skipped[:10])
        if len(skipped) > 10:
            names += f", ... ({len(skipped)} in all)"
        logger.warning("list_images(%r): skipped %d non-image file(s): %s", source, len(skipped), names)


def list_images(source: PathLike) -> List[Path]:
    """Expand a folder, glob pattern, list file or single image into image paths.

    - folder: its image files (extensions in ``IMAGE_EXTENSIONS``, any case), natural sort order
      by file name ("img2" before "img10"); other files are skipped with a logged warning naming them,
      sub-folders are ignored;
    - glob pattern (contains ``*``, ``?`` or ``[`` and is not an existing path; ``**`` recurses):
      the matching image files, natural sort order by path; non-image matches are skipped with a warning;
    - image file: a one-element list;
    - any other file: a text list, one path per line, relative paths resolved against the list
      file's folder, blank lines and lines starting with ``#`` ignored, order kept.

    Args:
        source: folder, pattern or file.

    Returns:
        List of paths.

    Raises:
        ValueError: the source does not exist, lists missing files, is not a text file, or yields
            no images.
        TypeError: ``source`` is not a path.
    """
    if not isinstance(source, (str, os.PathLike)):
        raise TypeError(
            f"source must be a str or os.PathLike (folder, glob pattern or list file); got {type(source).__name__}"
        )
    text = os.fspath(source)
    path = Path(text).expanduser()

    if path.is_dir():
        children = list(path.iterdir())
        entries = [p for p in children if p.is_file()]
        broken = sorted((p for p in children if p.is_symlink() and not p.exists()), key=lambda p: natural_key(p.name))
        if broken:  # dangling links and symlink loops: not silently ignored
            logger.warning("list_images(%r): skipped %d link(s) that lead to no file (dangling or a symlink loop): %s",
                           text, len(broken), ", ".join(p.name for p in broken[:10]))
        special = sorted((p for p in children if p.exists() and not p.is_file() and not p.is_dir()),
                         key=lambda p: natural_key(p.name))
        if special:  # FIFOs, sockets, devices (or links to them): named, never read
            logger.warning("list_images(%r): skipped %d entr%s that %s not a regular file (a FIFO, socket or device, or "
                           "a link to one): %s", text, len(special), "y" if len(special) == 1 else "ies",
                           "is" if len(special) == 1 else "are", ", ".join(p.name for p in special[:10]))
        images = sorted((p for p in entries if is_image_file(p)), key=lambda p: natural_key(p.name))
        _warn_skipped(text, sorted((p for p in entries if not is_image_file(p)), key=lambda p: natural_key(p.name)))
        if not images:
            raise ValueError(
                f"source {text!r} is a folder with no image files (expected extensions {sorted(IMAGE_EXTENSIONS)})"
            )
        return images

    if path.is_file():
        if is_image_file(path):
            return [path]
        try:
            lines = path.read_text(encoding="utf-8-sig").splitlines()  # a BOM (Windows editors) is not a path
        except UnicodeDecodeError:
            raise ValueError(
                f"source {text!r} is neither a folder, an image nor a UTF-8 text file listing image paths"
            ) from None
        except OSError as exc:
            raise ValueError(f"source {text!r} could not be read: {exc.strerror or exc}") from None
        images = []
        for line in lines:
            entry = line.strip()
            if not entry or entry.startswith("#"):
                continue
            p = Path(entry).expanduser()
            images.append(p if p.is_absolute() else path.parent / p)
        if not images:
            raise ValueError(f"source {text!r} is a list file with no image paths")
        missing = [str(p) for p in images if not p.is_file()]
        if missing:
            shown = ", ".join(missing[:5]) + (f", ... ({len(missing)} in all)" if len(missing) > 5 else "")
            raise ValueError(f"source {text!r} lists {len(missing)} missing file(s): {shown}")
        seen: dict = {}
        for p in images:
            seen[p.resolve()] = seen.get(p.resolve(), 0) + 1
        twice = [f"{p} ({n} times)" for p, n in seen.items() if n > 1]
        if twice:  # kept (the order is the user's), but said
            logger.warning("list_images(%r): %d file(s) listed more than once, each used as often as listed: %s",
                           text, len(twice), ", ".join(twice[:5]))
        return images

    if any(ch in text for ch in "*?["):
        pattern = os.path.expanduser(text)
        folder, base = os.path.split(pattern)
        if folder and glob.has_magic(folder) and os.path.isdir(folder):  # "set [1]/*.jpg" with a folder "set [1]"
            literal = os.path.join(glob.escape(folder), base)
            other = sorted(set(glob.glob(pattern, recursive=True)) - set(glob.glob(literal, recursive=True)))
            if other:
                logger.warning("list_images(%r): the folder %r exists, so its brackets are read literally; the pattern "
                               "would also match %s (escape them as glob.escape does to choose)", text, folder,
                               ", ".join(other[:3]))
            pattern = literal
        matches = [Path(p) for p in glob.glob(pattern, recursive=True) if os.path.isfile(p)]
        images = sorted((p for p in matches if is_image_file(p)), key=lambda p: natural_key(str(p)))
        _warn_skipped(text, sorted((p for p in matches if not is_image_file(p)), key=lambda p: natural_key(str(p))))
        if not images:
            raise ValueError(f"source {text!r} is a glob pattern that matches no image files")
        return images

    raise ValueError(f"source {text!r} does not exist (expected a folder, a glob pattern or a list file)")


# ------------------------------------------------------------------------------------------------
# preprocessing
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PreprocessInfo:
    """How one image was mapped into the preprocessed tensor.

    The original image was resized to ``resized_hw``; rows/columns ``[crop_top, crop_top + content_hw[0])``
    x ``[crop_left, crop_left + content_hw[1])`` of the resized image were kept; they sit at
    ``[pad_top, pad_top + content_hw[0]) x [pad_left, pad_left + content_hw[1])`` of the output
    (size ``output_hw``), the rest of the output is white padding (``pad_*`` includes the padding
    added to bring mixed sizes to a common shape).

    Pixel coordinates follow the usual resize convention: integer coordinates are pixel centres,
    and pixel edges are aligned (``x_orig + 0.5 = (x_resized + 0.5) / scale_x``).
    """

    original_hw: Tuple[int, int]
    resized_hw: Tuple[int, int]
    crop_top: int
    crop_left: int
    pad_top: int
    pad_left: int
    content_hw: Tuple[int, int]
    output_hw: Tuple[int, int]

    @property
    def scale_hw(self) -> Tuple[float, float]:
        """Resize factors ``(resized_h / original_h, resized_w / original_w)``."""
        return (self.resized_hw[0] / self.original_hw[0], self.resized_hw[1] / self.original_hw[1])

    def processed_to_original(self, xy: ImageLike) -> ImageLike:
        """Map pixel coordinates ``[..., 2]`` (x, y) in the output to the original image."""
        sy, sx = self.scale_hw
        ox = self.crop_left - self.pad_left
        oy = self.crop_top - self.pad_top
        x = (xy[..., 0] + ox + 0.5) / sx - 0.5
        y = (xy[..., 1] + oy + 0.5) / sy - 0.5
        return torch.stack((x, y), -1) if isinstance(xy, torch.Tensor) else np.stack((x, y), -1)

    def intrinsics_to_original(self, K: np.ndarray) -> np.ndarray:
        """Pinhole intrinsics ``[3, 3]`` of the processed image -> the same camera in the original image.

        Pixel centres at integer coordinates on both sides: ``fx' = fx / sx``, ``cx' = (cx + ox + 0.5) / sx - 0.5``
        with ``ox = crop_left - pad_left`` (and the same for y), so that a 3D point projected with the
        returned matrix lands on `processed_to_original` of its processed-image pixel.
        """
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be [3, 3]; got {K.shape}")
        sy, sx = self.scale_hw
        out = K.copy()
        out[0, 0], out[0, 1] = K[0, 0] / sx, K[0, 1] / sx
        out[1, 1] = K[1, 1] / sy
        out[0, 2] = (K[0, 2] + self.crop_left - self.pad_left + 0.5) / sx - 0.5
        out[1, 2] = (K[1, 2] + self.crop_top - self.pad_top + 0.5) / sy - 0.5
        return out

    def original_region(self) -> Tuple[float, float, float, float]:
        """``(x0, y0, x1, y1)``: the part of the original image the model saw, as pixel-edge coordinates
        (the whole image is ``(0, 0, W, H)``; a centre crop of a portrait gives ``y0 > 0``, ``y1 < H``)."""
        sy, sx = self.scale_hw
        h, w = self.content_hw
        return (self.crop_left / sx, self.crop_top / sy, (self.crop_left + w) / sx, (self.crop_top + h) / sy)

    def original_to_processed(self, xy: ImageLike) -> ImageLike:
        """Map pixel coordinates ``[..., 2]`` (x, y) in the original image to the output."""
        sy, sx = self.scale_hw
        ox = self.crop_left - self.pad_left
        oy = self.crop_top - self.pad_top
        x = (xy[..., 0] + 0.5) * sx - 0.5 - ox
        y = (xy[..., 1] + 0.5) * sy - 0.5 - oy
        return torch.stack((x, y), -1) if isinstance(xy, torch.Tensor) else np.stack((x, y), -1)


def _check_sizes(mode: str, target_size: int, patch_size: int) -> None:
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {_MODES}; got {mode!r}")
    for name, value in (("patch_size", patch_size), ("target_size", target_size)):
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ValueError(f"{name} must be a positive int; got {value!r}")
    if target_size % patch_size:
        raise ValueError(
            f"target_size must be a multiple of patch_size={patch_size}; got {target_size} "
            f"(nearest: {max(patch_size, round(target_size / patch_size) * patch_size)})"
        )


def _as_hwc(image: ImageLike, index: int) -> np.ndarray:
    """One input image -> ``[H, W, 3]`` uint8 numpy array (float checked to lie in [0, 1], then rounded to 8 bit)."""
    if isinstance(image, torch.Tensor):
        if image.ndim != 3 or image.shape[0] != 3:
            raise ValueError(f"images[{index}] as a torch tensor must be [3, H, W]; got {tuple(image.shape)}")
        arr = image.detach().cpu().permute(1, 2, 0).numpy()  # [H, W, 3]
    elif isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"images[{index}] as a numpy array must be [H, W, 3] RGB; got {image.shape}")
        arr = image
    else:
        raise TypeError(
            f"images[{index}] must be a numpy array [H, W, 3] or a torch tensor [3, H, W]; got {type(image).__name__}"
        )
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"images[{index}] is empty; got shape {arr.shape}")
    if arr.dtype == np.uint8:
        return np.ascontiguousarray(arr)
    if np.issubdtype(arr.dtype, np.floating):
        arr = np.ascontiguousarray(arr, dtype=np.float32)
        if not np.isfinite(arr).all():
            raise ValueError(f"images[{index}] holds NaN or infinite values")
        lo, hi = float(arr.min()), float(arr.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(
                f"images[{index}] is float with values in [{lo:g}, {hi:g}]; float images must be in [0, 1] "
                "(divide 8-bit values by 255, or pass them as uint8)"
            )
        return np.round(arr * 255.0).astype(np.uint8)  # upstream's pipeline is 8-bit throughout
    raise ValueError(f"images[{index}] must be uint8 in [0, 255] or float in [0, 1]; got dtype {arr.dtype}")


def _resize(img: np.ndarray, new_hw: Tuple[int, int]) -> torch.Tensor:
    """``[H, W, 3]`` uint8 -> ``[3, h, w]`` float32 in [0, 1]: Pillow's BICUBIC on the RGB image, then / 255
    as upstream's ``ToTensor`` (the values lie on the 1/255 grid)."""
    h, w = new_hw
    out = np.asarray(Image.fromarray(img, "RGB").resize((w, h), Image.Resampling.BICUBIC))  # [h, w, 3]
    return torch.from_numpy(out.copy()).permute(2, 0, 1).float().div_(255.0)  # [3, h, w]


def resized_hw(original_hw: Tuple[int, int], mode: str, target_size: int, patch_size: int) -> Tuple[int, int]:
    """``(h, w)`` an image of ``original_hw`` is resized to (before any crop or padding; see
    `preprocess_images`). In ``"crop"`` mode the output height is ``min(h, target_size)``.

    Upstream's arithmetic, operation for operation (``round(h * (target / w) / patch) * patch``: a
    different order of the float operations can round a size the other way), with at least one patch."""
    h0, w0 = original_hw
    if mode == "crop" or w0 >= h0:
        return max(patch_size, round(h0 * (target_size / w0) / patch_size) * patch_size), target_size
    return target_size, max(patch_size, round(w0 * (target_size / h0) / patch_size) * patch_size)


def _process_one(img: np.ndarray, mode: str, target_size: int, patch_size: int) -> Tuple[torch.Tensor, dict]:
    """``[H, W, 3]`` image -> (``[3, h, w]`` float32, fields of its PreprocessInfo before batching)."""
    h0, w0 = img.shape[:2]
    new_h, new_w = resized_hw((h0, w0), mode, target_size, patch_size)

    t = _resize(img, (new_h, new_w))  # [3, new_h, new_w]
    crop_top = pad_top = pad_left = 0
    if mode == "crop" and new_h > target_size:
        crop_top = (new_h - target_size) // 2
        t = t[:, crop_top : crop_top + target_size]  # [3, target, new_w]
    content_hw = (t.shape[1], t.shape[2])
    if mode == "pad":
        pad_top = (target_size - new_h) // 2
        pad_left = (target_size - new_w) // 2
        t = F.pad(
            t, (pad_left, target_size - new_w - pad_left, pad_top, target_size - new_h - pad_top), value=1.0
        )  # [3, target, target]
    part = dict(original_hw=(h0, w0), resized_hw=(new_h, new_w), crop_top=crop_top, crop_left=0,
                pad_top=pad_top, pad_left=pad_left, content_hw=content_hw)
    return t, part


_MIXED = ("pad", "refuse")


class MixedSizesError(ValueError):
    """Images whose processed sizes differ, with ``mixed="refuse"`` (the message names the sizes)."""


def _assemble(items: List[Tuple[torch.Tensor, dict]], mode: str, mixed: str = "pad") -> Tuple[torch.Tensor, List[PreprocessInfo]]:
    """Stack per-image ``[3, h, w]`` tensors, padding mixed sizes with white (centred) to the max H, W (or refusing
    them, ``mixed="refuse"``)."""
    shapes = sorted({tuple(t.shape[1:]) for t, _ in items})
    max_h = max(t.shape[1] for t, _ in items)
    max_w = max(t.shape[2] for t, _ in items)
    if len(shapes) > 1 and mixed == "refuse":
        counts = {hw: sum(tuple(t.shape[1:]) == hw for t, _ in items) for hw in shapes}
        raise MixedSizesError(f"the {len(items)} images have {len(shapes)} different sizes after {mode} preprocessing ("
                         + ", ".join(f"{n} of {h}x{w}" for (h, w), n in list(counts.items())[:4]) + ")")
    if len(shapes) > 1:
        logger.warning(
            "preprocess_images: images have different sizes after %s %s; padding each with white to %dx%d (HxW)",
            mode, shapes, max_h, max_w,
        )
    out = torch.empty((len(items), 3, max_h, max_w), dtype=torch.float32)  # [N, 3, H, W]
    infos: List[PreprocessInfo] = []
    for n, (t, part) in enumerate(items):
        dh, dw = max_h - t.shape[1], max_w - t.shape[2]
        top, left = dh // 2, dw // 2
        out[n] = F.pad(t, (left, dw - left, top, dh - top), value=1.0) if (dh or dw) else t
        info = dict(part, pad_top=part["pad_top"] + top, pad_left=part["pad_left"] + left, output_hw=(max_h, max_w))
        infos.append(PreprocessInfo(**info))
    return out, infos


#: ``images [N, 3, H, W]``, or ``(images, infos)`` with ``return_info``.
Preprocessed = Union[torch.Tensor, Tuple[torch.Tensor, List[PreprocessInfo]]]


def preprocess_images(
    images: Sequence[ImageLike],
    mode: str = "crop",
    target_size: int = 518,
    patch_size: int = 14,
    *,
    return_info: bool = False,
) -> Preprocessed:
    """Resize images for VGGT as upstream does (SPEC 9.1); with ``return_info``, also report how each was mapped.

    - ``"crop"``: width -> ``target_size``, height -> ``round(h * (target / w) / patch) * patch``
      (Python ``round``, halves to even; at least one patch); if that height exceeds
      ``target_size`` the rows are centre-cropped to ``target_size`` (top = excess // 2).
    - ``"pad"``: the longer side -> ``target_size``, the shorter side rounded the same way; then
      padded with white (1.0) to ``target_size`` x ``target_size``, top/left = floor(diff / 2).
    - If the results differ in size, each is padded with white, centred the same way, to the
      largest H and W, and a warning is logged.

    The contract by input type:

    - **uint8** (``[H, W, 3]`` numpy or ``[3, H, W]`` torch): resized with Pillow's BICUBIC as an RGB image
      and divided by 255, so the values lie on the 1/255 grid and equal, with ``torch.equal``, upstream's
      tensor for a file that decodes to these pixels (``np.asarray(Image.open(f).convert("RGB"))``).
    - **float** in [0, 1] (any float dtype; values outside [0, 1], NaN or inf are refused): rounded to
      8 bit (``round(x * 255)``) first, then as uint8. Upstream's pipeline is 8-bit throughout (Pillow
      rounds and clips between the resize's two passes), so an image that came from an 8-bit file (``x / 255``)
      gives exactly upstream's tensor; precision finer than 1/255 is not kept. (Resizing the float values
      directly would differ from upstream's tensor by up to 14/255, mean 0.35/255, on the reference photos.)

    Args:
        images: sequence of ``[H, W, 3]`` RGB numpy arrays or ``[3, H, W]`` torch tensors (moved to the CPU).
        mode: ``"crop"`` or ``"pad"``.
        target_size: output width (crop) or side (pad); a multiple of ``patch_size``.
        patch_size: the model's patch size.
        return_info: also return one `PreprocessInfo` per image.

    Returns:
        ``images [N, 3, H, W]`` float32 in [0, 1] on the CPU; with ``return_info``,
        ``(images, infos)``.
    """
    _check_sizes(mode, target_size, patch_size)
    if isinstance(images, (np.ndarray, torch.Tensor)) or not isinstance(images, Sequence):
        raise TypeError(
            f"images must be a sequence (list/tuple) of images; got {type(images).__name__}"
            + (f" of shape {tuple(images.shape)}" if isinstance(images, (np.ndarray, torch.Tensor)) else "")
        )
    if len(images) == 0:
        raise ValueError("images must contain at least one image; got an empty sequence")
    out, infos = _assemble(
        [_process_one(_as_hwc(image, n), mode, target_size, patch_size) for n, image in enumerate(images)], mode
    )
    return (out, infos) if return_info else out


def _check_paths(image_path_list: Sequence[PathLike]) -> List[str]:
    if isinstance(image_path_list, (str, os.PathLike)):
        raise TypeError(
            "image_path_list must be a sequence of image paths; got a single path "
            f"{os.fspath(image_path_list)!r} (use list_images(source) to expand a folder, glob or list file)"
        )
    paths = list(image_path_list)
    if not paths:
        raise ValueError("image_path_list must contain at least one path; got an empty sequence")
    return paths


#: Default number of decoding threads of `load_and_preprocess_images` (at most this many, at most the CPUs).
DEFAULT_WORKERS = 8


def load_and_preprocess_images(
    image_path_list: Sequence[PathLike],
    mode: str = "crop",
    target_size: int = 518,
    patch_size: int = 14,
    *,
    return_info: bool = False,
    num_workers: Optional[int] = None,
    mixed: str = "pad",
) -> Preprocessed:
    """Upstream's ``load_and_preprocess_images``: `load_image` on each path, then
    `preprocess_images` (SPEC 9.1); equal to upstream's tensor (``torch.equal``) but for EXIF
    orientation (module docstring). No batch dimension.

    Args:
        image_path_list: image file paths (see `list_images`).
        mode: ``"crop"`` or ``"pad"`` (as in `preprocess_images`).
        target_size: output width (crop) or side (pad); a multiple of ``patch_size``.
        patch_size: the model's patch size.
        return_info: also return one `PreprocessInfo` per image.
        mixed: images whose processed sizes differ: ``"pad"`` (upstream: white padding to the largest, a
            logged warning) or ``"refuse"`` (a ValueError naming the sizes, and no warning).
        num_workers: decoding threads (default ``min(DEFAULT_WORKERS, os.cpu_count())``; 1 decodes in the
            calling thread). The result does not depend on it; each thread holds one full-resolution image
            at a time.

    Returns:
        ``images [N, 3, H, W]`` float32 in [0, 1]; with ``return_info``, ``(images, infos)``.
    """
    _check_sizes(mode, target_size, patch_size)
    paths = _check_paths(image_path_list)
    if num_workers is None:
        num_workers = min(DEFAULT_WORKERS, os.cpu_count() or 1)
    if not isinstance(num_workers, int) or isinstance(num_workers, bool) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive int or None; got {num_workers!r}")
    if mixed not in _MIXED:
        raise ValueError(f"mixed must be one of {_MIXED}; got {mixed!r}")

    def one(path: PathLike) -> Tuple[torch.Tensor, dict]:  # decoded and resized at once: one full image held
        return _process_one(load_image(path), mode, target_size, patch_size)

    workers = min(num_workers, len(paths))
    if workers == 1:
        items = [one(p) for p in paths]
    else:
        with ThreadPoolExecutor(workers, thread_name_prefix="litevggt-load") as pool:
            items = list(pool.map(one, paths))  # in order; the first failing path's error is raised
    out, infos = _assemble(items, mode, mixed)
    return (out, infos) if return_info else out
