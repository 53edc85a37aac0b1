"""The ``litevggt`` command line: reconstruct (with --ba, --glb), demo, view, info, bench.

Exit codes: 0 success, 2 bad usage or input (one clear line, no traceback; ``--debug`` shows it),
1 any other failure.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import logging
import os
import re
import secrets
import shutil
import signal
import stat
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

from .runtime import SIGNAL_EXIT_CODES as EXIT_SIGNAL
from .runtime import Interrupted, OneLineParser, available_memory, exit_code, load_config, pick_device

logger = logging.getLogger("litevggt")

VIDEO_EXTS = {".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v"}
DEFAULT_CKPT = "facebook/VGGT-1B"


class UserError(Exception):
    """A mistake in the command line or its inputs: reported in one line with exit code 2."""


@dataclass
class RunContext:
    """What `main` needs to know about a run to report an interruption truthfully."""

    results: "ResultDir | None" = None
    parallel: Any = None  # litevggt.distributed.launch.ParallelRun under torchrun (WORLD_SIZE > 1)


# ---------------------------------------------------------------------------------------- flags
def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {low}; got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}; got {v}")
        return v
    return parse


def _port(text: str) -> int:
    v = _int_at_least(0)(text)
    if v > 65535:
        raise argparse.ArgumentTypeError(f"must be a port number from 0 to 65535; got {v}")
    return v


def _float_in(ok, expected: str, must: str):
    """An argparse type: a float for which ``ok(v)`` holds ("expected <expected>", "must be <must>")."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}; got {text!r}") from None
        if not ok(v):
            raise argparse.ArgumentTypeError(f"must be {must}; got {text!r}")
        return v
    return parse


_percentile = _float_in(lambda v: 0.0 <= v < 100.0, "a percentile in [0, 100)",
                        "a percentile in [0, 100) (the share of lowest-confidence pixels dropped)")
_positive_float = _float_in(lambda v: 0 < v < float("inf"), "a number > 0", "a finite number > 0")


def _resolution(text: str) -> int:
    v = _int_at_least(14)(text)
    if v % 14:
        raise argparse.ArgumentTypeError(f"must be a multiple of the patch size 14; got {v} (try {max(14, round(v / 14) * 14)})")
    return v


# ---------------------------------------------------------------------------------------- inputs
@dataclass
class FramePlan:
    """What INPUT will give, known before any image is decoded (except the first, for its size)."""

    paths: list[Path]  # image files; for a video, filled by `materialise`
    video: Path | None = None
    count: int = 0
    first_hw: tuple[int, int] | None = None  # original (H, W) of the first frame


def plan_frames(source: str, stride: int, max_frames: int | None) -> FramePlan:
    """Image paths for INPUT (folder, glob, list file or video), after --stride and --max-frames."""
    from .utils.images import image_hw, list_images

    path = Path(source)
    if path.is_file() and path.suffix.lower() in VIDEO_EXTS:
        import cv2

        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise UserError(f"cannot open video {str(path)!r} with OpenCV")
        total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        hw = (int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)))
        cap.release()
        count = -(-total // stride) if total > 0 else 0
        if max_frames is not None and count:
            count = min(count, max_frames)
        return FramePlan([], video=path, count=count, first_hw=hw if min(hw) > 0 else None)
    paths = list_images(source)
    picked = paths[::stride]
    if stride > 1:
        logger.info("--stride %d: using %d of %d frames", stride, len(picked), len(paths))
    if max_frames is not None and len(picked) > max_frames:
        logger.warning("--max-frames %d: skipping the last %d frames (%s ... %s)", max_frames,
                       len(picked) - max_frames, picked[max_frames].name, picked[-1].name)
        picked = picked[:max_frames]
    try:
        first_hw = image_hw(picked[0])  # the header only (orientation applied), for the memory estimate
    except ValueError as e:
        raise UserError(str(e)) from None
    return FramePlan(picked, count=len(picked), first_hw=first_hw)


def extract_video_frames(video: Path, stride: int, max_frames: int | None, work: Path) -> list[Path]:
    import cv2

    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise UserError(f"cannot open video {str(video)!r} with OpenCV")
    out, i = [], 0
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))  # what the container says (0 when unknown)
    complete = True
    work.mkdir(parents=True, exist_ok=True)
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if i % stride == 0:
                p = work / f"frame_{i:06d}.png"
                if not cv2.imwrite(str(p), frame):
                    raise OSError(f"cannot write the extracted video frame {str(p)!r}")
                out.append(p)
                if max_frames is not None and len(out) >= max_frames:
                    logger.warning("--max-frames %d reached; the rest of the video is not used", max_frames)
                    complete = False
                    break
            i += 1
    finally:
        cap.release()
    if not out:
        raise UserError(f"video {str(video)!r} has no readable frames")
    if complete and 0 < i < total:
        logger.warning("video %s: only %d of its %d frames could be read (truncated or damaged?); using the %d "
                       "sampled from those", video.name, i, total, len(out))
    logger.info("sampled %d frames from %s (every %d)", len(out), video.name, stride)
    return out


def processed_hw(original_hw: tuple[int, int], resolution: int, patch: int = 14, mode: str = "crop") -> tuple[int, int]:
    """(H, W) of an image of `original_hw` after preprocessing in `mode` (crop: width = resolution; pad: square)."""
    from .utils.images import resized_hw

    if mode == "pad":
        return resolution, resolution
    h, w = resized_hw(original_hw, "crop", resolution, patch)
    return min(h, resolution), w


# ---------------------------------------------------------------------------------------- output folder
RESULT_MARKER = "summary.json"


def _result_manifest(folder: Path) -> list[str] | None:
    """The files a litevggt result folder says it wrote (its summary.json's ``files``), or None when the folder
    is not a result of ours (no summary.json, not ours, or no manifest)."""
    try:
        summary = json.loads((folder / RESULT_MARKER).read_text())
    except (OSError, ValueError, TypeError):
        return None
    files = summary.get("files") if isinstance(summary, dict) and "litevggt_version" in summary else None
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files) or RESULT_MARKER not in files:
        return None
    return files


#: The temporary name of an atomic write of ours (litevggt.io.atomic_write): ``NAME.tmp-PID-XXXXXXXX``.
_OUR_TEMP = re.compile(r"^(.+)\.tmp-\d+-[0-9a-f]{8}$")


def _foreign_entries(folder: Path, manifest: Sequence[str]) -> list[str]:
    """What ``folder`` holds beyond its manifest: files not listed, and folders that hold no listed file (relative
    paths, sorted; links are not followed)."""
    listed = set(manifest)
    needed_dirs = {str(Path(f).parent) for f in manifest} | {str(p) for f in manifest for p in Path(f).parents}
    out = []
    for root, dirs, names in os.walk(folder):
        rel_root = Path(root).relative_to(folder)
        for n in names:
            rel = str(rel_root / n) if str(rel_root) != "." else n
            tmp = _OUR_TEMP.match(n)  # an atomic write of ours, interrupted: ours too
            if rel not in listed and not (tmp and str(rel_root / tmp.group(1)).removeprefix("./") in listed):
                out.append(rel)
        for d in dirs:
            rel = str(rel_root / d) if str(rel_root) != "." else d
            if rel not in needed_dirs or (Path(root) / d).is_symlink():
                out.append(rel + "/")
        dirs[:] = [d for d in dirs if not (Path(root) / d).is_symlink()]
    return sorted(out)


def _shown(names: Sequence[str], n: int = 5) -> str:
    return ", ".join(names[:n]) + (f", ... ({len(names)} in all)" if len(names) > n else "")


