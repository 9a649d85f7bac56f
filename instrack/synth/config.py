"""The synthetic scene's settings (``instrack synth``'s options are generated from them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class SynthConfig:
    """How one synthetic scene is made."""

    faces: int = 20000
    """target face count (furniture ~30%, room surfaces the rest; reached within a few %)"""
    frames: int = 240
    """iPhone frames in pose_intrinsic_imu.json (the 'video')"""
    image_stride: int = 1
    """write an RGB JPEG for every k-th iPhone frame only (the rest are 'not extracted')"""
    width: int = 192
    """iPhone RGB width in pixels (the real stream is 1920)"""
    height: int = 144
    """iPhone RGB height in pixels (the real stream is 1440)"""
    laps: int = 2
    """loops of the room the iPhone walks; later laps revisit the first lap's views"""
    lap_jitter_m: float = 0.01
    """how far (metres) later laps stray from the first"""
    speed_variation: float = 0.8
    """walking speed varies by this fraction along the loop (people slow down and dwell;
    0 = constant speed)"""
    n_objects: int = 10
    """furniture instances when no spec gives the objects"""
    dslr_frames: int = 24
    """DSLR images (0 = no DSLR stream)"""
    dslr_width: int = 219
    """DSLR width in pixels (the real resized images are 1752)"""
    dslr_height: int = 146
    """DSLR height in pixels (the real resized images are 1168)"""
    segment_size: int = 1
    """vertices per segment: 1 = identity segIndices, one segment per vertex, as the current
    ScanNet++ release; >1 writes segments with gaps in their ids (checks map reading)"""
    offset_m: tuple = (0.0, 0.0, 0.0)
    """translation of the whole scene (to test float32 precision far from the origin)"""
    depth_noise: float = 0.005
    """relative std of the iPhone sensor depth noise"""
    release_form: bool = True
    """write the iPhone stream as the release ships it (rgb.mkv, rgb_mask.mkv, depth.bin);
    False: extracted rgb/*.jpg, rgb_masks/*.png, depth/*.png"""
    depth_encoding: Literal["lz4-u16", "deflate-f32", "deflate-f32-frames"] = "lz4-u16"
    """depth.bin encoding (release form): deflate-f32, lz4-u16 or deflate-f32-frames"""
    anonymize_every: int = 7
    """every k-th iPhone frame (and DSLR image) gets an anonymized rectangle in its mask
    (0 = no masks written)"""
    stamp_frames: bool = False
    """draw each iPhone frame's number as a 12-bit block code at the top of its RGB (tests
    read it back to check which video frame landed where)"""
    colmap_unregistered_every: int = 10
    """iphone/colmap registers every frame but every k-th (0 = no iphone/colmap)"""
    iphone_distortion: tuple = (0.0, 0.0, 0.0, 0.0)
    """k1 k2 p1 p2 written into iphone/colmap/cameras.txt (OPENCV) while the images stay
    pinhole, as on real data, where the toolkit ignores them"""
    aligned_drift_m: float = 0.0
    """aligned_pose drifts from the COLMAP poses (the images' own) linearly along the walk,
    this far at the last frame (the real aligned poses are ARKit's, not COLMAP's)"""
    video_gap: tuple = (0, 0)
    """A,K: rgb.mkv / rgb_mask.mkv leave out the K time slots after decoded frame A (a
    timestamp gap; poses and depth.bin keep every slot); 0,0 = none"""
    object_id_offset: int = 0
    """each segGroup's id is its objectId + this (real files may have id != objectId; maps,
    prompts and text name the objectId)"""
    render_scale: int = 1
    """iPhone colour images rendered at 1/k of their size and resized up: a scene that costs a
    fraction to write, for measuring what the stages cost (doctor's calibration), whose cost
    does not depend on what the pixels show; 1 for scenes to look at"""
    fast_video: bool = False
    """rgb.mkv and rgb_mask.mkv encoded with x264's assembly and threads: faster, but the
    bytes then differ between runs and CPUs (calibration scenes only, never fixtures)"""
