// Fused CPU kernels of nerf_edu (built on first use by nerf_edu/kernels/__init__.py).
//
// Each kernel computes exactly what its pure-torch reference in the package computes — the
// hash encoding of nerf_edu/fields/hashgrid.py (HashGrid.corners + the weighted gather) and
// the compositing of nerf_edu/render/composite.py on packed samples — in one pass over the
// data instead of a dozen full-size tensor operations. The references stay the readable
// definition; tests compare the two.
//
// Threads: ATen's at::parallel_for (the threads torch.set_num_threads gives). No atomics: the
// hash backward gives each thread whole levels (levels own disjoint table rows); the
// compositing kernels give each thread whole rays.

#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <cstdint>

namespace {

constexpr uint32_t kPrime1 = 2654435761u;
constexpr uint32_t kPrime2 = 805459861u;

// Level l's cell of coordinate x in [0, 1]: the reference's
// base = min(floor(x * N), N - 1), frac = x * N - base (for x = 1 the last cell, frac = 1).
template <typename scalar_t>
inline void cell(scalar_t x, scalar_t n, int64_t& base, scalar_t& frac) {
  scalar_t pos = std::min(std::max(x, scalar_t(0)), scalar_t(1)) * n;
  scalar_t b = std::floor(pos);
  if (b > n - scalar_t(1)) b = n - scalar_t(1);
  base = static_cast<int64_t>(b);
  frac = pos - b;
}

// Row of corner c (offset (c & 1, c >> 1 & 1, c >> 2 & 1)) of the cell at (i0, i1, i2).
inline int64_t corner_row(int c, int64_t i0, int64_t i1, int64_t i2, bool dense, int64_t n1,
                          uint32_t mask) {
  const int64_t v0 = i0 + (c & 1), v1 = i1 + ((c >> 1) & 1), v2 = i2 + ((c >> 2) & 1);
  if (dense) return v0 + n1 * (v1 + n1 * v2);
  const uint32_t h = static_cast<uint32_t>(v0) ^ (static_cast<uint32_t>(v1) * kPrime1) ^
                     (static_cast<uint32_t>(v2) * kPrime2);
  return static_cast<int64_t>(h & mask);
}

// The reference's weight of corner c: (w_z * w_y) * w_x with w = 1 - f or f.
template <typename scalar_t>
inline scalar_t corner_weight(int c, scalar_t f0, scalar_t f1, scalar_t f2) {
  const scalar_t wx = (c & 1) ? f0 : scalar_t(1) - f0;
  const scalar_t wy = ((c >> 1) & 1) ? f1 : scalar_t(1) - f1;
  const scalar_t wz = ((c >> 2) & 1) ? f2 : scalar_t(1) - f2;
  return (wz * wy) * wx;
}

void check_hash_inputs(const torch::Tensor& points, const torch::Tensor& table,
                       const torch::Tensor& resolutions, const torch::Tensor& offsets,
                       const torch::Tensor& dense) {
  TORCH_CHECK(points.device().is_cpu() && table.device().is_cpu(), "hash_encode: CPU tensors");
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3, "hash_encode: points must be (P, 3)");
  TORCH_CHECK(table.dim() == 2, "hash_encode: table must be (rows, F)");
  TORCH_CHECK(points.scalar_type() == table.scalar_type(), "hash_encode: dtypes differ");
  TORCH_CHECK(points.is_contiguous() && table.is_contiguous(), "hash_encode: contiguous inputs");
  TORCH_CHECK(resolutions.scalar_type() == torch::kInt64 && offsets.scalar_type() == torch::kInt64
              && dense.scalar_type() == torch::kBool, "hash_encode: int64 / bool level data");
}

