// Gassidy CPU rasterizer: projection, tile binning, compositing and their backward.
//
// Implements the model of gassidy_core/render/model.py; the PyTorch reference
// (render/reference.py) is the oracle it is tested against.
//
// Design (each point measured to matter on a 2-core CPU):
// - 16x16 tiles, distributed over OpenMP threads with dynamic scheduling;
// - a tile's pixels are processed a row of 16 at a time in branch-free loops the
//   compiler vectorises (`omp simd`), with an inlined polynomial exp (libm's vector exp is
//   slow for very negative arguments; arguments are clamped at -30, far below 1/255);
// - opacity-aware bounds: a Gaussian reaches only pixels inside its alpha >= 1/255 ellipse,
//   q = d^T Sigma^-1 d <= 2 ln(255 o); tiles are enumerated per tile row from the exact
//   ellipse extent in that row band, and pixel rows the ellipse cannot reach are skipped;
// - race-free gradients: each (tile, Gaussian) intersection owns its gradient slot, so
//   threads never write the same float; slots are reduced per Gaussian afterwards;
// - projection, binning and the projection backward are here too: in PyTorch they
//   dominate at low resolution; the view-independent half of the projection (world
//   covariance, opacity) can come from a table made once for many renders of one map;
// - every entry point releases the GIL (the tracking and mapping threads render at once).
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <numeric>
#include <vector>
#include <chrono>
#include <cstdio>
#include <cstdlib>

#ifdef _OPENMP
#include <omp.h>
#endif
#include <type_traits>

namespace {

// Phase timings on stderr when GASSIDY_RASTER_PROFILE is set (profiling aid only).
struct PhaseTimer {
  bool on = std::getenv("GASSIDY_RASTER_PROFILE") != nullptr;
  std::chrono::steady_clock::time_point t = std::chrono::steady_clock::now();
  void lap(const char* name) {
    if (!on) return;
    auto now = std::chrono::steady_clock::now();
    std::fprintf(stderr, "[raster] %-16s %8.2f ms\n", name, std::chrono::duration<double, std::milli>(now - t).count());
    t = now;
  }
};

constexpr int TILE = 16;
constexpr float ALPHA_MIN = 1.0f / 255.0f;
constexpr float ALPHA_MAX = 0.99f;
constexpr float T_MIN = 1e-4f;
constexpr float POWER_MIN = -30.0f;
// A tile's list is in depth order, so the composite reads the projected records at random
// addresses; from ~20k Gaussians the table (64 B each) outgrows L2 and each entry waited on
// memory. Prefetching the record this many entries ahead: one tracking iteration on the
// synthetic long run's map at frame 450 (24k Gaussians, 160x120) 11.0 -> 10.0 ms, on crowd
// frame 140 (12.9k) 7.7 -> 7.1 ms (AMD EPYC, 2 threads; the same render bit for bit).
constexpr int PREFETCH = 8;
constexpr int64_t VIEW_CHUNK = 1024;  // Gaussians per partial sum of the pose gradient

// Per-Gaussian projected record (floats), shared by forward and backward.
enum ProjField {
  P_MX, P_MY,          // projected mean, px
  P_CA, P_CB, P_CC,    // conic (inverse of the dilated 2D covariance)
  P_OP,                // opacity (sigmoid of the logit)
  P_Z,                 // camera depth
  P_R, P_G, P_B,       // colour
  P_SXX, P_SXY, P_SYY, // dilated 2D covariance
  P_QB,                // squared Mahalanobis bound of the alpha >= 1/255 ellipse (+margin)
  P_VALID,             // 1 if the Gaussian can touch the image
  P_PAD,
  P_STRIDE
};

// Per-intersection gradient slot.
enum GradField { G_MX, G_MY, G_CA, G_CB, G_CC, G_OP, G_R, G_G, G_B, G_Z, G_STRIDE };

// One tile row of 16 pixels as one vector (GCC/Clang vector extensions: one AVX-512
// register, two AVX2 registers, or four NEON registers), so the hot loops are SIMD
// regardless of what the auto-vectoriser decides.
typedef float vf __attribute__((vector_size(TILE * sizeof(float))));
typedef int32_t vi __attribute__((vector_size(TILE * sizeof(int32_t))));

inline vf splat(float x) { return vf{} + x; }
inline vi splat_i(int32_t x) { return vi{} + x; }
// Horizontal sums as a tree of half-vector adds (a scalar 16-lane loop here cost more than
// the compositing itself at low resolution, where Gaussians cover few rows per tile).
template <typename V, typename E>
inline E hsum_tree(V v) {
  typedef E v8 __attribute__((vector_size(8 * sizeof(E))));
  typedef E v4 __attribute__((vector_size(4 * sizeof(E))));
  v8 a = __builtin_shufflevector(v, v, 0, 1, 2, 3, 4, 5, 6, 7) + __builtin_shufflevector(v, v, 8, 9, 10, 11, 12, 13, 14, 15);
  v4 b = __builtin_shufflevector(a, a, 0, 1, 2, 3) + __builtin_shufflevector(a, a, 4, 5, 6, 7);
  return (b[0] + b[2]) + (b[1] + b[3]);
}
inline float hsum(vf v) { return hsum_tree<vf, float>(v); }
inline int32_t hsum_i(vi v) { return hsum_tree<vi, int32_t>(v); }

inline vf vexp(vf x) {
  // exp for x in [-30, 0]: 2^n * p(r) with Cephes' expf polynomial (~1 ulp). For t <= 0,
  // trunc(t - 0.5) rounds t to the nearest integer.
  vf t = x * 1.44269504088896341f;
  vi ni = __builtin_convertvector(t - 0.5f, vi);
  vf n = __builtin_convertvector(ni, vf);
  vf r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  vf p = splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  vi bits = (ni + 127) << 23;
  return p * (vf)bits;
}

const vf LANE = {0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15};

// Alpha of one Gaussian over one tile row; also returns G = exp(power).
inline vf row_alpha(float op, float ca, float cb, float cc, vf dx, float dy, vf& g) {
  vf power = -0.5f * (ca * dx * dx + cc * dy * dy) - cb * dx * dy;
  power = power < POWER_MIN ? splat(POWER_MIN) : power;
  g = vexp(power);
  vf a = op * g;
  return a > ALPHA_MAX ? splat(ALPHA_MAX) : a;
}

int num_threads() {
#ifdef _OPENMP
  return std::max(1, at::get_num_threads());
#else
  return 1;
#endif
}

struct Camera {
  float fx, fy, cx, cy;
  int width, height;
  float near, eps2d;
  float lim_x_neg, lim_x_pos, lim_y_neg, lim_y_pos;
};

Camera make_camera(double fx, double fy, double cx, double cy, int64_t W, int64_t H, double near,
                   double eps2d, const std::vector<double>& lims) {
  TORCH_CHECK(lims.size() == 4, "clamp limits must have 4 values");
  return Camera{(float)fx, (float)fy, (float)cx, (float)cy, (int)W, (int)H, (float)near, (float)eps2d,
                (float)lims[0], (float)lims[1], (float)lims[2], (float)lims[3]};
}

inline void quat_to_rot(const float* q_raw, float* q_n, float R[9]) {
  float n = std::sqrt(q_raw[0] * q_raw[0] + q_raw[1] * q_raw[1] + q_raw[2] * q_raw[2] + q_raw[3] * q_raw[3]);
  float inv = 1.0f / n;
  float w = q_raw[0] * inv, x = q_raw[1] * inv, y = q_raw[2] * inv, z = q_raw[3] * inv;
  q_n[0] = w; q_n[1] = x; q_n[2] = y; q_n[3] = z;
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z);     R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y);     R[7] = 2 * (y * z + w * x);     R[8] = 1 - 2 * (x * x + y * y);
}

