"""An interactive viewer for a ``reconstruct`` output folder, served with viser (``litevggt view DIR``).

``pip install 'litevggt[viewer]'``. `load_result` reads the folder (``summary.json`` marks it as
litevggt's; ``cameras.json``, ``depth/``, ``conf/`` and ``images/``) into a `ViewerData`: one
world point per depth pixel (a seeded uniform subset of at most ``max_points``) with its confidence,
colour and frame. `serve` starts a viser server showing

- the point cloud, with a **confidence** slider (the percentage of lowest-confidence points hidden,
  starting at the run's ``--conf-threshold``) and a **point size** slider;
- one **camera frustum** per frame, textured with the image the model saw (a checkbox hides them);
- a **frame** selector: all frames, or one frame's points (its frustum highlighted).

The scene is in the reconstruction's world (VGGT's: the first camera's OpenCV frame), with -y as up.
`Viewer` gives access to the server and the scene handles (what the browser test checks).
An older output folder without ``images/`` is shown with grey points and untextured frustums.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["ViewerData", "Viewer", "load_result", "serve", "require_viser", "NotAResult", "ServeError",
           "check_address"]

#: Seconds to wait for the server to listen before giving up (it normally takes well under one).
START_TIMEOUT_S = 20.0


class NotAResult(ValueError):
    """The folder is not an output folder of ``litevggt reconstruct``."""


class ServeError(ValueError):
    """The viewer cannot serve on the requested host and port."""


def check_address(host: str, port: int) -> None:
    """Refuse, with the reason, a port outside 0-65535 or a host that is not an address of this machine.

    viser itself would fail on either in its server thread and never become ready (it tries the next
    1000 ports, catching each error): checked here first, so a mistake ends the command at once.
    """
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ServeError(f"--port must be an integer from 0 to 65535; got {port!r}")
    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise ServeError(f"--host {host!r} is not a valid host name or address ({e})") from e
    errors = []
    for family, kind, proto, _, addr in infos:
        try:
            with socket.socket(family, kind, proto) as sock:
                sock.bind((addr[0], 0, *addr[2:]))  # any free port: only the address is checked here
            return
        except OSError as e:
            errors.append(f"{addr[0]}: {e.strerror or e}")
    raise ServeError(f"--host {host!r} is not an address of this machine ({'; '.join(errors)}); use 127.0.0.1, "
                     "0.0.0.0 (every interface) or one of this machine's addresses")


def _start_server(viser: Any, host: str, port: int, timeout_s: float = START_TIMEOUT_S) -> Any:
    """``viser.ViserServer(host, port)``, or ServeError when it is not listening within ``timeout_s``.

    viser's constructor waits for its server thread without a timeout; a server that fails to bind
    would block forever, so it is constructed in a daemon thread here.
    """
    box: dict = {}

    def build() -> None:
        try:
            box["server"] = viser.ViserServer(host=host, port=port, verbose=False)
        except BaseException as e:  # reported by the caller
            box["error"] = e

    t = threading.Thread(target=build, name="litevggt-viewer-start", daemon=True)
    t.start()
    t.join(timeout_s)
    if "server" in box:
        return box["server"]
    if "error" in box:
        raise ServeError(f"cannot serve on {host}:{port}: {type(box['error']).__name__}: {box['error']}") from box["error"]
    raise ServeError(f"cannot serve on {host}:{port}: the server did not start listening within {timeout_s:.0f} s "
                     f"(ports {port} and above taken or not allowed?)")


def require_viser():
    """Import viser, or raise ImportError with the install hint."""
    try:
        import viser
    except ImportError as e:
        raise ImportError("the viewer needs viser: pip install 'litevggt[viewer]'") from e
    return viser


@dataclass
class ViewerData:
    """A reconstruction, as the viewer shows it.

    Attributes:
        names: ``S`` frame names; images: ``S`` ``[H, W, 3]`` uint8 or None each.
        camera_from_world: ``[S, 4, 4]``; intrinsics: ``[S, 3, 3]`` at ``hw`` (the model's resolution).
        hw: ``(H, W)`` of the depth maps.
        points: ``[M, 3]``; colors: ``[M, 3]`` uint8; conf: ``[M]``; frame: ``[M]`` int.
        conf_threshold: the run's ``--conf-threshold`` (percent), the slider's start.
    """

    names: list
    images: list
    camera_from_world: np.ndarray
    intrinsics: np.ndarray
    hw: tuple
    points: np.ndarray
    colors: np.ndarray
    conf: np.ndarray
    frame: np.ndarray
    conf_threshold: float = 50.0


def load_result(folder, max_points: int = 300_000, seed: int = 0) -> ViewerData:
    """Read a ``reconstruct`` output folder.

    Raises:
        NotAResult: the folder does not exist or is not a litevggt result (one-line message).
    """
    import cv2

    from .io import read_cameras_json, unique_stems
    from .utils.geometry import unproject_depth_map_to_point_map

    folder = Path(folder)
    if not folder.is_dir():
        raise NotAResult(f"{str(folder)!r} is not a folder")
    try:
        summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
        ok = isinstance(summary, dict) and "litevggt_version" in summary
    except (OSError, ValueError):
        ok = False
    if not ok or not (folder / "cameras.json").is_file() or not (folder / "depth").is_dir():
        raise NotAResult(f"{str(folder)!r} is not an output folder of `litevggt reconstruct` (no summary.json, "
                         "cameras.json and depth/ written by litevggt)")
    try:
        cams = read_cameras_json(folder / "cameras.json")
    except ValueError as e:
        raise NotAResult(str(e)) from None
    names = cams["names"]
    extra = cams["frames_extra"]
    stems = unique_stems(names)
    depth, conf, images = [], [], []
    for i, stem in enumerate(stems):  # per frame
        try:
            d = np.load(folder / "depth" / f"{stem}.npy")
        except (OSError, ValueError) as e:
            raise NotAResult(f"{str(folder)!r}: cannot read depth/{stem}.npy ({e})") from None
        c_path = folder / "conf" / f"{stem}.npy"
        depth.append(d)
        conf.append(np.load(c_path) if c_path.is_file() else np.ones_like(d))
        img = cv2.imread(str(folder / "images" / f"{stem}.jpg"), cv2.IMREAD_COLOR)
        images.append(None if img is None or img.shape[:2] != d.shape else img[:, :, ::-1].copy())
    if any(im is None for im in images):
        logger.warning("%s has no images/ for some frames (an older output?): those points are grey", folder)
    D, C = np.stack(depth), np.stack(conf)  # [S, H, W]
    H, W = D.shape[1:]
    K = np.array([e.get("model_intrinsics", k) for e, k in zip(extra, cams["intrinsics"])], dtype=np.float64)
    E = cams["camera_from_world"]  # [S, 4, 4]
    pts = unproject_depth_map_to_point_map(D[..., None], E[:, :3], K)  # [S, H, W, 3]
    rgb = np.stack([im if im is not None else np.full((H, W, 3), 160, np.uint8) for im in images])
    valid = np.isfinite(pts).all(-1) & (D > 0) & np.isfinite(C)
    idx = np.flatnonzero(valid.reshape(-1))
    if idx.size > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_points, replace=False))
    frame = idx // (H * W)
    thr = summary.get("points", {}).get("conf_threshold", 50.0) if isinstance(summary.get("points"), dict) else 50.0
    return ViewerData(list(names), images, E, K, (H, W), pts.reshape(-1, 3)[idx].astype(np.float32),
                      rgb.reshape(-1, 3)[idx], C.reshape(-1)[idx].astype(np.float32), frame, float(thr))


class Viewer:
    """A running viewer: `server` (a ``viser.ViserServer``), `url`, `point_cloud`
    (the handle of the shown points), `frustums`; `shown_points` counts what is shown;
    `stop` ends it."""

    def __init__(self, data: ViewerData, host: str = "127.0.0.1", port: int = 8080) -> None:
        viser = require_viser()
        import viser.transforms as vtf

        self.data = data
        check_address(host, port)
        self.server = _start_server(viser, host, port)
        self.url = f"http://{'localhost' if host in ('0.0.0.0', '127.0.0.1') else host}:{self.server.get_port()}"
        s, d = self.server, data
        s.scene.set_up_direction("-y")
        centers = np.linalg.inv(d.camera_from_world)[:, :3, 3]  # [S, 3]
        lo, hi = (np.percentile(d.points, [2, 98], axis=0) if len(d.points) else (centers.min(0) - 1, centers.max(0) + 1))
        extent = float(np.linalg.norm(hi - lo)) or 1.0
        self._size0 = extent / 400
        mid = (lo + hi) / 2
        look = d.camera_from_world[0, 2, :3]  # the first camera's viewing direction in the world
        s.initial_camera.position = tuple(centers[0] - 0.35 * extent * look + np.array([0, -0.15 * extent, 0]))
        s.initial_camera.look_at = tuple(mid)
        s.initial_camera.up = (0.0, -1.0, 0.0)

        names = ["all frames"] + [f"{i}: {n}" for i, n in enumerate(d.names)]
        self.gui_conf = s.gui.add_slider("Confidence (% hidden)", 0.0, 99.0, 1.0, round(d.conf_threshold))
        self.gui_size = s.gui.add_slider("Point size", self._size0 / 4, self._size0 * 8, self._size0 / 4, self._size0)
        self.gui_frame = s.gui.add_dropdown("Frame", names, initial_value=names[0])
        self.gui_cams = s.gui.add_checkbox("Show cameras", True)
        s.gui.add_markdown(f"{len(d.names)} frames, {len(d.points)} points")

        self.point_cloud = None
        self.frustums = []
        H, W = d.hw
        scale = 0.02 * extent
        for i in range(len(d.names)):  # per camera
            wfc = np.linalg.inv(d.camera_from_world[i])
            fy = d.intrinsics[i, 1, 1]
            img = d.images[i]
            if img is not None and max(img.shape[:2]) > 256:  # textures: small is enough
                import cv2
                f = 256 / max(img.shape[:2])
                img = cv2.resize(img, (round(img.shape[1] * f), round(img.shape[0] * f)), interpolation=cv2.INTER_AREA)
            self.frustums.append(s.scene.add_camera_frustum(
                f"/cameras/{i:04d}", fov=float(2 * np.arctan2(H / 2, fy)), aspect=W / H, scale=scale, image=img,
                wxyz=vtf.SO3.from_matrix(wfc[:3, :3]).wxyz, position=wfc[:3, 3], color=(40, 90, 220)))
        self._update()
        for g in (self.gui_conf, self.gui_size, self.gui_frame, self.gui_cams):
            g.on_update(lambda _: self._update())

    def _selection(self) -> np.ndarray:
        d = self.data
        keep = d.conf >= np.percentile(d.conf, self.gui_conf.value) if len(d.conf) else np.zeros(0, bool)
        choice = self.gui_frame.value
        if choice != "all frames":
            keep &= d.frame == int(choice.split(":", 1)[0])
        return keep

    def shown_points(self) -> int:
        """Points the current settings show."""
        return int(self.point_cloud.points.shape[0]) if self.point_cloud is not None else 0

    def _update(self) -> None:
        d = self.data
        keep = self._selection()
        with self.server.atomic():
            self.point_cloud = self.server.scene.add_point_cloud(
                "/points", points=d.points[keep], colors=d.colors[keep], point_size=float(self.gui_size.value),
                point_shape="rounded")
            choice = self.gui_frame.value
            sel = None if choice == "all frames" else int(choice.split(":", 1)[0])
            for i, f in enumerate(self.frustums):
                f.visible = bool(self.gui_cams.value)
                f.color = (230, 60, 40) if i == sel else (40, 90, 220)

    def wait(self) -> None:
        """Serve until interrupted (Ctrl-C)."""
        while True:
            time.sleep(1.0)

    def stop(self) -> None:
        self.server.stop()


def serve(folder, host: str = "127.0.0.1", port: int = 8080, max_points: int = 300_000) -> Viewer:
    """Load ``folder`` (`load_result`) and start serving it; returns the running `Viewer`.

    Raises ServeError (a ValueError) for a port outside 0-65535, a host that is not this machine's, or a
    server that does not start listening within `START_TIMEOUT_S` seconds.
    """
    require_viser()
    check_address(host, port)
    return Viewer(load_result(folder, max_points=max_points), host=host, port=port)
