/* A small C driver for Embree 4 round Bezier curves, compiled at run time by
 * experiments/_embree.py (gcc, linked against the libembree4 of the `embreex` wheel).
 *
 * Why C: the front-facing rule of phantom_jax (first crossing whose outward normal faces
 * the ray) needs an intersection filter that Embree calls for every candidate hit; a Python
 * callback per hit would dominate any timing. The ray loop runs here too, in packets of 16
 * (rtcIntersect16) or one ray at a time (rtcIntersect1), on `threads` pthreads, so that one
 * ctypes call (which releases the GIL) traces a whole batch.
 *
 * No Embree header is needed: the few types, enum values and prototypes used are declared
 * below, taken from Embree 4.4's public headers (include/embree4/rtcore_*.h). The ray/hit
 * structs end with spare room so that a library built with more instance levels or instance
 * arrays (which append fields to RTCHit*) never writes past them.
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#include <stdio.h>
#include <sys/types.h>

/* ---- the Embree 4 API subset (values from rtcore_*.h, Embree 4.4) ---------------------- */
typedef void *RTCDevice;
typedef void *RTCScene;
typedef void *RTCGeometry;

enum { RTC_GEOMETRY_TYPE_ROUND_BEZIER_CURVE_ = 24 };
enum { RTC_BUFFER_TYPE_INDEX_ = 0, RTC_BUFFER_TYPE_VERTEX_ = 1 };
enum { RTC_FORMAT_UINT_ = 0x5001, RTC_FORMAT_FLOAT4_ = 0x9004 };
enum { RTC_SCENE_FLAG_ROBUST_ = 1 << 2 };
enum { RTC_BUILD_QUALITY_MEDIUM_ = 1 };
#define RTC_INVALID_ID_ 0xFFFFFFFFu
#define SPARE_LEVELS 8 /* room for instID / instPrimID arrays of any build */

struct __attribute__((aligned(16))) Ray1 {
    float org_x, org_y, org_z, tnear;
    float dir_x, dir_y, dir_z, time;
    float tfar;
    unsigned int mask, id, flags;
};
struct __attribute__((aligned(16))) Hit1 {
    float Ng_x, Ng_y, Ng_z, u, v;
    unsigned int primID, geomID;
    unsigned int inst[2 * SPARE_LEVELS];
};
struct RayHit1 { struct Ray1 ray; struct Hit1 hit; };

struct __attribute__((aligned(64))) Ray16 {
    float org_x[16], org_y[16], org_z[16], tnear[16];
    float dir_x[16], dir_y[16], dir_z[16], time[16];
    float tfar[16];
    unsigned int mask[16], id[16], flags[16];
};
struct __attribute__((aligned(64))) Hit16 {
    float Ng_x[16], Ng_y[16], Ng_z[16], u[16], v[16];
    unsigned int primID[16], geomID[16];
    unsigned int inst[2 * SPARE_LEVELS][16];
};
struct RayHit16 { struct Ray16 ray; struct Hit16 hit; };

/* RTCFilterFunctionNArguments: rays and hits in SOA layout of width N */
struct FilterArgs {
    int *valid;
    void *geometryUserPtr;
    void *context;
    float *ray; /* RTCRayN: org_x[N] org_y[N] org_z[N] tnear[N] dir_x[N] ... tfar[N] mask id flags */
    float *hit; /* RTCHitN: Ng_x[N] Ng_y[N] Ng_z[N] u[N] v[N] primID[N] geomID[N] ... */
    unsigned int N;
};
typedef void (*FilterFn)(const struct FilterArgs *);

RTCDevice rtcNewDevice(const char *config);
void rtcReleaseDevice(RTCDevice device);
int rtcGetDeviceError(RTCDevice device);
const char *rtcGetDeviceLastErrorMessage(RTCDevice device);
ssize_t rtcGetDeviceProperty(RTCDevice device, int prop);
RTCScene rtcNewScene(RTCDevice device);
void rtcSetSceneFlags(RTCScene scene, int flags);
void rtcSetSceneBuildQuality(RTCScene scene, int quality);
void rtcCommitScene(RTCScene scene);
void rtcReleaseScene(RTCScene scene);
RTCGeometry rtcNewGeometry(RTCDevice device, int type);
void *rtcSetNewGeometryBuffer(RTCGeometry geometry, int type, unsigned int slot, int format,
                              size_t byteStride, size_t itemCount);
