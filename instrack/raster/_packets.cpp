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
#include <cstring>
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
int pk_abi() { return 4; }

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
// (coherent) of STREAM_W columns, the rays of each 2 x 4 tile consecutive, so Embree's
// coherent-stream traversal takes them as 8-ray packets of neighbours: 20% faster than a
// rtcIntersect8 call per tile, measured single-threaded on the 2.1M-face scan at 1920x1440
// (which rays share a stream follows from the image position alone). The streams are in
// Embree's pointer-SOA layout (rtcIntersectNp), which it reads a packet with one load a field,
// the same packets and hits as the array of RTCRayHit (rtcIntersect1M) it replaced, 3% faster.
static const int STREAM_W = 64;

static const int MAXN = TILE_H * STREAM_W;

// A ray stream: the fields every ray of a call shares (origin, tnear, time, mask, id, flags)
// are written once, when it is made.
struct Stream {
  alignas(64) float ox[MAXN], oy[MAXN], oz[MAXN], tn[MAXN], dx[MAXN], dy[MAXN], dz[MAXN],
      tm[MAXN], tf[MAXN];
  alignas(64) unsigned mask[MAXN], id[MAXN], flags[MAXN];
  alignas(64) float ngx[MAXN], ngy[MAXN], ngz[MAXN], u[MAXN], v[MAXN];
  alignas(64) unsigned prim[MAXN], geom[MAXN], inst[MAXN];
  int64_t loc[MAXN];
  RTCRayHitNp np;
  explicit Stream(const float* o) {
    for (int k = 0; k < MAXN; ++k) {
      ox[k] = o[0]; oy[k] = o[1]; oz[k] = o[2];
      tn[k] = 0.0f; tm[k] = 0.0f; mask[k] = 0xFFFFFFFFu; id[k] = k; flags[k] = 0;
      inst[k] = RTC_INVALID_GEOMETRY_ID;
    }
    np.ray = {ox, oy, oz, tn, dx, dy, dz, tm, tf, mask, id, flags};
    np.hit.Ng_x = ngx; np.hit.Ng_y = ngy; np.hit.Ng_z = ngz; np.hit.u = u; np.hit.v = v;
    np.hit.primID = prim; np.hit.geomID = geom; np.hit.instID[0] = inst;
  }
};