// Half-open range of tile columns the ellipse reaches within pixel rows [ya, yb] (inclusive,
// pixel-centre coordinates). Returns false if it reaches none.
inline bool ellipse_x_range(const float* P, float ya, float yb, float& xmin, float& xmax) {
  float q = P[P_QB], sxx = P[P_SXX], sxy = P[P_SXY], syy = P[P_SYY];
  float ry = std::sqrt(q * syy);
  float da = std::max(ya - P[P_MY], -ry), db = std::min(yb - P[P_MY], ry);
  if (da > db) return false;
  float k = sxy / syy;
  float A = std::max(sxx - sxy * k, 0.0f);  // det / syy
  auto half = [&](float dy) { return std::sqrt(A * std::max(q - dy * dy / syy, 0.0f)); };
  float x_ext = std::sqrt(q * sxx);
  float dy_r = sxy * std::sqrt(q / sxx);  // dy at which the ellipse reaches its max x
  float hi = (dy_r >= da && dy_r <= db) ? x_ext : std::max(k * da + half(da), k * db + half(db));
  float lo = (-dy_r >= da && -dy_r <= db) ? -x_ext : std::min(k * da - half(da), k * db - half(db));
  xmin = P[P_MX] + lo - 1e-3f;
  xmax = P[P_MX] + hi + 1e-3f;
  return true;
}

// Calls f(tile_index) for every tile the Gaussian's alpha >= 1/255 ellipse reaches.
template <typename F>
inline void for_each_tile(const float* P, const Camera& cam, int tiles_x, F&& f) {
  float ry = std::sqrt(P[P_QB] * P[P_SYY]) + 1e-3f;
  int py0 = std::max(0, (int)std::ceil(P[P_MY] - ry));
  int py1 = std::min(cam.height - 1, (int)std::floor(P[P_MY] + ry));
  if (py0 > py1) return;
  if (py0 / TILE == py1 / TILE) {
    // Within one tile row (most Gaussians at tracking resolution): if the bounding box
    // is within one tile column too, that tile is the only candidate. It is listed even in
    // the rare case that the ellipse misses every pixel centre in it: alpha < 1/255 there,
    // so the entry draws nothing and the render is the same.
    float rx = std::sqrt(P[P_QB] * P[P_SXX]) + 1e-3f;
    int px0 = std::max(0, (int)std::ceil(P[P_MX] - rx));
    int px1 = std::min(cam.width - 1, (int)std::floor(P[P_MX] + rx));
    if (px0 > px1) return;
    if (px0 / TILE == px1 / TILE) {
      f((py0 / TILE) * tiles_x + px0 / TILE);
      return;
    }
  }
  for (int ty = py0 / TILE; ty <= py1 / TILE; ++ty) {
    float ya = (float)std::max(py0, ty * TILE), yb = (float)std::min(py1, ty * TILE + TILE - 1);
    float xmin, xmax;
    if (!ellipse_x_range(P, ya, yb, xmin, xmax)) continue;
    int px0 = std::max(0, (int)std::ceil(xmin));
    int px1 = std::min(cam.width - 1, (int)std::floor(xmax));
    if (px0 > px1) continue;
    for (int tx = px0 / TILE; tx <= px1 / TILE; ++tx) f(ty * tiles_x + tx);
  }
}

// ---------------------------------------------------------------------------------------
// The view-independent part of the projection
// ---------------------------------------------------------------------------------------
// The view-independent part of a Gaussian's projection, which tracking's tens of renders
// per frame of one map can share: world covariance Sigma_W = (R S)(R S)^T (upper triangle),
// opacity, and whether every parameter is usable.
enum WorldField { WF_S00, WF_S01, WF_S02, WF_S11, WF_S12, WF_S22, WF_OP, WF_OK, WF_STRIDE };

// Sigma_W = (R S)(R S)^T of Gaussian i into W[WF_S00 .. WF_S22] (one routine for the
// forward and the backward, so both round it alike).
inline void world_covariance(const float* quats, const float* log_scales, int64_t i, float* W) {
  float qn[4], R[9];
  quat_to_rot(quats + 4 * i, qn, R);
  float s[3] = {std::exp(log_scales[3 * i]), std::exp(log_scales[3 * i + 1]), std::exp(log_scales[3 * i + 2])};
  float M[9];
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) M[3 * r + c] = R[3 * r + c] * s[c];
  auto sw = [&](int r, int c) { return M[3 * r] * M[3 * c] + M[3 * r + 1] * M[3 * c + 1] + M[3 * r + 2] * M[3 * c + 2]; };
  W[WF_S00] = sw(0, 0); W[WF_S01] = sw(0, 1); W[WF_S02] = sw(0, 2);
  W[WF_S11] = sw(1, 1); W[WF_S12] = sw(1, 2); W[WF_S22] = sw(2, 2);
}

// Fills W (WF_STRIDE floats) for Gaussian i; WF_OK = 0 for a non-finite parameter or a zero
// quaternion (the Gaussian is rejected: no pixels, zero gradients).
inline void world_part(const float* means, const float* quats, const float* log_scales, const float* colors,
                       const float* opac_logits, int64_t i, float* W) {
  std::fill(W, W + WF_STRIDE, 0.0f);
  bool finite = std::isfinite(opac_logits[i]);
  float qn2 = 0.0f;
  for (int k = 0; k < 3; ++k)
    finite = finite && std::isfinite(means[3 * i + k]) && std::isfinite(log_scales[3 * i + k]) &&
             std::isfinite(colors[3 * i + k]);
  for (int k = 0; k < 4; ++k) {
    finite = finite && std::isfinite(quats[4 * i + k]);
    qn2 += quats[4 * i + k] * quats[4 * i + k];
  }
  if (!finite || !(qn2 > 0.0f) || !std::isfinite(qn2)) return;
  world_covariance(quats, log_scales, i, W);
  W[WF_OP] = 1.0f / (1.0f + std::exp(-opac_logits[i]));
  W[WF_OK] = 1.0f;
}

inline void world_cov(const float* W, float Sw[9]) {
  Sw[0] = W[WF_S00]; Sw[1] = Sw[3] = W[WF_S01]; Sw[2] = Sw[6] = W[WF_S02];
  Sw[4] = W[WF_S11]; Sw[5] = Sw[7] = W[WF_S12]; Sw[8] = W[WF_S22];
}