#: Hidden sibling folders of a run: ``.NAME.litevggt-KIND-HOST-PID-XXXXXXXX`` (``.litevggt-...`` for long names).
_SIBLING = re.compile(r"^\.(?:.+\.)?litevggt-(new|old|probe)-([0-9a-f]{8})-(\d+)-[0-9a-f]{8}$")


def _host_tag() -> str:
    import hashlib
    import socket

    return hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists (another user's), or cannot tell: assume alive
    return True


def _tree_mib(path: Path) -> float:
    total = 0
    for root, _, names in os.walk(path):
        for n in names:
            try:
                total += os.lstat(os.path.join(root, n)).st_size
            except OSError:
                pass
    return total / 2**20


def remove_stale_staging(parent: Path) -> list[Path]:
    """Remove the hidden staging folders in ``parent`` that runs on this machine left when they were killed
    (SIGKILL, the OOM killer: their process is gone); each is logged with its size. Returns what was removed."""
    removed = []
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    host = _host_tag()
    for p in entries:
        m = _SIBLING.match(p.name)
        if not m or not p.is_dir() or p.is_symlink() or m.group(2) != host or _pid_alive(int(m.group(3))):
            continue
        size = _tree_mib(p)
        try:
            shutil.rmtree(p)
        except OSError as e:
            logger.warning("could not remove %s, left by an interrupted run (process %s, %.0f MiB): %s; remove it by hand",
                           p, m.group(3), size, e.strerror or e)
            continue
        logger.warning("removed %s, left by a run that was killed (process %s, %.0f MiB)", p, m.group(3), size)
        removed.append(p)
    return removed


class ResultDir:
    """The output folder, written as one result set, without ever removing what is not ours.

    Everything is written into a fresh hidden sibling folder (``.NAME.litevggt-new-*``); `commit`
    swaps it in with renames (signals blocked in between). So an interrupted or failed run
    leaves the previous state untouched, and ``--overwrite`` replaces the previous result set as a
    whole (no stale frames, no ``*.tmp-*`` files of interrupted runs).

    - A result carries its manifest (``summary.json``'s ``files``). ``--overwrite`` replaces only a folder whose
      every file is in its manifest; anything else in it (a user's notes, a folder) is named and the run refused.
      A folder that is not a litevggt result is never replaced.
    - The commit re-checks: a folder that appeared at ``--out`` during the run (another run's result, a user's
      folder) or a result that changed is not replaced; the run refuses in one line and keeps its complete
      result in a visible sibling folder (``NAME.unclaimed-*``), so no inference is lost.
    - Staging folders carry this machine's tag and the process id; one whose process is gone (a run killed
      with SIGKILL) is removed, with a log line, by the next run into the same parent folder.
    - Parent folders created for ``--out`` are removed again (when still empty) if the run ends without a result.
    - A symbolic link as ``--out`` names its target: the target folder's content is replaced, the
      link stays as it was (a dangling link is refused).
    - The new folder gets the mode of the folder it replaces (a new one: the umask's default).
    - The current folder, a folder above it and a mount point cannot be swapped and are refused by name;
      so is an ``--out`` that holds anything the user named (see `check_inputs`).
    """

    def __init__(self, out: Path, overwrite: bool) -> None:
        self.out = out  # as the user wrote it, for messages
        self.staging: Path | None = None
        self.staging_name: str | None = None  # kept after abort, to translate error messages
        self.committed = False
        self.mode: int | None = None  # of the folder a commit replaces (set by prepare)
        self.created_parents: list[Path] = []  # made by prepare, deepest first
        if out.is_symlink():
            target = out.resolve()
            if not target.exists():
                raise UserError(f"--out {str(out)!r} is a symbolic link to {str(target)!r}, which does not exist")
        elif out.exists() and not out.is_dir():
            raise UserError(f"--out {str(out)!r} exists and is not a folder")
        self.path = out.resolve()  # what a commit replaces: the real folder (a link's target)
        if not self.path.is_dir() and self.path.exists():
            raise UserError(f"--out {str(out)!r} points to {str(self.path)!r}, which is not a folder")
        cwd = Path.cwd().resolve()
        if self.path == cwd or self.path in cwd.parents:
            raise UserError(f"--out {str(out)!r} is the current folder{'' if self.path == cwd else ' or one above it'}; "
                            "a result folder is replaced as a whole, so choose a new folder (e.g. --out result)")
        if self.path.is_dir() and os.path.ismount(self.path):
            raise UserError(f"--out {str(out)!r} is a mount point, which cannot be replaced as a whole; choose a "
                            "folder inside it")
        self.had_previous = self.path.is_dir() and any(self.path.iterdir())
        self.identity: tuple[int, int] | None = None  # (device, inode) of the result a commit replaces
        if self.had_previous and not overwrite:
            raise UserError(f"output folder {str(out)!r} is not empty; pass --overwrite to replace its results")
        if self.had_previous:
            self._check_replaceable(self.path)
            st = self.path.stat()
            self.identity = (st.st_dev, st.st_ino)

    def _check_replaceable(self, folder: Path) -> None:
        """Refuse unless ``folder`` is a litevggt result holding nothing but its manifest's files."""
        manifest = _result_manifest(folder)
        if manifest is None:
            raise UserError(f"output folder {str(self.out)!r} holds files that are not a litevggt result (no {RESULT_MARKER} "
                            "with the list of files litevggt wrote); --overwrite replaces only earlier results: pick "
                            "another --out")
        foreign = _foreign_entries(folder, manifest)
        if foreign:
            raise UserError(f"output folder {str(self.out)!r} holds {len(foreign)} file(s) that its litevggt result did "
                            f"not write ({_shown(foreign)}); --overwrite replaces only a result's own files: move them "
                            "out or pick another --out")

    def check_inputs(self, paths: Sequence[Path | str | None], what: str = "the input") -> None:
        """Refuse the run if any of ``paths`` is --out or lies in it (a commit would remove it).

        Called before inference with every path the user named: INPUT itself, each file it lists,
        --ckpt and --config when they are files or folders. Paths are compared after resolving
        symbolic links, so a link into --out is caught as well.
        """
        for p in paths:
            if p is None:
                continue
            p = Path(p)
            if not p.exists() and not p.is_symlink():
                continue  # not a path (a preset name, a hub id): nothing a commit could remove
            real = p.resolve()
            if real == self.path or self.path in real.parents:
                raise UserError(f"--out {str(self.out)!r} contains {what} {str(p)!r}, which replacing the results "
                                "would delete; choose a folder outside the inputs")

    def prepare(self, need_bytes: int) -> None:
        """Create the staging folder, probe that the results can be written and swapped in, check free space."""
        parent = self.path.parent
        try:
            p = parent
            while not p.exists() and p != p.parent:
                self.created_parents.append(p)
                p = p.parent
            parent.mkdir(parents=True, exist_ok=True)
            remove_stale_staging(parent)
            self.staging = _make_sibling(self.path, "new")
            self.staging_name = str(self.staging)
            # the replaced folder's permissions, applied at the commit (a read-only one must still be written
            # into first); a new folder keeps the umask's default
            self.mode = stat.S_IMODE(self.path.stat().st_mode) if self.path.is_dir() else None
            probe = self.staging / ".probe"
            probe.write_bytes(b"0" * 4096)
            probe.unlink()
            if self.path.exists():  # an immutable or foreign-owned folder cannot be swapped: find out now
                moved = _sibling_name(self.path, "probe")
                with _signals_blocked():
                    os.rename(self.path, moved)
                    os.rename(moved, self.path)
        except OSError as e:
            self.abort()
            where = e.filename or self.out
            why = e.strerror or str(e)
            if e.errno == errno.EBUSY:
                why = "the folder is in use (a mount point or another process's working folder) and cannot be replaced"
            raise UserError(f"cannot write the results to --out {str(self.out)!r}: {why} ({where})") from e
        free = shutil.disk_usage(self.staging).free
        if need_bytes > free:
            self.abort()
            raise UserError(f"the results need about {need_bytes / 2**20:.0f} MiB but only {free / 2**20:.0f} MiB are free "
                            f"at {str(parent)!r}; free some space, choose another --out, or use --max-frames")

    def _unclaimed(self, why: str) -> UserError:
        """Keep the finished staging folder as a visible sibling and say where it is (nothing is replaced)."""
        assert self.staging is not None
        stamp = time.strftime("%Y%m%d-%H%M%S")
        for _ in range(100):
            keep = self.path.with_name(f"{self.path.name}.unclaimed-{stamp}-{secrets.token_hex(2)}")
            try:
                os.rename(self.staging, keep)  # a new name: fails rather than replaces if taken
                break
            except OSError as e:
                if e.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                    raise
        else:
            keep = self.staging
        self.staging = None
        return UserError(f"{why}; nothing was replaced, and this run's complete result is in {str(keep)!r}")

    def commit(self) -> None:
        assert self.staging is not None
        if self.mode is not None:
            os.chmod(self.staging, self.mode)
        if not self.had_previous:
            with _signals_blocked():
                self.committed = _rename_unless_taken(self.staging, self.path)
            if not self.committed:
                raise self._unclaimed(f"--out {str(self.out)!r} was created by another process while this run was "
                                      "computing (another run's result, or a folder of yours)")
            self.staging = None
            return
        # --overwrite: the folder must still be the result checked at the start, holding only its own files
        try:
            st = self.path.stat()
            same = (st.st_dev, st.st_ino) == self.identity
        except OSError:
            same = False
        if not same:
            raise self._unclaimed(f"the result in --out {str(self.out)!r} was replaced or removed by another process "
                                  "while this run was computing")
        backup = _sibling_name(self.path, "old")
        with _signals_blocked():
            os.rename(self.path, backup)  # no other process reaches it by its name now
            try:
                self._check_replaceable(backup)  # a file added during the run stays the user's
            except UserError:
                os.rename(backup, self.path)
                raise self._unclaimed(f"files were added to --out {str(self.out)!r} during the run") from None
            self.committed = _rename_unless_taken(self.staging, self.path)
        if not self.committed:
            raise self._unclaimed(f"--out {str(self.out)!r} was created by another process during the swap; the "
                                  f"previous result is in {str(backup)!r}")
        self.staging = None
        _remove_tree(backup, "the previous results")

    def abort(self) -> None:
        if self.staging is not None:
            staging, self.staging = self.staging, None
            _remove_tree(staging, "an unfinished result folder")
        if not self.committed:
            for p in self.created_parents:  # deepest first; only while empty (never anything of anyone's)
                try:
                    p.rmdir()
                except OSError:
                    break
            self.created_parents = []

    def state(self) -> str:
        if self.committed:
            return f"the new results in {str(self.out)!r} are complete"
        if self.had_previous:
            return f"{str(self.out)!r} still holds the previous results, unchanged"
        return f"nothing was written to {str(self.out)!r}"


def _rename_unless_taken(src: Path, dst: Path) -> bool:
    """``os.rename(src, dst)``, atomic and never over a folder that holds anything (another run's result, a user's
    files) or a file: False when ``dst`` is taken; other failures raise."""
    try:
        os.rename(src, dst)
        return True
    except OSError as e:
        if e.errno not in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR, errno.EISDIR):
            raise
        return False