static void cast_band(PkScene* s, RTCIntersectContext* ctx, Stream& st, const float* d,
                      const float* R, int64_t y0, int64_t y1, int64_t width, int32_t* face,
                      float* t) {
  const float inf = std::numeric_limits<float>::infinity();
  for (int64_t xs = 0; xs < width; xs += STREAM_W) {
    unsigned n = 0;
    for (int64_t x0 = xs; x0 < xs + STREAM_W && x0 < width; x0 += TILE_W)
      for (int64_t y = y0; y < y1; ++y)
        for (int64_t x = x0; x < x0 + TILE_W && x < width; ++x) {
          const int64_t i = y * width + x;
          const float ux = d[3 * i], uy = d[3 * i + 1], uz = d[3 * i + 2];
          st.dx[n] = R[0] * ux + R[1] * uy + R[2] * uz;
          st.dy[n] = R[3] * ux + R[4] * uy + R[5] * uz;
          st.dz[n] = R[6] * ux + R[7] * uy + R[8] * uz;
          st.tf[n] = inf;
          st.geom[n] = RTC_INVALID_GEOMETRY_ID;
          st.loc[n++] = (y - y0) * width + x;
        }
    rtcIntersectNp(s->scene, ctx, &st.np, n);
    for (unsigned k = 0; k < n; ++k) {
      const bool hit = st.geom[k] != RTC_INVALID_GEOMETRY_ID;
      face[st.loc[k]] = hit ? static_cast<int32_t>(st.prim[k]) : -1;
      t[st.loc[k]] = hit ? st.tf[k] : inf;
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
    Stream st(o);
    const int64_t rows_end = (b + width - 1) / width;
    for (int64_t y0 = a / width; y0 < rows_end; y0 += TILE_H) {
      const int64_t y1 = y0 + TILE_H < rows_end ? y0 + TILE_H : rows_end;
      cast_band(s, &ctx, st, d, R, y0, y1, width, face + y0 * width, t + y0 * width);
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

// The raster stage's whole per-pixel work for rays [a, b), fused behind the cast band by band
// (in passes over the band that the compiler vectorizes where they allow it: 2% of a frame's
// time less than one branchy loop per pixel, the same bytes), so no full-frame pass remains in
// Python (see instrack.raster.frame.FrameOutputs for the layout):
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

// PNG filter "sub" of row pixels [xa, xb) of uint16 values v: big-endian bytes after the row's
// filter byte (written with the row's first pixel, xa == 0), each byte minus the same byte of
// the pixel before (pixel -1 is 0).
static inline void sub_row(uint8_t* __restrict row, const uint16_t* __restrict v, int64_t xa,
                           int64_t xb) {
  if (xa == 0) row[0] = 1;
  if (xb <= xa) return;
  uint8_t* __restrict px = row + 1;
  px[2 * xa] = static_cast<uint8_t>(v[xa] >> 8);  // its predecessor 0 (a row's or chunk's first)
  px[2 * xa + 1] = static_cast<uint8_t>(v[xa] & 0xFF);
  for (int64_t x = xa + 1; x < xb; ++x) {
    px[2 * x] = static_cast<uint8_t>((v[x] >> 8) - (v[x - 1] >> 8));
    px[2 * x + 1] = static_cast<uint8_t>((v[x] & 0xFF) - (v[x - 1] & 0xFF));
  }
}

int64_t pk_frame(void* handle, const float* o, const float* d, const float* R,
                 const float* __restrict z, const uint8_t* __restrict valid, int64_t a,
                 int64_t b, int64_t width, const uint16_t* __restrict lookup, float near_m,
                 float far_m, int32_t* __restrict face_out, uint8_t* __restrict depth_rows,
                 uint8_t* __restrict inst_rows, int32_t* __restrict run_val,
                 uint32_t* __restrict run_len, uint8_t* seen_face, int64_t* __restrict obj_px,
                 int32_t* __restrict obj_box, int64_t* n_hits, const double* __restrict planes) {
  PkScene* s = static_cast<PkScene*>(handle);
  RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
  const int64_t stride = 1 + 2 * width;
  const size_t band = static_cast<size_t>(TILE_H * width);
  std::vector<int32_t> band_face(band);
  std::vector<float> band_t(band);
  std::vector<uint16_t> band_mm(band), band_id(band);
  Stream st(o);
  int64_t n_runs = 0, run_start = a, hits = 0;
  int32_t cur_face = 0;
  uint16_t cur_id = 0;
  const int64_t rows_end = (b + width - 1) / width;
  for (int64_t y0 = a / width; y0 < rows_end; y0 += TILE_H) {  // a band: cast, then passes
    const int64_t y1 = y0 + TILE_H < rows_end ? y0 + TILE_H : rows_end;
    cast_band(s, &ctx, st, d, R, y0, y1, width, band_face.data(), band_t.data());
    const int64_t base = y0 * width;
    const int64_t k0 = a > base ? a - base : 0;  // the chunk's first pixel in this band
    const int64_t k1 = (y1 * width < b ? y1 * width : b) - base;
    int32_t* __restrict bf = band_face.data();
    const float* __restrict bt = band_t.data();
    uint16_t* __restrict bm = band_mm.data();
    uint16_t* __restrict bi = band_id.data();
    const float* __restrict zb = z + base;
    const uint8_t* __restrict vb = valid ? valid + base : nullptr;
    // 1. hits and depth. The depth's ray parameter is the hit face's plane met in double
    // precision (planes: n = (p1 - p0) x (p2 - p0) and n . p0 per face, local coordinates),
    // not Embree's float32 t, which carries the CPU's reciprocal approximation (its last bit
    // differs between CPU designs); the same arithmetic as raster.frame.hit_t_exact.
    int64_t h = 0;
    const double ox = o[0], oy = o[1], oz = o[2];
    const float* __restrict db = d + 3 * base;
    for (int64_t k = k0; k < k1; ++k) {
      const bool hit = bf[k] >= 0 && (!vb || vb[k]);
      bf[k] = hit ? bf[k] : -1;
      h += hit;
      float dep = bt[k] * zb[k];
      if (hit && planes) {
        const float x = db[3 * k], y = db[3 * k + 1], zc = db[3 * k + 2];
        const double wx = R[0] * x + R[1] * y + R[2] * zc;
        const double wy = R[3] * x + R[4] * y + R[5] * zc;
        const double wz = R[6] * x + R[7] * y + R[8] * zc;
        const double* p = planes + 4 * static_cast<int64_t>(bf[k]);
        const double den = p[0] * wx + p[1] * wy + p[2] * wz;
        const double num = p[3] - (p[0] * ox + p[1] * oy + p[2] * oz);
        dep = static_cast<float>(num / (den == 0.0 ? 1.0 : den)) * zb[k];
      }
      bm[k] = (hit && dep >= near_m && dep <= far_m) ? to_mm(dep) : 0;
    }
    hits += h;
    if (face_out) std::memcpy(face_out + base + k0, bf + k0, (k1 - k0) * sizeof(int32_t));
    // 2. pixel-to-face runs (with each run's instance id and its face marked seen)
    for (int64_t k = k0; k < k1; ++k) {
      const int32_t f = bf[k];
      if (f != cur_face || base + k == a) {
        const int64_t i = base + k;
        if (n_runs) run_len[n_runs - 1] = static_cast<uint32_t>(i - run_start);
        run_val[n_runs++] = f;
        run_start = i;
        cur_face = f;
        cur_id = lookup[f + 1];
        if (f >= 0 && seen_face) __atomic_store_n(seen_face + f, 1, __ATOMIC_RELAXED);
      }
      bi[k] = cur_id;
    }
    // 3. per row: PNG "sub" scanlines, instance pixel counts and boxes
    for (int64_t y = (base + k0) / width; y < y1; ++y) {
      const int64_t r0 = y * width - base;  // the row's first pixel in the band
      const int64_t xa = k0 > r0 ? k0 - r0 : 0;
      const int64_t xb = (k1 - r0) < width ? k1 - r0 : width;
      if (xb <= xa) break;
      if (depth_rows) sub_row(depth_rows + y * stride, bm + r0, xa, xb);
      if (inst_rows) sub_row(inst_rows + y * stride, bi + r0, xa, xb);
      const uint16_t* __restrict row = bi + r0;
      for (int64_t x = xa; x < xb;) {
        const uint16_t id = row[x];
        int64_t e = x + 1;
        while (e < xb && row[e] == id) ++e;
        obj_px[id] += e - x;
        int32_t* bx = obj_box + 4 * static_cast<int64_t>(id);
        if (x < bx[0]) bx[0] = static_cast<int32_t>(x);
        if (y < bx[1]) bx[1] = static_cast<int32_t>(y);
        if (e - 1 > bx[2]) bx[2] = static_cast<int32_t>(e - 1);
        if (y > bx[3]) bx[3] = static_cast<int32_t>(y);
        x = e;
      }
    }
  }
  if (n_runs) run_len[n_runs - 1] = static_cast<uint32_t>(b - run_start);
  *n_hits = hits;
  return n_runs;
}

}  // extern "C"