void rtcSetGeometryIntersectFilterFunction(RTCGeometry geometry, FilterFn filter);
void rtcCommitGeometry(RTCGeometry geometry);
unsigned int rtcAttachGeometry(RTCScene scene, RTCGeometry geometry);
void rtcReleaseGeometry(RTCGeometry geometry);
void rtcIntersect1(RTCScene scene, struct RayHit1 *rayhit, void *args);
void rtcIntersect16(const int *valid, RTCScene scene, struct RayHit16 *rayhit, void *args);

/* ---- the front-facing filter ------------------------------------------------------------ */
/* Embree's Ng for round curves is the outward (non-normalised) surface normal, so a crossing
 * faces the ray when dot(Ng, dir) < 0. Rejecting a hit (valid = 0) lets traversal continue
 * to the next candidate. In pair mode the ray's id names the one curve it may hit
 * (0xFFFFFFFF: any). */
static void filter_hits(const struct FilterArgs *a, int front_facing)
{
    const unsigned int N = a->N;
    const float *dx = a->ray + 4 * N, *dy = a->ray + 5 * N, *dz = a->ray + 6 * N;
    const unsigned int *id = (const unsigned int *)(a->ray) + 10 * N;
    const float *nx = a->hit, *ny = a->hit + N, *nz = a->hit + 2 * N;
    const unsigned int *prim = (const unsigned int *)(a->hit) + 5 * N;
    for (unsigned int i = 0; i < N; ++i) {
        if (a->valid[i] == 0) continue;
        if (id[i] != RTC_INVALID_ID_ && id[i] != prim[i]) { a->valid[i] = 0; continue; }
        if (front_facing && !(nx[i] * dx[i] + ny[i] * dy[i] + nz[i] * dz[i] < 0.0f)) a->valid[i] = 0;
    }
}

static void front_facing_filter(const struct FilterArgs *a) { filter_hits(a, 1); }
static void target_only_filter(const struct FilterArgs *a) { filter_hits(a, 0); }

/* ---- scenes ------------------------------------------------------------------------------ */
typedef struct {
    RTCDevice device;
    RTCScene scene;
} PjScene;

/* vert4: m*4 float4 vertices (x y z r), 4 per segment; returns NULL and fills err on error. */
void *pj_scene_new(const char *config, const float *vert4, long m, int front_facing, int robust,
                   char *err, int errlen)
{
    PjScene *s = (PjScene *)calloc(1, sizeof(PjScene));
    if (!s) { snprintf(err, errlen, "out of memory"); return NULL; }
    s->device = rtcNewDevice(config);
    if (!s->device) { snprintf(err, errlen, "rtcNewDevice failed"); free(s); return NULL; }
    s->scene = rtcNewScene(s->device);
    if (robust) rtcSetSceneFlags(s->scene, RTC_SCENE_FLAG_ROBUST_);
    rtcSetSceneBuildQuality(s->scene, RTC_BUILD_QUALITY_MEDIUM_);
    RTCGeometry g = rtcNewGeometry(s->device, RTC_GEOMETRY_TYPE_ROUND_BEZIER_CURVE_);
    float *v = (float *)rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_VERTEX_, 0, RTC_FORMAT_FLOAT4_,
                                                16, (size_t)(4 * m));
    unsigned int *idx = (unsigned int *)rtcSetNewGeometryBuffer(g, RTC_BUFFER_TYPE_INDEX_, 0,
                                                                RTC_FORMAT_UINT_, 4, (size_t)m);
    if (!v || !idx) {
        snprintf(err, errlen, "buffer allocation failed: %s", rtcGetDeviceLastErrorMessage(s->device));
        rtcReleaseGeometry(g); rtcReleaseScene(s->scene); rtcReleaseDevice(s->device); free(s);
        return NULL;
    }
    memcpy(v, vert4, sizeof(float) * 16 * (size_t)m);
    for (long i = 0; i < m; ++i) idx[i] = (unsigned int)(4 * i);
    rtcSetGeometryIntersectFilterFunction(g, front_facing ? front_facing_filter : target_only_filter);
    rtcCommitGeometry(g);
    rtcAttachGeometry(s->scene, g);
    rtcReleaseGeometry(g);
    rtcCommitScene(s->scene);
    int e = rtcGetDeviceError(s->device);
    if (e != 0) {
        snprintf(err, errlen, "embree error %d: %s", e, rtcGetDeviceLastErrorMessage(s->device));
        rtcReleaseScene(s->scene); rtcReleaseDevice(s->device); free(s);
        return NULL;
    }
    return s;
}

