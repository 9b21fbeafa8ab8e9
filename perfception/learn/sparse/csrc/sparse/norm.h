// Batch norm + (residual) + ReLU over a feature matrix, in two passes.

#pragma once

#include "conv.h"  // nthreads()

#include <cmath>
#include <vector>

namespace {

// Training-mode batch norm of x (n_rows, C) with the batch's own statistics,
// then an optional residual r added and an optional ReLU:
//     y = act(x * scale + shift + r),  scale = w / sqrt(var + eps),  shift = b - mean * scale.
// PyTorch runs this as batch_norm, add and relu: five or six passes over the
// matrix forward and as many backward, each a read and a write of 40 MB at
// ScanNet sizes. Here the forward is one pass for the statistics and one to
// write y; the backward one pass for the two channel sums and one to write
// dx, the ReLU mask read from y. Sums are in double over a fixed share of
// rows per thread, added in thread order (reproducible for a thread count).

// Per-channel sums over rows, split by thread: part[t * 2C + c] and [t * 2C + C + c].
template <typename T, typename RowFn>
void channel_sums(int64_t n_rows, int64_t C, std::vector<double>& total, RowFn row) {
    const int nt = (int)std::max<int64_t>(1, std::min<int64_t>(nthreads(), (n_rows + 1023) / 1024));
    std::vector<double> part((size_t)nt * 2 * C, 0.0);
#pragma omp parallel num_threads(nt)
    {
        const int64_t t = omp_get_thread_num();
        const int64_t lo = n_rows * t / nt, hi = n_rows * (t + 1) / nt;
        double* a = part.data() + t * 2 * C;
        for (int64_t i = lo; i < hi; ++i) row(i, a, a + C);
    }
    total.assign(2 * C, 0.0);
    for (int t = 0; t < nt; ++t)
        for (int64_t c = 0; c < 2 * C; ++c) total[c] += part[(size_t)t * 2 * C + c];
}

template <typename T>
void norm_act_forward_impl(torch::Tensor y, torch::Tensor mean, torch::Tensor var, torch::Tensor invstd,
                           const torch::Tensor& x, const torch::Tensor& w, const torch::Tensor& b, const T* r,
                           bool relu, double eps) {
    const int64_t n = x.size(0), C = x.size(1);
    const T* xp = x.data_ptr<T>();
    std::vector<double> sums;
    channel_sums<T>(n, C, sums, [&](int64_t i, double* s, double* q) {
        const T* xi = xp + i * C;
        for (int64_t c = 0; c < C; ++c) {
            const double v = xi[c];
            s[c] += v;
            q[c] += v * v;
        }
    });
    std::vector<T> scale(C), shift(C);
    const T* wp = w.data_ptr<T>();
    const T* bp = b.data_ptr<T>();
    T *mp = mean.data_ptr<T>(), *vp = var.data_ptr<T>(), *ip = invstd.data_ptr<T>();
    for (int64_t c = 0; c < C; ++c) {
        const double m = sums[c] / n, v = std::max(0.0, sums[C + c] / n - m * m), is = 1.0 / std::sqrt(v + eps);
        mp[c] = (T)m, vp[c] = (T)v, ip[c] = (T)is;
        scale[c] = (T)(wp[c] * is);
        shift[c] = (T)(bp[c] - m * wp[c] * is);
    }
    T* yp = y.data_ptr<T>();
    const T *sc = scale.data(), *sh = shift.data();
#pragma omp parallel for num_threads(nthreads()) schedule(static)
    for (int64_t i = 0; i < n; ++i) {
        const T* xi = xp + i * C;
        T* yi = yp + i * C;
        const T* ri = r ? r + i * C : nullptr;
        for (int64_t c = 0; c < C; ++c) {
            T v = xi[c] * sc[c] + sh[c];
            if (ri) v += ri[c];
            yi[c] = relu ? std::max(v, T(0)) : v;
        }
    }
}

template <typename T>
void norm_act_backward_impl(torch::Tensor gx, torch::Tensor gw, torch::Tensor gb, T* gr, const torch::Tensor& gy,
                            const torch::Tensor& x, const torch::Tensor& y, const torch::Tensor& w,
                            const torch::Tensor& mean, const torch::Tensor& invstd, bool relu) {
    const int64_t n = x.size(0), C = x.size(1);
    const T *xp = x.data_ptr<T>(), *yp = y.data_ptr<T>(), *gp = gy.data_ptr<T>();
    const T *mp = mean.data_ptr<T>(), *ip = invstd.data_ptr<T>(), *wp = w.data_ptr<T>();
    std::vector<double> sums;
    // The gradient through the ReLU (0 where the output was clipped), and its
    // sums with and without (x - mean); the residual's gradient is that same g.
    channel_sums<T>(n, C, sums, [&](int64_t i, double* sg, double* sgx) {
        const T *xi = xp + i * C, *yi = yp + i * C, *gi = gp + i * C;
        T* ri = gr ? gr + i * C : nullptr;
        for (int64_t c = 0; c < C; ++c) {
            const T g = (relu && !(yi[c] > T(0))) ? T(0) : gi[c];
            if (ri) ri[c] = g;
            sg[c] += g;
            sgx[c] += (double)g * (double)(xi[c] - mp[c]);
        }
    });
    // dx = a (g - sg / n - (x - mean) is^2 sgx / n), a = w is: dx = a g + x k + k0 per channel.
    std::vector<T> a(C), k(C), k0(C);
    T *gwp = gw.data_ptr<T>(), *gbp = gb.data_ptr<T>();
    for (int64_t c = 0; c < C; ++c) {
        const double is = ip[c], ac = wp[c] * is, kc = -ac * is * is * sums[C + c] / n;
        gwp[c] = (T)(sums[C + c] * is);
        gbp[c] = (T)sums[c];
        a[c] = (T)ac, k[c] = (T)kc, k0[c] = (T)(-ac * sums[c] / n - kc * mp[c]);
    }
    T* gxp = gx.data_ptr<T>();
    const T *ap = a.data(), *kp = k.data(), *k0p = k0.data();
#pragma omp parallel for num_threads(nthreads()) schedule(static)
    for (int64_t i = 0; i < n; ++i) {
        const T *xi = xp + i * C, *yi = yp + i * C, *gi = gp + i * C;
        T* o = gxp + i * C;
        for (int64_t c = 0; c < C; ++c) {
            const T g = (relu && !(yi[c] > T(0))) ? T(0) : gi[c];
            o[c] = ap[c] * g + kp[c] * xi[c] + k0p[c];
        }
    }
}

}  // namespace