// ---------------------------------------------------------------------------------------
// Projection
// ---------------------------------------------------------------------------------------
// Returns the number of Gaussians rejected for a non-finite parameter or a zero quaternion;
// they are marked invalid (no pixels, zero gradients) rather than poisoning the image.
// ``world``: the Gaussians' world_part table [N, WF_STRIDE], or null to compute it here.
int64_t project_forward(const float* means, const float* quats, const float* log_scales, const float* colors,
                        const float* opac_logits, const float* world, const float* V, const Camera& cam, int64_t N,
                        float* proj) {
  int64_t n_rejected = 0;
#pragma omp parallel for schedule(static) num_threads(num_threads()) reduction(+ : n_rejected)
  for (int64_t i = 0; i < N; ++i) {
    float* P = proj + i * P_STRIDE;
    std::fill(P, P + P_STRIDE, 0.0f);
    float W_own[WF_STRIDE];
    const float* W = world ? world + i * WF_STRIDE : W_own;
    if (!world) world_part(means, quats, log_scales, colors, opac_logits, i, W_own);
    if (W[WF_OK] == 0.0f) {
      ++n_rejected;
      continue;
    }
    const float* mu = means + 3 * i;
    float px = V[0] * mu[0] + V[1] * mu[1] + V[2] * mu[2] + V[3];
    float py = V[4] * mu[0] + V[5] * mu[1] + V[6] * mu[2] + V[7];
    float pz = V[8] * mu[0] + V[9] * mu[1] + V[10] * mu[2] + V[11];
    if (!(pz > cam.near) || !std::isfinite(px) || !std::isfinite(py) || !std::isfinite(pz)) continue;
    const float op = W[WF_OP];
    if (!(op >= ALPHA_MIN)) continue;  // cannot reach the alpha threshold anywhere

    float Sw[9];
    world_cov(W, Sw);
    // Sigma_c = Rv Sw Rv^T
    const float Rv[9] = {V[0], V[1], V[2], V[4], V[5], V[6], V[8], V[9], V[10]};
    float T1[9], Sc[9];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) T1[3 * r + c] = Rv[3 * r] * Sw[c] + Rv[3 * r + 1] * Sw[3 + c] + Rv[3 * r + 2] * Sw[6 + c];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) Sc[3 * r + c] = T1[3 * r] * Rv[3 * c] + T1[3 * r + 1] * Rv[3 * c + 1] + T1[3 * r + 2] * Rv[3 * c + 2];

    float iz = 1.0f / pz;
    float tx = pz * std::min(cam.lim_x_pos, std::max(-cam.lim_x_neg, px * iz));
    float ty = pz * std::min(cam.lim_y_pos, std::max(-cam.lim_y_neg, py * iz));
    float J00 = cam.fx * iz, J02 = -cam.fx * tx * iz * iz;
    float J11 = cam.fy * iz, J12 = -cam.fy * ty * iz * iz;
    // Sigma_I = J Sc J^T (J = [[J00, 0, J02], [0, J11, J12]])
    float a = J00 * (J00 * Sc[0] + J02 * Sc[2]) + J02 * (J00 * Sc[6] + J02 * Sc[8]);
    float b = J00 * (J11 * Sc[1] + J12 * Sc[2]) + J02 * (J11 * Sc[7] + J12 * Sc[8]);
    float c = J11 * (J11 * Sc[4] + J12 * Sc[5]) + J12 * (J11 * Sc[7] + J12 * Sc[8]);
    a += cam.eps2d;
    c += cam.eps2d;
    float det = a * c - b * b;
    if (!(det > 0.0f) || !std::isfinite(det)) continue;
    float idet = 1.0f / det;
    float mx = cam.fx * px * iz + cam.cx, my = cam.fy * py * iz + cam.cy;
    float qb = 2.0f * std::log(255.0f * op) * (1.0f + 1e-4f) + 1e-3f;
    // Outside the image? (bounding box of the ellipse against the pixel-centre range)
    float rx = std::sqrt(qb * a), ry = std::sqrt(qb * c);
    if (!std::isfinite(mx) || !std::isfinite(my) || mx + rx < 0.0f || mx - rx > cam.width - 1 ||
        my + ry < 0.0f || my - ry > cam.height - 1)
      continue;
    P[P_MX] = mx; P[P_MY] = my;
    P[P_CA] = c * idet; P[P_CB] = -b * idet; P[P_CC] = a * idet;
    P[P_OP] = op; P[P_Z] = pz;
    P[P_R] = colors[3 * i]; P[P_G] = colors[3 * i + 1]; P[P_B] = colors[3 * i + 2];
    P[P_SXX] = a; P[P_SXY] = b; P[P_SYY] = c;
    P[P_QB] = qb;
    P[P_VALID] = 1.0f;
  }
  return n_rejected;
}

// ---------------------------------------------------------------------------------------
// Binning: per-tile lists of Gaussian indices, front to back.
// ---------------------------------------------------------------------------------------
struct Bins {
  std::vector<int32_t> tile_offsets;  // [n_tiles + 1]
  std::vector<int32_t> isect_gauss;   // [n_isect]
};

