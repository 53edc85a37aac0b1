"""``litevggt view``: the folder check, the scene it serves, and a real browser (headless Chromium) showing it."""

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import optional_import, run_cli as run

viser = optional_import("viser", "the viewer needs viser: pip install 'litevggt[viewer]'; the test extra installs it")
from litevggt.viewer import NotAResult, load_result, serve  # noqa: E402

CHROMIUM = next((p for p in ("/usr/bin/chromium", "/usr/bin/chromium-browser", shutil.which("chromium") or "")
                 if p and os.path.exists(p)), None)
CHROMEDRIVER = shutil.which("chromedriver") or ("/usr/bin/chromedriver" if os.path.exists("/usr/bin/chromedriver") else None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def result_dir(scene_dir, tmp_path_factory):
    from litevggt.cli import main

    out = tmp_path_factory.mktemp("view") / "rec"
    assert main(["--quiet", "reconstruct", str(scene_dir / "frame_*.png"), "--out", str(out)]) == 0
    return out


def _expected_shown(out: Path, percent: float) -> int:
    """What the viewer should show, from the files alone: depth pixels with conf >= the percentile."""
    conf = np.concatenate([np.load(p).reshape(-1) for p in sorted((out / "conf").glob("*.npy"))])
    return int((conf >= np.percentile(conf, percent)).sum())


def test_load_result_refuses_other_folders(tmp_path, scene_dir, capsys):
    with pytest.raises(NotAResult, match="not an output folder"):
        load_result(scene_dir)  # the input images: no summary.json of ours
    code, _, err = run(["view", str(tmp_path)], capsys)
    assert code == 2 and "not an output folder of `litevggt reconstruct`" in err and len(err.strip().splitlines()) == 1
    code, _, err = run(["view", str(tmp_path / "missing")], capsys)
    assert code == 2 and "is not a folder" in err


def test_viewer_scene_and_controls(result_dir):
    v = serve(result_dir, port=_free_port())
    try:
        d = v.data
        assert len(d.names) == 4 and len(v.frustums) == 4 and all(im is not None for im in d.images)
        assert v.shown_points() == _expected_shown(result_dir, 50.0) > 0  # the run's --conf-threshold 50
        v.gui_conf.value = 0.0
        assert v.shown_points() == len(d.points)
        v.gui_frame.value = f"2: {d.names[2]}"
        assert v.shown_points() == int((d.frame == 2).sum()) > 0
        v.gui_cams.value = False
        assert not any(f.visible for f in v.frustums)
    finally:
        v.stop()


def test_view_command_prints_the_address_and_serves(result_dir):
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "litevggt", "view", str(result_dir), "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = ""
        deadline = time.time() + 60
        while "serving" not in line and time.time() < deadline:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                pytest.fail(f"litevggt view exited: {proc.stderr.read()}")
        assert f"http://localhost:{port}" in line, line
        html = urllib.request.urlopen(f"http://localhost:{port}", timeout=10).read().decode()
        assert "<html" in html.lower()
    finally:
        proc.terminate()
        proc.wait(timeout=20)


@pytest.mark.skipif(CHROMIUM is None or CHROMEDRIVER is None,
                    reason="the browser test needs headless Chromium and its driver: apt-get install chromium "
                           "chromium-driver (Debian); .ci/run tries to install them")
def test_viewer_in_headless_chromium(result_dir, tmp_path):
    webdriver = optional_import("selenium.webdriver", "pip install selenium (the test extra installs it)")
    from selenium.webdriver.chrome.service import Service

    v = serve(result_dir, port=_free_port())
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=900,640",
              "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"):
        opts.add_argument(a)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)  # the system driver: no download
    try:
        driver.get(v.url)
        deadline = time.time() + 60
        while not v.server.get_clients() and time.time() < deadline:  # the page connected to the scene
            time.sleep(0.2)
        assert v.server.get_clients(), "the page never connected to the viser server"
        assert v.shown_points() == _expected_shown(result_dir, 50.0)
        time.sleep(4)  # the scene arrives over the websocket and is drawn (software WebGL)
        driver.save_screenshot(str(tmp_path / "with.png"))
        v.point_cloud.visible = False
        time.sleep(2)
        driver.save_screenshot(str(tmp_path / "without.png"))
    finally:
        driver.quit()
        v.stop()
    a = cv2.imread(str(tmp_path / "with.png")).astype(np.int16)
    b = cv2.imread(str(tmp_path / "without.png")).astype(np.int16)
    assert a.std() > 10, "blank screenshot"
    changed = (np.abs(a - b).sum(-1) > 30).mean()  # pixels that the points cover
    assert changed > 0.005, f"the points changed only {changed:.4f} of the screenshot"
