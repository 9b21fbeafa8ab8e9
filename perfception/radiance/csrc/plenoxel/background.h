// The background model (svox2's multi-sphere image) in the fused CPU
// kernel: forward and backward of perfception/radiance/background.py, sample
// for sample. Included by plenoxel_cpu.cpp.
//
// A unit-cube ray (origin o, unit direction d) meets the sample spheres
// r_i = n / (n - i - 0.5), n = L / step + 2, where it leaves them; spheres
// inside max(1, |o x d| + 1e-3) and intersections behind the origin are
// skipped. Each sample reads the (L, H, W) texels trilinearly (longitude
// wraps, latitude and layer clamp; dropped texels read 0): density through
// ReLU, colour max(0, C0 c + 0.5); its optical depth is
// sigma (1/r_prev - 1/r) delta; the ray stops once T < stop_thresh; the
// brightness gets what is left. The backward re-marches the ray (34 samples
// for 16 layers: cheaper than caching) and adds into a dense gradient per
// thread (no atomics), summed in thread order, or atomically for an MSI
// larger than the step's contributions.

#pragma once

#include "march.h"

namespace plenoxel {

// The background's tensors and scalars (pybind class `BackgroundTensors`):
// colour (L, H, W, 3) and density (L, H, W) of density's dtype, active
// (L, H, W) uint8; brightness and the optical-depth scale delta.
struct BackgroundTensors {
    torch::Tensor color, density, active;
    double brightness = 0.5, delta = 1.0 / 256.0;
};

template <typename T>
struct BgView {
    const T* color;
    const T* density;
    const uint8_t* active;
    int L, H, W;
    T brightness, delta;
};

template <typename T>
struct BgSample {
    int64_t rows[8];
    T w[8];
    T dinv;
};

// The samples of one ray (the module docstring's rule), in order.
template <typename T>
inline int bg_samples(const BgView<T>& bg, const T* o, const T* d, double step, BgSample<T>* out) {
    const int n = static_cast<int>(bg.L / step) + 2;
    const T b = o[0] * d[0] + o[1] * d[1] + o[2] * d[2];
    const T oo = o[0] * o[0] + o[1] * o[1] + o[2] * o[2];
    const T cx = o[1] * d[2] - o[2] * d[1], cy = o[2] * d[0] - o[0] * d[2], cz = o[0] * d[1] - o[1] * d[0];
    const T inner = std::max(std::sqrt(cx * cx + cy * cy + cz * cz) + T(1e-3), T(1));
    T invr_last = T(1) / inner;
    int k = 0;
    for (int i = 0; i < n; ++i) {
        const T r = T(n) / (T(n) - T(i) - T(0.5));
        if (r < inner) continue;
        const T t = -b + std::sqrt(std::max(b * b - oo + r * r, T(0)));
        if (!(t > 0)) continue;
        const T ux = (o[0] + t * d[0]) / r, uy = (o[1] + t * d[1]) / r, uz = (o[2] + t * d[2]) / r;
        const T pi = T(3.14159265358979323846);
        const T x = (std::atan2(uy, ux) / (T(2) * pi) + T(0.5)) * T(bg.W) - T(0.5);
        const T y = std::min(std::max((T(0.5) - std::asin(std::min(std::max(uz, T(-1)), T(1))) / pi) * T(bg.H) - T(0.5), T(0)), T(bg.H - 1));
        const T z = std::min(std::max((T(1) - T(1) / r) * T(bg.L) - T(0.5), T(0)), T(bg.L - 1));
        const T x0 = std::floor(x);
        const T y0 = std::min(std::floor(y), T(bg.H - 2));
        const T z0 = std::min(std::floor(z), T(bg.L - 2));
        const T fx = x - x0, fy = y - y0, fz = z - z0;
        const int64_t xi = static_cast<int64_t>(x0), yi = static_cast<int64_t>(y0), zi = static_cast<int64_t>(z0);
        BgSample<T>& s = out[k++];
        int c = 0;
        for (int dz = 0; dz < 2; ++dz)
            for (int dy = 0; dy < 2; ++dy)
                for (int dx = 0; dx < 2; ++dx, ++c) {
                    int64_t xx = (xi + dx) % bg.W;
                    if (xx < 0) xx += bg.W;
                    const int64_t row = ((zi + dz) * bg.H + (yi + dy)) * bg.W + xx;
                    const T wgt = (dx ? fx : T(1) - fx) * (dy ? fy : T(1) - fy) * (dz ? fz : T(1) - fz);
                    s.rows[c] = row;
                    s.w[c] = bg.active[row] ? wgt : T(0);
                }
        s.dinv = invr_last - T(1) / r;
        invr_last = T(1) / r;
    }
    return k;
}

template <typename T>
struct BgEval {
    T sigma_raw, sigma, coef[3], color[3], a;
};

template <typename T>
inline BgEval<T> bg_eval(const BgView<T>& bg, const BgSample<T>& s) {
    BgEval<T> e{};
    for (int c = 0; c < 8; ++c) {
        const T w = s.w[c];
        if (w == T(0)) continue;
        e.sigma_raw += w * bg.density[s.rows[c]];
        const T* col = bg.color + 3 * s.rows[c];
        for (int ch = 0; ch < 3; ++ch) e.coef[ch] += w * col[ch];
    }
    e.sigma = std::max(e.sigma_raw, T(0));
    for (int ch = 0; ch < 3; ++ch) e.color[ch] = std::max(T(0.28209479177387814) * e.coef[ch] + T(0.5), T(0));
    e.a = e.sigma * s.dinv * bg.delta;
    return e;
}

// Forward of one ray: rgb (3) and log T; returns the samples marched.
template <typename T>
inline void bg_forward_ray(const BgView<T>& bg, const T* o, const T* d, double step, double stop, T* rgb, T* log_t) {
    BgSample<T> samples[512];
    const int k = bg_samples(bg, o, d, step, samples);
    T lt = 0;
    rgb[0] = rgb[1] = rgb[2] = 0;
    const T max_depth = -std::log(T(stop));
    for (int i = 0; i < k; ++i) {
        if (-lt > max_depth) break;
        const BgEval<T> e = bg_eval(bg, samples[i]);
        const T weight = std::exp(lt) * (T(1) - std::exp(-e.a));
        for (int ch = 0; ch < 3; ++ch) rgb[ch] += weight * e.color[ch];
        lt -= e.a;
    }
    const T left = std::exp(lt) * bg.brightness;
    for (int ch = 0; ch < 3; ++ch) rgb[ch] += left;
    *log_t = lt;
}

template <typename T>
inline BgView<T> make_bg(const BackgroundTensors& t) {
    return BgView<T>{t.color.data_ptr<T>(), t.density.data_ptr<T>(), t.active.data_ptr<uint8_t>(), static_cast<int>(t.density.size(0)),
                     static_cast<int>(t.density.size(1)), static_cast<int>(t.density.size(2)), T(t.brightness), T(t.delta)};
}

inline void check_background(const BackgroundTensors& bg, const torch::Tensor& origins, const torch::Tensor& dirs, const Options& op) {
    TORCH_CHECK(bg.density.dim() == 3 && bg.density.size(0) >= 2 && bg.density.size(1) >= 2 && bg.density.size(2) == 2 * bg.density.size(1),
                "background density must be (L, H, 2H) with L >= 2 and H >= 2, got ", bg.density.sizes());
    TORCH_CHECK(bg.color.dim() == 4 && bg.color.size(0) == bg.density.size(0) && bg.color.size(1) == bg.density.size(1) &&
                    bg.color.size(2) == bg.density.size(2) && bg.color.size(3) == 3,
                "background colour must be (L, H, W, 3) like its density, got ", bg.color.sizes());
    TORCH_CHECK(bg.active.sizes() == bg.density.sizes() && bg.active.scalar_type() == torch::kUInt8, "background active must be (L, H, W) uint8");
    TORCH_CHECK(bg.color.scalar_type() == bg.density.scalar_type() && bg.density.scalar_type() == origins.scalar_type(),
                "background colour, density and the rays must share one dtype");
    TORCH_CHECK(bg.color.is_contiguous() && bg.density.is_contiguous() && bg.active.is_contiguous(), "background tensors must be contiguous");
    TORCH_CHECK(!bg.color.is_cuda() && !bg.density.is_cuda(), "the CPU kernel takes CPU tensors");
    TORCH_CHECK(origins.dim() == 2 && origins.size(1) == 3 && dirs.sizes() == origins.sizes() && origins.is_contiguous() && dirs.is_contiguous(),
                "origins and dirs must be contiguous (B, 3)");
    TORCH_CHECK(static_cast<double>(bg.density.size(0)) / op.step + 2 <= 512, "at most 255 background layers");
}

template <typename T>
void bg_forward_impl(const BgView<T> v, const T* o, const T* d, int64_t B, const Options& op, T* out, T* lt) {
#pragma omp parallel for schedule(static, 64) num_threads(op.threads)
    for (int64_t i = 0; i < B; ++i) bg_forward_ray(v, o + 3 * i, d + 3 * i, op.step, op.stop_thresh, out + 3 * i, lt + i);
}

// Returns rgb (B, 3) and log T (B,) of unit-cube rays through the background.
inline std::vector<torch::Tensor> background_forward(torch::Tensor origins, torch::Tensor dirs, const BackgroundTensors& bg, const Options& op) {
    check_background(bg, origins, dirs, op);
    const int64_t B = origins.size(0);
    auto rgb = torch::empty({B, 3}, origins.options());
    auto log_t = torch::empty({B}, origins.options());
    AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "plenoxel_background_forward", [&] {
        bg_forward_impl<scalar_t>(make_bg<scalar_t>(bg), origins.data_ptr<scalar_t>(), dirs.data_ptr<scalar_t>(), B, op, rgb.data_ptr<scalar_t>(),
                                  log_t.data_ptr<scalar_t>());
    });
    return {rgb, log_t};
}

