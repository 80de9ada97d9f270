// Per-pixel-set sums of the tracking loss terms, forward and backward, in one pass over
// the pixels (gassidy_core/slam/losses.py: component_losses on an id image).
//
// The tracker evaluates the loss of the background and of every object at each of its
// ~100 iterations per frame; written as PyTorch ops that is about 15 small kernels plus
// their autograd nodes per iteration, which cost as much as the rasterizer's own
// forward at tracking resolution. Here each pixel is read once.
//
// For pixel p in set s = slots[p] (sets 0..n_slots-1; slots[p] == n_slots is "no set"):
//   sums[s, 0] += mean_c |rgb_r[p, c] - rgb[p, c]|          (photometric error)
//   sums[s, 1] += valid[p] * |depth_r[p] - depth[p]|        (geometric error)
//   sums[s, 2] += valid[p]                                  (pixels with usable depth)
//   sums[s, 3] += 1                                         (pixels)
// valid[p]: depth[p] finite and > 0. Backward: d/d rgb_r = g[s, 0] / 3 * sign(diff),
// d/d depth_r = g[s, 1] * valid * sign(diff), with sign(0) = 0 as torch.abs's gradient.
#include <torch/extension.h>

#include <cmath>
#include <cstdint>
#include <algorithm>
#include <vector>

namespace {

void check_inputs(const torch::Tensor& rgb_r, const torch::Tensor& depth_r, const torch::Tensor& rgb,
                  const torch::Tensor& depth, const torch::Tensor& slots) {
  const int64_t n = slots.numel();
  TORCH_CHECK(rgb_r.dtype() == torch::kFloat32 && rgb.dtype() == torch::kFloat32 &&
                  depth_r.dtype() == torch::kFloat32 && depth.dtype() == torch::kFloat32,
              "segment_losses: images must be float32");
  TORCH_CHECK(slots.dtype() == torch::kInt64, "segment_losses: slots must be int64");
  TORCH_CHECK(rgb_r.numel() == 3 * n && rgb.numel() == 3 * n && depth_r.numel() == n && depth.numel() == n,
              "segment_losses: image sizes do not match the slots");
  TORCH_CHECK(rgb_r.is_contiguous() && rgb.is_contiguous() && depth_r.is_contiguous() && depth.is_contiguous() &&
                  slots.is_contiguous(),
              "segment_losses: tensors must be contiguous");
}

inline float sgn(float x) { return static_cast<float>((x > 0.f) - (x < 0.f)); }

// Adds one pixel's four terms to its set's row of the sums.
inline void add_pixel(double* row, const float* rendered_rgb, const float* rgb, bool valid, float depth_r,
                      float depth) {
  row[0] += (std::fabs(rendered_rgb[0] - rgb[0]) + std::fabs(rendered_rgb[1] - rgb[1]) +
             std::fabs(rendered_rgb[2] - rgb[2])) / 3.0f;
  if (valid) {
    row[1] += std::fabs(depth_r - depth);
    row[2] += 1.0;
  }
  row[3] += 1.0;
}

constexpr int64_t CHUNK = 2048;  // pixels per partial sum

int n_threads() { return std::max(1, at::get_num_threads()); }

// Chunks of CHUNK pixels the slots make (at least one, so partial-sum buffers are never empty).
int64_t n_chunks_of(const torch::Tensor& slots) { return std::max<int64_t>(1, (slots.numel() + CHUNK - 1) / CHUNK); }

// Calls f(p, s, chunk) for every pixel p whose set s = slots[p] is one of the n_slots (the
// rest, slots[p] == n_slots, belong to no set), the pixels of each chunk of CHUNK in order
// on one thread, the chunks in parallel.
template <typename F>
inline void for_each_set_pixel(const torch::Tensor& slots, int64_t n_slots, F&& f) {
  const int64_t n = slots.numel();
  const int64_t* sl = slots.data_ptr<int64_t>();
  const int64_t n_chunks = n_chunks_of(slots);
#pragma omp parallel for schedule(static) num_threads(n_threads())
  for (int64_t c = 0; c < n_chunks; ++c) {
    const int64_t end = std::min(n, (c + 1) * CHUNK);
    for (int64_t p = c * CHUNK; p < end; ++p) {
      const int64_t s = sl[p];
      if (s >= 0 && s < n_slots) f(p, s, c);
    }
  }
}

// sums [n_slots, 4] float64 of add(row of set s, p) over the set pixels: one partial sum per
// chunk of pixels, then the chunks in order, so the result does not depend on the thread
// count (the tracker's pose must not).
template <typename F>
torch::Tensor set_sums(const torch::Tensor& slots, int64_t n_slots, F&& add) {
  const int64_t n_chunks = n_chunks_of(slots), width = n_slots * 4;
  std::vector<double> part(static_cast<size_t>(n_chunks * width), 0.0);
  for_each_set_pixel(slots, n_slots, [&](int64_t p, int64_t s, int64_t c) { add(part.data() + c * width + 4 * s, p); });
  auto out = torch::zeros({n_slots, 4}, torch::kFloat64);
  double* o = out.data_ptr<double>();
  for (int64_t c = 0; c < n_chunks; ++c)
    for (int64_t k = 0; k < width; ++k) o[k] += part[c * width + k];
  return out;
}

}  // namespace

