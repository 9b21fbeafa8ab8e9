// The background model's training step in the fused CPU kernel: the
// forward that keeps its samples, the backward with marks, TV, and RMSProp
// on the marked texels. Included by plenoxel_cpu.cpp.
//
// These keep the MSI-sized gradients zero except on the texels a step
// touched, which they mark (one byte per texel): a fox-sized MSI
// (16 x 512 x 1024, 134 MB of gradients) is never zeroed or copied whole in
// a step, and only its marks are scanned. The update walks the marked
// texels in ascending order, which the hardware prefetches; from a list in
// touch order it took twice as long.

#pragma once

#include "background.h"

namespace plenoxel {

// One texel's RMSProp step, both groups, if it is active and its gradient
// is non-zero (svox2's touched texel); true if it was updated.
template <typename T>
inline bool bg_rmsprop_texel(int64_t i, T* p, const T* g, T* a, T* pc, const T* gc, T* ac, const uint8_t* active, T ld, T lc, T b, T e) {
    const T* gr = gc + 3 * i;
    if (!active[i] || (g[i] == T(0) && gr[0] == T(0) && gr[1] == T(0) && gr[2] == T(0))) return false;
    const T ib = T(1) - b;
    a[i] = b * a[i] + ib * g[i] * g[i];
    p[i] -= ld * g[i] / (std::sqrt(a[i]) + e);
    for (int q = 0; q < 3; ++q) {
        T& av = ac[3 * i + q];
        av = b * av + ib * gr[q] * gr[q];
        pc[3 * i + q] -= lc * gr[q] / (std::sqrt(av) + e);
    }
    return true;
}

// svox2's background TV on drawn texels idx (m, duplicates count): per
// channel sqrt(dx^2 + dy^2 + dz^2 + 1e-9) to the next column (wrapping),
// row and layer (clamped), averaged over m; its gradient is added in idx
// order (as index_add_ would) and every texel written is marked 1.
template <typename T>
void bg_tv_impl(const int64_t* idx, int64_t m, const T* color, const T* density, int L, int H, int W, T* gc, T* gd, double lambda_color,
                double lambda_density, uint8_t* marks) {
    const int64_t hw = static_cast<int64_t>(H) * W;
    for (int64_t k = 0; k < m; ++k) {
        const int64_t i = idx[k];
        const int64_t z = i / hw, y = (i % hw) / W, x = i % W;
        const int64_t nb[3] = {(z * H + y) * W + (x + 1) % W, (z * H + std::min<int64_t>(y + 1, H - 1)) * W + x,
                               (std::min<int64_t>(z + 1, L - 1) * H + y) * W + x};
        for (int g = 0; g < 2; ++g) {
            const double lam = g == 0 ? lambda_color : lambda_density;
            if (lam <= 0) continue;
            const int ch = g == 0 ? 3 : 1;
            const T* data = g == 0 ? color : density;
            T* grad = g == 0 ? gc : gd;
            const T scale = T(lam / static_cast<double>(m));
            for (int c = 0; c < ch; ++c) {
                const T v = data[ch * i + c];
                const T dx = data[ch * nb[0] + c] - v, dy = data[ch * nb[1] + c] - v, dz = data[ch * nb[2] + c] - v;
                const T f = scale / std::sqrt(dx * dx + dy * dy + dz * dz + T(1e-9));
                grad[ch * i + c] += -(dx + dy + dz) * f;
                grad[ch * nb[0] + c] += dx * f;
                grad[ch * nb[1] + c] += dy * f;
                grad[ch * nb[2] + c] += dz * f;
            }
        }
        for (const int64_t r : {i, nb[0], nb[1], nb[2]}) marks[r] = 1;
    }
}

template <typename T>
int64_t bg_rmsprop_marked_impl(int64_t n, T* p, T* g, T* a, T* pc, T* gc, T* ac, const uint8_t* act, uint8_t* mk, double lr_density,
                               double lr_color, double beta, double eps, int64_t threads) {
    const T ld = T(lr_density), lc = T(lr_color), b = T(beta), e = T(eps);
    int64_t count = 0;
    // Chunks of 64 texels: most are unmarked, tested 8 marks at a time.
#pragma omp parallel for schedule(static, 256) num_threads(threads) reduction(+ : count)
    for (int64_t c = 0; c < (n + 63) / 64; ++c) {
        const int64_t end = std::min(n, 64 * c + 64);
        for (int64_t w = 64 * c; w < end; w += 8) {
            uint64_t word = 0;
            if (w + 8 <= end)
                std::memcpy(&word, mk + w, 8);
            else
                word = 1;  // the tail: test each
            if (word == 0) continue;
            for (int64_t i = w; i < std::min(end, w + 8); ++i) {
                if (!mk[i]) continue;
                count += bg_rmsprop_texel<T>(i, p, g, a, pc, gc, ac, act, ld, lc, b, e);
                g[i] = T(0);
                gc[3 * i] = gc[3 * i + 1] = gc[3 * i + 2] = T(0);
                mk[i] = 0;
            }
        }
    }
    return count;
}

inline void check_marks(const torch::Tensor& marks, int64_t n) {
    TORCH_CHECK(marks.numel() == n && marks.scalar_type() == torch::kUInt8 && marks.is_contiguous() && marks.device().is_cpu(),
                "marks must be contiguous CPU uint8 with one entry per texel (", n, "), got ", marks.sizes());
}

// A training step's forward: rgb (B, 3) and log T (B,) as background_forward,
// keeping the marched samples in `cache` for background_backward_cached.
inline std::vector<torch::Tensor> background_forward_train(torch::Tensor origins, torch::Tensor dirs, const BackgroundTensors& bg,
                                                           BackgroundCache& cache, const Options& op) {
    check_background(bg, origins, dirs, op);
    const int64_t B = origins.size(0);
    auto rgb = torch::empty({B, 3}, origins.options());
    auto log_t = torch::empty({B}, origins.options());
    AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "plenoxel_background_forward_train", [&] {
        const BgView<scalar_t> v = make_bg<scalar_t>(bg);
        BgCached<scalar_t>* c = prepare_cache<scalar_t>(cache, v, B, op);
        bg_forward_impl<scalar_t>(v, origins.data_ptr<scalar_t>(), dirs.data_ptr<scalar_t>(), B, op, rgb.data_ptr<scalar_t>(),
                                  log_t.data_ptr<scalar_t>(), c, cache.slots, cache.used.data_ptr<int32_t>());
    });
    cache.log_t = log_t;
    return {rgb, log_t};
}

