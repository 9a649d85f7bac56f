"""Readers on small real-format fixtures written by hand, expected values written out as numbers.

Nothing here goes through ``instrack.synth`` or the geometry helpers the readers use: a
convention shared by the writer and the reader (the way the synthetic scenes are made) would
pass every round trip, so each expectation is computed by hand in the comments.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from instrack.scannetpp import ScenePaths, read_colmap_cameras, read_colmap_images, read_frames

# COLMAP images.txt as COLMAP writes it: two lines per image, the second its POINTS2D
# (X, Y, POINT3D_ID triples; -1 = not triangulated; empty for an image without points).
IMAGES_TXT = """\
# Image list with two lines of data per image:
#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME
#   POINTS2D[] as (X, Y, POINT3D_ID)
# Number of images: 3, mean observations per image: 2
1 1 0 0 0 0 0 0 1 DSC00001.JPG
100.5 200.25 17 300.0 50.0 -1
2 0.7071067811865476 0 0.7071067811865476 0 1 2 3 1 DSC00002.JPG

3 0 1 0 0 0.5 0 0 1 DSC00003.JPG
10.0 20.0 5 30.0 40.0 6 50.0 60.0 -1
"""
CAMERAS_TXT = """\
# Camera list with one line of data per camera:
#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
# Number of cameras: 1
1 OPENCV_FISHEYE 219 146 100.5 101.5 109.5 73.0 0.01 -0.002 0.0003 -0.00004
"""
# Expected camera-to-world (OpenCV axes), by hand from world-to-camera (R(q), t):
#   image 1: q = identity, t = 0                      -> identity
#   image 2: q = (cos 45, 0, sin 45, 0): R = R_y(90) = [[0,0,1],[0,1,0],[-1,0,0]], t = (1,2,3)
#            c2w rotation R^T = [[0,0,-1],[0,1,0],[1,0,0]]; centre -R^T t = (3, -2, -1)
#   image 3: q = (0, 1, 0, 0): R = R_x(180) = diag(1, -1, -1), t = (0.5, 0, 0)
#            c2w rotation diag(1, -1, -1); centre -R^T t = (-0.5, 0, 0)
EXPECTED_C2W = {
    "DSC00001.JPG": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    "DSC00002.JPG": [[0, 0, -1, 3], [0, 1, 0, -2], [1, 0, 0, -1], [0, 0, 0, 1]],
    "DSC00003.JPG": [[1, 0, 0, -0.5], [0, -1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]],
}

# dslr/nerfstudio/transforms.json as the toolkit writes it (common/utils/nerfstudio.py:
# c2w[0:3, 1:3] *= -1; c2w = c2w[[1, 0, 2, 3], :]; c2w[2, :] *= -1), worked by hand for
#   c2w = [[0, 0, 1, 1], [-1, 0, 0, 2], [0, -1, 0, 3], [0, 0, 0, 1]]
#   (camera at (1, 2, 3) looking along world +x, image right = world -y, image down = -z):
#   negate columns 1, 2 of the top rows: [[0, 0, -1, 1], [-1, 0, 0, 2], [0, 1, 0, 3], ...]
#   swap rows 0 and 1:                   [[-1, 0, 0, 2], [0, 0, -1, 1], [0, 1, 0, 3], ...]
#   negate row 2:                        [[-1, 0, 0, 2], [0, 0, -1, 1], [0, -1, 0, -3], ...]
TRANSFORM_MATRIX = [[-1, 0, 0, 2], [0, 0, -1, 1], [0, -1, 0, -3], [0, 0, 0, 1]]
NS_EXPECTED_C2W = [[0, 0, 1, 1], [-1, 0, 0, 2], [0, -1, 0, 3], [0, 0, 0, 1]]


@pytest.fixture()
def dslr_scene(tmp_path):
    p = ScenePaths(tmp_path, "0a1b2c3d4e")
    p.dslr_colmap.mkdir(parents=True)
    (p.dslr_colmap / "cameras.txt").write_text(CAMERAS_TXT)
    (p.dslr_colmap / "images.txt").write_text(IMAGES_TXT)
    p.dslr_images_dir.mkdir(parents=True)
    for name in EXPECTED_C2W:
        (p.dslr_images_dir / name).write_bytes(b"")
    p.dslr_transforms.parent.mkdir(parents=True)
    p.dslr_transforms.write_text(json.dumps({
        "camera_model": "OPENCV_FISHEYE", "fl_x": 100.5, "fl_y": 101.5, "cx": 109.5,
        "cy": 73.0, "w": 219, "h": 146, "k1": 0.01, "k2": -0.002, "k3": 0.0003, "k4": -0.00004,
        "frames": [{"file_path": "DSC00002.JPG", "transform_matrix": TRANSFORM_MATRIX}],
        "test_frames": [{"file_path": "DSC00003.JPG", "transform_matrix": TRANSFORM_MATRIX,
                         "is_bad": True}]}))
    return p


def test_colmap_images_txt_with_points2d_lines_is_read_as_written(tmp_path):
    f = tmp_path / "images.txt"
    f.write_text(IMAGES_TXT)
    got = read_colmap_images(f)
    assert [g[0] for g in got] == list(EXPECTED_C2W)  # POINTS2D lines are never images
    assert [g[1] for g in got] == [1, 1, 1] and all(g[3] is None for g in got)
    for name, _, T, _ in got:
        np.testing.assert_allclose(T, EXPECTED_C2W[name], atol=1e-12)


def test_colmap_cameras_txt_fisheye(tmp_path):
    f = tmp_path / "cameras.txt"
    f.write_text(CAMERAS_TXT)
    cam = read_colmap_cameras(f)[1]
    assert (cam.model, cam.width, cam.height) == ("OPENCV_FISHEYE", 219, 146)
    np.testing.assert_allclose(cam.K, [[100.5, 0, 109.5], [0, 101.5, 73.0], [0, 0, 1]])
    np.testing.assert_allclose(cam.distortion, [0.01, -0.002, 0.0003, -0.00004])


def test_dslr_frames_from_colmap_and_from_transforms_json(dslr_scene):
    by_colmap = {f.frame_id: f for f in read_frames(dslr_scene, "dslr")}
    assert sorted(by_colmap) == ["DSC00001", "DSC00002", "DSC00003"]
    for name, T in EXPECTED_C2W.items():
        np.testing.assert_allclose(by_colmap[name[:-4]].cam_to_world, T, atol=1e-12)
    assert by_colmap["DSC00003"].is_bad and not by_colmap["DSC00002"].is_bad  # from the json
    from instrack.scannetpp import read_dslr_frames

    ns = {f.frame_id: f for f in read_dslr_frames(dslr_scene, source="nerfstudio")}
    np.testing.assert_allclose(ns["DSC00002"].cam_to_world, NS_EXPECTED_C2W, atol=0)
    cam = ns["DSC00002"].camera
    assert cam.model == "OPENCV_FISHEYE" and (cam.width, cam.height) == (219, 146)
    np.testing.assert_allclose(cam.params, [100.5, 101.5, 109.5, 73.0, 0.01, -0.002, 0.0003,
                                            -0.00004])


def test_iphone_pose_intrinsic_imu_json(tmp_path):
    """pose_intrinsic_imu.json as the release has it: per frame ``aligned_pose`` (camera to
    world, OpenCV axes, mesh frame), ``intrinsic`` (3x3 at the RGB size), ``pose`` and ``imu``
    (not used); a frame with a non-finite pose keeps a reason to be dropped."""
    p = ScenePaths(tmp_path, "0a1b2c3d4e")
    p.iphone_rgb_dir.mkdir(parents=True)
    import cv2

    for k in (0, 1):
        cv2.imwrite(str(p.iphone_rgb(f"frame_{k:06d}")), np.zeros((36, 48, 3), np.uint8))
    pose = [[0, 0, 1, 1.5], [-1, 0, 0, 2.0], [0, -1, 0, 1.25], [0, 0, 0, 1]]
    K = [[40.0, 0, 24.25], [0, 41.0, 18.5], [0, 0, 1]]
    p.iphone_poses.write_text(json.dumps({
        "frame_000000": {"aligned_pose": pose, "intrinsic": K, "pose": pose,
                         "imu": {"timestamp": 0.0}},
        "frame_000001": {"aligned_pose": [[float("nan")] * 4] * 4, "intrinsic": K}}))
    frames = read_frames(p, "iphone")
    assert [f.frame_id for f in frames] == ["frame_000000", "frame_000001"]
    np.testing.assert_allclose(frames[0].cam_to_world, pose, atol=0)
    np.testing.assert_allclose(frames[0].camera.K, K, atol=0)
    assert (frames[0].camera.width, frames[0].camera.height) == (48, 36)
    assert frames[0].pose_problem is None and frames[1].pose_problem


def test_binary_ply_segments_and_annotation(tmp_path):
    """A binary little-endian PLY as the release's mesh_aligned_0.05.ply is laid out (float
    xyz, uchar rgb, int list faces), segments.json and segments_anno.json, all written here;
    the object of each vertex and face worked out by hand."""
    import struct

    from instrack.scannetpp import Scene

    p = ScenePaths(tmp_path, "0a1b2c3d4e")
    p.mesh.parent.mkdir(parents=True)
    verts = [(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (1.0, 1.0, 0.5), (2.0, 2.0, 2.0)]
    faces = [(0, 1, 2), (1, 3, 2), (3, 4, 2)]
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\n"
              "property float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
              "property uchar blue\nelement face 3\nproperty list uchar int vertex_indices\n"
              "end_header\n").encode()
    body = b"".join(struct.pack("<fffBBB", *v, 10, 20, 30) for v in verts)
    body += b"".join(struct.pack("<Biii", 3, *f) for f in faces)
    p.mesh.write_bytes(header + body)
    # segments: vertices 0,1 -> segment 40; 2 -> 41; 3,4 -> 42 (ids are labels, not 0..V-1)
    p.segments.write_text(json.dumps({"sceneId": "0a1b2c3d4e", "segIndices": [40, 40, 41, 42, 42]}))
    p.segments_anno.write_text(json.dumps({"sceneId": "0a1b2c3d4e", "segGroups": [
        {"id": 3, "objectId": 3, "label": "table", "segments": [40, 41]},
        {"id": 9, "objectId": 9, "label": "lamp", "segments": [42]},
        {"id": 0, "objectId": 0, "label": "background", "segments": []}]}))
    scene = Scene(tmp_path, "0a1b2c3d4e")
    mesh = scene.mesh()
    np.testing.assert_array_equal(mesh.faces, faces)
    np.testing.assert_allclose(mesh.vertices, verts)
    anno = scene.annotation()
    # vertices: 0, 1, 2 -> table (3); 3, 4 -> lamp (9)
    np.testing.assert_array_equal(anno.vertex_object, [3, 3, 3, 9, 9])
    # faces by majority of their vertices: (0,1,2) -> 3; (1,3,2) -> 3 (two of three);
    # (3,4,2) -> 9 (two of three)
    np.testing.assert_array_equal(anno.face_object, [3, 3, 9])
    assert [g.id for g in anno.groups] == [3, 9] and anno.skipped_groups[0]["id"] == 0


# PLY layouts the numpy reader takes and those it hands to trimesh: each written by hand, the
# arrays expected written out; both readers must give them (the module's two paths agree)
_PLY_VERTS = [(0.0, 0.0, 0.0), (1.5, 0.0, 0.25), (0.0, 2.0, -1.0), (1.0, 1.0, 0.5)]
_PLY_TRIS = [(0, 1, 2), (1, 3, 2)]


def _ply_bytes(fmt: str, coord: str = "float", index: str = "int",
               count: str = "uchar", extra_vertex: bool = False, extra_element: bool = False,
               quads: bool = False) -> bytes:
    import struct

    order = ">" if fmt == "binary_big_endian" else "<"
    c = {"float": "f", "double": "d"}[coord]
    i = {"int": "i", "uint": "I"}[index]
    n = {"uchar": "B", "ushort": "H"}[count]
    props = "".join(f"property {coord} {a}\n" for a in "xyz")
    props += "property uchar red\nproperty uchar green\nproperty uchar blue\n"
    if extra_vertex:  # normals and alpha, as Open3D and MeshLab write
        props += "".join(f"property float n{a}\n" for a in "xyz") + "property uchar alpha\n"
    faces = [(0, 1, 3, 2)] if quads else _PLY_TRIS
    head = f"ply\nformat {fmt} 1.0\ncomment written by hand\nelement vertex {len(_PLY_VERTS)}\n"
    head += props
    if extra_element:  # an element of scalars between vertices and faces
        head += "element material 2\nproperty ushort id\nproperty float shininess\n"
    head += (f"element face {len(faces)}\nproperty list {count} {index} vertex_indices\n"
             "end_header\n")
    colour = [(10, 20, 30), (40, 50, 60), (70, 80, 90), (250, 251, 252)]
    if fmt == "ascii":
        body = "".join(" ".join(str(x) for x in (*v, *col)) + "\n"
                       for v, col in zip(_PLY_VERTS, colour))
        body += "".join(f"{len(f)} " + " ".join(map(str, f)) + "\n" for f in faces)
        return head.encode() + body.encode()
    body = b""
    for v, col in zip(_PLY_VERTS, colour):
        body += struct.pack(order + c * 3 + "BBB", *v, *col)
        if extra_vertex:
            body += struct.pack(order + "fffB", 0.0, 0.0, 1.0, 255)
    if extra_element:
        body += struct.pack(order + "Hf", 7, 0.5) + struct.pack(order + "Hf", 8, 0.25)
    for f in faces:
        body += struct.pack(order + n + i * len(f), len(f), *f)
    return head.encode() + body


@pytest.mark.parametrize("layout", [
    {"fmt": "binary_little_endian"},
    {"fmt": "binary_little_endian", "extra_vertex": True, "extra_element": True},
    {"fmt": "binary_big_endian", "coord": "double", "index": "uint", "count": "ushort"},
    {"fmt": "binary_big_endian", "extra_vertex": True},
    {"fmt": "ascii"},
])
def test_ply_layouts_numpy_and_trimesh_agree(tmp_path, layout):

    from instrack import ply

    p = tmp_path / "mesh.ply"
    p.write_bytes(_ply_bytes(**layout))
    mesh = ply.read_mesh(p, "0a1b2c3d4e")
    np.testing.assert_array_equal(mesh.vertices, _PLY_VERTS)
    np.testing.assert_array_equal(mesh.faces, _PLY_TRIS)
    np.testing.assert_array_equal(mesh.colors, [(10, 20, 30), (40, 50, 60), (70, 80, 90),
                                                (250, 251, 252)])
    assert mesh.vertices.dtype == np.float64 and mesh.faces.dtype == np.int32
    header = ply._read_header(p, None)
    fast = ply._read_binary(p, header, None) if layout["fmt"] != "ascii" else None
    assert (fast is None) == (layout["fmt"] == "ascii")  # binary layouts take the numpy path
    v, f, c = ply._read_with_trimesh(p, None)
    np.testing.assert_array_equal(v, mesh.vertices)
    np.testing.assert_array_equal(f, mesh.faces)
    np.testing.assert_array_equal(np.asarray(c)[:, :3], mesh.colors)


def test_ply_quads_go_to_trimesh_and_truncation_is_named(tmp_path):
    from instrack import ply
    from instrack.errors import DataError

    p = tmp_path / "quads.ply"
    p.write_bytes(_ply_bytes("binary_little_endian", quads=True))
    assert ply._read_binary(p, ply._read_header(p, None), None) is None
    try:  # trimesh triangulates the quad or refuses it; either way never a 4-column array
        mesh = ply.read_mesh(p, "0a1b2c3d4e")
        assert mesh.faces.shape == (2, 3)
    except DataError as exc:
        assert "0a1b2c3d4e" in str(exc) and str(p) in str(exc)
    t = tmp_path / "short.ply"
    b = _ply_bytes("binary_little_endian")
    t.write_bytes(b[:-6])  # the last face cut
    with pytest.raises(DataError) as ei:
        ply.read_mesh(t, "0a1b2c3d4e")
    assert "truncated" in str(ei.value) and str(t) in str(ei.value) and "0a1b2c3d4e" in str(
        ei.value)


def test_face_areas_by_hand():
    from instrack.scene import Mesh

    v = np.array([(0, 0, 0), (2, 0, 0), (0, 3, 0), (0, 0, 4)], np.float64)
    m = Mesh(v, np.array([(0, 1, 2), (0, 1, 3), (1, 2, 3)], np.int32), np.zeros((4, 3), np.uint8))
    # right triangles 2x3 / 2 = 3 and 2x4 / 2 = 4; the third: |(-2,3,0) x (-2,0,4)| / 2 =
    # |(12, 8, 6)| / 2 = sqrt(244) / 2
    np.testing.assert_allclose(m.face_areas(), [3.0, 4.0, np.sqrt(244) / 2], rtol=1e-15)
    rng = np.random.default_rng(0)
    v = rng.normal(size=(500, 3))
    f = rng.integers(0, 500, (2000, 3)).astype(np.int32)
    t = v[f]
    ref = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
    assert np.array_equal(Mesh(v, f, np.zeros((500, 3), np.uint8)).face_areas(), ref)


def _video_with_b_frames(path, codec: str, n: int = 40) -> list:
    """A video of moving bars and noise, B-frames on (x264 / x265 with 3 B-frames, a keyframe
    every 30): the BGR frames every decoder gives, decoded whole."""
    import av

    opts = {"libx264": {"x264-params": "bframes=3:b-pyramid=normal:keyint=30"},
            "libx265": {"x265-params": "bframes=3:keyint=30:log-level=error"}}[codec]
    rng = np.random.default_rng(0)
    with av.open(str(path), "w") as c:
        st = c.add_stream(codec, rate=60, options=opts)
        st.width, st.height, st.pix_fmt = 64, 48, "yuv420p"
        for k in range(n):
            img = rng.integers(0, 20, (48, 64, 3), dtype=np.uint8)
            img[:, (3 * k) % 56:(3 * k) % 56 + 8] += 180
            img[(2 * k) % 48, :] += 80
            for pkt in st.encode(av.VideoFrame.from_ndarray(img, format="bgr24")):
                c.mux(pkt)
        for pkt in st.encode():
            c.mux(pkt)
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="bgr24") for f in c.decode(c.streams.video[0])]


@pytest.mark.parametrize("codec", ["libx264", "libx265"])
def test_video_frames_skipping_unwanted_b_frames_are_the_same_pixels(tmp_path, codec):
    """The reader leaves out the non-reference frames nobody asked for: the frames it yields
    are pixel for pixel the whole decode's, in the toolkit's numbering, whichever frames are
    asked (B-frames among them), and fewer frames were decoded than the video holds."""
    import av

    from instrack import streams

    p = tmp_path / "rgb.mkv"
    ref = _video_with_b_frames(p, codec)
    info = streams.video_info(p)
    assert info.frames == len(ref) == 40 and info.pts is not None
    with av.open(str(p)) as c:
        types = [int(f.pict_type) for f in c.decode(c.streams.video[0])]  # 1 I, 2 P, 3 B
    assert 3 in types  # the encoder did make B-frames (AV_PICTURE_TYPE_B)
    for want in ([0, 39], list(range(0, 40, 5)), list(range(7, 40, 3)),
                 [i for i, t in enumerate(types) if t == 3], list(range(40))):
        got = dict(streams.iter_video_frames(p, want))
        assert sorted(got) == want
        for i in want:
            assert np.array_equal(got[i], ref[i]), (codec, i)
    with av.open(str(p)) as c:  # what was decoded for two wanted frames
        st = c.streams.video[0]
        decoded = sum(1 for _ in streams._skipping_frames(c, st, info.pts, {0, 39}))
    assert decoded < 40


def test_video_without_timestamps_is_decoded_whole(tmp_path):
    """A raw H.264 stream (no container timestamps): frames are counted as decoded."""
    import av

    from instrack import streams

    p = tmp_path / "rgb.h264"
    with av.open(str(p), "w", format="h264") as c:
        st = c.add_stream("libx264", rate=60)
        st.width, st.height, st.pix_fmt = 64, 48, "yuv420p"
        for k in range(10):  # frame k a flat grey of level 20 k + 10
            frame = av.VideoFrame.from_ndarray(np.full((48, 64, 3), 20 * k + 10, np.uint8),
                                               format="bgr24")
            for pkt in st.encode(frame):
                c.mux(pkt)
        for pkt in st.encode():
            c.mux(pkt)
    assert streams.video_info(p).pts is None
    got = dict(streams.iter_video_frames(p, [2, 5, 9]))
    assert sorted(got) == [2, 5, 9]
    for k, img in got.items():
        assert abs(float(img.mean()) - (20 * k + 10)) < 4, k


def test_frames_without_timestamps_fall_back_to_counting(tmp_path, monkeypatch):
    """A stream whose packets have timestamps but whose decoded frames have none (the
    decoder's first frame tells): the reader decodes it whole instead, the same frames."""
    from instrack import streams

    p = tmp_path / "rgb.mkv"
    ref = _video_with_b_frames(p, "libx264", n=12)

    def no_frame_pts(container, st, pts, want):
        raise streams._NoTimestamps
        yield  # a generator, as the real one

    monkeypatch.setattr(streams, "_skipping_frames", no_frame_pts)
    got = dict(streams.iter_video_frames(p, [1, 6, 11]))
    assert sorted(got) == [1, 6, 11]
    for i, img in got.items():
        assert np.array_equal(img, ref[i]), i