// Returns sums [n_slots, 4] float64 (accumulated in double: 300k pixels of float32 errors
// would otherwise lose the last digits the loss flows are compared on).
torch::Tensor segment_sums_forward(torch::Tensor rgb_r, torch::Tensor depth_r, torch::Tensor rgb, torch::Tensor depth,
                                   torch::Tensor slots, int64_t n_slots) {
  check_inputs(rgb_r, depth_r, rgb, depth, slots);
  const float* rr = rgb_r.data_ptr<float>();
  const float* dr = depth_r.data_ptr<float>();
  const float* ro = rgb.data_ptr<float>();
  const float* dob = depth.data_ptr<float>();
  return set_sums(slots, n_slots, [&](double* row, int64_t p) {
    const float d = dob[p];
    add_pixel(row, rr + 3 * p, ro + 3 * p, std::isfinite(d) && d > 0.f, dr[p], d);
  });
}

// grad_sums [n_slots, 4] (only columns 0 and 1 carry gradient). Returns (grad_rgb_r [.., 3],
// grad_depth_r [..]) shaped like the inputs.
std::vector<torch::Tensor> segment_sums_backward(torch::Tensor grad_sums, torch::Tensor rgb_r, torch::Tensor depth_r,
                                                 torch::Tensor rgb, torch::Tensor depth, torch::Tensor slots) {
  check_inputs(rgb_r, depth_r, rgb, depth, slots);
  const int64_t n_slots = grad_sums.size(0);
  auto g = grad_sums.to(torch::kFloat64).contiguous();
  const double* gs = g.data_ptr<double>();
  auto grad_rgb = torch::zeros_like(rgb_r);
  auto grad_depth = torch::zeros_like(depth_r);
  float* gr = grad_rgb.data_ptr<float>();
  float* gd = grad_depth.data_ptr<float>();
  const float* rr = rgb_r.data_ptr<float>();
  const float* dr = depth_r.data_ptr<float>();
  const float* ro = rgb.data_ptr<float>();
  const float* dob = depth.data_ptr<float>();
  for_each_set_pixel(slots, n_slots, [&](int64_t p, int64_t s, int64_t) {
    const float g_pho = static_cast<float>(gs[4 * s] / 3.0);
    const float g_geo = static_cast<float>(gs[4 * s + 1]);
    for (int c = 0; c < 3; ++c) gr[3 * p + c] = g_pho * sgn(rr[3 * p + c] - ro[3 * p + c]);
    const float d = dob[p];
    if (std::isfinite(d) && d > 0.f) gd[p] = g_geo * sgn(dr[p] - d);
  });
  return {grad_rgb, grad_depth};
}

// ---------------------------------------------------------------------------------------
// The same sums straight from the rasterizer's raw outputs, for the tracker's pose-only
// iterations (gassidy_core/slam/pose_loss.py, FusedPoseLoss): the expected depth
// (depth_acc / alpha where alpha > alpha_min, else 0), the affine exposure
// (gain * color + bias) and the covered-pixel rule of the depth term (observed depth
// counts only where alpha > covered) are folded into the one pass, so an iteration runs
// no PyTorch op and builds no autograd graph between the two kernels.
// ---------------------------------------------------------------------------------------
namespace {

struct PosePixel {
  float col[3];   // exposure-corrected rendered colour
  float d_r;      // expected rendered depth
  bool valid;     // the depth term counts here
};

inline PosePixel pose_pixel(const float* color, const float* depth_acc, const float* alpha, const float* dob,
                            int64_t p, float gain, float bias, float alpha_min, float covered) {
  PosePixel px;
  for (int c = 0; c < 3; ++c) px.col[c] = gain * color[3 * p + c] + bias;
  const float a = alpha[p];
  px.d_r = a > alpha_min ? depth_acc[p] / a : 0.0f;
  const float d = dob[p];
  px.valid = a > covered && std::isfinite(d) && d > 0.f;
  return px;
}

void check_pose_inputs(const torch::Tensor& color, const torch::Tensor& depth_acc, const torch::Tensor& alpha,
                       const torch::Tensor& rgb, const torch::Tensor& depth, const torch::Tensor& slots) {
  check_inputs(color, depth_acc, rgb, depth, slots);
  TORCH_CHECK(alpha.dtype() == torch::kFloat32 && alpha.is_contiguous() && alpha.numel() == slots.numel(),
              "pose_terms: alpha must be contiguous float32 shaped like the depth");
}

}  // namespace

