"""Format writers: one scene's files in the ScanNet++ layout (PLY, segments, the iPhone stream
in release or extracted form, iphone/colmap, the DSLR stream with dslr/colmap and
nerfstudio/transforms.json). The stream encoders (rgb.mkv, depth.bin) are
:mod:`instrack.streams`'.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import fpmath

from ..camera import Camera
from ..codecs import sensor_depth_to_mm
from ..geometry import cam_to_world_to_colmap, scannetpp_nerfstudio_from_c2w
from ..scannetpp import ScenePaths
from ..seeds import derive_rng
from ..streams import DEPTH_H, DEPTH_W
from .capture import (SceneModel, anon_mask, colmap_points2d, dslr_trajectory, iphone_trajectory,
                      render_depth, stamp_number)
from .config import SynthConfig
from .room import FURNITURE, assemble, build_room


# ---------------------------------------------------------------------------------------------
# writing
def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> None:
    """Binary little-endian PLY: float x y z, uchar red green blue; uchar-counted int faces."""
    vd = np.empty(len(vertices), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                        ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vd["x"], vd["y"], vd["z"] = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    vd["red"], vd["green"], vd["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    fd = np.empty(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    fd["n"] = 3
    fd["i"] = faces
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(vertices)}\nproperty float x\nproperty float y\n"
              "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vd.tobytes())
        fh.write(fd.tobytes())


def _dump_json(path: Path, obj, indent=None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=indent))


def write_scene(root: Path, scene_id: str, seed: int, cfg: SynthConfig,
                objects: list[tuple[int, str]] | None = None) -> dict:
    """Write one synthetic scene under ``root/data/scene_id``; returns a summary dict."""
    rng = derive_rng(seed, scene_id, "synth")
    from_spec = objects is not None
    if objects is None:
        objects = [(k + 1, FURNITURE[k % len(FURNITURE)][0]) for k in range(cfg.n_objects)]
    parts, room = build_room(rng, cfg, objects, label_surfaces=not from_spec)
    vertices, faces, colors, seg, groups = assemble(parts, cfg, scene_id)
    paths = ScenePaths(Path(root), scene_id)
    write_ply(paths.mesh, vertices, faces, colors)
    paths.mesh_mask.write_text("")
    _dump_json(paths.segments, {"params": {"segMinVerts": cfg.segment_size, "kThresh": 0.0},
                                "sceneId": scene_id, "segIndices": seg.tolist()})
    _dump_json(paths.segments_anno, {"sceneId": f"scannetpp.{scene_id}", "appId": "instrack.synth",
                                     "annId": 0, "segGroups": groups}, indent=1)
    model = SceneModel.of(vertices, faces, colors)
    poses = iphone_trajectory(rng, room, cfg)
    points_rng = derive_rng(seed, scene_id, "points2d")
    _write_iphone(paths, cfg, model, poses, rng, derive_rng(seed, scene_id, "depth-noise"),
                  points_rng)
    if cfg.dslr_frames:
        _write_dslr(paths, cfg, model, dslr_trajectory(rng, room, cfg), points_rng)
    return {"scene_id": scene_id, "vertices": len(vertices), "faces": len(faces),
            "objects": len(groups), "frames": len(poses)}


def _write_dslr(paths, cfg, model: SceneModel, dposes, points_rng):
    """The DSLR stream: fisheye JPEGs, anonymization masks, dslr/colmap, transforms.json."""
    import cv2

    w, h = cfg.dslr_width, cfg.dslr_height
    fcam = Camera("OPENCV_FISHEYE", w, h, (0.46 * w, 0.46 * w, w / 2 + 0.7, h / 2 - 0.4,
                                           -0.02, 0.003, -0.0005, 0.00005))
    paths.dslr_images_dir.mkdir(parents=True, exist_ok=True)
    images, frames, test_frames = [], [], []
    for k, T in enumerate(dposes):
        name = f"DSC{k + 1:05d}.JPG"
        rgb = model.colour_image(fcam, T)
        cv2.imwrite(str(paths.dslr_images_dir / name), rgb[:, :, ::-1],
                    [cv2.IMWRITE_JPEG_QUALITY, 92])
        if cfg.anonymize_every:
            paths.dslr_mask_dir.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(paths.dslr_mask_dir / name.replace(".JPG", ".png")),
                        anon_mask(w, h, k, cfg.anonymize_every))
        images.append((name, T))
        rec = {"file_path": name, "transform_matrix": scannetpp_nerfstudio_from_c2w(T).tolist(),
               "mask_path": name.replace(".JPG", ".png"), "is_bad": bool(k % 11 == 5)}
        (test_frames if k % 10 == 9 else frames).append(rec)
    _write_colmap(paths.dslr_colmap, "OPENCV_FISHEYE", fcam, tuple(fcam.params), images,
                  model.vertices, points_rng)
    fx, fy, cx, cy, k1, k2, k3, k4 = fcam.params
    _dump_json(paths.dslr_transforms, {
        "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": w, "h": h, "k1": k1, "k2": k2,
        "k3": k3, "k4": k4, "camera_model": "OPENCV_FISHEYE", "frames": frames,
        "test_frames": test_frames, "has_mask": bool(cfg.anonymize_every)}, indent=1)


def _pose_record(i: int, T: np.ndarray, n: int, unaligned: np.ndarray, cam: Camera,
                 cfg: SynthConfig) -> dict:
    """One frame of pose_intrinsic_imu.json; ``aligned_pose`` drifts from the images' pose T
    by ``cfg.aligned_drift_m`` at the last frame."""
    drift = np.asarray([1.0, -0.5, 0.25]) / np.linalg.norm([1.0, -0.5, 0.25])
    aligned = T.copy()
    aligned[:3, 3] += cfg.aligned_drift_m * i / max(1, n - 1) * drift
    return {"timestamp": round(i / 60.0, 6), "pose": fpmath.matmul(unaligned, T).tolist(),
            "intrinsic": cam.K.tolist(),
            "imu": {"gravity": [0.0, 0.0, -9.81], "rotation_rate": [0.0, 0.0, 0.0]},
            "aligned_pose": aligned.tolist()}


def _write_iphone(paths, cfg, model: SceneModel, poses, rng, noise_rng, points_rng) -> None:
    """pose_intrinsic_imu.json, the RGB / mask / depth streams (release or extracted form) and
    iphone/colmap."""

    from ..streams import VideoWriter, write_depth_bin

    cam = Camera("PINHOLE", cfg.width, cfg.height,
                 (0.78 * cfg.width, 0.78 * cfg.width, cfg.width / 2, cfg.height / 2))
    dcam = cam.scaled(DEPTH_W, DEPTH_H)  # the LiDAR map is 256x192 whatever the RGB size

    d = paths.iphone_dir
    d.mkdir(parents=True, exist_ok=True)
    unaligned = np.eye(4)
    unaligned[:3, 3] = rng.normal(0, 1, 3)
    rgb_video = (VideoWriter(paths.iphone_dir / "rgb.mkv", fast=cfg.fast_video)
                 if cfg.release_form else None)
    mask_video = (VideoWriter(paths.iphone_dir / "rgb_mask.mkv", gray=True, fast=cfg.fast_video)
                  if cfg.release_form and cfg.anonymize_every else None)
    meta, depth_frames = {}, []
    gap_at, gap_k = (tuple(cfg.video_gap) + (0, 0))[:2]
    gap = range(gap_at + 1, gap_at + 1 + gap_k) if gap_k else range(0)
    for i, T in enumerate(poses):
        fid = f"frame_{i:06d}"
        meta[fid] = _pose_record(i, T, len(poses), unaligned, cam, cfg)
        if not cfg.release_form and i % cfg.image_stride:
            continue  # extracted form: only every k-th frame was extracted
        bgr = _colour(model, cam, T, cfg.render_scale)[:, :, ::-1]
        if cfg.stamp_frames:
            bgr = stamp_number(bgr, i)
        mask = anon_mask(cam.width, cam.height, i, cfg.anonymize_every)
        z = render_depth(model.depth_caster, dcam, T, model.vertices, model.faces, model.planes)
        z = (z * (1 + cfg.depth_noise * noise_rng.standard_normal(z.shape, np.float32))
             ).astype(np.float32)  # the sensor's float32 metres
        if cfg.release_form:
            if i not in gap:  # the phone dropped these slots; the sensor did not
                rgb_video.write(bgr, i)
                if mask_video:
                    mask_video.write(mask, i)
            depth_frames.append(z)
            continue
        _write_extracted_frame(paths, fid, bgr, z, mask if cfg.anonymize_every else None)
    if rgb_video:
        rgb_video.close()
    if mask_video:
        mask_video.close()
    if cfg.release_form:
        write_depth_bin(paths.iphone_depth_bin, depth_frames, cfg.depth_encoding)
    _dump_json(paths.iphone_poses, meta)
    if cfg.colmap_unregistered_every:
        _write_colmap(paths.iphone_colmap, "OPENCV", cam,
                      tuple(cam.params) + tuple(float(k) for k in cfg.iphone_distortion),
                      [(f"frame_{i:06d}.jpg", T) for i, T in enumerate(poses)
                       if i % cfg.colmap_unregistered_every != cfg.colmap_unregistered_every - 3],
                      model.vertices, points_rng)


def _write_extracted_frame(paths, fid: str, bgr: np.ndarray, z: np.ndarray, mask) -> None:
    """One iPhone frame in the extracted form: rgb/ JPEG, depth/ PNG in mm (as the toolkit
    extracts depth.bin), rgb_masks/ PNG when the scene has masks."""
    import cv2

    paths.iphone_rgb_dir.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(paths.iphone_rgb(fid)), bgr, [cv2.IMWRITE_JPEG_QUALITY, 92])
    paths.iphone_depth_dir.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(paths.iphone_depth(fid)), sensor_depth_to_mm(z))
    if mask is not None:
        paths.iphone_mask_dir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(paths.iphone_mask(fid)), mask)


def _write_colmap(directory: Path, model: str, cam: Camera, params: tuple, images, vertices,
                  rng) -> None:
    """cameras.txt (one camera) and images.txt (pose line + POINTS2D line per image), with
    the header comments COLMAP writes."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: 1\n"
        f"1 {model} {cam.width} {cam.height} {' '.join(f'{p:.17g}' for p in params)}\n")
    lines = []
    for k, (name, T) in enumerate(images):
        q, t = cam_to_world_to_colmap(T)
        lines.append(f"{k + 1} {' '.join(f'{x:.17g}' for x in q)} "
                     f"{' '.join(f'{x:.17g}' for x in t)} 1 {name}\n"
                     f"{colmap_points2d(vertices, cam, T, rng)}\n")
    (directory / "points3D.txt").write_text(  # the release has it; a header is enough here
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n")
    (directory / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
        "#   POINTS2D[] as (X, Y, POINT3D_ID)\n"
        f"# Number of images: {len(images)}, mean observations per image: 6\n" + "".join(lines))


def _colour(model, cam, T, scale: int):
    """The frame's colour image; rendered at 1/scale and resized up when scale > 1."""
    if scale <= 1:
        return model.colour_image(cam, T)
    import cv2

    small = cam.scaled(max(1, cam.width // scale), max(1, cam.height // scale))
    return cv2.resize(model.colour_image(small, T), (cam.width, cam.height),
                      interpolation=cv2.INTER_LINEAR)