template <typename T>
void bg_backward_impl(const BackgroundTensors& bg, const torch::Tensor& origins, const torch::Tensor& dirs, const torch::Tensor& grad_rgb,
                      const torch::Tensor& grad_log_t, torch::Tensor& grad_color, torch::Tensor& grad_density, const Options& op) {
    const int64_t B = origins.size(0);
    const BgView<T> v = make_bg<T>(bg);
    const T* o = origins.data_ptr<T>();
    const T* d = dirs.data_ptr<T>();
    const T* g = grad_rgb.data_ptr<T>();
    const T* gl = grad_log_t.data_ptr<T>();
    const int64_t n = grad_density.numel();
    const T max_depth = -std::log(T(op.stop_thresh));
    // Thread 0 adds into the outputs, the others into zeroed copies summed at
    // the end (no atomics, a fixed order for a thread count), unless the
    // copies would outweigh the step's contributions (a large MSI): then
    // every thread adds into the outputs atomically.
    const int threads = static_cast<int>(std::max<int64_t>(1, op.threads));
    const int64_t contributions = B * (static_cast<int64_t>(v.L / op.step) + 2) * 8;
    const bool atomic = threads > 1 && 4 * n > contributions;
    std::vector<std::vector<T>> extra(atomic ? 0 : threads - 1);
    int used_threads = 1;
#pragma omp parallel num_threads(threads)
    {
    const int tid = omp_get_thread_num();
#pragma omp single
    used_threads = omp_get_num_threads();
    T* gc = grad_color.data_ptr<T>();
    T* gd = grad_density.data_ptr<T>();
    if (tid > 0 && !atomic) {
        extra[tid - 1].assign(4 * n, T(0));
        gd = extra[tid - 1].data();
        gc = gd + n;
    }
#pragma omp for schedule(static, 64)
    for (int64_t i = 0; i < B; ++i) {
        BgSample<T> samples[512];
        BgEval<T> evals[512];
        T before[512];  // log T in front of each sample
        const int k = bg_samples(v, o + 3 * i, d + 3 * i, op.step, samples);
        T lt = 0;
        int used = 0;
        for (; used < k; ++used) {
            if (-lt > max_depth) break;
            evals[used] = bg_eval(v, samples[used]);
            before[used] = lt;
            lt -= evals[used].a;
        }
        const T* go = g + 3 * i;
        const T left = std::exp(lt);
        // dL/da_j = -(sum over later samples and the brightness of their colour . g) ... with
        // C = sum_j T_j (1 - e_j) c_j + T_end b, T_j = exp(-sum_{i<j} a_i):
        //   dC/da_j = T_j e_j c_j - sum_{i>j} T_i (1 - e_i) c_i - T_end b  (per channel)
        //   d log T_end / da_j = -1
        T after = left * v.brightness * (go[0] + go[1] + go[2]);
        for (int j = used - 1; j >= 0; --j) {
            const BgEval<T>& e = evals[j];
            const T ej = std::exp(-e.a);
            const T trans_j = std::exp(before[j]);
            const T wj = trans_j * (T(1) - ej);
            T cg = e.color[0] * go[0] + e.color[1] * go[1] + e.color[2] * go[2];
            const T ga = trans_j * ej * cg - after - gl[i];
            after += wj * cg;
            const BgSample<T>& s = samples[j];
            const T gsig = e.sigma_raw > T(0) ? ga * s.dinv * v.delta : T(0);
            T gcoef[3];
            for (int ch = 0; ch < 3; ++ch)
                gcoef[ch] = (T(0.28209479177387814) * e.coef[ch] + T(0.5)) > T(0) ? wj * go[ch] * T(0.28209479177387814) : T(0);
            for (int c = 0; c < 8; ++c) {
                const T w = s.w[c];
                if (w == T(0)) continue;
                const int64_t row = s.rows[c];
                if (atomic) {
#pragma omp atomic
                    gd[row] += w * gsig;
                    for (int ch = 0; ch < 3; ++ch) {
#pragma omp atomic
                        gc[3 * row + ch] += w * gcoef[ch];
                    }
                } else {
                    gd[row] += w * gsig;
                    for (int ch = 0; ch < 3; ++ch) gc[3 * row + ch] += w * gcoef[ch];
                }
            }
        }
    }
    }
    T* gc = grad_color.data_ptr<T>();
    T* gd = grad_density.data_ptr<T>();
    for (int t = 1; t < (atomic ? 1 : used_threads); ++t) {
        const T* src = extra[t - 1].data();
#pragma omp parallel for schedule(static) num_threads(threads)
        for (int64_t r = 0; r < n; ++r) {
            gd[r] += src[r];
            for (int ch = 0; ch < 3; ++ch) gc[3 * r + ch] += src[n + 3 * r + ch];
        }
    }
}