// The compositing kernels read every tensor through a raw pointer: each must be contiguous
// (an expanded or strided view would be read out of bounds), on the CPU, of the samples' dtype.
void check_composite_inputs(const char* name, std::initializer_list<torch::Tensor> tensors,
                            const torch::Tensor& sigma, const torch::Tensor& first) {
  TORCH_CHECK(first.scalar_type() == torch::kInt64 && first.is_contiguous() && first.dim() == 1
              && first.size(0) >= 1, name, ": first must be contiguous (R + 1,) int64");
  for (const auto& x : tensors) {
    TORCH_CHECK(x.device().is_cpu() && x.is_contiguous(), name,
                ": every tensor must be a contiguous CPU tensor");
    TORCH_CHECK(x.numel() == 0 || x.scalar_type() == sigma.scalar_type(), name,
                ": dtypes differ");
  }
}

}  // namespace

// out (P, L * F): level l's F features of point p at columns l*F .. l*F + F - 1.
torch::Tensor hash_encode_forward(torch::Tensor points, torch::Tensor table,
                                  torch::Tensor resolutions, torch::Tensor offsets,
                                  torch::Tensor dense, int64_t log2_hashmap_size) {
  check_hash_inputs(points, table, resolutions, offsets, dense);
  const int64_t P = points.size(0), L = resolutions.size(0), F = table.size(1);
  auto out = torch::empty({P, L * F}, table.options());
  const uint32_t mask = static_cast<uint32_t>((uint64_t(1) << log2_hashmap_size) - 1);
  const int64_t* res = resolutions.data_ptr<int64_t>();
  const int64_t* off = offsets.data_ptr<int64_t>();
  const bool* dns = dense.data_ptr<bool>();
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "hash_encode_forward", [&] {
    const scalar_t* x = points.data_ptr<scalar_t>();
    const scalar_t* tab = table.data_ptr<scalar_t>();
    scalar_t* o = out.data_ptr<scalar_t>();
    // level by level: one level's table (at most T rows) stays in cache while every point
    // reads it; the points are shared out among the threads
    for (int64_t l = 0; l < L; ++l) {
      const scalar_t n = static_cast<scalar_t>(res[l]);
      const int64_t n1 = res[l] + 1, base_row = off[l];
      const bool dn = dns[l];
      at::parallel_for(0, P, 2048, [&](int64_t begin, int64_t end) {
        for (int64_t p = begin; p < end; ++p) {
          int64_t i0, i1, i2;
          scalar_t f0, f1, f2;
          cell(x[3 * p], n, i0, f0);
          cell(x[3 * p + 1], n, i1, f1);
          cell(x[3 * p + 2], n, i2, f2);
          scalar_t* dst = o + p * L * F + l * F;
          if (F == 2) {
            scalar_t a0 = 0, a1 = 0;
            for (int c = 0; c < 8; ++c) {
              const scalar_t w = corner_weight(c, f0, f1, f2);
              const scalar_t* row = tab + 2 * (base_row + corner_row(c, i0, i1, i2, dn, n1, mask));
              a0 += w * row[0];
              a1 += w * row[1];
            }
            dst[0] = a0;
            dst[1] = a1;
          } else {
            for (int64_t f = 0; f < F; ++f) dst[f] = 0;
            for (int c = 0; c < 8; ++c) {
              const scalar_t w = corner_weight(c, f0, f1, f2);
              const scalar_t* row = tab + F * (base_row + corner_row(c, i0, i1, i2, dn, n1, mask));
              for (int64_t f = 0; f < F; ++f) dst[f] += w * row[f];
            }
          }
        }
      });
    }
  });
  return out;
}

