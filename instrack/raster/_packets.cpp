// Packet ray casting with Embree 3 (rtcIntersect16, coherent rays), called through ctypes.
//
// The Python side (instrack.raster.casters.EmbreePacketCaster) owns the threads: ctypes drops
// the GIL during a foreign call, so two Python threads casting two halves of a frame run on
// both cores. Rays arrive as camera-frame unit directions (float32, N x 3, row-major pixels)
// plus a camera-to-world rotation; 16 consecutive rays form one packet (adjacent pixels of a
// row: coherent). Build: see the Makefile (g++ -O3 -shared -fPIC ... -lembree3).
#include <embree3/rtcore.h>

#include <cmath>
#include <cstdint>
#include <limits>

extern "C" {

struct PkScene {
  RTCDevice device;
  RTCScene scene;
};

void* pk_build(const float* vertices, int64_t nv, const int32_t* faces, int64_t nf,
               int robust) {
  PkScene* s = new PkScene();
  s->device = rtcNewDevice(nullptr);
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

// Cast rays [a, b): origin o (3), directions d (N x 3, camera frame), rotation R (3 x 3,
// row-major, world = R @ d). Writes face ids (-1 = miss) and t (inf = miss) for [a, b).
void pk_cast(void* handle, const float* o, const float* d, const float* R, int64_t a, int64_t b,
             int32_t* face, float* t) {
  PkScene* s = static_cast<PkScene*>(handle);
  RTCIntersectContext ctx;
  rtcInitIntersectContext(&ctx);
  ctx.flags = RTC_INTERSECT_CONTEXT_FLAG_COHERENT;
  const float inf = std::numeric_limits<float>::infinity();
  alignas(64) RTCRayHit16 rh;
  alignas(64) int valid[16];
  for (int64_t base = a; base < b; base += 16) {
    const int n = static_cast<int>((b - base) < 16 ? (b - base) : 16);
    for (int k = 0; k < 16; ++k) {
      const int64_t i = base + (k < n ? k : 0);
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
    rtcIntersect16(valid, s->scene, &ctx, &rh);
    for (int k = 0; k < n; ++k) {
      const bool hit = rh.hit.geomID[k] != RTC_INVALID_GEOMETRY_ID;
      face[base + k] = hit ? static_cast<int32_t>(rh.hit.primID[k]) : -1;
      t[base + k] = hit ? rh.ray.tfar[k] : inf;
    }
  }
}

}  // extern "C"
