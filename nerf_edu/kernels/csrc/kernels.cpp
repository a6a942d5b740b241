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
#include <type_traits>

// The compositing kernels evaluate exp and expm1 on whole rays in `omp simd` loops. glibc's
// vector math library (libmvec) has SIMD versions of both, but <math.h> announces them only
// under -ffast-math, which would also let the compiler assume there is no inf or NaN. These
// declarations announce them without it (x86-64 glibc; elsewhere the loops call the scalar
// functions). The build defines NERF_EDU_LIBMVEC where it links libmvec.
#if defined(NERF_EDU_LIBMVEC) && defined(__x86_64__) && defined(__GLIBC__) && defined(_OPENMP)
extern "C" {
#pragma omp declare simd notinbranch
double exp(double) noexcept;
#pragma omp declare simd notinbranch
double expm1(double) noexcept;
#pragma omp declare simd notinbranch
float expf(float) noexcept;
#pragma omp declare simd notinbranch
float expm1f(float) noexcept;
}
#endif

namespace {
inline double vexp(double x) { return exp(x); }
inline float vexp(float x) { return expf(x); }
inline double vexpm1(double x) { return expm1(x); }
inline float vexpm1(float x) { return expm1f(x); }
}  // namespace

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

// The 8 corners of the cell of point xp at one level: their table rows (relative to the level's
// first row) and trilinear weights, the reference's numbers — rows v0 + n1 (v1 + n1 v2) on a
// dense level, (v0 ^ v1 P1 ^ v2 P2) mod 2^32 & (T - 1) on a hashed one; weights
// (w_z w_y) w_x with w = 1 - f or f — with each axis's two values computed once, not per corner.
template <typename scalar_t>
inline void corners8(const scalar_t* xp, scalar_t n, bool dense, int64_t n1, uint32_t mask,
                     int64_t* rows, scalar_t* w) {
  int64_t i0, i1, i2;
  scalar_t f0, f1, f2;
  cell(xp[0], n, i0, f0);
  cell(xp[1], n, i1, f1);
  cell(xp[2], n, i2, f2);
  if (dense) {
    const int64_t n2 = n1 * n1;
    const int64_t bx[2] = {i0, i0 + 1}, by[2] = {n1 * i1, n1 * (i1 + 1)},
                  bz[2] = {n2 * i2, n2 * (i2 + 1)};
    for (int c = 0; c < 8; ++c) rows[c] = bx[c & 1] + by[(c >> 1) & 1] + bz[(c >> 2) & 1];
  } else {
    const uint32_t hx[2] = {static_cast<uint32_t>(i0), static_cast<uint32_t>(i0 + 1)};
    const uint32_t hy[2] = {static_cast<uint32_t>(i1) * kPrime1,
                            static_cast<uint32_t>(i1 + 1) * kPrime1};
    const uint32_t hz[2] = {static_cast<uint32_t>(i2) * kPrime2,
                            static_cast<uint32_t>(i2 + 1) * kPrime2};
    for (int c = 0; c < 8; ++c)
      rows[c] = static_cast<int64_t>((hx[c & 1] ^ hy[(c >> 1) & 1] ^ hz[(c >> 2) & 1]) & mask);
  }
  const scalar_t wx[2] = {scalar_t(1) - f0, f0}, wy[2] = {scalar_t(1) - f1, f1},
                 wz[2] = {scalar_t(1) - f2, f2};
  const scalar_t wzy[4] = {wz[0] * wy[0], wz[0] * wy[1], wz[1] * wy[0], wz[1] * wy[1]};
  for (int c = 0; c < 8; ++c) w[c] = wzy[c >> 1] * wx[c & 1];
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
          int64_t rows[8];
          scalar_t w[8];
          corners8(x + 3 * p, n, dn, n1, mask, rows, w);
          scalar_t* dst = o + p * L * F + l * F;
          const scalar_t* level = tab + F * base_row;
          if (F == 2) {
            scalar_t a0 = 0, a1 = 0;
            for (int c = 0; c < 8; ++c) {
              const scalar_t* row = level + 2 * rows[c];
              a0 += w[c] * row[0];
              a1 += w[c] * row[1];
            }
            dst[0] = a0;
            dst[1] = a1;
          } else {
            for (int64_t f = 0; f < F; ++f) dst[f] = 0;
            for (int c = 0; c < 8; ++c) {
              const scalar_t* row = level + F * rows[c];
              for (int64_t f = 0; f < F; ++f) dst[f] += w[c] * row[f];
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
    // whole levels per thread: levels own disjoint rows, so no two threads add to one row.
    // The coarse (dense, small) levels are cheap and the fine (hashed) ones dear, so the
    // threads' contiguous ranges run over the levels in the order 0, L-1, 1, L-2, ...
    at::parallel_for(0, L, 1, [&](int64_t lbegin, int64_t lend) {
      for (int64_t j = lbegin; j < lend; ++j) {
        const int64_t l = (j % 2 == 0) ? j / 2 : L - 1 - j / 2;
        const scalar_t n = static_cast<scalar_t>(res[l]);
        const int64_t n1 = res[l] + 1, base_row = off[l];
        const bool dn = dns[l];
        scalar_t* level = gt + F * base_row;
        for (int64_t p = 0; p < P; ++p) {
          int64_t rows[8];
          scalar_t w[8];
          corners8(x + 3 * p, n, dn, n1, mask, rows, w);
          const scalar_t* src = go + p * L * F + l * F;
          if (F == 2) {
            const scalar_t g0 = src[0], g1 = src[1];
            for (int c = 0; c < 8; ++c) {
              scalar_t* row = level + 2 * rows[c];
              row[0] += w[c] * g0;
              row[1] += w[c] * g1;
            }
          } else {
            for (int c = 0; c < 8; ++c) {
              scalar_t* row = level + F * rows[c];
              for (int64_t f = 0; f < F; ++f) row[f] += w[c] * src[f];
            }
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
    // the colour's channel count as a compile-time constant for RGB (unrolled loops)
    auto body = [&](auto channels) {
      constexpr int64_t kC = decltype(channels)::value;
      const int64_t CC = kC ? kC : C;
      at::parallel_for(0, R, 256, [&](int64_t begin, int64_t end) {
        for (int64_t r = begin; r < end; ++r) {
          const int64_t b = fst[r], e = fst[r + 1];
          // 1. the optical depth in front of each sample, a running sum (kept, never
          //    subtracted from), parked in tr
          scalar_t tau_sum = 0;
          for (int64_t i = b; i < e; ++i) {
            tr[i] = tau_sum;
            tau_sum += s[i] * dl[i];
          }
          // 2. T_i = exp(-that) and w_i = T_i (-expm1(-tau_i)), vectorised over the ray
          _Pragma("omp simd")
          for (int64_t i = b; i < e; ++i) {
            const scalar_t T = vexp(-tr[i]);
            tr[i] = T;
            w[i] = T * -vexpm1(-(s[i] * dl[i]));
          }
          // 3. the pixel: sum of w_i c_i (and w_i t_i), then what is left of the background
          scalar_t* dst = out + r * CC;
          scalar_t d = 0;
          if constexpr (kC > 0) {  // in registers
            scalar_t acc[kC > 0 ? kC : 1] = {};
            for (int64_t i = b; i < e; ++i)
              for (int64_t k = 0; k < kC; ++k) acc[k] += w[i] * c[i * kC + k];
            for (int64_t k = 0; k < kC; ++k) dst[k] = acc[k];
          } else {
            for (int64_t k = 0; k < CC; ++k) dst[k] = 0;
            for (int64_t i = b; i < e; ++i)
              for (int64_t k = 0; k < CC; ++k) dst[k] += w[i] * c[i * CC + k];
          }
          if (has_t)
            for (int64_t i = b; i < e; ++i) d += w[i] * tt[i];
          const scalar_t TN = std::exp(-tau_sum);
          res[r] = TN;
          if (has_bg) {
            const scalar_t* bgr = bg_per_ray ? bg + r * CC : bg;
            for (int64_t k = 0; k < CC; ++k) dst[k] += TN * bgr[k];
          }
          op[r] = -std::expm1(-tau_sum);
          dp[r] = d;
        }
      });
    };
    if (C == 3) body(std::integral_constant<int64_t, 3>{});
    else body(std::integral_constant<int64_t, 0>{});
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
    torch::Tensor trans, torch::Tensor residual, bool need_deltas, bool need_t) {
  check_composite_inputs("composite_backward", {g_rgb, g_opacity, g_depth, g_weights, g_trans,
                         sigma, color, deltas, t, background, weights, trans, residual},
                         sigma, first);
  const int64_t R = first.size(0) - 1, C = color.size(1);
  const bool has_bg = background.numel() > 0, has_t = t.numel() > 0;
  const bool bg_per_ray = has_bg && background.dim() == 2;
  // gradients nobody asked for are neither read (empty g_weights / g_trans: zero) nor written
  const bool has_gw = g_weights.numel() > 0, has_gT = g_trans.numel() > 0;
  need_t = need_t && has_t;
  auto d_sigma = torch::empty_like(sigma), d_color = torch::empty_like(color);
  auto d_deltas = need_deltas ? torch::empty_like(sigma) : torch::empty({0}, sigma.options());
  auto d_t = need_t ? torch::empty_like(sigma) : torch::empty({0}, sigma.options());
  auto d_bg_rays = torch::zeros({has_bg ? R : 0, C}, sigma.options());
  AT_DISPATCH_FLOATING_TYPES(sigma.scalar_type(), "composite_backward", [&] {
    const scalar_t *gr = g_rgb.data_ptr<scalar_t>(), *go = g_opacity.data_ptr<scalar_t>();
    const scalar_t* gd = g_depth.data_ptr<scalar_t>();
    const scalar_t* gw = has_gw ? g_weights.data_ptr<scalar_t>() : nullptr;
    const scalar_t* gT = has_gT ? g_trans.data_ptr<scalar_t>() : nullptr;
    const scalar_t *s = sigma.data_ptr<scalar_t>(), *c = color.data_ptr<scalar_t>();
    const scalar_t* dl = deltas.data_ptr<scalar_t>();
    const scalar_t* tt = has_t ? t.data_ptr<scalar_t>() : nullptr;
    const int64_t* fst = first.data_ptr<int64_t>();
    const scalar_t* bg = has_bg ? background.data_ptr<scalar_t>() : nullptr;
    const scalar_t *w = weights.data_ptr<scalar_t>(), *tr = trans.data_ptr<scalar_t>();
    const scalar_t* res = residual.data_ptr<scalar_t>();
    scalar_t *ds = d_sigma.data_ptr<scalar_t>(), *dc = d_color.data_ptr<scalar_t>();
    scalar_t* ddl = need_deltas ? d_deltas.data_ptr<scalar_t>() : nullptr;
    scalar_t* dt = need_t ? d_t.data_ptr<scalar_t>() : nullptr;
    scalar_t* dbg = has_bg ? d_bg_rays.data_ptr<scalar_t>() : nullptr;
    // the colour's channel count as a compile-time constant for RGB (unrolled loops)
    auto body = [&](auto channels) {
      constexpr int64_t kC = decltype(channels)::value;
      const int64_t CC = kC ? kC : C;
      at::parallel_for(0, R, 256, [&](int64_t begin, int64_t end) {
        for (int64_t r = begin; r < end; ++r) {
          const scalar_t* g = gr + r * CC;
          const scalar_t TN = res[r];
          scalar_t g_bg = 0;
          if (has_bg) {
            const scalar_t* b = bg_per_ray ? bg + r * CC : bg;
            for (int64_t k = 0; k < CC; ++k) {
              g_bg += g[k] * b[k];
              dbg[r * CC + k] = TN * g[k];
            }
          }
          const scalar_t tail = TN * go[r] - TN * g_bg;
          const int64_t b = fst[r], e = fst[r + 1];
          const scalar_t gdr = has_t ? gd[r] : scalar_t(0);
          // what each sample's own weight is worth, g . c_i + g_w_i + g_depth t_i (parked in ds)
          for (int64_t i = b; i < e; ++i) {
            scalar_t gc = 0;
            for (int64_t k = 0; k < CC; ++k) {
              gc += g[k] * c[i * CC + k];
              dc[i * CC + k] = w[i] * g[k];
            }
            ds[i] = gc + (has_gw ? gw[i] : scalar_t(0)) + (has_t ? gdr * tt[i] : scalar_t(0));
          }
          // back to front; T_{i+1} is the forward pass's own (the next sample's T, or T_N)
          scalar_t after = 0;  // A_i
          scalar_t T_next = TN;
          for (int64_t i = e - 1; i >= b; --i) {
            const scalar_t own = ds[i];
            const scalar_t d_tau = T_next * own - after + tail;
            ds[i] = d_tau * dl[i];
            if (need_deltas) ddl[i] = d_tau * s[i];
            if (need_t) dt[i] = w[i] * gdr;
            after += w[i] * own + (has_gT ? tr[i] * gT[i] : scalar_t(0));
            T_next = tr[i];
          }
        }
      });
    };
    if (C == 3) body(std::integral_constant<int64_t, 3>{});
    else body(std::integral_constant<int64_t, 0>{});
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