inline void check_background_grads(const BackgroundTensors& bg, const torch::Tensor& grad_rgb, const torch::Tensor& grad_log_t,
                                   const torch::Tensor& grad_color, const torch::Tensor& grad_density, const torch::Tensor& marks,
                                   int64_t B) {
    TORCH_CHECK(grad_rgb.dim() == 2 && grad_rgb.size(0) == B && grad_rgb.size(1) == 3 && grad_rgb.is_contiguous() &&
                    grad_rgb.scalar_type() == bg.density.scalar_type(),
                "grad_rgb must be contiguous (B, 3) of the background's dtype");
    TORCH_CHECK(grad_log_t.dim() == 1 && grad_log_t.size(0) == B && grad_log_t.scalar_type() == bg.density.scalar_type() && grad_log_t.is_contiguous(),
                "grad_log_t must be contiguous (B,) of the rays' dtype");
    TORCH_CHECK(grad_color.sizes() == bg.color.sizes() && grad_density.sizes() == bg.density.sizes() && grad_color.is_contiguous() &&
                    grad_density.is_contiguous() && grad_color.scalar_type() == bg.color.scalar_type() &&
                    grad_density.scalar_type() == bg.density.scalar_type(),
                "background gradients must be contiguous and shaped and typed like colour and density");
    if (marks.numel() > 0) check_marks(marks, bg.density.numel());
}

// Adds dL/d(colour) and dL/d(density) for dL/d(rgb) (B, 3) and dL/d(log T)
// (B,) of the rays of the last background_forward_train on `cache` into
// grad_color (L, H, W, 3) and grad_density (L, H, W); with marks ((L, H, W)
// uint8, or empty for none), marks every texel it wrote 1.
inline void background_backward_cached(BackgroundCache& cache, const BackgroundTensors& bg, torch::Tensor grad_rgb, torch::Tensor grad_log_t,
                                       torch::Tensor grad_color, torch::Tensor grad_density, torch::Tensor marks, const Options& op) {
    check_background_grads(bg, grad_rgb, grad_log_t, grad_color, grad_density, marks, cache.rays);
    AT_DISPATCH_FLOATING_TYPES(bg.density.scalar_type(), "plenoxel_background_backward", [&] {
        bg_backward_impl<scalar_t>(bg, cache, grad_rgb, grad_log_t, grad_color, grad_density, marks.numel() > 0 ? marks.data_ptr<uint8_t>() : nullptr,
                                   op);
    });
}

// The same for given rays, re-marched (no cache kept).
inline void background_backward(torch::Tensor origins, torch::Tensor dirs, const BackgroundTensors& bg, torch::Tensor grad_rgb,
                                torch::Tensor grad_log_t, torch::Tensor grad_color, torch::Tensor grad_density, torch::Tensor marks,
                                const Options& op) {
    BackgroundCache cache;
    background_forward_train(origins, dirs, bg, cache, op);
    background_backward_cached(cache, bg, grad_rgb, grad_log_t, grad_color, grad_density, marks, op);
}