// grad_table (rows, F) = sum over points and corners of w * grad_out at the corner's row.
torch::Tensor hash_encode_backward(torch::Tensor points, torch::Tensor grad_out,
                                   torch::Tensor resolutions, torch::Tensor offsets,
                                   torch::Tensor dense, int64_t log2_hashmap_size, int64_t rows) {
  const int64_t P = points.size(0), L = resolutions.size(0);
  TORCH_CHECK(grad_out.dim() == 2 && grad_out.size(0) == P && grad_out.size(1) % L == 0,
              "hash_encode_backward: grad_out must be (P, L * F)");
  auto g = grad_out.contiguous();
  const int64_t F = g.size(1) / L;
  auto grad_table = torch::zeros({rows, F}, g.options());
  const uint32_t mask = static_cast<uint32_t>((uint64_t(1) << log2_hashmap_size) - 1);
  const int64_t* res = resolutions.data_ptr<int64_t>();
  const int64_t* off = offsets.data_ptr<int64_t>();
  const bool* dns = dense.data_ptr<bool>();
  AT_DISPATCH_FLOATING_TYPES(g.scalar_type(), "hash_encode_backward", [&] {
    const scalar_t* x = points.data_ptr<scalar_t>();
    const scalar_t* go = g.data_ptr<scalar_t>();
    scalar_t* gt = grad_table.data_ptr<scalar_t>();
    // whole levels per thread: levels own disjoint rows, so no two threads add to one row
    at::parallel_for(0, L, 1, [&](int64_t lbegin, int64_t lend) {
      for (int64_t l = lbegin; l < lend; ++l) {
        const scalar_t n = static_cast<scalar_t>(res[l]);
        const int64_t n1 = res[l] + 1, base_row = off[l];
        const bool dn = dns[l];
        for (int64_t p = 0; p < P; ++p) {
          int64_t i0, i1, i2;
          scalar_t f0, f1, f2;
          cell(x[3 * p], n, i0, f0);
          cell(x[3 * p + 1], n, i1, f1);
          cell(x[3 * p + 2], n, i2, f2);
          const scalar_t* src = go + p * L * F + l * F;
          for (int c = 0; c < 8; ++c) {
            const scalar_t w = corner_weight(c, f0, f1, f2);
            scalar_t* row = gt + F * (base_row + corner_row(c, i0, i1, i2, dn, n1, mask));
            for (int64_t f = 0; f < F; ++f) row[f] += w * src[f];
          }
        }
      }
    });
  });
  return grad_table;
}