def _sibling_name(path: Path, kind: str) -> Path:
    """``.NAME.litevggt-KIND-HOST-PID-XXXXXXXX`` next to ``path`` (not created); without NAME when the name would
    be too long for the file system (a legal long ``--out`` name must not fail on its staging folder's name)."""
    tag = f"litevggt-{kind}-{_host_tag()}-{os.getpid()}-{secrets.token_hex(4)}"
    name = f".{path.name}.{tag}"
    try:
        limit = os.pathconf(path.parent if path.parent.exists() else "/", "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = 255
    return path.with_name(name if len(os.fsencode(name)) <= limit else f".{tag}")


def _make_sibling(path: Path, kind: str) -> Path:
    """A new empty folder `_sibling_name` next to ``path``, created with the umask's mode
    (``tempfile.mkdtemp`` would make it 0700, narrowing the result folder's permissions)."""
    for _ in range(100):
        cand = _sibling_name(path, kind)
        try:
            os.mkdir(cand, 0o777)
            return cand
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, f"no free name for a {kind} folder next to {path}")


def _remove_tree(path: Path, what: str) -> None:
    """Remove a folder of ours; a failure is reported (with the folder's name), never silently left behind."""
    try:
        shutil.rmtree(path)
    except OSError as e:
        logger.warning("could not remove %s at %s (%s); remove it by hand", what, path, e.strerror or e)


@contextlib.contextmanager
def _signals_blocked():
    """Hold SIGINT/SIGTERM for a few renames (delivered right after), where the platform allows."""
    sigs = {signal.SIGINT, signal.SIGTERM}
    can = hasattr(signal, "pthread_sigmask")
    if can:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        if can:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def output_bytes(S: int, H: int, W: int, conf_threshold: float, sparse_per_frame: int) -> int:
    """Upper estimate of what `write_outputs` writes for S frames of H x W (for the free-space check)."""
    px = S * H * W
    maps = px * (4 + 4 + 2 + 1) + S * 1024  # depth .npy, conf .npy, 16-bit preview, JPEG input, sidecar JSON
    dense = int(px * (1 - conf_threshold / 100)) * 15 + 1024  # PLY: xyz float32 + rgb
    sparse = S * sparse_per_frame * 64 + S * 512  # binary COLMAP: point record + track, image records
    return int(1.1 * (maps + dense + sparse)) + (1 << 20)


