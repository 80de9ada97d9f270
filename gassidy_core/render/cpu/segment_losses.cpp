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

}  // namespace

// Returns sums [n_slots, 4] float64 (accumulated in double: 300k pixels of float32 errors
// would otherwise lose the last digits the loss flows are compared on).
torch::Tensor segment_sums_forward(torch::Tensor rgb_r, torch::Tensor depth_r, torch::Tensor rgb, torch::Tensor depth,
                                   torch::Tensor slots, int64_t n_slots) {
  check_inputs(rgb_r, depth_r, rgb, depth, slots);
  const int64_t n = slots.numel();
  const float* rr = rgb_r.data_ptr<float>();
  const float* dr = depth_r.data_ptr<float>();
  const float* ro = rgb.data_ptr<float>();
  const float* dob = depth.data_ptr<float>();
  const int64_t* sl = slots.data_ptr<int64_t>();
  std::vector<double> acc(static_cast<size_t>(n_slots) * 4, 0.0);
  for (int64_t p = 0; p < n; ++p) {
    const int64_t s = sl[p];
    if (s < 0 || s >= n_slots) continue;
    const float* a = rr + 3 * p;
    const float* b = ro + 3 * p;
    const double pho = (std::fabs(a[0] - b[0]) + std::fabs(a[1] - b[1]) + std::fabs(a[2] - b[2])) / 3.0f;
    const float d = dob[p];
    const bool valid = std::isfinite(d) && d > 0.f;
    double* row = acc.data() + 4 * s;
    row[0] += pho;
    if (valid) {
      row[1] += std::fabs(dr[p] - d);
      row[2] += 1.0;
    }
    row[3] += 1.0;
  }
  auto out = torch::empty({n_slots, 4}, torch::kFloat64);
  std::copy(acc.begin(), acc.end(), out.data_ptr<double>());
  return out;
}

// grad_sums [n_slots, 4] (only columns 0 and 1 carry gradient). Returns (grad_rgb_r [.., 3],
// grad_depth_r [..]) shaped like the inputs.
std::vector<torch::Tensor> segment_sums_backward(torch::Tensor grad_sums, torch::Tensor rgb_r, torch::Tensor depth_r,
                                                 torch::Tensor rgb, torch::Tensor depth, torch::Tensor slots) {
  check_inputs(rgb_r, depth_r, rgb, depth, slots);
  const int64_t n = slots.numel();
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
  const int64_t* sl = slots.data_ptr<int64_t>();
  for (int64_t p = 0; p < n; ++p) {
    const int64_t s = sl[p];
    if (s < 0 || s >= n_slots) continue;
    const float g_pho = static_cast<float>(gs[4 * s] / 3.0);
    const float g_geo = static_cast<float>(gs[4 * s + 1]);
    for (int c = 0; c < 3; ++c) gr[3 * p + c] = g_pho * sgn(rr[3 * p + c] - ro[3 * p + c]);
    const float d = dob[p];
    if (std::isfinite(d) && d > 0.f) gd[p] = g_geo * sgn(dr[p] - d);
  }
  return {grad_rgb, grad_depth};
}
