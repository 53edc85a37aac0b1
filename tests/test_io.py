"""litevggt.io: PLY, COLMAP text model, cameras JSON, depth maps, point clouds, atomic writes."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from litevggt.io import (
    ColmapTracks,
    atomic_write,
    colmap_image_names,
    points_from_depth,
    read_cameras_json,
    read_depth_preview,
    read_ply,
    read_ply_vertices,
    unique_stems,
    write_cameras_json,
    write_colmap_model,
    write_depth,
    write_ply,
)
from litevggt.utils.geometry import quat_to_mat
from colmap_reader import read_colmap_model, read_colmap_text
from conftest import optional_import


def _cameras(S: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    R = quat_to_mat(rng.normal(size=(S, 4)))  # [S, 3, 3] float64
    t = rng.normal(size=(S, 3))
    E = np.concatenate([R, t[:, :, None]], axis=2)  # [S, 3, 4]
    K = np.zeros((S, 3, 3))
    K[:, 0, 0] = rng.uniform(300, 600, S)
    K[:, 1, 1] = rng.uniform(300, 600, S)
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = 259.0, 175.0, 1.0  # VGGT's (W/2, H/2) for 518 x 350
    return E, K


def _data_lines(path: Path) -> list[str]:
    return [line for line in path.read_text().split("\n") if not line.startswith("#")]


# ------------------------------------------------------------------------------------------------
# atomic writes and names
# ------------------------------------------------------------------------------------------------
def test_atomic_write_leaves_nothing_when_the_writer_raises(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_write(target, "wb") as f:
            f.write(b"half of the data")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_atomic_write_keeps_the_old_file_on_failure_and_replaces_on_success(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(KeyError):
        with atomic_write(target, "w") as f:
            f.write("new but incomplete")
            raise KeyError("x")
    assert target.read_text() == "old"
    with atomic_write(target, "w") as f:
        f.write("new")
    assert target.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


class _FullDisk:
    """A file object whose writes fail like a full disk (the real temporary file stays open)."""

    def __init__(self, f):
        self._f = f

    def write(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self._f, name)


def _full_disk(monkeypatch):
    import builtins

    import litevggt.io._common as common_mod

    monkeypatch.setattr(common_mod, "open", lambda *a, **k: _FullDisk(builtins.open(*a, **k)), raising=False)


def test_atomic_write_full_disk_names_the_path_and_leaves_no_temp_file(tmp_path, monkeypatch):
    _full_disk(monkeypatch)
    target = tmp_path / "out.bin"
    with pytest.raises(OSError) as info:
        with atomic_write(target, "wb") as f:
            f.write(b"data")
    assert info.value.errno == errno.ENOSPC
    assert str(target) in str(info.value) and "cannot write" in str(info.value)
    assert isinstance(info.value.__cause__, OSError)
    assert list(tmp_path.iterdir()) == []  # no *.tmp-* left, no final file


def test_writers_on_a_full_disk_keep_the_old_file(tmp_path, monkeypatch):
    old = tmp_path / "points.ply"
    old.write_bytes(b"old cloud")
    _full_disk(monkeypatch)
    with pytest.raises(OSError, match="cannot write .*points.ply"):
        write_ply(old, np.zeros((3, 3)))
    E, K = _cameras(2)
    with pytest.raises(OSError, match=r"cannot write .*cameras\.bin") as info:
        write_colmap_model(tmp_path / "sparse", E, K, (350, 518), ["a.png", "b.png"], np.zeros((1, 3)),
                           np.zeros((1, 3), np.uint8))
    assert info.value.errno == errno.ENOSPC
    with pytest.raises(OSError, match=r"cannot write .*cameras\.json"):
        write_cameras_json(tmp_path / "cameras.json", E, K, ["a.png", "b.png"], (350, 518))
    assert old.read_bytes() == b"old cloud"
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["points.ply", "sparse"]


def test_atomic_write_failed_rename_and_unwritable_folder(tmp_path, monkeypatch):
    import litevggt.io._common as common_mod

    def no_rename(src, dst):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

    monkeypatch.setattr(common_mod.os, "replace", no_rename)
    target = tmp_path / "out.txt"
    with pytest.raises(PermissionError, match="cannot write .*out.txt"):
        with atomic_write(target, "w") as f:
            f.write("text")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    missing = tmp_path / "no" / "such" / "folder" / "x.txt"
    with pytest.raises(FileNotFoundError, match=f"cannot write {missing}"):
        with atomic_write(missing, "w"):
            pass


def test_unique_stems_sanitises_and_deduplicates():
    names = ["a/img.png", "b\\img.png", "img.jpg", "IMG.png", "img_1.png", "my photo (2).JPG", ".png"]
    stems = unique_stems(names)
    assert stems == ["img", "img_1", "img_2", "IMG_3", "img_1_1", "my_photo_2", "png"]
    assert len({s.lower() for s in stems}) == len(stems)


# ------------------------------------------------------------------------------------------------
# PLY
# ------------------------------------------------------------------------------------------------
def test_ply_binary_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(101, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (101, 3), dtype=np.uint8)
    nrm = rng.normal(size=(101, 3)).astype(np.float32)
    write_ply(tmp_path / "c.ply", pts, rgb, normals=nrm)
    p, c = read_ply(tmp_path / "c.ply")
    assert p.dtype == np.float32 and c.dtype == np.uint8
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_array_equal(c, rgb)
    v = read_ply_vertices(tmp_path / "c.ply")
    assert v.dtype.names == ("x", "y", "z", "nx", "ny", "nz", "red", "green", "blue")
    np.testing.assert_array_equal(np.stack([v["nx"], v["ny"], v["nz"]], 1), nrm)
    data = (tmp_path / "c.ply").read_bytes()
    assert data.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert len(data) - data.index(b"end_header\n") - len(b"end_header\n") == 101 * 27


def test_ply_float_colours_and_no_colours(tmp_path):
    pts = np.arange(12, dtype=np.float64).reshape(4, 3)
    write_ply(tmp_path / "f.ply", pts, np.array([[0, 0.5, 1]] * 4))
    _, c = read_ply(tmp_path / "f.ply")
    np.testing.assert_array_equal(c, [[0, 128, 255]] * 4)
    write_ply(tmp_path / "n.ply", pts)
    p, c = read_ply(tmp_path / "n.ply")
    assert c is None
    np.testing.assert_array_equal(p, pts)


def test_ply_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match=r"points must be \[M, 3\]"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 2)))
    bad = np.zeros((5, 3))
    bad[1, 0], bad[3, 2] = np.nan, np.inf
    with pytest.raises(ValueError, match="2 of 5 rows with non-finite"):
        write_ply(tmp_path / "x.ply", bad)
    with pytest.raises(ValueError, match=r"colors must be \[5, 3\]"):
        write_ply(tmp_path / "x.ply", np.zeros((5, 3)), np.zeros((4, 3), np.uint8))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        write_ply(tmp_path / "x.ply", np.zeros((1, 3)), np.array([[0.0, 2.0, 0.0]]))
    assert not list(tmp_path.iterdir())


def test_ply_ascii_read(tmp_path):
    text = (
        "ply\nformat ascii 1.0\ncomment hand written\nelement vertex 3\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        "0 0 0 255 0 0\n1.5 -2 3e-1 0 255 0\n  7 8 9   1 2 3 \n3 0 1 2\n"
    )
    (tmp_path / "a.ply").write_text(text, newline="\r\n")  # CRLF line ends throughout
    p, c = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(p, np.array([[0, 0, 0], [1.5, -2, 0.3], [7, 8, 9]], dtype=np.float32))
    np.testing.assert_array_equal(c, [[255, 0, 0], [0, 255, 0], [1, 2, 3]])


def test_ply_big_endian_read(tmp_path):
    pts = np.array([[1.0, 2.0, 3.0], [-4.0, 5.5, 6.25]])
    header = b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\nproperty double y\n" \
             b"property double z\nend_header\n"
    (tmp_path / "b.ply").write_bytes(header + pts.astype(">f8").tobytes())
    p, c = read_ply(tmp_path / "b.ply")
    np.testing.assert_array_equal(p, pts)
    assert c is None


def _mesh_ply(v: np.ndarray, faces: list, first: str, order: str = "<") -> bytes:
    """A binary PLY mesh written by hand: ``v`` (a structured array of scalar properties) and faces (index lists,
    any lengths), the faces element first or last."""
    kinds = {"f4": "float", "u1": "uchar"}
    vh = [f"element vertex {len(v)}"] + [f"property {kinds[v.dtype[n].str[1:]]} {n}" for n in v.dtype.names]
    fh = [f"element face {len(faces)}", "property list uchar int vertex_indices", "property uchar flags"]
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    head = ["ply", f"format {fmt} 1.0", "comment a mesh", *(fh + vh if first == "faces" else vh + fh), "end_header"]
    vb = v.astype(v.dtype.newbyteorder(order)).tobytes()
    fb = b"".join(np.uint8(len(f)).tobytes() + np.asarray(f, dtype=order + "i4").tobytes() + b"\x07" for f in faces)
    return ("\n".join(head) + "\n").encode() + (fb + vb if first == "faces" else vb + fb)


@pytest.mark.parametrize("first", ["vertices", "faces"])
@pytest.mark.parametrize("order", ["<", ">"])
@pytest.mark.parametrize("corners", [(3, 3, 3), (3, 4, 3)])  # one length (one vectorised pass), mixed lengths
def test_ply_mesh_vertices_read_with_faces_before_or_after_them(tmp_path, corners, first, order):
    rng = np.random.default_rng(3)
    v = np.zeros(6, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                           ("blue", "u1"), ("alpha", "u1")])
    v["x"], v["y"], v["red"] = rng.normal(size=6), rng.normal(size=6), rng.integers(0, 256, 6)
    faces = [list(range(i, i + n)) for i, n in enumerate(corners)]
    (tmp_path / "mesh.ply").write_bytes(_mesh_ply(v, faces, first, order))
    p, c = read_ply(tmp_path / "mesh.ply")
    np.testing.assert_array_equal(p[:, 0], v["x"])
    np.testing.assert_array_equal(p[:, 1], v["y"])
    np.testing.assert_array_equal(c[:, 0], v["red"])
    face_bytes = sum(2 + 4 * len(f) for f in faces)
    (tmp_path / "cut.ply").write_bytes(_mesh_ply(v, faces, first, order)[: -5 if first == "faces" else -(face_bytes + 5)])
    with pytest.raises(ValueError, match=r"cut\.ply: malformed or truncated"):
        read_ply(tmp_path / "cut.ply")


def test_ply_ascii_with_faces_first(tmp_path):
    text = ("ply\nformat ascii 1.0\nelement face 2\nproperty list uchar int vertex_indices\n"
            "element vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\n"
            "property uchar green\nproperty uchar blue\nend_header\n3 0 1 2\n4 0 1 2 0\n"
            "0.5 1 2 10 20 30\n-1 0 3.25 0 0 255\n7 8 9 1 2 3\n")
    (tmp_path / "a.ply").write_text(text)
    p, c = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(p, np.array([[0.5, 1, 2], [-1, 0, 3.25], [7, 8, 9]], np.float32))
    np.testing.assert_array_equal(c, np.array([[10, 20, 30], [0, 0, 255], [1, 2, 3]], np.uint8))


def test_ply_read_errors_name_the_file(tmp_path):
    (tmp_path / "no.ply").write_bytes(b"hello\n")
    with pytest.raises(ValueError, match=r"no\.ply is not a PLY file"):
        read_ply(tmp_path / "no.ply")
    header = b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nend_header\n"
    (tmp_path / "short.ply").write_bytes(header + b"\0" * 8)  # 2 of 5 records
    with pytest.raises(ValueError, match=r"short\.ply: malformed or truncated"):
        read_ply(tmp_path / "short.ply")
    (tmp_path / "faces.ply").write_bytes(b"ply\nformat ascii 1.0\nelement face 0\n"
                                         b"property list uchar int vertex_indices\nend_header\n")
    with pytest.raises(ValueError, match="no 'vertex' element"):
        read_ply(tmp_path / "faces.ply")


def test_ply_cross_check_with_trimesh_and_open3d(tmp_path):
    """Two permissive (MIT) readers read our file as we wrote it."""
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(33, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (33, 3), dtype=np.uint8)
    write_ply(tmp_path / "ours.ply", pts, rgb)
    trimesh = optional_import("trimesh", "trimesh (MIT) cross-checks the PLY writer")
    cloud = trimesh.load(tmp_path / "ours.ply")
    np.testing.assert_array_equal(np.asarray(cloud.vertices, dtype=np.float32), pts)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], rgb)
    # and what trimesh writes (binary and ASCII) reads back through ours
    for encoding in ("binary", "ascii"):
        name = tmp_path / f"theirs_{encoding}.ply"
        name.write_bytes(trimesh.PointCloud(pts, colors=rgb).export(file_type="ply", encoding=encoding))
        p, c = read_ply(name)
        np.testing.assert_allclose(p, pts, rtol=0, atol=1e-6 if encoding == "ascii" else 0)
        np.testing.assert_array_equal(c, rgb)


# ------------------------------------------------------------------------------------------------
# COLMAP
# ------------------------------------------------------------------------------------------------
def test_colmap_round_trip(tmp_path):
    S, M = 4, 50
    E, K = _cameras(S)
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(M, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (M, 3), dtype=np.uint8)
    names = [f"frame_{i:03d}.png" for i in range(S)]
    write_colmap_model(tmp_path, E, K, (350, 518), names, pts, rgb, binary=False)
    m = read_colmap_model(tmp_path)
    np.testing.assert_allclose(m.extrinsics, E, rtol=0, atol=1e-9)
    np.testing.assert_allclose(m.intrinsics, K, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(m.points, pts)  # float32 values come back exactly (as float64)
    np.testing.assert_array_equal(m.colors, rgb)
    np.testing.assert_array_equal(m.image_size_hw, [[350, 518]] * S)
    assert m.names == names
    assert m.tracks.point_index.size == 0

    cameras, images, p3d = read_colmap_text(tmp_path)
    assert sorted(cameras) == sorted(images) == [1, 2, 3, 4]
    assert all(c.model == "PINHOLE" for c in cameras.values())
    np.testing.assert_allclose(images[2].camera_from_world, E[1], atol=1e-9)
    assert all(im.qvec[0] >= 0 and abs(np.linalg.norm(im.qvec) - 1) < 1e-12 for im in images.values())
    np.testing.assert_array_equal(p3d.ids, np.arange(1, M + 1))
    np.testing.assert_array_equal(p3d.error, -1.0)


def test_colmap_principal_point_gets_half_a_pixel(tmp_path):
    E, K = _cameras(2)
    write_colmap_model(tmp_path, E, K, [(350, 518), (360, 500)], ["a.png", "b.png"], np.zeros((0, 3)),
                       np.zeros((0, 3), np.uint8), binary=False)
    rows = [line.split() for line in _data_lines(tmp_path / "cameras.txt") if line]
    assert [r[:4] for r in rows] == [["1", "PINHOLE", "518", "350"], ["2", "PINHOLE", "500", "360"]]
    assert [float(r[6]) for r in rows] == [259.5, 259.5] and [float(r[7]) for r in rows] == [175.5, 175.5]
    cameras, _, p3d = read_colmap_text(tmp_path)
    np.testing.assert_array_equal(cameras[1].intrinsics, K[0])  # exact for VGGT's (W/2, H/2)
    assert len(p3d) == 0


def test_colmap_files_structure_and_header_counts(tmp_path):
    S, M = 3, 6
    E, K = _cameras(S)
    rng = np.random.default_rng(4)
    pts = rng.normal(size=(M, 3))
    rgb = rng.integers(0, 256, (M, 3), dtype=np.uint8)
    # observations: point 0 in frames 0 and 2, point 3 in frame 0, point 5 in frame 1; frame 2 sees one
    tracks = ColmapTracks(np.array([0, 3, 0, 5]), np.array([0, 0, 2, 1]), rng.uniform(0, 300, (4, 2)))
    write_colmap_model(tmp_path, E, K, (350, 518), ["a.png", "b.png", "c.png"], pts, rgb, tracks=tracks,
                       binary=False)

    images_txt = (tmp_path / "images.txt").read_text()
    assert "# Number of images: 3, mean observations per image: 1.3333333333333333\n" in images_txt
    lines = _data_lines(tmp_path / "images.txt")
    assert lines[-1] == ""  # the file ends with a newline
    lines = lines[:-1]
    assert len(lines) == 2 * S
    for i in range(S):
        head, obs = lines[2 * i].split(), lines[2 * i + 1].split()
        assert len(head) == 10 and head[0] == str(i + 1) and head[8] == str(i + 1)
        assert len(obs) % 3 == 0
    obs0 = np.array(lines[1].split(), dtype=float).reshape(-1, 3)
    np.testing.assert_array_equal(obs0[:, 2], [1, 4])  # POINT3D_IDs, in the given order
    np.testing.assert_array_equal(obs0[:, :2], tracks.xy[:2] + 0.5)

    assert "# Number of cameras: 3\n" in (tmp_path / "cameras.txt").read_text()
    p_txt = (tmp_path / "points3D.txt").read_text()
    assert "# Number of points: 6, mean track length: 0.6666666666666666\n" in p_txt
    rows = [line.split() for line in _data_lines(tmp_path / "points3D.txt") if line]
    assert len(rows) == M
    assert rows[0][8:] == ["1", "0", "3", "0"] and rows[3][8:] == ["1", "1"] and rows[5][8:] == ["2", "0"]
    assert all(len(r) == 8 for i, r in enumerate(rows) if i not in (0, 3, 5))

    m = read_colmap_model(tmp_path)
    order = np.lexsort((tracks.frame_index, tracks.point_index))  # read back grouped by point
    np.testing.assert_array_equal(m.tracks.point_index, tracks.point_index[order])
    np.testing.assert_array_equal(m.tracks.frame_index, tracks.frame_index[order])
    np.testing.assert_allclose(m.tracks.xy, tracks.xy[order], atol=1e-9)


def test_colmap_reads_foreign_text_model(tmp_path):
    s = np.sqrt(0.5)
    (tmp_path / "cameras.txt").write_text(
        "# Camera list\n7 SIMPLE_RADIAL 640 480 500 320.5 240.5 0.01\n\n"
    )
    (tmp_path / "images.txt").write_text(
        "# Image list\n"
        "1 1 0 0 0 0.5 0 0 7 first.jpg\n"
        "\n"
        f"3 {s} 0 0 {s} 1 2 3 7 second.jpg\n"
        "10.5 20.5 -1 30 40 12\n"
    )
    (tmp_path / "points3D.txt").write_text("# points\n12 1 2 3 10 20 30 0.5 3 1\n")
    cameras, images, p3d = read_colmap_text(tmp_path)
    np.testing.assert_allclose(cameras[7].intrinsics, [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    np.testing.assert_allclose(images[1].camera_from_world, [[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0]])
    # scalar-first quaternion of +90 degrees about z
    np.testing.assert_allclose(images[3].rotation, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert images[1].xys.shape == (0, 2)
    np.testing.assert_array_equal(images[3].point3d_ids, [-1, 12])
    m = read_colmap_model(tmp_path)
    assert m.names == ["first.jpg", "second.jpg"]
    np.testing.assert_array_equal(m.tracks.frame_index, [1])
    np.testing.assert_allclose(m.tracks.xy, [[29.5, 39.5]])
    np.testing.assert_array_equal(p3d.rgb, [[10, 20, 30]])


def test_colmap_rejects_bad_input(tmp_path):
    E, K = _cameras(2)
    pts, rgb = np.zeros((1, 3)), np.zeros((1, 3), np.uint8)
    with pytest.raises(ValueError, match="whitespace"):
        write_colmap_model(tmp_path, E, K, (350, 518), ["a b.png", "c.png"], pts, rgb)
    with pytest.raises(ValueError, match="names must be 2 strings"):
        write_colmap_model(tmp_path, E, K, (350, 518), ["a.png"], pts, rgb)
    E_bad = E.copy()
    E_bad[0, :, :3] *= 2
    with pytest.raises(ValueError, match="must be rotations"):
        write_colmap_model(tmp_path, E_bad, K, (350, 518), ["a.png", "b.png"], pts, rgb)
    with pytest.raises(ValueError, match="point_index"):
        write_colmap_model(tmp_path, E, K, (350, 518), ["a.png", "b.png"], pts, rgb,
                           tracks=ColmapTracks(np.array([1]), np.array([0]), np.zeros((1, 2))))


# ------------------------------------------------------------------------------------------------
# cameras JSON and depth maps
# ------------------------------------------------------------------------------------------------
def test_cameras_json_round_trip(tmp_path):
    E, K = _cameras(3)
    E = E.astype(np.float32)
    write_cameras_json(tmp_path / "cams" / "cameras.json", E, K, ["x/a.png", "b.png", "c.png"], (350, 518))
    doc = json.loads((tmp_path / "cams" / "cameras.json").read_text())
    assert set(doc["frames"][0]) == {"name", "width", "height", "intrinsics", "camera_from_world",
                                     "world_from_camera"}
    r = read_cameras_json(tmp_path / "cams" / "cameras.json")
    assert r["names"] == ["x/a.png", "b.png", "c.png"]
    np.testing.assert_array_equal(r["camera_from_world"][:, :3, :], E)
    np.testing.assert_array_equal(r["camera_from_world"][:, 3], [[0, 0, 0, 1]] * 3)
    np.testing.assert_array_equal(r["intrinsics"], K)
    np.testing.assert_allclose(r["world_from_camera"] @ r["camera_from_world"], np.tile(np.eye(4), (3, 1, 1)),
                               atol=1e-6)
    np.testing.assert_array_equal(r["image_size_hw"], [[350, 518]] * 3)


def test_write_depth_files(tmp_path):
    rng = np.random.default_rng(5)
    depth = rng.uniform(1.0, 4.0, (2, 6, 8, 1)).astype(np.float32)
    depth[0, 0, 0, 0] = np.nan
    depth[1, 2, 3, 0] = 0.0
    conf = rng.uniform(1, 5, (2, 6, 8)).astype(np.float32)
    stems = write_depth(tmp_path, ["dir1/img.png", "dir2/img.png"], depth, conf)
    assert stems == ["img", "img_1"]
    for i, stem in enumerate(stems):
        np.testing.assert_array_equal(np.load(tmp_path / "depth" / f"{stem}.npy"), depth[i, ..., 0])
        np.testing.assert_array_equal(np.load(tmp_path / "conf" / f"{stem}.npy"), conf[i])
        png = cv2.imread(str(tmp_path / "depth" / f"{stem}.png"), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and png.shape == (6, 8)
        d = depth[i, ..., 0]
        valid = np.isfinite(d) & (d > 0)
        assert (png[~valid] == 0).all() and (png[valid] >= 1).all() and png.max() == 65535
        meta = json.loads((tmp_path / "depth" / f"{stem}.json").read_text())
        assert meta["depth_min"] == float(d[valid].min()) and meta["depth_max"] == float(d[valid].max())
        decoded = read_depth_preview(tmp_path / "depth" / f"{stem}.png")
        assert np.isnan(decoded[~valid]).all()
        np.testing.assert_allclose(decoded[valid], d[valid], atol=3.0 / 65534)
    leftovers = [p for p in tmp_path.rglob("*") if ".tmp-" in p.name]
    assert leftovers == []


def test_write_depth_checks_shapes(tmp_path):
    with pytest.raises(ValueError, match="names must be 2 strings"):
        write_depth(tmp_path, ["a.png"], np.ones((2, 4, 4)))
    with pytest.raises(ValueError, match="conf must"):
        write_depth(tmp_path, ["a.png", "b.png"], np.ones((2, 4, 4)), np.ones((2, 4, 5)))


# ------------------------------------------------------------------------------------------------
# points from depth
# ------------------------------------------------------------------------------------------------
def _plane_scene(S: int = 2, H: int = 12, W: int = 16):
    """Cameras looking at the world plane n . X = h; returns depth maps that render it exactly."""
    E, K = _cameras(S, seed=6)
    # point every camera roughly along +z of the world, from z = -5, at the plane z = 2 (tilted)
    R = quat_to_mat(np.array([[0.05, -0.03, 0.02, 1.0], [-0.04, 0.06, 0.01, 1.0]])[:S])
    C = np.array([[0.3, -0.2, -5.0], [-0.4, 0.1, -6.0]])[:S]  # camera centres
    E = np.concatenate([R, -(R @ C[:, :, None])], axis=2)  # [S, 3, 4]
    K[:, 0, 2], K[:, 1, 2] = W / 2, H / 2
    n, h = np.array([0.1, -0.2, 1.0]), 2.0
    u, v = np.meshgrid(np.arange(W), np.arange(H))  # [H, W]
    pix = np.stack([u, v, np.ones_like(u)], -1).astype(np.float64)  # [H, W, 3]
    rays_cam = pix @ np.linalg.inv(K).transpose(0, 2, 1)[:, None]  # [S, H, W, 3], z = 1
    rays_world = rays_cam @ R[:, None]  # R^T d as row vectors: [S, H, W, 3]
    depth = (h - C @ n)[:, None, None] / (rays_world @ n)  # [S, H, W]
    return depth.astype(np.float32), E, K, n, h


def test_points_from_depth_lie_on_the_plane():
    depth, E, K, n, h = _plane_scene()
    S, H, W = depth.shape
    images = np.random.default_rng(7).integers(0, 256, (S, 3, H, W), dtype=np.uint8)
    pts, rgb = points_from_depth(depth, E, K, images)
    assert pts.shape == (S * H * W, 3) and pts.dtype == np.float32 and rgb.dtype == np.uint8
    np.testing.assert_allclose(pts.astype(np.float64) @ n, h, atol=1e-4)
    np.testing.assert_array_equal(rgb, images.transpose(0, 2, 3, 1).reshape(-1, 3))
    pts_hwc, rgb_f = points_from_depth(depth, E, K, images.transpose(0, 2, 3, 1) / 255.0)
    np.testing.assert_array_equal(pts_hwc, pts)
    np.testing.assert_array_equal(rgb_f, rgb)


def test_points_from_depth_accepts_torch_tensors():
    torch = pytest.importorskip("torch")
    depth, E, K, n, h = _plane_scene()
    pts, rgb = points_from_depth(torch.from_numpy(depth)[..., None], torch.from_numpy(E).float(),
                                 torch.from_numpy(K).float())
    assert rgb is None
    np.testing.assert_allclose(pts.astype(np.float64) @ n, h, atol=1e-3)


def test_points_from_depth_drops_invalid_and_low_confidence():
    depth, E, K, _, _ = _plane_scene(S=2, H=10, W=10)
    N = depth.size
    conf = np.random.default_rng(8).permutation(N).reshape(depth.shape).astype(np.float32) + 1.0
    pts, _ = points_from_depth(depth, E, K, conf=conf, conf_threshold=30.0)
    assert pts.shape[0] == int(0.7 * N)  # 200 distinct confidences: the lowest 60 go
    full, _ = points_from_depth(depth, E, K, conf=conf)
    keep = (conf >= np.percentile(conf, 30.0)).reshape(-1)
    np.testing.assert_array_equal(pts, full[keep])

    depth = depth.copy()
    depth[0, 0, :3] = [np.nan, 0.0, -1.0]
    pts, _ = points_from_depth(depth, E, K)
    assert pts.shape[0] == N - 3 and np.isfinite(pts).all()
    with pytest.raises(ValueError, match="conf_threshold"):
        points_from_depth(depth, E, K, conf=conf, conf_threshold=100.0)


def test_points_from_depth_seeded_subsample():
    depth, E, K, _, _ = _plane_scene()
    full, _ = points_from_depth(depth, E, K)
    a, _ = points_from_depth(depth, E, K, max_points=50, generator=np.random.default_rng(123))
    b, _ = points_from_depth(depth, E, K, max_points=50, generator=np.random.default_rng(123))
    c, _ = points_from_depth(depth, E, K, max_points=50, generator=np.random.default_rng(124))
    assert a.shape == (50, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    rows = {tuple(r) for r in full.tolist()}
    assert all(tuple(r) in rows for r in a.tolist())
    d, _ = points_from_depth(depth, E, K, max_points=10 ** 6)
    np.testing.assert_array_equal(d, full)


def test_export_pipeline_into_ply_and_colmap(tmp_path):
    depth, E, K, _, _ = _plane_scene()
    S, H, W = depth.shape
    images = np.random.default_rng(9).random((S, 3, H, W)).astype(np.float32)
    pts, rgb = points_from_depth(depth, E, K, images, max_points=40)
    write_ply(tmp_path / "points.ply", pts, rgb)
    write_colmap_model(tmp_path / "sparse", E, K, (H, W), ["a.png", "b.png"], pts, rgb)
    p, c = read_ply(tmp_path / "points.ply")
    m = read_colmap_model(tmp_path / "sparse")
    np.testing.assert_array_equal(p, pts)
    np.testing.assert_array_equal(m.points, pts)
    np.testing.assert_array_equal(m.colors, c)
    assert sorted(os.listdir(tmp_path / "sparse")) == ["cameras.bin", "images.bin", "points3D.bin"]  # binary by default


def test_colmap_tracks_round_trip_across_formatting_chunks(tmp_path, monkeypatch):
    import litevggt.io.colmap as colmap_mod

    monkeypatch.setattr(colmap_mod, "_LINES_PER_CHUNK", 3)  # force many chunks, some with empty tracks
    S, M, K_obs = 3, 11, 25
    E, K = _cameras(S)
    rng = np.random.default_rng(10)
    pts = rng.normal(size=(M, 3))
    rgb = rng.integers(0, 256, (M, 3), dtype=np.uint8)
    tracks = ColmapTracks(rng.integers(0, M - 2, K_obs), rng.integers(0, S, K_obs), rng.uniform(0, 300, (K_obs, 2)))
    errors = rng.uniform(0, 2, M)
    write_colmap_model(tmp_path, E, K, (350, 518), ["a.png", "b.png", "c.png"], pts, rgb, tracks=tracks, errors=errors,
                       binary=False)
    m = read_colmap_model(tmp_path)
    _, _, p3d = read_colmap_text(tmp_path)
    np.testing.assert_array_equal(m.points, pts)
    np.testing.assert_array_equal(p3d.error, errors)
    order = np.argsort(tracks.point_index, kind="stable")
    np.testing.assert_array_equal(m.tracks.point_index, tracks.point_index[order])
    np.testing.assert_array_equal(m.tracks.frame_index, tracks.frame_index[order])
    np.testing.assert_allclose(m.tracks.xy, tracks.xy[order], atol=1e-9)
    assert p3d.track_lengths[-2:].tolist() == [0, 0]


# ------------------------------------------------------------------------------------------------
# names COLMAP can store
# ------------------------------------------------------------------------------------------------
def test_colmap_image_names_replace_whitespace_and_control_characters():
    names = ["my photo.jpg", "tab\there.png", "line\nbreak.png", "nul\x00.png", "del\x7f.png", "nbsp\u00a0.png",
             "crlf\r\n.png", "plain/dir name/IMG 1.JPG", "ok.png"]
    out = colmap_image_names(names)
    assert out == ["my_photo.jpg", "tab_here.png", "line_break.png", "nul_.png", "del_.png", "nbsp_.png",
                   "crlf__.png", "plain/dir_name/IMG_1.JPG", "ok.png"]
    assert colmap_image_names(names) == out  # deterministic


def test_colmap_image_names_are_unique_and_never_take_an_input_name():
    names = ["a b.jpg", "a_b.jpg", "x.jpg", "x.jpg", "x_2.jpg", "IMG_0001.jpg", "IMG_0001.jpg", "IMG_0001.jpg",
             "noext", "noext", "a\tb.jpg"]
    out = colmap_image_names(names)
    assert out == ["a_b_2.jpg", "a_b.jpg", "x.jpg", "x_3.jpg", "x_2.jpg", "IMG_0001.jpg", "IMG_0001_2.jpg",
                   "IMG_0001_3.jpg", "noext", "noext_2", "a_b_3.jpg"]
    assert len(set(out)) == len(out)
    # a storable input name keeps its name even when a sanitised one comes first
    assert out[names.index("a_b.jpg")] == "a_b.jpg" and out[names.index("x_2.jpg")] == "x_2.jpg"
    assert colmap_image_names(["a.b/c d", "a.b/c_d"]) == ["a.b/c_d_2", "a.b/c_d"]  # extension of the last part only


def test_colmap_image_names_reject_empty_and_non_strings():
    with pytest.raises(ValueError, match=r"names\[1\] is empty"):
        colmap_image_names(["a.png", ""])
    with pytest.raises(TypeError, match="single string"):
        colmap_image_names("a.png")
    with pytest.raises(TypeError, match=r"names\[0\] must be a string"):
        colmap_image_names([3])


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("bad", ["a b.png", "a\tb.png", "a\nb.png", "a\x00b.png", "a\x1bb.png"])
def test_colmap_model_refuses_names_it_cannot_store(tmp_path, binary, bad):
    E, K = _cameras(2)
    pts, rgb = np.zeros((1, 3)), np.zeros((1, 3), np.uint8)
    with pytest.raises(ValueError, match="colmap_image_names") as info:
        write_colmap_model(tmp_path, E, K, (350, 518), [bad, "c.png"], pts, rgb, binary=binary)
    assert repr(bad) in str(info.value)
    with pytest.raises(ValueError, match=r"'c.png' appears more than once.*colmap_image_names"):
        write_colmap_model(tmp_path, E, K, (350, 518), ["c.png", "c.png"], pts, rgb, binary=binary)
    with pytest.raises(ValueError, match=r"names\[0\] is empty"):
        write_colmap_model(tmp_path, E, K, (350, 518), ["", "c.png"], pts, rgb, binary=binary)
    assert list(tmp_path.iterdir()) == []  # nothing written


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_model_with_sanitised_names_round_trips(tmp_path, binary):
    S = 4
    E, K = _cameras(S)
    names = colmap_image_names(["IMG 0001.jpg", "IMG_0001.jpg", "IMG_0001.jpg", "x\ny.png"])
    write_colmap_model(tmp_path, E, K, (350, 518), names, np.zeros((2, 3)), np.zeros((2, 3), np.uint8),
                       binary=binary)
    assert read_colmap_model(tmp_path).names == names == ["IMG_0001_2.jpg", "IMG_0001.jpg", "IMG_0001_3.jpg",
                                                          "x_y.png"]


# ------------------------------------------------------------------------------------------------
# cameras.json extras
# ------------------------------------------------------------------------------------------------
def test_cameras_json_frame_extra_and_meta_round_trip(tmp_path):
    E, K = _cameras(2)
    names = ["my photo.jpg", "IMG_0001.jpg"]
    extra = [{"original_name": "my photo.jpg", "colmap_name": "my_photo.jpg", "model_region": [0, 10, 518, 360],
              "model_intrinsics": K[0]},  # numpy array: written as a list
             {"original_name": "IMG_0001.jpg", "colmap_name": "IMG_0001.jpg", "model_region": (0, 0, 518, 392),
              "model_intrinsics": K[1].tolist(), "scale": np.float32(0.5)}]
    meta = {"cameras_for": "original", "nested": {"a": [1, 2]}}
    write_cameras_json(tmp_path / "cameras.json", E, K, names, (350, 518), frame_extra=extra, meta=meta)
    r = read_cameras_json(tmp_path / "cameras.json")
    assert r["names"] == names
    assert r["meta"] == meta
    assert r["frames_extra"][0] == {"original_name": "my photo.jpg", "colmap_name": "my_photo.jpg",
                                   "model_region": [0, 10, 518, 360], "model_intrinsics": K[0].tolist()}
    assert r["frames_extra"][1]["model_region"] == [0, 0, 518, 392] and r["frames_extra"][1]["scale"] == 0.5
    np.testing.assert_array_equal(r["intrinsics"], K)
    doc = json.loads((tmp_path / "cameras.json").read_text())
    assert list(doc) == ["convention", "cameras_for", "nested", "frames"]
    # without extras: empty dicts, as before
    write_cameras_json(tmp_path / "plain.json", E, K, names, (350, 518))
    r = read_cameras_json(tmp_path / "plain.json")
    assert r["frames_extra"] == [{}, {}] and r["meta"] == {}


def test_cameras_json_extras_are_checked(tmp_path):
    E, K = _cameras(2)
    args = (tmp_path / "c.json", E, K, ["a.png", "b.png"], (350, 518))
    with pytest.raises(ValueError, match=r"frame_extra must be 2 mappings"):
        write_cameras_json(*args, frame_extra=[{}])
    with pytest.raises(ValueError, match=r"frame_extra\[1\] keys .*'intrinsics'"):
        write_cameras_json(*args, frame_extra=[{}, {"intrinsics": 1}])
    with pytest.raises(TypeError, match="frame_extra must be a sequence"):
        write_cameras_json(*args, frame_extra={"a": 1})
    with pytest.raises(ValueError, match=r"meta keys .*'frames'"):
        write_cameras_json(*args, meta={"frames": []})
    with pytest.raises(ValueError, match="non-finite"):
        write_cameras_json(*args, meta={"x": float("nan")})
    with pytest.raises(TypeError, match="cannot be written as JSON"):
        write_cameras_json(*args, frame_extra=[{"x": object()}, {}])
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------
# bounded point clouds: per-frame budget and voxels
# ------------------------------------------------------------------------------------------------
def _random_depth_scene(S: int = 3, H: int = 20, W: int = 24, seed: int = 11):
    rng = np.random.default_rng(seed)
    E, K = _cameras(S, seed)
    K[:, 0, 2], K[:, 1, 2] = W / 2, H / 2
    depth = rng.uniform(1.0, 3.0, (S, H, W)).astype(np.float32)
    depth[0, :5] = np.nan  # frame 0 loses 5 rows
    depth[2, :, 3:] = 0.0  # frame 2 keeps only 3 columns: fewer valid pixels than the budget below
    conf = rng.permutation(S * H * W).reshape(S, H, W).astype(np.float32) + 1.0
    return depth, E, K, conf


def _rows_in(pts_full, pts):
    """Row index in ``pts_full`` of every row of ``pts`` (KeyError if one is missing)."""
    lookup = {tuple(r): i for i, r in enumerate(pts_full.tolist())}
    return np.array([lookup[tuple(r)] for r in pts.tolist()], dtype=np.int64)


def test_points_from_depth_per_frame_budget():
    depth, E, K, conf = _random_depth_scene()
    S, H, W = depth.shape
    full, full_rgb = points_from_depth(depth, E, K, conf=conf, images=np.zeros((S, H, W, 3), np.uint8))
    valid = np.isfinite(depth) & (depth > 0)
    per_frame_full = valid.reshape(S, -1).sum(1)  # [S] = 380, 480, 60
    budget = 100
    a, rgb = points_from_depth(depth, E, K, conf=conf, images=np.zeros((S, H, W, 3), np.uint8),
                               max_points_per_frame=budget)
    b, _ = points_from_depth(depth, E, K, conf=conf, max_points_per_frame=budget)
    np.testing.assert_array_equal(a, b)  # deterministic by default
    assert rgb.shape == (a.shape[0], 3)
    pos = _rows_in(full, a)  # kept points are points of the unbounded cloud
    assert (np.diff(pos) > 0).all()  # in pixel order, no repeats
    frame_of_full = np.repeat(np.arange(S), per_frame_full)
    counts = np.bincount(frame_of_full[pos], minlength=S)
    np.testing.assert_array_equal(counts, np.minimum(per_frame_full, budget))
    c, _ = points_from_depth(depth, E, K, conf=conf, max_points_per_frame=budget, generator=np.random.default_rng(5))
    d, _ = points_from_depth(depth, E, K, conf=conf, max_points_per_frame=budget, generator=np.random.default_rng(5))
    np.testing.assert_array_equal(c, d)
    assert not np.array_equal(a, c)
    big, _ = points_from_depth(depth, E, K, max_points_per_frame=10 ** 6)
    np.testing.assert_array_equal(big, full)
    # after the confidence selection: each frame keeps at most `budget` of its above-threshold pixels
    thr, _ = points_from_depth(depth, E, K, conf=conf, conf_threshold=50.0)
    kept, _ = points_from_depth(depth, E, K, conf=conf, conf_threshold=50.0, max_points_per_frame=budget)
    rows = {tuple(r) for r in thr.tolist()}
    assert all(tuple(r) in rows for r in kept.tolist())


def test_points_from_depth_voxel_keeps_the_most_confident_point_per_voxel():
    depth, E, K, conf = _random_depth_scene()
    full, _ = points_from_depth(depth, E, K, conf=conf)
    voxel = 0.4
    kept, _ = points_from_depth(depth, E, K, conf=conf, voxel_size=voxel)
    # reference, one voxel at a time (from the float64 world points, recomputed here)
    from litevggt.utils.geometry import unproject_depth_map_to_point_map
    w64 = unproject_depth_map_to_point_map(depth, E, K).reshape(-1, 3)
    valid = (np.isfinite(depth) & (depth > 0)).reshape(-1)
    w64, c = w64[valid], conf.reshape(-1)[valid]
    best = {}
    for i, key in enumerate(map(tuple, np.floor(w64 / voxel).astype(np.int64).tolist())):
        if key not in best or c[i] > c[best[key]]:
            best[key] = i
    expected = np.sort(np.array(list(best.values())))
    np.testing.assert_array_equal(kept, full[expected])
    assert kept.shape[0] == len(best) < full.shape[0]
    # without conf: the first point (pixel order) of each voxel
    first = {}
    for i, key in enumerate(map(tuple, np.floor(w64 / voxel).astype(np.int64).tolist())):
        first.setdefault(key, i)
    nc, _ = points_from_depth(depth, E, K, voxel_size=voxel)
    np.testing.assert_array_equal(nc, full[np.sort(np.array(list(first.values())))])
    assert not np.array_equal(nc, kept)  # the confidence decides


def test_points_from_depth_budget_then_voxel_then_cap():
    depth, E, K, conf = _random_depth_scene()
    full, _ = points_from_depth(depth, E, K, conf=conf)
    budget_only, _ = points_from_depth(depth, E, K, conf=conf, max_points_per_frame=150)
    both, _ = points_from_depth(depth, E, K, conf=conf, max_points_per_frame=150, voxel_size=0.3)
    rows = {tuple(r) for r in budget_only.tolist()}
    assert both.shape[0] < budget_only.shape[0] and all(tuple(r) in rows for r in both.tolist())
    capped, _ = points_from_depth(depth, E, K, conf=conf, max_points_per_frame=150, voxel_size=0.3, max_points=20)
    rows = {tuple(r) for r in both.tolist()}
    assert capped.shape[0] == 20 and all(tuple(r) in rows for r in capped.tolist())
    assert full.shape[0] > budget_only.shape[0]


@pytest.mark.parametrize("kw", [{"max_points_per_frame": 0}, {"max_points_per_frame": -3},
                                {"max_points_per_frame": 2.5}, {"max_points_per_frame": True},
                                {"voxel_size": 0.0}, {"voxel_size": -1.0}, {"voxel_size": float("nan")},
                                {"voxel_size": float("inf")}, {"voxel_size": True}, {"voxel_size": "1"}])
def test_points_from_depth_checks_budget_and_voxel(kw):
    depth, E, K, conf = _random_depth_scene()
    with pytest.raises(ValueError, match=next(iter(kw))):
        points_from_depth(depth, E, K, conf=conf, **kw)


def test_points_from_depth_tiny_voxel_is_refused():
    depth, E, K, conf = _random_depth_scene()
    with pytest.raises(ValueError, match="too small"):
        points_from_depth(depth, E, K, voxel_size=1e-300)