// Adds the background TV's gradient on drawn texels idx (int64, m) into
// grad_color / grad_density (bg_tv_impl), marking every texel it wrote 1.
inline void background_tv(torch::Tensor idx, const BackgroundTensors& bg, torch::Tensor grad_color, torch::Tensor grad_density,
                                   double lambda_color, double lambda_density, torch::Tensor marks) {
    const int64_t n = bg.density.numel();
    TORCH_CHECK(bg.density.dim() == 3 && bg.color.numel() == 3 * n && bg.color.is_contiguous() && bg.density.is_contiguous() &&
                    bg.color.device().is_cpu() && bg.color.scalar_type() == bg.density.scalar_type(),
                "background colour (L, H, W, 3) and density (L, H, W) must be contiguous CPU tensors of one dtype");
    TORCH_CHECK(grad_color.sizes() == bg.color.sizes() && grad_density.sizes() == bg.density.sizes() && grad_color.is_contiguous() &&
                    grad_density.is_contiguous() && grad_color.scalar_type() == bg.color.scalar_type() &&
                    grad_density.scalar_type() == bg.density.scalar_type(),
                "background gradients must be contiguous and shaped and typed like colour and density");
    TORCH_CHECK(idx.dim() == 1 && idx.scalar_type() == torch::kInt64 && idx.is_contiguous() && idx.device().is_cpu(),
                "idx must be contiguous CPU int64 (m,)");
    check_marks(marks, n);
    const int64_t* ip = idx.data_ptr<int64_t>();
    for (int64_t k = 0; k < idx.numel(); ++k) TORCH_CHECK(ip[k] >= 0 && ip[k] < n, "texel index ", ip[k], " out of range [0, ", n, ")");
    if (idx.numel() == 0) return;
    AT_DISPATCH_FLOATING_TYPES(bg.density.scalar_type(), "background_tv", [&] {
        bg_tv_impl<scalar_t>(ip, idx.numel(), bg.color.data_ptr<scalar_t>(), bg.density.data_ptr<scalar_t>(), static_cast<int>(bg.density.size(0)),
                             static_cast<int>(bg.density.size(1)), static_cast<int>(bg.density.size(2)), grad_color.data_ptr<scalar_t>(),
                             grad_density.data_ptr<scalar_t>(), lambda_color, lambda_density, marks.data_ptr<uint8_t>());
    });
}

// RMSProp on the marked texels the step touched (active, with a non-zero
// gradient), both groups, as svox2 updates; then every marked texel's
// gradient is zeroed and its mark cleared, ready for the next step.
// Returns the texels updated.
inline int64_t background_rmsprop_marked(torch::Tensor density, torch::Tensor grad_density, torch::Tensor avg_density, torch::Tensor color,
                                         torch::Tensor grad_color, torch::Tensor avg_color, torch::Tensor active, torch::Tensor marks,
                                         double lr_density, double lr_color, double beta, double eps, int64_t threads) {
    const int64_t n = density.numel();
    for (const torch::Tensor* x : {&density, &grad_density, &avg_density, &color, &grad_color, &avg_color})
        TORCH_CHECK(x->device().is_cpu() && x->is_contiguous() && x->scalar_type() == density.scalar_type(),
                    "background_rmsprop_marked takes contiguous CPU tensors of one dtype");
    TORCH_CHECK(grad_density.numel() == n && avg_density.numel() == n && color.numel() == 3 * n && grad_color.numel() == 3 * n &&
                    avg_color.numel() == 3 * n,
                "density (n), colour (n, 3), their gradients and averages must match");
    TORCH_CHECK(active.numel() == n && active.scalar_type() == torch::kUInt8 && active.is_contiguous(), "active must be n uint8");
    check_marks(marks, n);
    int64_t count = 0;
    AT_DISPATCH_FLOATING_TYPES(density.scalar_type(), "background_rmsprop_marked", [&] {
        count = bg_rmsprop_marked_impl<scalar_t>(n, density.data_ptr<scalar_t>(), grad_density.data_ptr<scalar_t>(), avg_density.data_ptr<scalar_t>(),
                                                 color.data_ptr<scalar_t>(), grad_color.data_ptr<scalar_t>(), avg_color.data_ptr<scalar_t>(),
                                                 active.data_ptr<uint8_t>(), marks.data_ptr<uint8_t>(), lr_density, lr_color, beta, eps, threads);
    });
    return count;
}

}  // namespace plenoxel