// Compositing, rays in CSR layout: ray r owns samples first[r] .. first[r+1]-1, front to back
// (a dense (R, N) batch is first = 0, N, 2N, ...). Per sample: tau = sigma * delta,
// alpha = -expm1(-tau), weight = T * alpha with T = exp(-sum of the ray's earlier tau) (the sum
// is kept, never subtracted from). Per ray: rgb = sum of weight * colour + T_N * background,
// opacity = -expm1(-sum tau), depth = sum of weight * t (t: the samples' positions, optional).
std::vector<torch::Tensor> composite_forward(torch::Tensor sigma, torch::Tensor color,
                                             torch::Tensor deltas, torch::Tensor t,
                                             torch::Tensor first, torch::Tensor background) {
  check_composite_inputs("composite_forward", {sigma, color, deltas, t, background}, sigma, first);
  TORCH_CHECK(color.dim() == 2 && color.size(0) == sigma.size(0) && deltas.numel() == sigma.numel()
              && (t.numel() == 0 || t.numel() == sigma.numel()),
              "composite_forward: sigma, deltas, t (S,) and color (S, C)");
  const int64_t R = first.size(0) - 1, C = color.size(1);
  TORCH_CHECK(background.numel() == 0 || background.numel() == C || background.numel() == R * C,
              "composite_forward: background must be (C,) or (R, C)");
  {  // the rays' ranges tile 0 .. S - 1 in order, so every per-sample output is written
    const int64_t* f = first.data_ptr<int64_t>();
    bool ok = f[0] == 0 && f[R] == sigma.numel();
    for (int64_t r = 0; ok && r < R; ++r) ok = f[r] <= f[r + 1];
    TORCH_CHECK(ok, "composite_forward: first must rise from 0 to S (CSR offsets of sorted rays)");
  }
  auto opts = sigma.options();
  auto rgb = torch::empty({R, C}, opts), opacity = torch::empty({R}, opts);
  auto depth = torch::zeros({R}, opts);
  auto weights = torch::empty_like(sigma), trans = torch::empty_like(sigma);
  auto residual = torch::empty({R}, opts);
  const bool has_bg = background.numel() > 0, has_t = t.numel() > 0;
  const bool bg_per_ray = has_bg && background.dim() == 2;
  AT_DISPATCH_FLOATING_TYPES(sigma.scalar_type(), "composite_forward", [&] {
    const scalar_t* s = sigma.data_ptr<scalar_t>();
    const scalar_t* c = color.data_ptr<scalar_t>();
    const scalar_t* dl = deltas.data_ptr<scalar_t>();
    const scalar_t* tt = has_t ? t.data_ptr<scalar_t>() : nullptr;
    const int64_t* fst = first.data_ptr<int64_t>();
    const scalar_t* bg = has_bg ? background.data_ptr<scalar_t>() : nullptr;
    scalar_t *out = rgb.data_ptr<scalar_t>(), *op = opacity.data_ptr<scalar_t>();
    scalar_t *dp = depth.data_ptr<scalar_t>(), *w = weights.data_ptr<scalar_t>();
    scalar_t *tr = trans.data_ptr<scalar_t>(), *res = residual.data_ptr<scalar_t>();
    at::parallel_for(0, R, 256, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        scalar_t* dst = out + r * C;
        for (int64_t k = 0; k < C; ++k) dst[k] = 0;
        scalar_t tau_sum = 0, d = 0;
        for (int64_t i = fst[r]; i < fst[r + 1]; ++i) {
          const scalar_t tau = s[i] * dl[i];
          const scalar_t T = std::exp(-tau_sum);
          const scalar_t wi = T * -std::expm1(-tau);
          tr[i] = T;
          w[i] = wi;
          for (int64_t k = 0; k < C; ++k) dst[k] += wi * c[i * C + k];
          if (has_t) d += wi * tt[i];
          tau_sum += tau;
        }
        const scalar_t TN = std::exp(-tau_sum);
        res[r] = TN;
        if (has_bg) {
          const scalar_t* b = bg_per_ray ? bg + r * C : bg;
          for (int64_t k = 0; k < C; ++k) dst[k] += TN * b[k];
        }
        op[r] = -std::expm1(-tau_sum);
        dp[r] = d;
      }
    });
  });
  return {rgb, opacity, depth, weights, trans, residual};
}

