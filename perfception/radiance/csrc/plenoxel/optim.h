// Per-row updates: RMSProp on the rows a step touched, and svox2's sparse
// TV gradients. Included by plenoxel_cpu.cpp.
#pragma once

#include "march.h"

namespace plenoxel {

template <typename T>
void rmsprop_rows_impl(const int64_t* rr, int64_t n, T* p, const T* g, T* a, T* ps, const T* gs, T* as, double lr_density, double lr_sh,
                       double beta, double eps, int64_t n_threads) {
    const T b = T(beta), ib = T(1) - T(beta), e = T(eps), ld = T(lr_density), ls = T(lr_sh);
#pragma omp parallel for schedule(static, 256) num_threads(n_threads)
    for (int64_t k = 0; k < n; ++k) {
        if (k + 8 < n) {  // the touched rows are sparse: a later row's SH lines, ahead of the hardware prefetcher
            const int64_t j = rr[k + 8] * SH_CH;
            for (int64_t off = 0; off < SH_CH; off += 64 / static_cast<int64_t>(sizeof(T))) {
                __builtin_prefetch(gs + j + off, 0);
                __builtin_prefetch(as + j + off, 1);
                __builtin_prefetch(ps + j + off, 1);
            }
        }
        const int64_t i = rr[k];
        a[i] = b * a[i] + ib * g[i] * g[i];
        p[i] -= ld * g[i] / (std::sqrt(a[i]) + e);
        const T* gr = gs + i * SH_CH;
        T* ar = as + i * SH_CH;
        T* pr = ps + i * SH_CH;
        for (int q = 0; q < SH_CH; ++q) {
            ar[q] = b * ar[q] + ib * gr[q] * gr[q];
            pr[q] -= ls * gr[q] / (std::sqrt(ar[q]) + e);
        }
    }
}

// RMSProp on the given rows (each once) of both groups (svox2 updates only
// the voxels a step touched):
//   avg = beta * avg + (1 - beta) * g^2;  p -= lr * g / (sqrt(avg) + eps).
inline int64_t rmsprop_rows(torch::Tensor rows, torch::Tensor density, torch::Tensor grad_density, torch::Tensor avg_density, torch::Tensor sh,
                     torch::Tensor grad_sh, torch::Tensor avg_sh, double lr_density, double lr_sh, double beta, double eps, int64_t threads) {
    const int64_t N = density.numel();
    for (const torch::Tensor* x : {&density, &grad_density, &avg_density, &sh, &grad_sh, &avg_sh})
        TORCH_CHECK(x->device().is_cpu() && x->is_contiguous() && x->scalar_type() == density.scalar_type(),
                    "rmsprop_rows takes contiguous CPU tensors of one dtype");
    TORCH_CHECK(density.dim() == 1 && grad_density.sizes() == density.sizes() && avg_density.sizes() == density.sizes(),
                "density, its gradient and its average must be (N,)");
    TORCH_CHECK(sh.dim() == 2 && sh.size(0) == N && sh.size(1) == SH_CH && grad_sh.sizes() == sh.sizes() && avg_sh.sizes() == sh.sizes(),
                "sh, its gradient and its average must be (N, 27)");
    TORCH_CHECK(threads >= 1, "threads must be positive");
    check_row_list(rows, N, "rows");
    const int64_t n = rows.numel();
    const int64_t* rr = rows.data_ptr<int64_t>();
    AT_DISPATCH_FLOATING_TYPES(density.scalar_type(), "rmsprop_rows", [&] {
        using T = scalar_t;
        T* p = density.data_ptr<T>();
        const T* g = grad_density.data_ptr<T>();
        T* a = avg_density.data_ptr<T>();
        T* ps = sh.data_ptr<T>();
        const T* gs = grad_sh.data_ptr<T>();
        T* as = avg_sh.data_ptr<T>();
        rmsprop_rows_impl<T>(rr, n, p, g, a, ps, gs, as, lr_density, lr_sh, beta, eps, threads);
    });
    return n;
}

// svox2's sparse TV on one set of channels (see radiance/losses.py): for each
// base row b and channel ch, forward differences d_a = v[n_a] - v[b] to the
// +x/+y/+z neighbours n_a (0 where empty or outside), r = sqrt(1e-9 + sum d_a^2),
// and with k = scale * weight / r: grad[n_a] += k d_a, grad[b] -= k sum d_a.
// `nbr` holds each base row's three neighbour rows (-1: none), found once for
// every group. Single-threaded: a step draws a few thousand rows, and repeats
// must add up in a fixed order. Each stage runs over all channels at once
// (differences, then k, then the writes), so it vectorises; every gradient
// element still gets its adds in the same order as one channel at a time.
template <typename T>
void tv_channels(const int64_t* base, const int32_t* nbr, int64_t m, const T* v, T* grad, int C, T k_scale) {
    std::vector<T> buf(4 * C);
    T* __restrict d = buf.data();
    T* __restrict k = d + 3 * C;
    constexpr int64_t ahead = 8;  // rows are random: fetch a later base row's four rows while this one computes
    const int64_t row_bytes = static_cast<int64_t>(sizeof(T)) * C;
    auto fetch = [&](int64_t r) {
        for (int64_t off = 0; off < row_bytes; off += 64) {
            __builtin_prefetch(reinterpret_cast<const char*>(v + r * C) + off, 0);
            __builtin_prefetch(reinterpret_cast<const char*>(grad + r * C) + off, 1);
        }
    };
    for (int64_t i = 0; i < m; ++i) {
        if (i + ahead < m) {
            fetch(base[i + ahead]);
            for (int a = 0; a < 3; ++a)
                if (nbr[3 * (i + ahead) + a] >= 0) fetch(nbr[3 * (i + ahead) + a]);
        }
        const int64_t b = base[i];
        const int32_t* n = nbr + 3 * i;
        const T* __restrict v0 = v + b * C;
        for (int a = 0; a < 3; ++a) {
            T* __restrict da = d + a * C;
            if (n[a] >= 0) {
                const T* __restrict vn = v + static_cast<int64_t>(n[a]) * C;
                for (int ch = 0; ch < C; ++ch) da[ch] = vn[ch] - v0[ch];
            } else {
                for (int ch = 0; ch < C; ++ch) da[ch] = -v0[ch];
            }
        }
        for (int ch = 0; ch < C; ++ch) {
            const T d0 = d[ch], d1 = d[C + ch], d2 = d[2 * C + ch];
            k[ch] = k_scale / std::sqrt(T(1e-9) + d0 * d0 + d1 * d1 + d2 * d2);
        }
        T* __restrict g0 = grad + b * C;
        for (int ch = 0; ch < C; ++ch) g0[ch] -= k[ch] * (d[ch] + d[C + ch] + d[2 * C + ch]);
        for (int a = 0; a < 3; ++a) {
            if (n[a] < 0) continue;
            T* __restrict gn = grad + static_cast<int64_t>(n[a]) * C;
            const T* __restrict da = d + a * C;
            for (int ch = 0; ch < C; ++ch) gn[ch] += k[ch] * da[ch];
        }
    }
}

// The TV gradients of density and SH on the same base rows, added into
// grad_density (N) and grad_sh (N, 27): each group's `weight * scale`
// (scale = (R / 256) / norm). Returns the rows written (base rows and their
// present neighbours, with repeats), as losses.add_tv_grad_ does.
inline torch::Tensor tv_grad(torch::Tensor links, torch::Tensor coords, torch::Tensor base, torch::Tensor density, torch::Tensor sh,
                      torch::Tensor grad_density, torch::Tensor grad_sh, double scale_density, double scale_sh) {
    TORCH_CHECK(links.dim() == 3 && links.scalar_type() == torch::kInt32 && links.is_contiguous() && links.device().is_cpu() &&
                    links.size(0) == links.size(1) && links.size(1) == links.size(2),
                "links must be a contiguous (R, R, R) int32 CPU grid");
    const int64_t R = links.size(0);
    const int64_t N = density.numel();
    TORCH_CHECK(coords.scalar_type() == torch::kInt64 && coords.is_contiguous() && coords.dim() == 2 && coords.size(0) == N && coords.size(1) == 3,
                "coords must be contiguous (N, 3) int64, one row per voxel");

    TORCH_CHECK(sh.dim() == 2 && sh.size(0) == N && sh.size(1) == SH_CH && grad_sh.sizes() == sh.sizes() && grad_density.numel() == N,
                "density (N,), sh (N, 27) and their gradients must match");
    TORCH_CHECK(density.is_contiguous() && sh.is_contiguous() && grad_density.is_contiguous() && grad_sh.is_contiguous(), "inputs must be contiguous");
    TORCH_CHECK(sh.scalar_type() == density.scalar_type() && grad_density.scalar_type() == density.scalar_type() &&
                    grad_sh.scalar_type() == density.scalar_type(),
                "density, sh and gradients must share one dtype");
    check_row_list(base, N, "base rows");
    const int64_t m = base.numel();
    const int64_t* bp = base.data_ptr<int64_t>();
    const int32_t* lk = links.data_ptr<int32_t>();
    const int64_t* cp = coords.data_ptr<int64_t>();
    // the neighbours once for both groups; the rows written: the base rows, then the present neighbours
    std::vector<int32_t> nbr(3 * m);
    std::vector<int64_t> rows(bp, bp + m);
    rows.reserve(4 * m);
    for (int64_t i = 0; i < m; ++i) {
        const int64_t* c = cp + 3 * bp[i];
        for (int a = 0; a < 3; ++a) {
            int64_t q[3] = {c[0], c[1], c[2]};
            q[a] += 1;
            const int32_t n = q[a] < R ? lk[(q[0] * R + q[1]) * R + q[2]] : -1;
            nbr[3 * i + a] = n;
            if (n >= 0) rows.push_back(n);
        }
    }
    AT_DISPATCH_FLOATING_TYPES(density.scalar_type(), "tv_grad", [&] {
        using T = scalar_t;
        if (scale_density != 0)
            tv_channels<T>(bp, nbr.data(), m, density.data_ptr<T>(), grad_density.data_ptr<T>(), 1, T(scale_density));
        if (scale_sh != 0) tv_channels<T>(bp, nbr.data(), m, sh.data_ptr<T>(), grad_sh.data_ptr<T>(), SH_CH, T(scale_sh));
    });
    return torch::from_blob(rows.data(), {static_cast<int64_t>(rows.size())}, torch::dtype(torch::kInt64)).clone();
}

}  // namespace plenoxel