# ---------------------------------------------------------------------------------------- reconstruct
def reconstruct(args: argparse.Namespace, ctx: RunContext | None = None) -> dict:
    """Check everything that can be checked, run the model, write the result set (see docs/command-line.md)."""
    import torch

    from . import __version__
    from .merge import MergeConfig
    from .models.vggt import autocast_for
    from .utils.geometry import pose_encoding_to_extri_intri
    from .utils.images import MixedSizesError, load_and_preprocess_images
    from .weights import is_shipped

    from tqdm import tqdm

    ctx = ctx or RunContext()
    t_start = time.perf_counter()
    # 1. flags, output folder, configuration and checkpoint source: no image is read yet
    from .distributed.launch import parallel_from_env

    par = ctx.parallel = parallel_from_env(args.device)  # torchrun: frames sharded, rank 0 writes; else None
    results = ResultDir(Path(args.out), args.overwrite) if par is None else \
        par.results(lambda: ResultDir(Path(args.out), args.overwrite))
    ckpt, cfg = resolve_model(args)
    have_ckpt = ckpt is not None
    # nothing the user named may lie in what a commit replaces (checked again for the listed images below)
    results.check_inputs([args.input], "INPUT")
    results.check_inputs([args.ckpt], "the --ckpt")
    results.check_inputs([args.config], "the --config")
    args.resolution = args.resolution or cfg.img_size
    if args.no_points_head:
        cfg = cfg.replace(enable_point=False)
    cfg = cfg.replace(enable_track=False)  # the track head's keys are checked, then dropped, at load
    if not (cfg.enable_camera and cfg.enable_depth):
        raise UserError("reconstruct needs the camera and depth heads; the configuration disables "
                        + ("the camera head" if not cfg.enable_camera else "the depth head"))
    device = pick_device(args.device) if par is None else par.device
    ba_options = _check_extras(args)
    merge = {"ga": MergeConfig(), "naive": MergeConfig.naive(), "none": MergeConfig.none()}[args.merge]
    precision = "autocast" if device.type == "cuda" else "fp32"  # what step 5 runs

    with tempfile.TemporaryDirectory(prefix="litevggt-") as tmp:
        # 2. inputs: names and count, and the first image's size
        plan = plan_frames(args.input, args.stride, args.max_frames)
        results.check_inputs(plan.paths, "the input image")
        S = plan.count
        if plan.first_hw is not None and S:
            H, W = (args.resolution, args.resolution) if args.pad_mixed else \
                processed_hw(plan.first_hw, args.resolution, mode=args.preprocess)
            _plan_memory(cfg, merge, S if par is None else par.share(S), H, W, device, precision, args.low_memory,
                         weights_loaded=False)
            need = output_bytes(S, H, W, args.conf_threshold, args.sparse_points_per_frame)
        else:
            need = 1 << 20
        results.prepare(need)
        ctx.results = results
        if par is not None:
            par.checkpoint()  # rank 0's output folder is ready (or its failure ends every rank here)
        try:
            # 3. the model: checkpoint read and checked (keys, shapes, finiteness) before any image is loaded
            bar = tqdm(total=4, desc="reconstruct", unit="stage", leave=False,
                       disable=True if args.quiet else None)  # None: only on a terminal
            t0 = time.perf_counter()
            model = build_model(cfg, merge, ckpt, device, args.fp8)
            attention = _set_attention(model, args.attention)
            from .quant import fp8_backend
            fp8_used = fp8_backend(model)
            ba_run = None
            if ba_options is not None:
                from .ba import BARun
                ba_run = BARun(model, cfg, ckpt, ba_options)
            timing = {"model_s": time.perf_counter() - t0}
            bar.set_postfix_str("model ready")
            bar.update()
            # 4. images
            t0 = time.perf_counter()
            paths = plan.paths if plan.video is None else \
                extract_video_frames(plan.video, args.stride, args.max_frames, Path(tmp) / "video")
            try:  # crop mode without --pad-mixed: refused by name, before padding (and its warning)
                images, infos = load_and_preprocess_images(
                    paths if par is None else paths[par.frames(len(paths))], mode=args.preprocess,
                    target_size=args.resolution, return_info=True,
                    mixed="pad" if args.pad_mixed or args.preprocess == "pad" or par is not None else "refuse")
            except MixedSizesError as e:
                raise UserError(f"{e}; pass --pad-mixed to pad them to one size (white borders, as upstream) or use "
                                "images from one camera") from None
            if par is not None:  # every rank read its frames: every rank's infos, for the checks and the export
                infos = [i for part in par.checkpoint(infos) for i in part]
            distinct = sorted({tuple(i.content_hw) for i in infos})  # pad mode pads every image to a square
            if len(distinct) > 1 and args.preprocess == "crop" and not args.pad_mixed:
                raise UserError(f"the {len(paths)} images have {len(distinct)} different sizes after resizing "
                                f"({', '.join(f'{h}x{w}' for h, w in distinct[:4])}); pass --pad-mixed to pad them to "
                                "one size (white borders, as upstream) or use images from one camera")
            S, _, H, W = images.shape
            # exact sizes now; still before the run
            mem = _plan_memory(cfg, merge, S, H, W, device, precision, args.low_memory, weights_loaded=True)
            if mem.low_memory is not None:
                model.enable_low_memory(mem.low_memory)
            logger.info("memory: %s%s", "low-memory mode, " if mem.low_memory is not None else "", mem.describe())
            estimate = float("nan")
            if device.type == "cpu":  # a CPU run can take minutes: say so before it starts
                estimate = _log_cpu_time(cfg, merge, attention, S, H, W)
            timing["load_s"] = time.perf_counter() - t0
            bar.set_postfix_str(f"loaded {S} images")
            bar.update()
            if ba_run is not None:
                try:
                    ba_run.prepare((H, W))
                except ValueError as e:
                    raise UserError(f"--ba: {e}; use --ba-tracker opencv or a larger --resolution") from e
            # 5. inference
            t0 = time.perf_counter()
            if device.type == "cuda":
                torch.cuda.reset_peak_memory_stats(device)
            with torch.inference_mode(), autocast_for(device), _still_running(estimate), \
                    (ba_run.tracking(images) if ba_run else contextlib.nullcontext()) as query_points:
                if par is None:
                    pred = model(images.to(device), query_points=query_points)  # query points: --ba's track head
                else:  # this rank's frames; the whole scene's predictions and images on rank 0, None elsewhere
                    pred = par.predict(model, images.to(device), query_points)
            if par is not None:
                if not par.is_main:
                    return par.finish()  # rank 0 writes; its commit (or failure) ends this rank
                images, S = pred["images"][0], pred["images"].shape[1]
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            timing["inference_s"] = time.perf_counter() - t0
            bar.set_postfix_str("inference done")
            bar.update()
            stats = model.last_merge_stats if par is None else par.stats
            names = [p.name for p in paths]
            _check_fov(pred["pose_enc"][0], names)
            # 6. export into the staging folder, then swap it in
            t0 = time.perf_counter()
            # float64 so that the rotations are orthonormal to ~1e-15 (COLMAP stores quaternions)
            extr, intr = pose_encoding_to_extri_intri(pred["pose_enc"].double().cpu(), (H, W))
            result = {
                "images": images.permute(0, 2, 3, 1).numpy(),  # [S, H, W, 3]
                "extrinsics": extr[0].numpy(), "intrinsics": intr[0].numpy(),
                "depth": pred["depth"][0, ..., 0].float().cpu().numpy(),
                "depth_conf": pred["depth_conf"][0].float().cpu().numpy(),
            }
            ba = None
            if ba_run is not None:
                t1 = time.perf_counter()
                if args.ba_shared_camera == "auto":
                    ba_run.options = replace(ba_run.options, shared_camera=len({i.original_hw for i in infos}) == 1)
                ba = ba_run.refine(result["images"], result["extrinsics"], result["intrinsics"], pred)
                result["extrinsics"], result["intrinsics"] = ba.extrinsics, ba.intrinsics
                timing["ba_s"] = time.perf_counter() - t1
            exported = write_outputs(results.staging, result, names, infos, args, ba=ba)
            timing["export_s"] = time.perf_counter() - t0
            timing["total_s"] = time.perf_counter() - t_start
            bar.update()
            bar.close()
            summary = {
                "litevggt_version": __version__, "torch_version": torch.__version__,
                "input": {"source": str(args.input), "frames": S, "names": names,
                          "colmap_names": exported["colmap_names"], "image_hw": [H, W],
                          "original_hw": [list(i.original_hw) for i in infos]},
                "model": {"checkpoint": ckpt, "random_weights": not have_ckpt, "config": args.config or
                          (ckpt if is_shipped(ckpt) else "vggt-1b"), "device": str(device),
                          "checkpoint_notes": getattr(getattr(model, "_checkpoint_report", None), "notes", list)()},
                "merge": {"method": merge.method, "config": dict(merge.__dict__)},
                "attention": None if attention is None else {"method": args.attention, "config": dict(attention.__dict__)},
                "fp8": fp8_used,
                "cameras": args.cameras,
                "points": {"dense": exported["dense_points"], "sparse": exported["sparse_points"],
                           "sparse_per_frame_budget": args.sparse_points_per_frame,
                           "conf_threshold": args.conf_threshold},
                "colmap_format": args.colmap_format,
                "ba": _ba_summary(ba),
                "glb": exported.get("glb"),
                "timing_s": timing,
                "peak_memory_mib": _peak_memory_mib(device),
                "memory_plan": mem.to_dict(),
                "tokens": stats.to_dict() if stats is not None else None,
                "files": sorted(str(p.relative_to(results.staging)) for p in results.staging.rglob("*") if p.is_file())
                + [RESULT_MARKER],
            }
            _atomic_json(results.staging / RESULT_MARKER, summary)
            results.commit()
            if par is not None:
                par.checkpoint()  # the other ranks wait for the commit
        finally:
            results.abort()  # no-op after commit
    return summary