Bins bin_gaussians(const float* proj, int64_t N, const Camera& cam, int tiles_x, int tiles_y) {
  PhaseTimer bt;
  const int n_tiles = tiles_x * tiles_y;
  std::vector<int32_t> order;
  order.reserve(N);
  for (int64_t i = 0; i < N; ++i)
    if (proj[i * P_STRIDE + P_VALID] > 0.0f) order.push_back((int32_t)i);
  const int64_t M = (int64_t)order.size();
  // Front-to-back order: LSD radix sort on the depth's float bits (z > 0, so the bit
  // patterns sort like the values), 4 passes of 8 bits; stable, so ties keep index order.
  if (M > 1) {
    std::vector<uint32_t> key(M), key_tmp(M);
    std::vector<int32_t> tmp(M);
    for (int64_t k = 0; k < M; ++k) std::memcpy(&key[k], &proj[(int64_t)order[k] * P_STRIDE + P_Z], sizeof(uint32_t));
    for (int shift = 0; shift < 32; shift += 8) {
      int64_t hist[257] = {0};
      for (int64_t k = 0; k < M; ++k) hist[((key[k] >> shift) & 0xFF) + 1]++;
      if (hist[((key[0] >> shift) & 0xFF) + 1] == M) continue;  // all equal in this byte
      for (int b = 0; b < 256; ++b) hist[b + 1] += hist[b];
      for (int64_t k = 0; k < M; ++k) {
        const int64_t dst = hist[(key[k] >> shift) & 0xFF]++;
        tmp[dst] = order[k];
        key_tmp[dst] = key[k];
      }
      order.swap(tmp);
      key.swap(key_tmp);
    }
  }
  bt.lap("  sort");
  // Pass 1 (parallel): the tiles of each Gaussian, kept for the first TILES_KEPT of them
  // (at tracking resolution nearly every Gaussian reaches fewer); pass 2 recomputes only
  // for the Gaussians that reach more. Both in depth order.
  constexpr int TILES_KEPT = 8;
  std::vector<int64_t> per_g(M + 1, 0);
  std::vector<int32_t> kept((size_t)M * TILES_KEPT);
#pragma omp parallel for schedule(dynamic, 256) num_threads(num_threads())
  for (int64_t k = 0; k < M; ++k) {
    int64_t cnt = 0;
    int32_t* mine = kept.data() + (size_t)k * TILES_KEPT;
    for_each_tile(proj + (int64_t)order[k] * P_STRIDE, cam, tiles_x, [&](int t) {
      if (cnt < TILES_KEPT) mine[cnt] = t;
      ++cnt;
    });
    per_g[k + 1] = cnt;
  }
  for (int64_t k = 0; k < M; ++k) per_g[k + 1] += per_g[k];
  const int64_t n_isect = per_g[M];
  std::vector<int32_t> tile_of(n_isect);
#pragma omp parallel for schedule(dynamic, 256) num_threads(num_threads())
  for (int64_t k = 0; k < M; ++k) {
    int64_t pos = per_g[k];
    const int64_t cnt = per_g[k + 1] - pos;
    if (cnt <= TILES_KEPT) {
      std::copy_n(kept.data() + (size_t)k * TILES_KEPT, cnt, tile_of.data() + pos);
    } else {
      for_each_tile(proj + (int64_t)order[k] * P_STRIDE, cam, tiles_x, [&](int t) { tile_of[pos++] = t; });
    }
  }
  bt.lap("  tiles");
  // Counting sort by tile, stable, so each tile's list stays in depth order.
  Bins bins;
  bins.tile_offsets.assign(n_tiles + 1, 0);
  for (int64_t e = 0; e < n_isect; ++e) bins.tile_offsets[tile_of[e] + 1]++;
  for (int t = 0; t < n_tiles; ++t) bins.tile_offsets[t + 1] += bins.tile_offsets[t];
  std::vector<int32_t> cursor(bins.tile_offsets.begin(), bins.tile_offsets.end() - 1);
  bins.isect_gauss.resize(n_isect);
  for (int64_t k = 0; k < M; ++k)
    for (int64_t e = per_g[k]; e < per_g[k + 1]; ++e) bins.isect_gauss[cursor[tile_of[e]]++] = order[k];
  bt.lap("  scatter");
  return bins;
}

// Pixel rows [r0, r1] of tile row origin y0 that the Gaussian can reach.
inline bool reachable_rows(const float* P, int y0, int& r0, int& r1) {
  float ry = std::sqrt(P[P_QB] * P[P_SYY]) + 1e-3f;
  r0 = std::max(0, (int)std::ceil(P[P_MY] - ry) - y0);
  r1 = std::min(TILE - 1, (int)std::floor(P[P_MY] + ry) - y0);
  return r0 <= r1;
}

// The world_part table of ``world`` for N Gaussians, or null when it is empty (compute inline).
const float* world_table(const torch::Tensor& world, int64_t N) {
  if (world.numel() == 0) return nullptr;
  TORCH_CHECK(world.dtype() == torch::kFloat32 && world.is_contiguous() && world.dim() == 2 &&
                  world.size(0) == N && world.size(1) == WF_STRIDE,
              "world table must be contiguous float32 [N, ", (int)WF_STRIDE, "] from world_table()");
  return world.data_ptr<float>();
}

}  // namespace

// The view-independent per-Gaussian table [N, WF_STRIDE] that forward / backward accept:
// made once for a map that many views render (tracking), it spares every render the
// quaternion, scale and covariance work.
torch::Tensor world_table_of(torch::Tensor means, torch::Tensor quats, torch::Tensor log_scales, torch::Tensor colors,
                             torch::Tensor opac_logits) {
  TORCH_CHECK(means.dtype() == torch::kFloat32 && means.is_contiguous(), "means must be contiguous float32");
  const int64_t N = means.size(0);
  torch::Tensor world = torch::empty({N, (int64_t)WF_STRIDE}, torch::TensorOptions().dtype(torch::kFloat32));
  float* W = world.data_ptr<float>();
  const float *mu = means.data_ptr<float>(), *q = quats.data_ptr<float>(), *ls = log_scales.data_ptr<float>();
  const float *col = colors.data_ptr<float>(), *op = opac_logits.data_ptr<float>();
#pragma omp parallel for schedule(static) num_threads(num_threads())
  for (int64_t i = 0; i < N; ++i) world_part(mu, q, ls, col, op, i, W + i * WF_STRIDE);
  return world;
}

