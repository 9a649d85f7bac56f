"""Ray casters behind one small interface, and per-frame rasterization on top of them.

A caster is built once per scene mesh and answers ``cast(origin, directions)`` for one frame:
``face_id : (N,) int32`` (-1 = no hit) and ``t : (N,) float32`` (ray parameter along the given
directions; inf on a miss), optionally barycentrics ``(u, v)``. Backends:

* ``auto`` (default): ``embree-packets`` when its compiled kernel is there, else ``embree``.
* ``embree``: embreex, rays cast in chunks from a thread pool (embreex releases the GIL).
* ``embree-packets``: Embree 3 with coherent ray streams through a small compiled kernel
  (``_packets.cpp``, plain C ABI over ctypes; built by ``pip install`` and ``make build``).
* ``open3d``: open3d's ``RaycastingScene``, an independent implementation used as a cross-check
  and as the peer in ``benchmarks/raster.py``.

Embree works in float32, so every backend subtracts a local origin (the mesh's bounding-box
centre, in float64) from vertices and camera centres before building: a mesh 1 km from the
origin would otherwise change ~0.5% of the pixels.
"""

from __future__ import annotations

from .casters import Caster, EmbreeCaster, Hits, Open3dCaster, make_caster  # noqa: F401