// Returns sums [n_slots, 4] float64, as segment_sums_forward of (gain * color + bias,
// expected depth, rgb, observed depth where covered).
torch::Tensor pose_terms_forward(torch::Tensor color, torch::Tensor depth_acc, torch::Tensor alpha, torch::Tensor rgb,
                                 torch::Tensor depth, torch::Tensor slots, int64_t n_slots, double gain, double bias,
                                 double alpha_min, double covered) {
  check_pose_inputs(color, depth_acc, alpha, rgb, depth, slots);
  const float* C = color.data_ptr<float>();
  const float* DA = depth_acc.data_ptr<float>();
  const float* A = alpha.data_ptr<float>();
  const float* ro = rgb.data_ptr<float>();
  const float* dob = depth.data_ptr<float>();
  return set_sums(slots, n_slots, [&](double* row, int64_t p) {
    const PosePixel px = pose_pixel(C, DA, A, dob, p, (float)gain, (float)bias, (float)alpha_min, (float)covered);
    add_pixel(row, px.col, ro + 3 * p, px.valid, px.d_r, dob[p]);
  });
}

// grad_sums [n_slots, 4] (columns 0 and 1). Returns (grad_color [.., 3], grad_depth_acc,
// grad_alpha, grad_exposure [2] = d/d(log gain), d/d bias) for the rasterizer's backward.
std::vector<torch::Tensor> pose_terms_backward(torch::Tensor grad_sums, torch::Tensor color, torch::Tensor depth_acc,
                                               torch::Tensor alpha, torch::Tensor rgb, torch::Tensor depth,
                                               torch::Tensor slots, double gain, double bias, double alpha_min,
                                               double covered) {
  check_pose_inputs(color, depth_acc, alpha, rgb, depth, slots);
  const int64_t n_slots = grad_sums.size(0);
  auto g = grad_sums.to(torch::kFloat64).contiguous();
  const double* gs = g.data_ptr<double>();
  auto grad_color = torch::zeros_like(color);
  auto grad_depth = torch::zeros_like(depth_acc);
  auto grad_alpha = torch::zeros_like(alpha);
  float* gc = grad_color.data_ptr<float>();
  float* gd = grad_depth.data_ptr<float>();
  float* ga = grad_alpha.data_ptr<float>();
  const float* C = color.data_ptr<float>();
  const float* DA = depth_acc.data_ptr<float>();
  const float* A = alpha.data_ptr<float>();
  const float* ro = rgb.data_ptr<float>();
  const float* dob = depth.data_ptr<float>();
  const float fgain = (float)gain;
  // d/d(log gain) and d/d bias: one partial sum per chunk of pixels, then the chunks in order.
  std::vector<double> expo(static_cast<size_t>(2 * n_chunks_of(slots)), 0.0);
  for_each_set_pixel(slots, n_slots, [&](int64_t p, int64_t s, int64_t chunk) {
    const PosePixel px = pose_pixel(C, DA, A, dob, p, fgain, (float)bias, (float)alpha_min, (float)covered);
    const float g_pho = static_cast<float>(gs[4 * s] / 3.0);
    for (int c = 0; c < 3; ++c) {
      const float g_col = g_pho * sgn(px.col[c] - ro[3 * p + c]);  // d/d(corrected colour)
      gc[3 * p + c] = g_col * fgain;
      expo[2 * chunk] += (double)g_col * fgain * C[3 * p + c];
      expo[2 * chunk + 1] += g_col;
    }
    if (px.valid && A[p] > alpha_min) {
      const float g_d = static_cast<float>(gs[4 * s + 1]) * sgn(px.d_r - dob[p]);
      gd[p] = g_d / A[p];
      ga[p] = -g_d * px.d_r / A[p];
    }
  });
  double g_log_gain = 0.0, g_bias = 0.0;
  for (size_t c = 0; c < expo.size(); c += 2) { g_log_gain += expo[c]; g_bias += expo[c + 1]; }
  auto grad_exposure = torch::tensor({g_log_gain, g_bias}, torch::kFloat64);
  return {grad_color, grad_depth, grad_alpha, grad_exposure};
}