template <typename T>
int64_t bg_rmsprop_impl(int64_t n, T* p, const T* g, T* a, T* pc, const T* gc, T* ac, const uint8_t* active, double lr_density,
                        double lr_color, double beta, double eps, int64_t threads) {
    const T b = T(beta), ib = T(1) - T(beta), e = T(eps), ld = T(lr_density), lc = T(lr_color);
    int64_t count = 0;
#pragma omp parallel for schedule(static, 4096) num_threads(threads) reduction(+ : count)
    for (int64_t i = 0; i < n; ++i) {
        const T* gr = gc + 3 * i;
        if (!active[i] || (g[i] == T(0) && gr[0] == T(0) && gr[1] == T(0) && gr[2] == T(0))) continue;
        ++count;
        a[i] = b * a[i] + ib * g[i] * g[i];
        p[i] -= ld * g[i] / (std::sqrt(a[i]) + e);
        for (int q = 0; q < 3; ++q) {
            T& av = ac[3 * i + q];
            av = b * av + ib * gr[q] * gr[q];
            pc[3 * i + q] -= lc * gr[q] / (std::sqrt(av) + e);
        }
    }
    return count;
}

// Adds dL/d(colour) and dL/d(density) for dL/d(rgb) (B, 3) and dL/d(log T)
// (B,) into grad_color (L, H, W, 3) and grad_density (L, H, W).
inline void background_backward(torch::Tensor origins, torch::Tensor dirs, const BackgroundTensors& bg, torch::Tensor grad_rgb,
                                torch::Tensor grad_log_t, torch::Tensor grad_color, torch::Tensor grad_density, const Options& op) {
    check_background(bg, origins, dirs, op);
    const int64_t B = origins.size(0);
    check_rows3(grad_rgb, B, origins, "grad_rgb");
    TORCH_CHECK(grad_log_t.dim() == 1 && grad_log_t.size(0) == B && grad_log_t.scalar_type() == origins.scalar_type() && grad_log_t.is_contiguous(),
                "grad_log_t must be contiguous (B,) of the rays' dtype");
    TORCH_CHECK(grad_color.sizes() == bg.color.sizes() && grad_density.sizes() == bg.density.sizes() && grad_color.is_contiguous() &&
                    grad_density.is_contiguous() && grad_color.scalar_type() == bg.color.scalar_type() &&
                    grad_density.scalar_type() == bg.density.scalar_type(),
                "background gradients must be contiguous and shaped and typed like colour and density");
    AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "plenoxel_background_backward", [&] {
        bg_backward_impl<scalar_t>(bg, origins, dirs, grad_rgb, grad_log_t, grad_color, grad_density, op);
    });
}

