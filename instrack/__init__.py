"""instrack: regenerate the InsTrack dataset from scenes in the ScanNet++ layout.

Conventions (stated once, used everywhere in the package):

* Units: metres, radians inside the code (degrees only in configs, suffix ``_deg``).
* Camera axes: OpenCV (x right, y down, z forward).
* Poses: ``cam_to_world`` 4x4 float64, mapping camera coordinates to the mesh's "aligned" world
  frame (z up in ScanNet++). COLMAP's ``(q, t)`` are world-to-camera and are inverted on read.
* Pixels: ``uv`` = (x, y) in pixels with pixel centres at +0.5 (COLMAP convention: pixel
  (row i, col j) has centre ``(j + 0.5, i + 0.5)``); ``ij`` = (row, col) integer indices.
* Ids: ``object_id`` is the segGroup ``objectId`` of ``segments_anno.json`` (as the ScanNet++
  toolkit paints it; its ``id`` is kept as ``group_id``); instance id 0 =
  background or unannotated; face id -1 = no hit.
* Depth: camera z in metres (float32 in memory), uint16 millimetres on disk, 0 = invalid.
* Boxes: tight, inclusive ``xyxy`` pixel indices.
* Masks on the wire: COCO RLE (column-major, pycocotools-compatible, ``counts`` a UTF-8 string).
"""

__version__ = "0.1.0"


def docs_ref(page: str, anchor: str = "") -> str:
    """Where the documentation explains a rule: ``docs/<page>.md#<anchor>`` of instrack's source,
    whose site (``make docs``) has the same pages as ``<page>.html``. The card and messages cite
    it; ``tests/test_docs.py`` checks that every page and anchor cited exists."""
    return f"docs/{page}.md" + (f"#{anchor}" if anchor else "")