#: ``reconstruct --attention``: dense, or one of the peers' methods (litevggt.merge.methods.ATTENTION_METHODS)
ATTENTION_CHOICES = ("dense", "block-sparse", "avggt", "httm")


def _set_attention(model, name: str):
    """``--attention NAME`` on the model (litevggt.engine.set_global_attention): the method, or None for dense;
    a combination the method refuses (e.g. AVGGT with --merge ga) becomes one line."""
    if name == "dense":
        return None
    from .engine import set_global_attention
    from .merge.methods import ATTENTION_METHODS

    method = ATTENTION_METHODS[name]()
    try:
        set_global_attention(model, method)
    except ValueError as e:
        hint = " (on the command line: --merge none)" if "token merging" in str(e) else ""
        raise UserError(f"--attention {name}: {e}{hint}") from e
    return model.aggregator.attention


#: seconds between the "still computing" lines of a long inference
HEARTBEAT_S = 30.0


@contextlib.contextmanager
def _still_running(estimate_s: float, every_s: float = HEARTBEAT_S):
    """Log "still computing (elapsed of ~estimate)" every ``every_s`` while the block runs, when the estimate says
    it takes longer than that (a long CPU forward shows no other sign of life)."""
    import threading

    if not estimate_s > every_s:  # NaN (no estimate) or short
        yield
        return
    done = threading.Event()
    t0 = time.perf_counter()

    def beat() -> None:
        while not done.wait(every_s):
            logger.warning("still computing: %.0f s of about %.0f s estimated", time.perf_counter() - t0, estimate_s)

    thread = threading.Thread(target=beat, name="litevggt-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()


def _log_cpu_time(cfg, merge, attention, S: int, H: int, W: int) -> float:
    """Log the cost model's estimate of the forward on this CPU (litevggt.costs at its CPU rates); returns seconds."""
    from .costs import MachineRates, forward_cost

    try:
        seconds = forward_cost(cfg, S, H, W, None if merge.method == "none" else merge, attention=attention).time(
            MachineRates())
    except (ValueError, TypeError):  # a method the cost model does not cover: no estimate rather than a wrong one
        return float("nan")
    text = f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"
    (logger.warning if seconds > 60 else logger.info)(
        "estimated inference time on this CPU: about %s for %d frames of %dx%d (litevggt.costs at %.0f GFLOP/s; "
        "this machine may differ)", text, S, H, W, MachineRates().matmul_flops / 1e9)
    return seconds


def _plan_memory(cfg, merge, S: int, H: int, W: int, device, precision: str, mode: str, weights_loaded: bool):
    """`litevggt.costs.choose` for this run's device; a refusal becomes a UserError."""
    from .costs import InsufficientMemory, choose

    try:
        return choose(cfg, S, H, W, None if merge.method == "none" else merge, available_memory(device), mode,
                      precision=precision, include_weights=not weights_loaded, on_cpu=device.type == "cpu",
                      where=str(device))
    except InsufficientMemory as e:
        raise UserError(f"{e}. Use --max-frames, --stride or a lower --resolution") from None


def _check_extras(args: argparse.Namespace):
    """Refuse --ba / --glb before anything runs when their optional packages are missing; --ba's options."""
    if getattr(args, "glb", False):
        from .io.glb import require_trimesh
        try:
            require_trimesh()
        except ImportError as e:
            raise UserError(f"--glb: {e}") from e
    if not getattr(args, "ba", False):
        return None
    from .ba import BAOptions, require_pycolmap
    try:
        require_pycolmap()
    except ImportError as e:
        raise UserError(f"--ba: {e}") from e
    return BAOptions(query_frames=args.ba_query_frames, keypoints_per_frame=args.ba_keypoints,
                     detector=args.ba_detector, tracker=args.ba_tracker, max_reproj_error=args.ba_max_error,
                     refine_focal_length=args.ba_refine_focal, shared_camera=args.ba_shared_camera == "on")


def _ba_summary(ba) -> dict | None:
    """summary.json's "ba": tracks used, reprojection error before/after, time, options."""
    if ba is None:
        return None
    return {"points": int(len(ba.points)), **ba.stats}


def _check_fov(pose_enc, names: list[str]) -> None:
    """Refuse cameras with a non-positive or non-finite field of view (infinite focal), naming the frames."""
    import torch

    fov = pose_enc[..., 7:9].float().cpu()  # [S, 2] (fov_h, fov_w)
    bad = (~torch.isfinite(fov) | (fov <= 0)).any(-1).nonzero().flatten().tolist()
    if bad:
        shown = ", ".join(f"{names[i]!r} (fov {fov[i, 0]:.3g}, {fov[i, 1]:.3g} rad)" for i in bad[:4])
        raise UserError(f"the model predicted a field of view <= 0 or not finite for {len(bad)} of {len(names)} frames "
                        f"({shown}{', ...' if len(bad) > 4 else ''}): their focal length would be infinite. The "
                        "checkpoint does not fit these images (or has random weights)")


DEFAULT_MODEL = "micro"  # shipped with the package; used when neither --ckpt nor --config is given


def resolve_model(args: argparse.Namespace):
    """(checkpoint or None for random weights, VGGTConfig) of a run, checked before anything is loaded.

    No ``--ckpt`` and no ``--config``: the shipped micro model (trained on synthetic rooms). ``--config``
    without ``--ckpt``: random weights of that architecture (for tests and pipelines).
    """
    from .checkpoint import CheckpointError, resolve_source
    from .weights import is_shipped, shipped_config

    ckpt = args.ckpt
    if ckpt is None and args.config is None:
        ckpt = DEFAULT_MODEL
    if ckpt is not None:
        try:
            resolve_source(ckpt)
        except CheckpointError as e:
            raise UserError(str(e)) from e
    if is_shipped(ckpt) and args.config is None:
        return ckpt, shipped_config(ckpt)
    if ckpt is not None and args.config is None:  # the checkpoint's own config.json (or NAME.json), when it has one
        from .checkpoint import config_beside, config_from_json

        try:
            beside = config_beside(ckpt)
            cfg = config_from_json(beside) if beside is not None else None
        except CheckpointError as e:
            raise UserError(str(e)) from e
        if cfg is not None:
            logger.info("architecture from %s", beside)
            return ckpt, cfg
    return ckpt, load_config(args.config, ckpt is not None)


def build_model(cfg, merge, ckpt: str | None, device, fp8: str):
    """LiteVGGT from a checkpoint (strict; disabled heads dropped after a check) or the random demo model,
    through `litevggt.load`; every error it raises becomes one line."""
    from .checkpoint import CheckpointError
    from .lite import load
    from .testing import set_constant_fov

    if ckpt == DEFAULT_MODEL and not Path(ckpt).exists():
        logger.warning("no --ckpt: using the shipped micro model (%s), trained on synthetic rooms at 112 px; for "
                       "real photos use --ckpt %s (needs internet or a downloaded model.pt: "
                       "https://huggingface.co/%s/resolve/main/model.pt)", DEFAULT_MODEL, DEFAULT_CKPT, DEFAULT_CKPT)
    if ckpt is None:
        logger.warning("--config without --ckpt: using RANDOM weights (field of view fixed at 1 rad); the geometry is "
                       "meaningless. Get the real model with --ckpt %s (needs internet or a downloaded model.pt: "
                       "https://huggingface.co/%s/resolve/main/model.pt)", DEFAULT_CKPT, DEFAULT_CKPT)
    try:
        model = load(ckpt, merge=merge, config=cfg, fp8=fp8, device=device, seed=0 if ckpt is None else None)
    except CheckpointError as e:
        msg = str(e)
        if "point_head" in msg and "missing keys" in msg and cfg.enable_point:
            msg += " (a checkpoint without the point head loads with --no-points-head)"
        raise UserError(msg) from e
    except (ImportError, ValueError) as e:
        raise UserError(f"--fp8 {fp8}: {e}" if fp8 != "off" else str(e)) from e
    return (set_constant_fov(model) if ckpt is None else model).eval()


def _peak_memory_mib(device) -> float:
    import resource

    import torch
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _atomic_json(path: Path, data: Any) -> None:
    from .io import atomic_write

    with atomic_write(path, "w") as f:
        f.write(json.dumps(data, indent=1, default=str))


def write_outputs(out: Path, r: dict, names: list[str], infos: Sequence[Any], args: argparse.Namespace,
                  ba=None) -> dict:
    """points.ply, sparse/0 (COLMAP), cameras.json, depth/, images/ (and scene.glb) into `out`, atomically.

    With ``ba`` (a `litevggt.ba.BAResult`), the COLMAP model holds its triangulated points with
    their observations (and one shared camera when it adjusted one); the cameras in ``r`` are its refined ones.

    Cameras are written for the original photos (``--cameras original``, the default: the resize,
    crop and padding undone, so COLMAP / gsplat / nerfstudio can use the photos as they are) or for
    the model's input (``--cameras model``); cameras.json records both, the photo region the model
    saw, and the original file names (COLMAP's are sanitised: no whitespace, unique).
    """
    import numpy as np

    from .io import (ColmapTracks, colmap_image_names, points_from_depth, write_cameras_json, write_colmap_model,
                     write_depth, write_input_images, write_ply)

    colors_src = (np.clip(r["images"], 0, 1) * 255).round().astype(np.uint8)
    E, K_model = r["extrinsics"], r["intrinsics"]
    S, H, W = r["depth"].shape
    depth = r["depth"].copy()  # for the points: the white borders of pad mode and --pad-mixed are not the scene
    for i, info in enumerate(infos):
        content = np.zeros((H, W), dtype=bool)
        content[info.pad_top:info.pad_top + info.content_hw[0], info.pad_left:info.pad_left + info.content_hw[1]] = True
        depth[i][~content] = np.nan
    pts, cols = points_from_depth(depth, E, K_model, colors_src, conf=r["depth_conf"],
                                  conf_threshold=args.conf_threshold)
    write_ply(out / "points.ply", pts, cols)
    sp, sc = points_from_depth(depth, E, K_model, colors_src, conf=r["depth_conf"],
                               conf_threshold=args.conf_threshold, max_points_per_frame=args.sparse_points_per_frame)
    tracks = errors = None
    shared = ba is not None and ba.applied and ba.stats["options"]["shared_camera"]
    colmap_names = colmap_image_names(names)
    K_orig = np.stack([info.intrinsics_to_original(K_model[i]) for i, info in enumerate(infos)])  # [S, 3, 3]
    orig_hw = np.array([info.original_hw for info in infos])  # [S, 2]
    if args.cameras == "original":
        K_out, hw_out = K_orig, orig_hw
    else:
        K_out, hw_out = K_model, np.array([[H, W]] * S)
    if ba is not None and len(ba.points):  # the bundle-adjusted points, with their observations
        xy = ba.xy.copy()
        if args.cameras == "original":
            for i, info in enumerate(infos):  # per frame: model pixels -> original pixels
                xy[ba.frame_index == i] = info.processed_to_original(ba.xy[ba.frame_index == i])
        sp, sc, errors = ba.points, ba.colors, ba.errors
        tracks = ColmapTracks(ba.point_index, ba.frame_index, xy)
    if shared:  # equal up to rounding after the per-frame conversion to the original photos
        K_out = np.broadcast_to(K_out.mean(0), K_out.shape).copy()
    write_colmap_model(out / "sparse" / "0", E, K_out, hw_out, colmap_names, sp, sc, tracks=tracks, errors=errors,
                       binary=args.colmap_format == "bin", shared_camera=shared and len({tuple(h) for h in hw_out}) == 1)
    extra = [{"original_name": names[i], "colmap_name": colmap_names[i],
              "original_hw": [int(v) for v in orig_hw[i]], "original_intrinsics": K_orig[i].tolist(),
              "model_hw": [H, W], "model_intrinsics": K_model[i].tolist(),
              "model_region": list(info.original_region())} for i, info in enumerate(infos)]
    meta = {"cameras_for": args.cameras,
            "model_region": "x0, y0, x1, y1: the part of the original photo the model saw (pixel edges)",
            "depth_maps": "depth/ and conf/ are at the model's resolution (model_hw): use model_intrinsics with them"}
    write_cameras_json(out / "cameras.json", E, K_out, names, hw_out, frame_extra=extra, meta=meta)
    write_depth(out, names, r["depth"], r["depth_conf"])  # depth/NAME.npy + .png, conf/NAME.npy
    write_input_images(out, names, colors_src)  # images/NAME.jpg: what the model saw (for litevggt view)
    glb = None
    if getattr(args, "glb", False):
        from .io.glb import write_glb
        glb = write_glb(out / "scene.glb", pts, cols, E, K_model, (H, W), max_points=args.glb_max_points)
    return {"colmap_names": colmap_names, "dense_points": int(len(pts)), "sparse_points": int(len(sp)), "glb": glb}


# ---------------------------------------------------------------------------------------- demo / info
def demo(args: argparse.Namespace, ctx: RunContext | None = None) -> dict:
    from .data.synthetic import render_scene, write_image_folder

    ResultDir(Path(args.out), args.overwrite)  # refuse a taken folder before rendering
    _, cfg = resolve_model(args)
    res = args.resolution or cfg.img_size
    scene_dir = Path(tempfile.mkdtemp(prefix="litevggt-demo-"))
    try:
        logger.info("rendering the bundled default scene (%d frames, textured room)", args.frames)
        scene = render_scene(num_frames=args.frames, height=res * 3 // 4 // 14 * 14,
                             width=res, trajectory="orbit", seed=0)
        write_image_folder(scene, scene_dir)
        ns = argparse.Namespace(**vars(args))
        ns.input = str(scene_dir / "frame_*.png")  # only the frames, not the ground-truth files beside them
        for k, v in dict(stride=1, max_frames=None, merge="ga", attention="dense", fp8="off", no_points_head=False,
                         pad_mixed=False, preprocess="crop", low_memory="auto").items():
            if not hasattr(ns, k):
                setattr(ns, k, v)
        ns.resolution = res
        summary = reconstruct(ns, ctx)
        summary["demo_accuracy"] = demo_accuracy(Path(args.out), scene)
        return summary
    finally:
        shutil.rmtree(scene_dir, ignore_errors=True)


def demo_accuracy(out: Path, scene) -> dict:
    """The demo's reconstruction against the rendered scene's exact ground truth (logged and returned)."""
    import numpy as np

    from .eval import metrics as M
    from .io import read_cameras_json

    cams = read_cameras_json(out / "cameras.json")
    gt = scene.depth.double().numpy()  # [S, H, W]
    absrel, const = [], []
    for i, name in enumerate(scene.names):
        d = np.load(out / "depth" / f"{Path(name).stem}.npy").astype(np.float64)
        v = (gt[i] > 0) & np.isfinite(d) & (d > 0)
        s = np.median(gt[i][v]) / np.median(d[v])
        absrel.append(float(np.mean(np.abs(s * d[v] - gt[i][v]) / gt[i][v])))
        const.append(float(np.mean(np.abs(np.median(gt[i][v]) - gt[i][v]) / gt[i][v])))
    r, _ = M.relative_pose_errors(cams["camera_from_world"][:, :3], scene.extrinsics.double().numpy())
    acc = {"depth_absrel": float(np.mean(absrel)), "constant_depth_absrel": float(np.mean(const)),
           "rotation_error_deg_mean": float(np.mean(r)), "rra15": float(np.mean(r < 15))}
    logger.warning("demo accuracy against the exact ground truth: depth AbsRel %.3f (a constant depth per frame: "
                   "%.3f), relative rotation error %.1f deg (mean over %d pairs)", acc["depth_absrel"],
                   acc["constant_depth_absrel"], acc["rotation_error_deg_mean"], len(r))
    return acc


def describe_checkpoint(source: str, config: str | None = None, no_points_head: bool = False) -> dict:
    """What `litevggt info` prints: layout, dtypes, non-finite entries, the matching architecture, and
    whether ``reconstruct`` accepts it (the same checks, in the same code, as ``reconstruct`` runs)."""
    import torch

    from .checkpoint import (HEAD_FLAGS, CheckpointError, check_compatible, check_finite, drop_disabled_heads,
                             filter_checkpoint, read_checkpoint, tensor_summary)
    from .config import VGGTConfig
    from .lite import VGGT

    raw = read_checkpoint(source)
    sd, report = filter_checkpoint(raw)
    res: dict[str, Any] = {"checkpoint": str(source), "entries": len(raw),
                           "parameters": sum(v.numel() for v in sd.values()), "layout": report.layout,
                           "notes": report.notes(), **tensor_summary(sd)}
    cam = sd.get("aggregator.camera_token")
    res["embed_dim"] = int(cam.shape[-1]) if cam is not None else None
    res["depth"] = len({k.split(".")[2] for k in sd if k.startswith("aggregator.frame_blocks.")})
    heads = sorted({k.split(".")[0] for k in sd if k.split(".")[0] in HEAD_FLAGS})
    res["heads"] = heads
    candidates = [(config, load_config(config, True))] if config else [(n, VGGTConfig.preset(n)) for n in ("vggt-1b", "tiny")]
    res["architecture"] = "unknown (matches neither the vggt-1b nor the tiny preset)" if not config else \
        f"does not match --config {config}"
    errors = []
    for name, base in candidates:
        cfg = base.replace(**{flag: h in heads for h, flag in HEAD_FLAGS.items()})
        with torch.device("meta"):
            m = VGGT(cfg)
        try:
            check_compatible(m, sd, strict=True)
        except CheckpointError as e:
            errors.append(f"{name}: {e}")
            continue
        res["architecture"] = name
        res["missing_keys"], res["unexpected_keys"] = [], []
        # exactly reconstruct's load path: disabled heads dropped after a check, strict keys, finiteness
        rcfg = base.replace(enable_track=False, enable_point=base.enable_point and not no_points_head)
        with torch.device("meta"):
            rm = VGGT(rcfg)
        try:
            if not (rcfg.enable_camera and rcfg.enable_depth):
                raise CheckpointError("reconstruct needs the camera and depth heads")
            kept, dropped = drop_disabled_heads(rm, sd)
            check_compatible(rm, kept, strict=True)
            if res["non_finite"]:  # tensor_summary already scanned every entry; the same check and message
                check_finite(kept)
            res["reconstruct"] = {"accepted": True, "dropped_heads": dropped}
        except CheckpointError as e:
            msg = str(e)
            if "point_head" in msg and not no_points_head:
                msg += " (loads with --no-points-head)"
            res["reconstruct"] = {"accepted": False, "reason": msg}
        break
    else:
        res["reconstruct"] = {"accepted": False, "reason": "; ".join(errors)[:2000]}
    return res


def view(args: argparse.Namespace) -> int:
    """``litevggt view DIR``: serve the folder until Ctrl-C (see `litevggt.viewer`)."""
    try:
        from .viewer import NotAResult, ServeError, serve
        viewer = serve(args.dir, host=args.host, port=args.port, max_points=args.max_points)
    except (ImportError, NotAResult, ServeError) as e:
        raise UserError(str(e)) from e
    print(f"litevggt view: serving {args.dir} at {viewer.url} (Ctrl-C to stop)", flush=True)
    try:
        viewer.wait()
    finally:
        viewer.stop()
    return 0


def info(args: argparse.Namespace) -> dict:
    from .checkpoint import CheckpointError

    try:
        res = describe_checkpoint(args.ckpt, args.config, args.no_points_head)
    except CheckpointError as e:
        raise UserError(str(e)) from e
    print(json.dumps(res, indent=1))
    if not res["reconstruct"]["accepted"]:  # a check command: its exit code is the verdict
        print(f"litevggt info: reconstruct would refuse {args.ckpt!r}: {res['reconstruct']['reason']}", file=sys.stderr)
    return res


# ---------------------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    # --verbose/--quiet/--debug are accepted before and after the subcommand (SUPPRESS keeps the
    # subcommand's parser from resetting a flag given before it).
    glob = OneLineParser(add_help=False)
    glob.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="debug logging")
    glob.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress output")
    glob.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    ap = OneLineParser(prog="litevggt", parents=[glob],
                                 description="Fast VGGT reconstruction with LiteVGGT token merging.")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--out", required=True, help="output folder (written as a whole: see --overwrite)")
        p.add_argument("--ckpt", help=f"checkpoint file, hub-style folder or Hugging Face repo id (e.g. {DEFAULT_CKPT}); "
                       "or a shipped name (micro, micro-lite); without it and without --config: the shipped micro model")
        p.add_argument("--config", help="vggt-1b | tiny | a VGGTConfig JSON | an upstream tiny_config.json")
        p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda", "mps"])
        p.add_argument("--conf-threshold", type=_percentile, default=50.0,
                       help="drop this percentile (0 <= P < 100) of lowest-confidence depth pixels from the points")
        p.add_argument("--resolution", type=_resolution, default=None,
                       help="image width fed to the model (multiple of 14; default: the model's own, 518 for VGGT-1B)")
        p.add_argument("--cameras", default="original", choices=["original", "model"],
                       help="write cameras for the original photos (default) or for the model's input images")
        p.add_argument("--colmap-format", default="bin", choices=["bin", "txt"], help="COLMAP model format (default bin)")
        p.add_argument("--sparse-points-per-frame", type=_int_at_least(1), default=2000,
                       help="points per frame in the COLMAP model (after --conf-threshold; default 2000)")
        p.add_argument("--overwrite", action="store_true",
                       help="replace an earlier litevggt result in --out as a whole (other folders are never replaced)")
        b = p.add_argument_group("bundle adjustment (--ba; pip install 'litevggt[ba]'; see litevggt.ba)")
        b.add_argument("--ba", action="store_true", help="refine the cameras with tracks and pycolmap's bundle adjustment")
        b.add_argument("--ba-tracker", default="auto", choices=["auto", "head", "opencv"],
                       help="auto (default): the track head when the checkpoint has trained track-head weights, "
                            "else OpenCV's Lucas-Kanade flow")
        b.add_argument("--ba-query-frames", type=_int_at_least(1), default=4, help="frames to detect keypoints in (4)")
        b.add_argument("--ba-keypoints", type=_int_at_least(1), default=512, help="keypoints per query frame (512)")
        b.add_argument("--ba-detector", default="gftt", choices=["gftt", "sift", "orb"],
                       help="OpenCV detector (gftt: Shi-Tomasi corners)")
        b.add_argument("--ba-max-error", type=_positive_float, default=8.0,
                       help="drop observations farther than this many pixels (model resolution) from their "
                            "triangulated point's projection (8)")
        b.add_argument("--ba-shared-camera", default="auto", choices=["auto", "on", "off"],
                       help="one set of intrinsics for all frames; auto: when all inputs have the same size")
        b.add_argument("--ba-refine-focal", action="store_true", help="also refine the focal lengths")
        g = p.add_argument_group("GLB scene (--glb; pip install 'litevggt[glb]')")
        g.add_argument("--glb", action="store_true", help="also write scene.glb: coloured points and camera frustums")
        g.add_argument("--glb-max-points", type=_int_at_least(1), default=500_000,
                       help="at most this many points in scene.glb (500000)")

    r = sub.add_parser("reconstruct", help="reconstruct a scene from images or a video", parents=[glob])
    r.add_argument("input", help="folder of images, a glob, a text file listing images, or a video")
    common(r)
    r.add_argument("--merge", default="ga", choices=["ga", "naive", "none"])
    r.add_argument("--attention", default="dense", choices=ATTENTION_CHOICES,
                   help="a training-free global-attention method, its paper's defaults (docs/comparison.md): "
                        "block-sparse (composes with --merge ga), avggt or httm (with --merge none)")
    r.add_argument("--fp8", default="off", choices=["auto", "te", "torch", "emulate", "off"])
    r.add_argument("--max-frames", type=_int_at_least(1))
    r.add_argument("--stride", type=_int_at_least(1), default=1)
    r.add_argument("--no-points-head", action="store_true", help="skip the point head (points come from depth)")
    r.add_argument("--low-memory", default="auto", choices=["auto", "on", "off"],
                   help="chunked inference with compact taps (see litevggt.lowmem): auto (default) uses it only "
                        "when the normal forward is predicted not to fit the free memory")
    r.add_argument("--pad-mixed", action="store_true", help="pad images of different aspect ratios to one size")
    r.add_argument("--preprocess", default="crop", choices=["crop", "pad"],
                   help="upstream's preprocessing modes: crop (default; width -> --resolution, taller images "
                        "centre-cropped) or pad (longer side -> --resolution, white borders to a square; the borders "
                        "give no points)")
    d = sub.add_parser("demo", help="reconstruct the bundled default scene", parents=[glob])
    common(d)
    d.add_argument("--frames", type=_int_at_least(1), default=8)
    d.set_defaults(out="demo_out")
    for a in d._actions:
        if a.dest == "out":
            a.required = False
    i = sub.add_parser("info", help="describe a checkpoint and say whether reconstruct accepts it (exit code 0 if "
                       "it does, 1 if not)", parents=[glob])
    i.add_argument("ckpt")
    i.add_argument("--config", help="check against this architecture instead of the presets")
    i.add_argument("--no-points-head", action="store_true", help="check as `reconstruct --no-points-head` would")
    v = sub.add_parser("view", help="serve a reconstruct output folder in the browser (pip install 'litevggt[viewer]')",
                       parents=[glob])
    v.add_argument("dir", help="an output folder of litevggt reconstruct")
    v.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1; 0.0.0.0 for other machines)")
    v.add_argument("--port", type=_port, default=8080, help="port (8080; the next free one if taken)")
    v.add_argument("--max-points", type=_int_at_least(1), default=300_000, help="points sent to the browser (300000)")
    sub.add_parser("bench", help="speed/memory benchmark (see litevggt bench --help)", add_help=False)
    sub.add_parser("eval", help="the paper's evaluations on a dataset folder (see litevggt eval --help)", add_help=False)
    sub.add_parser("train", help="fine-tune or train with merging active (see litevggt train --help)", add_help=False)
    return ap