// ---------------------------------------------------------------------------------------
// Forward
// ---------------------------------------------------------------------------------------
std::vector<torch::Tensor> forward(torch::Tensor means, torch::Tensor quats, torch::Tensor log_scales,
                                   torch::Tensor colors, torch::Tensor opac_logits, torch::Tensor viewmat,
                                   double fx, double fy, double cx, double cy, int64_t W, int64_t H,
                                   double near, double eps2d, std::vector<double> lims,
                                   std::vector<double> background, torch::Tensor world, bool need_counts) {
  TORCH_CHECK(means.dtype() == torch::kFloat32 && means.is_contiguous(), "means must be contiguous float32");
  const float* WT = world_table(world, means.size(0));
  TORCH_CHECK(background.size() == 3, "background must have 3 values");
  const Camera cam = make_camera(fx, fy, cx, cy, W, H, near, eps2d, lims);
  const int64_t N = means.size(0);
  const int tiles_x = (cam.width + TILE - 1) / TILE, tiles_y = (cam.height + TILE - 1) / TILE;
  const int n_tiles = tiles_x * tiles_y;
  auto f32 = torch::TensorOptions().dtype(torch::kFloat32);
  auto i32 = torch::TensorOptions().dtype(torch::kInt32);

  PhaseTimer timer;
  torch::Tensor proj = torch::empty({N, (int64_t)P_STRIDE}, f32);
  const int64_t n_rejected = project_forward(means.data_ptr<float>(), quats.data_ptr<float>(), log_scales.data_ptr<float>(),
                  colors.data_ptr<float>(), opac_logits.data_ptr<float>(), WT, viewmat.data_ptr<float>(), cam, N,
                  proj.data_ptr<float>());
  const float* PJ = proj.data_ptr<float>();
  timer.lap("project");
  Bins bins = bin_gaussians(PJ, N, cam, tiles_x, tiles_y);
  const int64_t n_isect = (int64_t)bins.isect_gauss.size();
  timer.lap("bin");

  torch::Tensor color = torch::empty({H, W, 3}, f32);
  torch::Tensor depth = torch::empty({H, W}, f32);
  torch::Tensor alpha = torch::empty({H, W}, f32);
  torch::Tensor final_T = torch::empty({H, W}, f32);
  torch::Tensor last = torch::empty({H, W}, i32);  // #list entries up to the last contributor
  torch::Tensor isect_counts = torch::zeros({n_isect}, i32);
  float* C = color.data_ptr<float>();
  float* D = depth.data_ptr<float>();
  float* A = alpha.data_ptr<float>();
  float* TF = final_T.data_ptr<float>();
  int32_t* LAST = last.data_ptr<int32_t>();
  int32_t* ICNT = isect_counts.data_ptr<int32_t>();
  const int32_t* TO = bins.tile_offsets.data();
  const int32_t* IG = bins.isect_gauss.data();
  const float bg0 = (float)background[0], bg1 = (float)background[1], bg2 = (float)background[2];

  int64_t rows_done = 0, entries_done = 0;
#pragma omp parallel for schedule(dynamic, 1) num_threads(num_threads()) reduction(+ : rows_done, entries_done)
  for (int tile = 0; tile < n_tiles; ++tile) {
    const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
    const vf px = splat((float)x0) + LANE;
    // Per tile row: transmittance, colour/depth sums, done mask, last contributing entry.
    vf T[TILE], cr[TILE], cg[TILE], cb[TILE], cd[TILE];
    vi done[TILE], lst[TILE];
    int n_alive = 0;
    const vi inside_x = __builtin_convertvector(px, vi) < cam.width;
    for (int r = 0; r < TILE; ++r) {
      T[r] = splat(1.0f); cr[r] = cg[r] = cb[r] = cd[r] = vf{}; lst[r] = vi{};
      const vi inside = (y0 + r < cam.height) ? inside_x : vi{};
      done[r] = ~inside;
      n_alive -= hsum_i(inside);
    }
    const int start = TO[tile], end = TO[tile + 1];
    for (int e = start; e < end && n_alive > 0; ++e) {
      if (e + PREFETCH < end) __builtin_prefetch(PJ + (int64_t)IG[e + PREFETCH] * P_STRIDE);
      const float* P = PJ + (int64_t)IG[e] * P_STRIDE;
      int r0, r1;
      if (!reachable_rows(P, y0, r0, r1)) continue;
      const float mx = P[P_MX], my = P[P_MY], ca = P[P_CA], cbb = P[P_CB], cc = P[P_CC], op = P[P_OP];
      const float gr = P[P_R], gg = P[P_G], gb = P[P_B], gz = P[P_Z];
      const vi local = splat_i(e - start + 1);
      const vf dx = px - mx;
      vi cnt = vi{}, n_term = vi{};
      rows_done += r1 - r0 + 1; entries_done += 1;
      for (int r = r0; r <= r1; ++r) {
        const float dy = (float)(y0 + r) - my;
        vf g;
        const vf a = row_alpha(op, ca, cbb, cc, dx, dy, g);
        const vi vis = (a >= ALPHA_MIN) & ~done[r];
        const vf tT = T[r] * (1.0f - a);
        const vi term = vis & (tT < T_MIN);
        const vi contrib = vis & ~term;
        const vf w = contrib ? a * T[r] : vf{};
        cr[r] += w * gr; cg[r] += w * gg; cb[r] += w * gb; cd[r] += w * gz;
        T[r] = contrib ? tT : T[r];
        lst[r] = contrib ? local : lst[r];
        done[r] |= term;
        cnt -= contrib;   // masks are -1 where true
        n_term -= term;
      }
      if (need_counts) ICNT[e] = hsum_i(cnt);
      n_alive -= hsum_i(n_term);
    }
    for (int r = 0; r < TILE; ++r) {
      const int y = y0 + r;
      if (y >= cam.height) break;
      for (int j = 0; j < TILE && x0 + j < cam.width; ++j) {
        const int64_t o = (int64_t)y * cam.width + x0 + j;
        const float t = T[r][j];
        C[3 * o] = cr[r][j] + t * bg0; C[3 * o + 1] = cg[r][j] + t * bg1; C[3 * o + 2] = cb[r][j] + t * bg2;
        D[o] = cd[r][j]; A[o] = 1.0f - t; TF[o] = t; LAST[o] = lst[r][j];
      }
    }
  }

  timer.lap("rasterize");
  torch::Tensor counts = torch::zeros({N}, i32);
  int32_t* CNT = counts.data_ptr<int32_t>();
  if (need_counts)  // (the tracker's iterations but the last of a phase need none)
    for (int64_t e = 0; e < n_isect; ++e) CNT[IG[e]] += ICNT[e];
  torch::Tensor tile_offsets = torch::from_blob(bins.tile_offsets.data(), {(int64_t)n_tiles + 1}, i32).clone();
  torch::Tensor isect_gauss = torch::from_blob(bins.isect_gauss.data(), {n_isect}, i32).clone();
  timer.lap("finish");
  if (timer.on) std::fprintf(stderr, "[raster] %lld intersections, %lld processed, %lld rows, %lld Gaussians\n", (long long)n_isect, (long long)entries_done, (long long)rows_done, (long long)N);
  torch::Tensor rejected = torch::full({1}, n_rejected, torch::TensorOptions().dtype(torch::kInt64));
  return {color, depth, alpha, counts, proj, tile_offsets, isect_gauss, final_T, last, rejected};
}