// RMSProp on the texels the step touched (an active texel with a non-zero
// gradient), both groups, in one scan: svox2's sparse update, without
// building the row list. Returns the texels updated.
inline int64_t background_rmsprop(torch::Tensor density, torch::Tensor grad_density, torch::Tensor avg_density, torch::Tensor color,
                                  torch::Tensor grad_color, torch::Tensor avg_color, torch::Tensor active, double lr_density,
                                  double lr_color, double beta, double eps, int64_t threads) {
    const int64_t n = density.numel();
    for (const torch::Tensor* x : {&density, &grad_density, &avg_density, &color, &grad_color, &avg_color})
        TORCH_CHECK(x->device().is_cpu() && x->is_contiguous() && x->scalar_type() == density.scalar_type(),
                    "background_rmsprop takes contiguous CPU tensors of one dtype");
    TORCH_CHECK(grad_density.numel() == n && avg_density.numel() == n && color.numel() == 3 * n && grad_color.numel() == 3 * n &&
                    avg_color.numel() == 3 * n,
                "density (n), colour (n, 3), their gradients and averages must match");
    TORCH_CHECK(active.numel() == n && active.scalar_type() == torch::kUInt8 && active.is_contiguous(), "active must be n uint8");
    int64_t count = 0;
    AT_DISPATCH_FLOATING_TYPES(density.scalar_type(), "background_rmsprop", [&] {
        count = bg_rmsprop_impl<scalar_t>(n, density.data_ptr<scalar_t>(), grad_density.data_ptr<scalar_t>(), avg_density.data_ptr<scalar_t>(),
                                          color.data_ptr<scalar_t>(), grad_color.data_ptr<scalar_t>(), avg_color.data_ptr<scalar_t>(),
                                          active.data_ptr<uint8_t>(), lr_density, lr_color, beta, eps, threads);
    });
    return count;
}

}  // namespace plenoxel