// Gradients of rgb, opacity, depth (per ray) and weights, transmittance (per sample) with
// respect to sigma, colour, deltas, t and the background. For tau_i of ray r:
//   dL/dtau_i = T_{i+1} (g_rgb . c_i + g_w_i + g_depth t_i) - A_i - T_N g_rgb . bg + T_N g_op
// with A_i = sum over j > i of [w_j (g_rgb . c_j + g_w_j + g_depth t_j) + T_j g_T_j],
// accumulated back to front (a sum of the terms, never a difference of sums).
std::vector<torch::Tensor> composite_backward(
    torch::Tensor g_rgb, torch::Tensor g_opacity, torch::Tensor g_depth, torch::Tensor g_weights,
    torch::Tensor g_trans, torch::Tensor sigma, torch::Tensor color, torch::Tensor deltas,
    torch::Tensor t, torch::Tensor first, torch::Tensor background, torch::Tensor weights,
    torch::Tensor trans, torch::Tensor residual) {
  check_composite_inputs("composite_backward", {g_rgb, g_opacity, g_depth, g_weights, g_trans,
                         sigma, color, deltas, t, background, weights, trans, residual},
                         sigma, first);
  const int64_t R = first.size(0) - 1, C = color.size(1);
  auto d_sigma = torch::empty_like(sigma), d_color = torch::empty_like(color);
  auto d_deltas = torch::empty_like(sigma);
  const bool has_bg = background.numel() > 0, has_t = t.numel() > 0;
  const bool bg_per_ray = has_bg && background.dim() == 2;
  auto d_t = has_t ? torch::empty_like(sigma) : torch::empty({0}, sigma.options());
  auto d_bg_rays = torch::zeros({has_bg ? R : 0, C}, sigma.options());
  AT_DISPATCH_FLOATING_TYPES(sigma.scalar_type(), "composite_backward", [&] {
    const scalar_t *gr = g_rgb.data_ptr<scalar_t>(), *go = g_opacity.data_ptr<scalar_t>();
    const scalar_t *gd = g_depth.data_ptr<scalar_t>(), *gw = g_weights.data_ptr<scalar_t>();
    const scalar_t* gT = g_trans.data_ptr<scalar_t>();
    const scalar_t *s = sigma.data_ptr<scalar_t>(), *c = color.data_ptr<scalar_t>();
    const scalar_t* dl = deltas.data_ptr<scalar_t>();
    const scalar_t* tt = has_t ? t.data_ptr<scalar_t>() : nullptr;
    const int64_t* fst = first.data_ptr<int64_t>();
    const scalar_t* bg = has_bg ? background.data_ptr<scalar_t>() : nullptr;
    const scalar_t *w = weights.data_ptr<scalar_t>(), *tr = trans.data_ptr<scalar_t>();
    const scalar_t* res = residual.data_ptr<scalar_t>();
    scalar_t *ds = d_sigma.data_ptr<scalar_t>(), *dc = d_color.data_ptr<scalar_t>();
    scalar_t* ddl = d_deltas.data_ptr<scalar_t>();
    scalar_t* dt = has_t ? d_t.data_ptr<scalar_t>() : nullptr;
    scalar_t* dbg = has_bg ? d_bg_rays.data_ptr<scalar_t>() : nullptr;
    at::parallel_for(0, R, 256, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) {
        const scalar_t* g = gr + r * C;
        const scalar_t TN = res[r];
        scalar_t g_bg = 0;
        if (has_bg) {
          const scalar_t* b = bg_per_ray ? bg + r * C : bg;
          for (int64_t k = 0; k < C; ++k) {
            g_bg += g[k] * b[k];
            dbg[r * C + k] = TN * g[k];
          }
        }
        const scalar_t tail = TN * go[r] - TN * g_bg;
        scalar_t after = 0;  // A_i
        for (int64_t i = fst[r + 1] - 1; i >= fst[r]; --i) {
          scalar_t gc = 0;
          for (int64_t k = 0; k < C; ++k) {
            gc += g[k] * c[i * C + k];
            dc[i * C + k] = w[i] * g[k];
          }
          const scalar_t own = gc + gw[i] + (has_t ? gd[r] * tt[i] : scalar_t(0));
          const scalar_t T_next = tr[i] * std::exp(-s[i] * dl[i]);  // T_{i+1}
          const scalar_t d_tau = T_next * own - after + tail;
          ds[i] = d_tau * dl[i];
          ddl[i] = d_tau * s[i];
          if (has_t) dt[i] = w[i] * gd[r];
          after += w[i] * own + tr[i] * gT[i];
        }
      }
    });
  });
  torch::Tensor d_bg;
  if (!has_bg) d_bg = torch::empty({0}, sigma.options());
  else d_bg = bg_per_ray ? d_bg_rays : d_bg_rays.sum(0);
  return {d_sigma, d_color, d_deltas, d_t, d_bg};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("hash_encode_forward", &hash_encode_forward, "hash encoding, forward");
  m.def("hash_encode_backward", &hash_encode_backward, "hash encoding, backward (table)");
  m.def("composite_forward", &composite_forward, "compositing (CSR rays), forward");
  m.def("composite_backward", &composite_backward, "compositing (CSR rays), backward");
}