// ---------------------------------------------------------------------------------------
// Backward
// ---------------------------------------------------------------------------------------
std::vector<torch::Tensor> backward(torch::Tensor means, torch::Tensor quats, torch::Tensor log_scales,
                                    torch::Tensor viewmat, torch::Tensor proj, torch::Tensor tile_offsets,
                                    torch::Tensor isect_gauss, torch::Tensor final_T, torch::Tensor last,
                                    torch::Tensor grad_color, torch::Tensor grad_depth, torch::Tensor grad_alpha,
                                    double fx, double fy, double cx, double cy, int64_t W, int64_t H, double near,
                                    double eps2d, std::vector<double> lims, std::vector<double> background,
                                    bool need_map_grads, bool need_view_grad, torch::Tensor world) {
  const Camera cam = make_camera(fx, fy, cx, cy, W, H, near, eps2d, lims);
  const int64_t N = means.size(0);
  const int tiles_x = (cam.width + TILE - 1) / TILE, tiles_y = (cam.height + TILE - 1) / TILE;
  const int n_tiles = tiles_x * tiles_y;
  const int64_t n_isect = isect_gauss.size(0);
  auto f32 = torch::TensorOptions().dtype(torch::kFloat32);
  const float* PJ = proj.data_ptr<float>();
  const int32_t* TO = tile_offsets.data_ptr<int32_t>();
  const int32_t* IG = isect_gauss.data_ptr<int32_t>();
  const float* TF = final_T.data_ptr<float>();
  const int32_t* LAST = last.data_ptr<int32_t>();
  const float* GC = grad_color.data_ptr<float>();
  const float* GD = grad_depth.data_ptr<float>();
  const float* GA = grad_alpha.data_ptr<float>();
  const float bg0 = (float)background[0], bg1 = (float)background[1], bg2 = (float)background[2];
  const float* WT = world_table(world, N);

  PhaseTimer timer;
  std::vector<float> isect_grad((size_t)n_isect * G_STRIDE, 0.0f);
  float* IGR = isect_grad.data();

  // MAP: the map's colour and opacity gradients are wanted too; without them (tracking:
  // the pose only) their accumulators and horizontal sums are skipped.
  auto raster_backward = [&](auto map_tag) {
  constexpr bool MAP = decltype(map_tag)::value;
#pragma omp parallel for schedule(dynamic, 1) num_threads(num_threads())
  for (int tile = 0; tile < n_tiles; ++tile) {
    const int start = TO[tile], end = TO[tile + 1];
    if (start == end) continue;
    const int x0 = (tile % tiles_x) * TILE, y0 = (tile / tiles_x) * TILE;
    const vf px = splat((float)x0) + LANE;
    // Per tile row: transmittance (walked back from T_final), colour/depth composited
    // behind the current Gaussian, the incoming gradients, and the last contributor.
    vf T[TILE], Sr[TILE], Sg[TILE], Sb[TILE], Sd[TILE], gcr[TILE], gcg[TILE], gcb[TILE], gd[TILE], gextra[TILE];
    vi lst[TILE];
    // A pixel whose incoming gradients are all zero (the tracker's coarse phase: every
    // object's pixels; the fine phase: the excluded ones') adds exact zeros to every sum,
    // and its transmittance and colour walk serve only itself: a row of such pixels is
    // skipped, and the walk starts at the last contributor of a pixel that has a gradient.
    // The same sums to float rounding: the skipping walk is compiled apart and may
    // contract its arithmetic differently (on crowd frames the pose gradient differed from
    // the full walk's in the last bit on some calls). Pose-only backward, crowd frame 140
    // at 160x120 (38 % of the pixels in objects, coarse phase): 2.39 -> 2.09 ms; with
    // every pixel read, the same. The map's backward (MAP) always takes the full walk, so
    // mapping is what it was bit for bit.
    bool live[TILE];
    int max_last = 0;
    for (int r = 0; r < TILE; ++r) {
      Sr[r] = Sg[r] = Sb[r] = Sd[r] = vf{};
      T[r] = splat(1.0f); lst[r] = vi{}; gcr[r] = gcg[r] = gcb[r] = gd[r] = gextra[r] = vf{};
      live[r] = false;
      const int y = y0 + r;
      if (y >= cam.height) continue;
      for (int j = 0; j < TILE && x0 + j < cam.width; ++j) {
        const int64_t o = (int64_t)y * cam.width + x0 + j;
        if (GC[3 * o] == 0.0f && GC[3 * o + 1] == 0.0f && GC[3 * o + 2] == 0.0f && GD[o] == 0.0f && GA[o] == 0.0f)
          continue;
        live[r] = true;
        T[r][j] = TF[o]; lst[r][j] = LAST[o];
        gcr[r][j] = GC[3 * o]; gcg[r][j] = GC[3 * o + 1]; gcb[r][j] = GC[3 * o + 2]; gd[r][j] = GD[o];
        // d/dalpha_i of (T_final * bg) and of the opacity output (1 - T_final), before
        // the per-Gaussian factor 1 / (1 - alpha_i).
        gextra[r][j] = (GA[o] - (bg0 * GC[3 * o] + bg1 * GC[3 * o + 1] + bg2 * GC[3 * o + 2])) * TF[o];
        max_last = std::max(max_last, (int)LAST[o]);
      }
    }
    // (The skipping walk is a second instantiation: its row test in the inner loop cost
    // the all-live tiles ~5 %.)
    auto walk = [&](auto skip_tag) {
      constexpr bool SKIP = decltype(skip_tag)::value;
      for (int e = start + max_last - 1; e >= start; --e) {
        if (e - PREFETCH >= start) __builtin_prefetch(PJ + (int64_t)IG[e - PREFETCH] * P_STRIDE);
        const float* P = PJ + (int64_t)IG[e] * P_STRIDE;
        int r0, r1;
        if (!reachable_rows(P, y0, r0, r1)) continue;
        if (SKIP) {
          while (r0 <= r1 && !live[r0]) ++r0;
          while (r1 >= r0 && !live[r1]) --r1;
          if (r0 > r1) continue;
        }
        const float mx = P[P_MX], my = P[P_MY], ca = P[P_CA], cbb = P[P_CB], cc = P[P_CC], op = P[P_OP];
        const float gr = P[P_R], gg = P[P_G], gb = P[P_B], gz = P[P_Z];
        const vi local = splat_i(e - start);  // entry is active where lst > local
        const vf dx = px - mx;
        vf a_mx{}, a_my{}, a_ca{}, a_cb{}, a_cc{}, a_op{}, a_r{}, a_g{}, a_b{}, a_z{};
        for (int r = r0; r <= r1; ++r) {
          if (SKIP && !live[r]) continue;
          const float dy = (float)(y0 + r) - my;
          vf g;
          const vf a = row_alpha(op, ca, cbb, cc, dx, dy, g);
          const vi active = (lst[r] > local) & (a >= ALPHA_MIN);
          const vf one_m = 1.0f - a;
          const vf inv_one_m = 1.0f / one_m;  // one division per row, not two
          const vf Ti = active ? T[r] * inv_one_m : T[r];
          const vf w = active ? a * Ti : vf{};
          if (MAP) { a_r += w * gcr[r]; a_g += w * gcg[r]; a_b += w * gcb[r]; }
          a_z += w * gd[r];
          vf dL_da = Ti * ((gr - Sr[r]) * gcr[r] + (gg - Sg[r]) * gcg[r] + (gb - Sb[r]) * gcb[r] + (gz - Sd[r]) * gd[r]) +
                     gextra[r] * inv_one_m;
          // alpha = min(0.99, op * G): no gradient through the clamp.
          dL_da = (active & (op * g < ALPHA_MAX)) ? dL_da : vf{};
          if (MAP) a_op += dL_da * g;
          const vf dL_dpow = dL_da * op * g;
          a_mx += dL_dpow * (ca * dx + cbb * dy);
          a_my += dL_dpow * (cbb * dx + cc * dy);
          a_ca += dL_dpow * (-0.5f * dx * dx);
          a_cb += dL_dpow * (-dx * dy);
          a_cc += dL_dpow * (-0.5f * dy * dy);
          Sr[r] = active ? a * gr + one_m * Sr[r] : Sr[r];
          Sg[r] = active ? a * gg + one_m * Sg[r] : Sg[r];
          Sb[r] = active ? a * gb + one_m * Sb[r] : Sb[r];
          Sd[r] = active ? a * gz + one_m * Sd[r] : Sd[r];
          T[r] = Ti;
        }
        float* G = IGR + (int64_t)e * G_STRIDE;
        G[G_MX] = hsum(a_mx); G[G_MY] = hsum(a_my); G[G_CA] = hsum(a_ca); G[G_CB] = hsum(a_cb); G[G_CC] = hsum(a_cc);
        G[G_Z] = hsum(a_z);
        if (MAP) { G[G_OP] = hsum(a_op); G[G_R] = hsum(a_r); G[G_G] = hsum(a_g); G[G_B] = hsum(a_b); }
      }
    };
    bool any_live = false, any_dead = false;
    for (int r = 0; r < TILE && y0 + r < cam.height; ++r) (live[r] ? any_live : any_dead) = true;
    if (!any_live) continue;
    if (any_dead && !MAP) walk(std::true_type{}); else walk(std::false_type{});
  }
  };
  if (need_map_grads) raster_backward(std::true_type{}); else raster_backward(std::false_type{});

  timer.lap("raster backward");
  // Reduce intersection slots per Gaussian: each thread owns a range of Gaussians and scans
  // every entry for its own, so each Gaussian's slots are still added in entry order (the
  // same sums as one serial pass, whatever the thread count).
  std::vector<float> g2d((size_t)N * G_STRIDE, 0.0f);
  const int reduce_teams = (int)std::min<int64_t>(num_threads(), std::max<int64_t>(1, n_isect / 4096));
#pragma omp parallel num_threads(reduce_teams)
  {
#ifdef _OPENMP
    const int team = omp_get_thread_num(), teams = omp_get_num_threads();
#else
    const int team = 0, teams = 1;
#endif
    const int64_t lo = N * team / teams, hi = N * (team + 1) / teams;
    for (int64_t e = 0; e < n_isect; ++e) {
      const int64_t i = IG[e];
      if (i < lo || i >= hi) continue;
      float* dst = g2d.data() + i * G_STRIDE;
      const float* src = IGR + e * G_STRIDE;
      for (int k = 0; k < G_STRIDE; ++k) dst[k] += src[k];
    }
  }

  timer.lap("reduce");
  torch::Tensor g_means = torch::zeros({N, 3}, f32), g_quats = torch::zeros({N, 4}, f32);
  torch::Tensor g_logs = torch::zeros({N, 3}, f32), g_colors = torch::zeros({N, 3}, f32);
  torch::Tensor g_opac = torch::zeros({N}, f32), g_view = torch::zeros({4, 4}, f32);
  float* GM = g_means.data_ptr<float>(); float* GQ = g_quats.data_ptr<float>();
  float* GLS = g_logs.data_ptr<float>(); float* GCOL = g_colors.data_ptr<float>();
  float* GOP = g_opac.data_ptr<float>();
  const float* MU = means.data_ptr<float>(); const float* Q = quats.data_ptr<float>();
  const float* LS = log_scales.data_ptr<float>(); const float* V = viewmat.data_ptr<float>();
  const float Rv[9] = {V[0], V[1], V[2], V[4], V[5], V[6], V[8], V[9], V[10]};

  // dL/dRv (9) and dL/dt (3) summed per fixed chunk of Gaussians, then the chunks in order:
  // the pose gradient is the same whatever the thread count (per-thread partial sums made
  // tracking depend on it by millimetres after a few frames).
  const int64_t n_chunks = (N + VIEW_CHUNK - 1) / VIEW_CHUNK;
  std::vector<double> view_acc((size_t)std::max<int64_t>(n_chunks, 1) * 12, 0.0);
#pragma omp parallel for schedule(static) num_threads(num_threads())
  for (int64_t chunk = 0; chunk < n_chunks; ++chunk) {
    double* VA = view_acc.data() + (size_t)chunk * 12;
    const int64_t i_end = std::min<int64_t>(N, (chunk + 1) * VIEW_CHUNK);
    for (int64_t i = chunk * VIEW_CHUNK; i < i_end; ++i) {
      const float* P = PJ + i * P_STRIDE;
      if (P[P_VALID] == 0.0f) continue;
      const float* g = g2d.data() + i * G_STRIDE;
      // --- recompute the forward quantities
      const float* mu = MU + 3 * i;
      float pc[3];
      for (int r = 0; r < 3; ++r) pc[r] = Rv[3 * r] * mu[0] + Rv[3 * r + 1] * mu[1] + Rv[3 * r + 2] * mu[2] + V[4 * r + 3];
      // Sigma_W exactly as the forward had it (from the shared table, or made the same way)
      float W_own[WF_STRIDE];
      const float* Wi = WT ? WT + i * WF_STRIDE : W_own;
      if (!WT) world_covariance(Q, LS, i, W_own);
      float qn[4], R[9], s[3], M[9], Sw[9], T1[9], Sc[9];
      world_cov(Wi, Sw);
      if (need_map_grads) {
        quat_to_rot(Q + 4 * i, qn, R);
        for (int c = 0; c < 3; ++c) s[c] = std::exp(LS[3 * i + c]);
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c) M[3 * r + c] = R[3 * r + c] * s[c];
      }
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) T1[3 * r + c] = Rv[3 * r] * Sw[c] + Rv[3 * r + 1] * Sw[3 + c] + Rv[3 * r + 2] * Sw[6 + c];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) Sc[3 * r + c] = T1[3 * r] * Rv[3 * c] + T1[3 * r + 1] * Rv[3 * c + 1] + T1[3 * r + 2] * Rv[3 * c + 2];
      const float z = pc[2], iz = 1.0f / z;
      const float ux = pc[0] * iz, uy = pc[1] * iz;
      const bool in_x = ux >= -cam.lim_x_neg && ux <= cam.lim_x_pos;
      const bool in_y = uy >= -cam.lim_y_neg && uy <= cam.lim_y_pos;
      const float lx = std::min(cam.lim_x_pos, std::max(-cam.lim_x_neg, ux));
      const float ly = std::min(cam.lim_y_pos, std::max(-cam.lim_y_neg, uy));
      const float tx = z * lx, ty = z * ly;
      const float J[6] = {cam.fx * iz, 0.0f, -cam.fx * tx * iz * iz, 0.0f, cam.fy * iz, -cam.fy * ty * iz * iz};

      // --- conic -> Sigma_I: dSigma = -C G C with G the symmetric gradient of the conic
      const float ca = P[P_CA], cb = P[P_CB], cc = P[P_CC];
      const float G00 = g[G_CA], G01 = 0.5f * g[G_CB], G11 = g[G_CC];
      // C G
      const float CG00 = ca * G00 + cb * G01, CG01 = ca * G01 + cb * G11;
      const float CG10 = cb * G00 + cc * G01, CG11 = cb * G01 + cc * G11;
      const float dS00 = -(CG00 * ca + CG01 * cb), dS01 = -(CG00 * cb + CG01 * cc);
      const float dS11 = -(CG10 * cb + CG11 * cc);
      const float dS[4] = {dS00, dS01, dS01, dS11};
      // --- Sigma_I = J Sc J^T: dSc = J^T dS J, dJ = 2 dS J Sc
      float dSJ[6];  // dS (2x2) @ J (2x3)
      for (int r = 0; r < 2; ++r)
        for (int c = 0; c < 3; ++c) dSJ[3 * r + c] = dS[2 * r] * J[c] + dS[2 * r + 1] * J[3 + c];
      float dSc[9];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) dSc[3 * r + c] = J[r] * dSJ[c] + J[3 + r] * dSJ[3 + c];
      float dJ[6];
      for (int r = 0; r < 2; ++r)
        for (int c = 0; c < 3; ++c)
          dJ[3 * r + c] = 2.0f * (dSJ[3 * r] * Sc[c] + dSJ[3 * r + 1] * Sc[3 + c] + dSJ[3 * r + 2] * Sc[6 + c]);
      // --- J and the projected mean -> camera point
      float dpc[3] = {0.0f, 0.0f, 0.0f};
      dpc[2] += -cam.fx * iz * iz * dJ[0] - cam.fy * iz * iz * dJ[4];
      const float dtx = dJ[2] * (-cam.fx * iz * iz), dty = dJ[5] * (-cam.fy * iz * iz);
      dpc[2] += dJ[2] * 2.0f * cam.fx * tx * iz * iz * iz + dJ[5] * 2.0f * cam.fy * ty * iz * iz * iz;
      if (in_x) dpc[0] += dtx; else dpc[2] += dtx * lx;
      if (in_y) dpc[1] += dty; else dpc[2] += dty * ly;
      dpc[0] += g[G_MX] * cam.fx * iz;
      dpc[1] += g[G_MY] * cam.fy * iz;
      dpc[2] += -g[G_MX] * cam.fx * pc[0] * iz * iz - g[G_MY] * cam.fy * pc[1] * iz * iz + g[G_Z];
      // --- Sc = Rv Sw Rv^T: dSw = Rv^T dSc Rv, dRv += 2 dSc Rv Sw
      float dScRv[9];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) dScRv[3 * r + c] = dSc[3 * r] * Rv[c] + dSc[3 * r + 1] * Rv[3 + c] + dSc[3 * r + 2] * Rv[6 + c];
      if (need_view_grad) {
        for (int r = 0; r < 3; ++r) {
          for (int c = 0; c < 3; ++c) {
            const float rvsw = dScRv[3 * r] * Sw[c] + dScRv[3 * r + 1] * Sw[3 + c] + dScRv[3 * r + 2] * Sw[6 + c];
            VA[3 * r + c] += 2.0 * rvsw + (double)dpc[r] * mu[c];
          }
          VA[9 + r] += dpc[r];
        }
      }
      if (!need_map_grads) continue;
      float dSw[9];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) dSw[3 * r + c] = Rv[r] * dScRv[c] + Rv[3 + r] * dScRv[3 + c] + Rv[6 + r] * dScRv[6 + c];
      // --- Sw = M M^T, M = R S: dM = 2 dSw M; dR = dM S; ds_c = sum_r R_rc dM_rc
      float dM[9];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) dM[3 * r + c] = 2.0f * (dSw[3 * r] * M[c] + dSw[3 * r + 1] * M[3 + c] + dSw[3 * r + 2] * M[6 + c]);
      float dR[9];
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) dR[3 * r + c] = dM[3 * r + c] * s[c];
      for (int c = 0; c < 3; ++c)
        GLS[3 * i + c] = (R[c] * dM[c] + R[3 + c] * dM[3 + c] + R[6 + c] * dM[6 + c]) * s[c];
      const float w = qn[0], x = qn[1], y = qn[2], zq = qn[3];
      float dq[4];
      dq[0] = 2.0f * (-zq * dR[1] + y * dR[2] + zq * dR[3] - x * dR[5] - y * dR[6] + x * dR[7]);
      dq[1] = 2.0f * (y * dR[1] + zq * dR[2] + y * dR[3] - 2.0f * x * dR[4] - w * dR[5] + zq * dR[6] + w * dR[7] - 2.0f * x * dR[8]);
      dq[2] = 2.0f * (-2.0f * y * dR[0] + x * dR[1] + w * dR[2] + x * dR[3] + zq * dR[5] - w * dR[6] + zq * dR[7] - 2.0f * y * dR[8]);
      dq[3] = 2.0f * (-2.0f * zq * dR[0] - w * dR[1] + x * dR[2] + w * dR[3] - 2.0f * zq * dR[4] + y * dR[5] + x * dR[6] + y * dR[7]);
      const float* qr = Q + 4 * i;
      const float qnorm = std::sqrt(qr[0] * qr[0] + qr[1] * qr[1] + qr[2] * qr[2] + qr[3] * qr[3]);
      const float dot = qn[0] * dq[0] + qn[1] * dq[1] + qn[2] * dq[2] + qn[3] * dq[3];
      for (int k = 0; k < 4; ++k) GQ[4 * i + k] = (dq[k] - qn[k] * dot) / qnorm;
      // --- p = Rv mu + t
      for (int c = 0; c < 3; ++c) GM[3 * i + c] = Rv[c] * dpc[0] + Rv[3 + c] * dpc[1] + Rv[6 + c] * dpc[2];
      GCOL[3 * i] = g[G_R]; GCOL[3 * i + 1] = g[G_G]; GCOL[3 * i + 2] = g[G_B];
      const float op = P[P_OP];
      GOP[i] = g[G_OP] * op * (1.0f - op);
    }
  }
  if (need_view_grad) {
    float* GV = g_view.data_ptr<float>();
    for (int64_t c = 0; c < n_chunks; ++c) {
      const double* VA = view_acc.data() + (size_t)c * 12;
      for (int r = 0; r < 3; ++r) {
        for (int c = 0; c < 3; ++c) GV[4 * r + c] += (float)VA[3 * r + c];
        GV[4 * r + 3] += (float)VA[9 + r];
      }
    }
  }
  timer.lap("project backward");
  return {g_means, g_quats, g_logs, g_colors, g_opac, g_view};
}