void pj_scene_free(void *h)
{
    PjScene *s = (PjScene *)h;
    if (!s) return;
    rtcReleaseScene(s->scene);
    rtcReleaseDevice(s->device);
    free(s);
}

long pj_device_property(void *h, int prop) { return (long)rtcGetDeviceProperty(((PjScene *)h)->device, prop); }

/* ---- ray loop ---------------------------------------------------------------------------- */
typedef struct {
    RTCScene scene;
    const float *org, *dir, *tmin, *tmax; /* (n,3) (n,3) (n,) (n,) float32, C order */
    const int32_t *target;                /* (n,) curve a ray may hit, or NULL (any) */
    uint8_t *hit; float *s; int32_t *prim; float *u; float *ng;
    long start, stop;
    int packet;
} Job;

/* A lane is traced when its numbers are finite, its direction non-zero and tmin <= tmax.
 * Embree needs tnear >= 0: a negative tmin moves the origin back to o + tmin d and the
 * answer forward by tmin. */
static int prepare(const Job *j, long k, float o[3], float d[3], float *tn, float *tf, float *shift)
{
    const float *ok = j->org + 3 * k, *dk = j->dir + 3 * k;
    float t0 = j->tmin[k], t1 = j->tmax[k];
    for (int c = 0; c < 3; ++c) {
        if (!isfinite(ok[c]) || !isfinite(dk[c])) return 0;
        o[c] = ok[c]; d[c] = dk[c];
    }
    if (d[0] == 0.0f && d[1] == 0.0f && d[2] == 0.0f) return 0;
    if (isnan(t0) || isnan(t1) || !(t0 <= t1) || t1 < 0.0f) return 0;
    *shift = 0.0f;
    if (t0 < 0.0f) {
        if (!isfinite(t0)) return 0;
        for (int c = 0; c < 3; ++c) o[c] += t0 * d[c];
        *shift = t0; t1 -= t0; t0 = 0.0f;
    }
    *tn = t0; *tf = t1;
    return 1;
}

static void store(const Job *j, long k, int hit, float t, unsigned int prim, float u,
                  float nx, float ny, float nz)
{
    j->hit[k] = (uint8_t)hit;
    j->s[k] = hit ? t : INFINITY;
    j->prim[k] = hit ? (int32_t)prim : -1;
    j->u[k] = hit ? u : 0.0f;
    j->ng[3 * k + 0] = hit ? nx : 0.0f;
    j->ng[3 * k + 1] = hit ? ny : 0.0f;
    j->ng[3 * k + 2] = hit ? nz : 0.0f;
}