def _raise_interrupted(signum: int, frame: Any) -> None:
    raise Interrupted(signum)


@contextlib.contextmanager
def _signal_handlers():
    """SIGINT and SIGTERM raise `Interrupted` (so cleanup runs) while a command runs; restored afterwards."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.signal(s, _raise_interrupted) for s in EXIT_SIGNAL}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def main(argv: Sequence[str] | None = None) -> int:
    """``litevggt ...``; returns the exit code. Ctrl-C at any moment (also while torch is being imported,
    before a command's own handlers are in place) ends it with one line and exit code 130."""
    try:
        return _main(argv)
    except KeyboardInterrupt as e:
        return exit_code(e, "litevggt", interrupted="nothing was written")


def _main(argv: Sequence[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "bench":
        from .bench import main as bench_main
        return bench_main(argv[1:])
    if argv and argv[0] == "eval":
        from .eval.runner import main as eval_main
        return eval_main(argv[1:])
    if argv and argv[0] == "train":
        from .train.cli import main as train_main
        return train_main(argv[1:])
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0) if e.code in (0, None) else 2
    for flag in ("verbose", "quiet", "debug"):
        setattr(args, flag, getattr(args, flag, False))
    logging.basicConfig(level=logging.DEBUG if args.verbose else (logging.WARNING if args.quiet else logging.INFO),
                        format="%(levelname)s: %(message)s" if args.verbose else "%(message)s")
    ctx = RunContext()
    try:
        with _signal_handlers():
            if args.command == "reconstruct":
                s = reconstruct(args, ctx)
            elif args.command == "demo":
                s = demo(args, ctx)
            elif args.command == "view":
                return view(args)
            else:  # 0: reconstruct accepts the checkpoint; 1: it would refuse it; 2: unreadable or bad usage
                return 0 if info(args)["reconstruct"]["accepted"] else 1
        if not args.quiet and (ctx.parallel is None or ctx.parallel.is_main):
            t = s["timing_s"]
            print(f"wrote {args.out}: {s['input']['frames']} frames, inference {t['inference_s']:.2f}s, "
                  f"export {t['export_s']:.2f}s; points.ply ({s['points']['dense']} points), sparse/0 "
                  f"({args.colmap_format}, {s['points']['sparse']} points), cameras.json, depth/, summary.json"
                  + (f", scene.glb ({s['glb']['points']} points, {s['glb']['cameras']} cameras)" if s.get("glb") else ""))
            if s.get("ba"):
                b = s["ba"]
                print(f"bundle adjustment ({b['tracker']}): {b['tracks_used']} of {b['tracks']} tracks, reprojection "
                      f"error {b['reproj_error_before_px']['mean']:.3f} -> {b['reproj_error_after_px']['mean']:.3f} px, "
                      f"{b['time_s']:.2f}s" + ("" if b["applied"] else f"; not applied: {b['reason']}"))
        return 0
    except (KeyboardInterrupt, Exception) as e:
        res = ctx.results

        def explain(exc: BaseException, msg: str) -> str:  # the file as it would have been; the state left
            if res is not None and res.staging_name:
                msg = msg.replace(res.staging_name, str(res.out))
            if res is not None and isinstance(exc, OSError) and not isinstance(exc, FileNotFoundError):
                msg += f"; {res.state()}"
            return msg

        left = res.state() if res is not None else f"nothing was written to {args.out!r}" \
            if hasattr(args, "out") else "nothing was written"
        if ctx.parallel is not None:  # torchrun: one line for the job (the first failing rank's), peers quiet
            return ctx.parallel.fail(e, debug=args.debug, usage=(UserError,), interrupted=left, explain=explain)
        return exit_code(e, "litevggt", debug=args.debug, usage=(UserError,), interrupted=left, explain=explain)
    finally:
        if ctx.parallel is not None:
            ctx.parallel.close()