// segment_losses.cpp (compiled into the same extension)
torch::Tensor segment_sums_forward(torch::Tensor rgb_r, torch::Tensor depth_r, torch::Tensor rgb, torch::Tensor depth,
                                   torch::Tensor slots, int64_t n_slots);
std::vector<torch::Tensor> segment_sums_backward(torch::Tensor grad_sums, torch::Tensor rgb_r, torch::Tensor depth_r,
                                                 torch::Tensor rgb, torch::Tensor depth, torch::Tensor slots);
torch::Tensor pose_terms_forward(torch::Tensor color, torch::Tensor depth_acc, torch::Tensor alpha, torch::Tensor rgb,
                                 torch::Tensor depth, torch::Tensor slots, int64_t n_slots, double gain, double bias,
                                 double alpha_min, double covered);
std::vector<torch::Tensor> pose_terms_backward(torch::Tensor grad_sums, torch::Tensor color, torch::Tensor depth_acc,
                                               torch::Tensor alpha, torch::Tensor rgb, torch::Tensor depth,
                                               torch::Tensor slots, double gain, double bias, double alpha_min,
                                               double covered);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  // Every entry point releases the GIL while it computes (none touches a Python object):
  // tracking and the mapping thread call the kernel concurrently, and holding it made them
  // take turns (threaded mapping was slower than sequential on two cores).
  using release = py::call_guard<py::gil_scoped_release>;
  m.def("forward", &forward, "Gassidy CPU rasterizer forward", release());
  m.def("backward", &backward, "Gassidy CPU rasterizer backward", release());
  m.def("world_table", &world_table_of, "view-independent per-Gaussian table for forward / backward", release());
  m.def("segment_sums_forward", &segment_sums_forward, "per-pixel-set sums of the tracking loss terms", release());
  m.def("segment_sums_backward", &segment_sums_backward, "gradient of segment_sums_forward", release());
  m.def("pose_terms_forward", &pose_terms_forward, "segment sums of the tracking loss from the raw render", release());
  m.def("pose_terms_backward", &pose_terms_backward, "gradient of pose_terms_forward", release());
}
