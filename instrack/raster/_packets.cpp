// Packet ray casting with Embree 3 (coherent ray streams of 2 x 4 tiles; rtcIntersect8 for
// rays that are no image), called through ctypes.
//
// The Python side (instrack.raster.casters.EmbreePacketCaster) owns the threads: ctypes drops
// the GIL during a foreign call, so two Python threads casting two halves of a frame run on
// both cores. Rays arrive as camera-frame unit directions (float32, N x 3, row-major pixels)
// plus a camera-to-world rotation; an image's rays go in tiles of 2 x 4 neighbouring pixels,
// streamed to Embree a band of 4 rows at a time (see TILE_W, TILE_H, STREAM_W). Build: see the
// Makefile (g++ -O3 -shared -fPIC ... -lembree3).
#include <embree3/rtcore.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

extern "C" {

struct PkScene {
  RTCDevice device;
  RTCScene scene;
};

// config: Embree's device configuration ("isa=avx2": the caller pins the instruction set,
// since which one runs can move a hit on a shared edge; nullptr: Embree's choice).
void* pk_build(const float* vertices, int64_t nv, const int32_t* faces, int64_t nf,
               int robust, const char* config) {
  PkScene* s = new PkScene();
  s->device = rtcNewDevice(config);
  if (!s->device) {
    delete s;
    return nullptr;
  }
  s->scene = rtcNewScene(s->device);
  rtcSetSceneFlags(s->scene, robust ? RTC_SCENE_FLAG_ROBUST : RTC_SCENE_FLAG_NONE);
  rtcSetSceneBuildQuality(s->scene, RTC_BUILD_QUALITY_MEDIUM);
  RTCGeometry g = rtcNewGeometry(s->device, RTC_GEOMETRY_TYPE_TRIANGLE);
  float* vb = static_cast<float*>(rtcSetNewGeometryBuffer(
      g, RTC_BUFFER_TYPE_VERTEX, 0, RTC_FORMAT_FLOAT3, 3 * sizeof(float), nv));
  unsigned* ib = static_cast<unsigned*>(rtcSetNewGeometryBuffer(
      g, RTC_BUFFER_TYPE_INDEX, 0, RTC_FORMAT_UINT3, 3 * sizeof(unsigned), nf));
  for (int64_t i = 0; i < 3 * nv; ++i) vb[i] = vertices[i];
  for (int64_t i = 0; i < 3 * nf; ++i) ib[i] = static_cast<unsigned>(faces[i]);
  rtcCommitGeometry(g);
  rtcAttachGeometry(s->scene, g);
  rtcReleaseGeometry(g);
  rtcCommitScene(s->scene);
  return s;
}

void pk_free(void* handle) {
  PkScene* s = static_cast<PkScene*>(handle);
  if (!s) return;
  rtcReleaseScene(s->scene);
  rtcReleaseDevice(s->device);
  delete s;
}

// Packets of 8 rays (Embree's native width on AVX2; Debian's Embree 3 has no native 16-wide
// packets), filled from the ray indices idx[0..n) (n <= 8; unused lanes masked off and given
// ray idx[0]), from origin o, directions d (camera frame) rotated by R into the world.
static inline void fill_packet(RTCRayHit8& rh, int* valid, const float* o, const float* d,
                               const float* R, const int64_t* idx, int n) {
  const float inf = std::numeric_limits<float>::infinity();
  for (int k = 0; k < 8; ++k) {
    const int64_t i = idx[k < n ? k : 0];
    const float x = d[3 * i], y = d[3 * i + 1], z = d[3 * i + 2];
    valid[k] = k < n ? -1 : 0;
    rh.ray.org_x[k] = o[0];
    rh.ray.org_y[k] = o[1];
    rh.ray.org_z[k] = o[2];
    rh.ray.dir_x[k] = R[0] * x + R[1] * y + R[2] * z;
    rh.ray.dir_y[k] = R[3] * x + R[4] * y + R[5] * z;
    rh.ray.dir_z[k] = R[6] * x + R[7] * y + R[8] * z;
    rh.ray.tnear[k] = 0.0f;
    rh.ray.tfar[k] = inf;
    rh.ray.time[k] = 0.0f;
    rh.ray.mask[k] = 0xFFFFFFFFu;
    rh.ray.id[k] = static_cast<unsigned>(k);
    rh.ray.flags[k] = 0;
    rh.hit.geomID[k] = RTC_INVALID_GEOMETRY_ID;
    rh.hit.primID[k] = RTC_INVALID_GEOMETRY_ID;
    rh.hit.instID[0][k] = RTC_INVALID_GEOMETRY_ID;
  }
}

// Image rays go in tiles of TILE_W x TILE_H pixels (2 x 4: more coherent than 8 of a row, about
// a quarter faster at 1920x1440 on a 2M-face scan), in bands of TILE_H rows counted from the
// image's first row; which rays share a packet can move a hit on an edge shared by two faces, so
// callers cut frames into chunks on band boundaries (pk_tile_rows) and every byte stays the same
// for any chunking and thread count.
static const int TILE_W = 2, TILE_H = 4;

int pk_tile_rows() { return TILE_H; }

// The version of this file's C interface: the loader refuses a kernel built from another one
// (a stale build beside newer Python code would be called with the wrong arguments).
int pk_abi() { return 3; }

static inline void put_hits(const RTCRayHit8& rh, int n, const int64_t* loc, int32_t* face,
                            float* t) {
  const float inf = std::numeric_limits<float>::infinity();
  for (int k = 0; k < n; ++k) {
    const bool hit = rh.hit.geomID[k] != RTC_INVALID_GEOMETRY_ID;
    face[loc[k]] = hit ? static_cast<int32_t>(rh.hit.primID[k]) : -1;
    t[loc[k]] = hit ? rh.ray.tfar[k] : inf;
  }
}

// The pixels of rows [y0, y1) (y1 - y0 <= TILE_H), all columns, into face / t laid out
// row-major from row y0 (face[(y - y0) * width + x]). The band goes to Embree as ray streams
// (rtcIntersect1M, coherent) of STREAM_W columns, the rays of each 2 x 4 tile consecutive, so
// Embree's coherent-stream traversal takes them as 8-ray packets of neighbours: 20% faster
// than a rtcIntersect8 call per tile, measured single-threaded on the 2.1M-face scan at
// 1920x1440 (which rays share a stream follows from the image position alone).
static const int STREAM_W = 64;

static void cast_band(PkScene* s, RTCIntersectContext* ctx, const float* o, const float* d,
                      const float* R, int64_t y0, int64_t y1, int64_t width, int32_t* face,
                      float* t) {
  const float inf = std::numeric_limits<float>::infinity();
  alignas(64) RTCRayHit rays[TILE_H * STREAM_W];
  int64_t loc[TILE_H * STREAM_W];
  for (int64_t xs = 0; xs < width; xs += STREAM_W) {
    unsigned n = 0;
    for (int64_t x0 = xs; x0 < xs + STREAM_W && x0 < width; x0 += TILE_W)
      for (int64_t y = y0; y < y1; ++y)
        for (int64_t x = x0; x < x0 + TILE_W && x < width; ++x) {
          const int64_t i = y * width + x;
          const float dx = d[3 * i], dy = d[3 * i + 1], dz = d[3 * i + 2];
          RTCRayHit& r = rays[n];
          r.ray.org_x = o[0];
          r.ray.org_y = o[1];
          r.ray.org_z = o[2];
          r.ray.dir_x = R[0] * dx + R[1] * dy + R[2] * dz;
          r.ray.dir_y = R[3] * dx + R[4] * dy + R[5] * dz;
          r.ray.dir_z = R[6] * dx + R[7] * dy + R[8] * dz;
          r.ray.tnear = 0.0f;
          r.ray.tfar = inf;
          r.ray.time = 0.0f;
          r.ray.mask = 0xFFFFFFFFu;
          r.ray.id = n;
          r.ray.flags = 0;
          r.hit.geomID = RTC_INVALID_GEOMETRY_ID;
          r.hit.primID = RTC_INVALID_GEOMETRY_ID;
          r.hit.instID[0] = RTC_INVALID_GEOMETRY_ID;
          loc[n++] = (y - y0) * width + x;
        }
    rtcIntersect1M(s->scene, ctx, rays, n, sizeof(RTCRayHit));
    for (unsigned k = 0; k < n; ++k) {
      const bool hit = rays[k].hit.geomID != RTC_INVALID_GEOMETRY_ID;
      face[loc[k]] = hit ? static_cast<int32_t>(rays[k].hit.primID) : -1;
      t[loc[k]] = hit ? rays[k].ray.tfar : inf;
    }
  }
}

// Cast rays [a, b): origin o (3), directions d (N x 3, camera frame), rotation R (3 x 3,
// row-major, world = R @ d). Writes face ids (-1 = miss) and t (inf = miss) for [a, b).
// width > 0: the rays are an image's pixels, row-major, cast in tiles; [a, b) then starts on a
// band boundary (a multiple of TILE_H rows) and ends on one or at the image's end. width = 0:
// any rays, 8 consecutive ones a packet.
void pk_cast(void* handle, const float* o, const float* d, const float* R, int64_t a, int64_t b,
             int64_t width, int32_t* face, float* t) {
  PkScene* s = static_cast<PkScene*>(handle);
  RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
  if (width > 0) {
    const int64_t rows_end = (b + width - 1) / width;
    for (int64_t y0 = a / width; y0 < rows_end; y0 += TILE_H) {
      const int64_t y1 = y0 + TILE_H < rows_end ? y0 + TILE_H : rows_end;
      cast_band(s, &ctx, o, d, R, y0, y1, width, face + y0 * width, t + y0 * width);
    }
    return;
  }
  alignas(32) RTCRayHit8 rh;
  alignas(32) int valid[8];
  int64_t idx[8], loc[8];
  for (int64_t base = a; base < b; base += 8) {
    const int n = static_cast<int>((b - base) < 8 ? (b - base) : 8);
    for (int k = 0; k < n; ++k) idx[k] = loc[k] = base + k;
    fill_packet(rh, valid, o, d, R, idx, n);
    rtcIntersect8(valid, s->scene, &ctx, &rh);
    put_hits(rh, n, loc, face, t);
  }
}

// The raster stage's whole per-pixel work for rays [a, b), fused behind the cast, so no
// full-frame pass remains in Python (see instrack.raster.frame.FrameOutputs for the layout):
//
// * face ids (optional) and the pixel-to-face runs of [a, b): ``run_val`` / ``run_len`` (room
//   for b - a runs; the number written is returned); neighbouring chunks' runs are joined by
//   the caller;
// * depth: t * z (camera z of the unit ray) kept when near <= depth <= far, else 0, as uint16
//   millimetres rounded half to even (numpy's rint) and clipped to 0..65535;
// * instance id = lookup[face + 1] (lookup[0] = 0: misses are background);
// * both as PNG scanlines (1 filter byte + 2W bytes of big-endian uint16 per row, filter
//   "sub"); [a, b) starts on a band boundary (a multiple of TILE_H rows) and ends on one or
//   at the frame's last pixel;
// * per instance id: pixel count and inclusive box (x0, y0, x1, y1) into obj_px / obj_box
//   (this chunk's own arrays, merged by the caller);
// * seen_face[f] = 1 for every face some pixel hits (stores of the same value from both
//   threads: relaxed atomics; one store a run: marking the face's three vertices here instead
//   cost a load and three stores at random places a run, 11% of the frame's time);
// * the number of pixels with a hit into n_hits.
// Metres -> uint16 mm, rounded half to even like numpy's rint (adding and subtracting 2^23 rounds
// a float in [0, 2^23) in the default rounding mode; no SSE4.1 or libm call), clipped at 65535.
static inline uint16_t to_mm(float dep) {
  float v = dep * 1000.0f;
  if (!(v > 0.0f)) return 0;
  if (v >= 65535.0f) return 65535;
  v = (v + 8388608.0f) - 8388608.0f;
  return static_cast<uint16_t>(v);
}

static inline void put_sub(uint8_t* row, int64_t x, uint16_t v, uint16_t prev) {
  row[1 + 2 * x] = static_cast<uint8_t>((v >> 8) - (prev >> 8));
  row[2 + 2 * x] = static_cast<uint8_t>((v & 0xFF) - (prev & 0xFF));
}

int64_t pk_frame(void* handle, const float* o, const float* d, const float* R,
                 const float* __restrict z, const uint8_t* __restrict valid, int64_t a,
                 int64_t b, int64_t width, const uint16_t* __restrict lookup, float near_m,
                 float far_m, int32_t* __restrict face_out, uint8_t* __restrict depth_rows,
                 uint8_t* __restrict inst_rows, int32_t* __restrict run_val,
                 uint32_t* __restrict run_len, uint8_t* seen_face, int64_t* __restrict obj_px,
                 int32_t* __restrict obj_box, int64_t* n_hits) {
  PkScene* s = static_cast<PkScene*>(handle);
  RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
  const int64_t stride = 1 + 2 * width;
  std::vector<int32_t> band_face(static_cast<size_t>(TILE_H * width));
  std::vector<float> band_t(static_cast<size_t>(TILE_H * width));
  int64_t n_runs = 0;
  int32_t cur_face = 0;
  int64_t run_start = a, hits = 0;
  uint16_t cur_id = 0, prev_mm = 0, prev_id = 0;
  uint16_t run_id = 0;      // instance run within the current row
  int64_t run_x0 = 0;
  int64_t y = a / width, x = a - (a / width) * width;
  auto flush_id = [&](int64_t x_end) {  // instance run [run_x0, x_end) of row y
    if (x_end <= run_x0) return;
    obj_px[run_id] += x_end - run_x0;
    int32_t* bx = obj_box + 4 * static_cast<int64_t>(run_id);
    if (run_x0 < bx[0]) bx[0] = static_cast<int32_t>(run_x0);
    if (y < bx[1]) bx[1] = static_cast<int32_t>(y);
    if (x_end - 1 > bx[2]) bx[2] = static_cast<int32_t>(x_end - 1);
    if (y > bx[3]) bx[3] = static_cast<int32_t>(y);
  };
  const int64_t rows_end = (b + width - 1) / width;
  for (int64_t y0 = a / width; y0 < rows_end; y0 += TILE_H) {  // a band: cast, then each pixel
    const int64_t y1 = y0 + TILE_H < rows_end ? y0 + TILE_H : rows_end;
    cast_band(s, &ctx, o, d, R, y0, y1, width, band_face.data(), band_t.data());
    const int64_t base = y0 * width;
    const int n = static_cast<int>((y1 * width < b ? y1 * width : b) - base);
    for (int k = 0; k < n; ++k) {
      const int64_t i = base + k;
      const bool hit = band_face[k] >= 0 && (!valid || valid[i]);
      const int32_t f = hit ? band_face[k] : -1;
      hits += hit;
      if (face_out) face_out[i] = f;
      if (f != cur_face || i == a) {  // a new pixel-to-face run (its instance id with it)
        if (n_runs) run_len[n_runs - 1] = static_cast<uint32_t>(i - run_start);
        run_val[n_runs++] = f;
        run_start = i;
        cur_face = f;
        cur_id = lookup[f + 1];
        if (f >= 0 && seen_face) __atomic_store_n(seen_face + f, 1, __ATOMIC_RELAXED);
      }
      uint16_t mm = 0;
      if (hit) {
        const float dep = band_t[k] * z[i];
        if (dep >= near_m && dep <= far_m) mm = to_mm(dep);
      }
      const uint16_t id = cur_id;
      if (x == 0) {  // a new row: filter byte, fresh "sub" predecessors, instance run
        if (depth_rows) depth_rows[y * stride] = 1;
        if (inst_rows) inst_rows[y * stride] = 1;
        prev_mm = prev_id = 0;
        run_id = id;
        run_x0 = 0;
      } else if (i == a) {  // a chunk starting inside a row
        run_id = id;
        run_x0 = x;
      } else if (id != run_id) {
        flush_id(x);
        run_id = id;
        run_x0 = x;
      }
      if (depth_rows) put_sub(depth_rows + y * stride, x, mm, prev_mm);
      if (inst_rows) put_sub(inst_rows + y * stride, x, id, prev_id);
      prev_mm = mm;
      prev_id = id;
      if (++x == width) {
        flush_id(width);
        run_x0 = width;
        x = 0;
        ++y;
      }
    }
  }
  if (n_runs) run_len[n_runs - 1] = static_cast<uint32_t>(b - run_start);
  *n_hits = hits;
  if (x > 0) flush_id(x);  // a chunk ending inside a row (no PNG rows asked then)
  return n_runs;
}

}  // extern "C"