static void *run_job(void *arg)
{
    const Job *j = (const Job *)arg;
    if (j->packet == 16) {
        struct RayHit16 rh;
        int valid[16];
        float shift[16];
        for (long b = j->start; b < j->stop; b += 16) {
            const long nb = (j->stop - b) < 16 ? (j->stop - b) : 16;
            memset(&rh, 0, sizeof(rh));
            for (int i = 0; i < 16; ++i) {
                float o[3] = {0, 0, 0}, d[3] = {0, 0, 1}, tn = 0, tf = -1;
                valid[i] = (i < nb && prepare(j, b + i, o, d, &tn, &tf, &shift[i])) ? -1 : 0;
                rh.ray.org_x[i] = o[0]; rh.ray.org_y[i] = o[1]; rh.ray.org_z[i] = o[2];
                rh.ray.dir_x[i] = d[0]; rh.ray.dir_y[i] = d[1]; rh.ray.dir_z[i] = d[2];
                rh.ray.tnear[i] = valid[i] ? tn : 0.0f;
                rh.ray.tfar[i] = valid[i] ? tf : 0.0f;
                rh.ray.mask[i] = 0xFFFFFFFFu;
                rh.ray.id[i] = (j->target && i < nb) ? (unsigned int)j->target[b + i] : RTC_INVALID_ID_;
                rh.hit.geomID[i] = RTC_INVALID_ID_;
                rh.hit.primID[i] = RTC_INVALID_ID_;
            }
            rtcIntersect16(valid, j->scene, &rh, NULL);
            for (int i = 0; i < nb; ++i) {
                const int h = valid[i] && rh.hit.geomID[i] != RTC_INVALID_ID_;
                store(j, b + i, h, rh.ray.tfar[i] + shift[i], rh.hit.primID[i], rh.hit.u[i],
                      rh.hit.Ng_x[i], rh.hit.Ng_y[i], rh.hit.Ng_z[i]);
            }
        }
    } else {
        struct RayHit1 rh;
        for (long k = j->start; k < j->stop; ++k) {
            float o[3], d[3], tn, tf, shift;
            if (!prepare(j, k, o, d, &tn, &tf, &shift)) { store(j, k, 0, 0, 0, 0, 0, 0, 0); continue; }
            memset(&rh, 0, sizeof(rh));
            rh.ray.org_x = o[0]; rh.ray.org_y = o[1]; rh.ray.org_z = o[2]; rh.ray.tnear = tn;
            rh.ray.dir_x = d[0]; rh.ray.dir_y = d[1]; rh.ray.dir_z = d[2]; rh.ray.time = 0.0f;
            rh.ray.tfar = tf; rh.ray.mask = 0xFFFFFFFFu;
            rh.ray.id = j->target ? (unsigned int)j->target[k] : RTC_INVALID_ID_;
            rh.hit.geomID = RTC_INVALID_ID_; rh.hit.primID = RTC_INVALID_ID_;
            rtcIntersect1(j->scene, &rh, NULL);
            const int h = rh.hit.geomID != RTC_INVALID_ID_;
            store(j, k, h, rh.ray.tfar + shift, rh.hit.primID, rh.hit.u, rh.hit.Ng_x, rh.hit.Ng_y, rh.hit.Ng_z);
        }
    }
    return NULL;
}

/* Traces n rays on `threads` threads (contiguous blocks, multiples of 16 rays). Returns 0, or
 * the Embree error code seen after the batch. */
int pj_intersect(void *h, long n, const float *org, const float *dir, const float *tmin,
                 const float *tmax, const int32_t *target, uint8_t *hit, float *s, int32_t *prim,
                 float *u, float *ng, int threads, int packet)
{
    PjScene *sc = (PjScene *)h;
    if (threads < 1) threads = 1;
    if (threads > 256) threads = 256;
    Job jobs[256];
    pthread_t tid[256];
    int spawned[256];
    long per = (n + threads - 1) / threads;
    per = (per + 15) / 16 * 16;
    for (int t = 0; t < threads; ++t) {
        Job *j = &jobs[t];
        spawned[t] = 0;
        j->scene = sc->scene; j->org = org; j->dir = dir; j->tmin = tmin; j->tmax = tmax;
        j->target = target; j->hit = hit; j->s = s; j->prim = prim; j->u = u; j->ng = ng;
        j->packet = packet;
        j->start = t * per < n ? t * per : n;
        j->stop = (t + 1) * per < n ? (t + 1) * per : n;
        if (j->start >= j->stop) continue;
        /* the last block (or one whose thread fails to start) runs on the calling thread */
        if (t < threads - 1 && pthread_create(&tid[t], NULL, run_job, j) == 0) spawned[t] = 1;
        else run_job(j);
    }
    for (int t = 0; t < threads; ++t)
        if (spawned[t]) pthread_join(tid[t], NULL);
    return rtcGetDeviceError(sc->device);
}
