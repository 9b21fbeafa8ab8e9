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
// for 16 layers), or a training step's backward reads the samples its
// forward kept (BackgroundCache), and adds into the gradients without
// atomics (bg_backward_cached_impl). The training step's entry points are
// in background_step.h.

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

// What a training forward leaves of one sample for its backward.
template <typename T>
struct BgCached {
    BgSample<T> s;
    BgEval<T> e;
    T before;            // log T in front of the sample
    T grad_sigma;        // dL/d(raw density) of the sample (the backward's first pass)
    T grad_coef[3];      // dL/d(colour coefficient)
};

// Forward of one ray: rgb (3) and log T; with `kept` (the ray's slots of a
// BackgroundCache), every sample marched is kept for the backward. Returns
// the samples marched (those before the early stop).
template <typename T>
inline int bg_forward_ray(const BgView<T>& bg, const T* o, const T* d, double step, double stop, T* rgb, T* log_t,
                          BgCached<T>* kept = nullptr) {
    BgSample<T> samples[512];
    const int k = bg_samples(bg, o, d, step, samples);
    T lt = 0;
    rgb[0] = rgb[1] = rgb[2] = 0;
    const T max_depth = -std::log(T(stop));
    int n = 0;
    for (; n < k; ++n) {
        if (-lt > max_depth) break;
        const BgEval<T> e = bg_eval(bg, samples[n]);
        if (kept != nullptr) {
            kept[n].s = samples[n];
            kept[n].e = e;
            kept[n].before = lt;
        }
        const T weight = std::exp(lt) * (T(1) - std::exp(-e.a));
        for (int ch = 0; ch < 3; ++ch) rgb[ch] += weight * e.color[ch];
        lt -= e.a;
    }
    const T left = std::exp(lt) * bg.brightness;
    for (int ch = 0; ch < 3; ++ch) rgb[ch] += left;
    *log_t = lt;
    return n;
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
void bg_forward_impl(const BgView<T> v, const T* o, const T* d, int64_t B, const Options& op, T* out, T* lt, BgCached<T>* cache = nullptr,
                     int64_t slots = 0, int32_t* used = nullptr) {
#pragma omp parallel for schedule(static, 64) num_threads(op.threads)
    for (int64_t i = 0; i < B; ++i) {
        const int n = bg_forward_ray(v, o + 3 * i, d + 3 * i, op.step, op.stop_thresh, out + 3 * i, lt + i,
                                     cache != nullptr ? cache + i * slots : nullptr);
        if (used != nullptr) used[i] = n;
    }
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

// A training step's marched samples (pybind class `BackgroundCache`):
// `samples` holds B x `slots` BgCached records (uint8 storage, grown as
// needed), `used` (B,) int32 each ray's samples before its early stop,
// `log_t` (B,) each ray's log T. Filled by background_forward_train.
struct BackgroundCache {
    torch::Tensor samples, used, log_t;
    int64_t rays = 0, slots = 0, dtype_bytes = 0;
};

// The backward from a cache, in two passes. First, per ray (in parallel),
// each sample's gradients w.r.t. its raw density and colour coefficients.
// Then every thread walks all samples and adds only into the texels of its
// own layers (layer mod threads; a sample's 8 corners lie on two adjacent
// layers): no atomics, and each texel sums its contributions in sample
// order whatever the thread count, so the gradients are the same bits on
// 1 or 16 threads. Atomic adds took twice as long on a 134 MB MSI.
template <typename T>
void bg_backward_cached_impl(const BgView<T> v, BgCached<T>* cache, int64_t slots, const int32_t* used, const T* lts, int64_t B, const T* g,
                             const T* gl, T* gc, T* gd, uint8_t* marks, int threads) {
    const T C0 = T(0.28209479177387814);
#pragma omp parallel for schedule(static, 64) num_threads(threads)
    for (int64_t i = 0; i < B; ++i) {
        BgCached<T>* cs = cache + i * slots;
        const T* go = g + 3 * i;
        // dL/da_j with C = sum_j T_j (1 - e_j) c_j + T_end b, T_j = exp(-sum_{i<j} a_i):
        //   dC/da_j = T_j e_j c_j - sum_{i>j} T_i (1 - e_i) c_i - T_end b  (per channel)
        //   d log T_end / da_j = -1
        T after = std::exp(lts[i]) * v.brightness * (go[0] + go[1] + go[2]);
        for (int j = used[i] - 1; j >= 0; --j) {
            BgCached<T>& c = cs[j];
            const BgEval<T>& e = c.e;
            const T ej = std::exp(-e.a);
            const T trans_j = std::exp(c.before);
            const T wj = trans_j * (T(1) - ej);
            const T cg = e.color[0] * go[0] + e.color[1] * go[1] + e.color[2] * go[2];
            const T ga = trans_j * ej * cg - after - gl[i];
            after += wj * cg;
            c.grad_sigma = e.sigma_raw > T(0) ? ga * c.s.dinv * v.delta : T(0);
            for (int ch = 0; ch < 3; ++ch) c.grad_coef[ch] = (C0 * e.coef[ch] + T(0.5)) > T(0) ? wj * go[ch] * C0 : T(0);
        }
    }
    const int64_t layer = static_cast<int64_t>(v.H) * v.W;
#pragma omp parallel num_threads(threads)
    {
        const int nt = omp_get_num_threads(), tid = omp_get_thread_num();
        for (int64_t i = 0; i < B; ++i) {
            const BgCached<T>* cs = cache + i * slots;
            for (int j = 0; j < used[i]; ++j) {
                const BgCached<T>& c = cs[j];
                const int64_t z0 = c.s.rows[0] / layer;
                for (int half = 0; half < 2; ++half) {
                    if ((z0 + half) % nt != tid) continue;
                    for (int q = 4 * half; q < 4 * half + 4; ++q) {
                        const T w = c.s.w[q];
                        if (w == T(0)) continue;
                        const int64_t row = c.s.rows[q];
                        gd[row] += w * c.grad_sigma;
                        for (int ch = 0; ch < 3; ++ch) gc[3 * row + ch] += w * c.grad_coef[ch];
                        if (marks != nullptr) marks[row] = 1;
                    }
                }
            }
        }
    }
}

// Sizes `cache` for B rays of dtype T (growing its storage only when needed).
template <typename T>
BgCached<T>* prepare_cache(BackgroundCache& cache, const BgView<T>& v, int64_t B, const Options& op) {
    const int64_t slots = static_cast<int64_t>(v.L / op.step) + 2;
    const int64_t bytes = B * slots * static_cast<int64_t>(sizeof(BgCached<T>));
    if (!cache.samples.defined() || cache.samples.numel() < bytes) cache.samples = torch::empty({bytes}, torch::kUInt8);
    if (!cache.used.defined() || cache.used.numel() < B) cache.used = torch::empty({B}, torch::kInt32);
    cache.rays = B;
    cache.slots = slots;
    cache.dtype_bytes = sizeof(T);
    return reinterpret_cast<BgCached<T>*>(cache.samples.data_ptr<uint8_t>());
}

template <typename T>
void bg_backward_impl(const BackgroundTensors& bg, BackgroundCache& cache, const torch::Tensor& grad_rgb, const torch::Tensor& grad_log_t,
                      torch::Tensor& grad_color, torch::Tensor& grad_density, uint8_t* marks, const Options& op) {
    TORCH_CHECK(cache.dtype_bytes == static_cast<int64_t>(sizeof(T)) && cache.samples.defined(),
                "the background cache holds no samples of this dtype: run background_forward_train first");
    const BgView<T> v = make_bg<T>(bg);
    TORCH_CHECK(cache.slots == static_cast<int64_t>(v.L / op.step) + 2, "the background cache was filled for another background or step");
    bg_backward_cached_impl<T>(v, reinterpret_cast<BgCached<T>*>(cache.samples.data_ptr<uint8_t>()), cache.slots, cache.used.data_ptr<int32_t>(),
                               cache.log_t.data_ptr<T>(), cache.rays, grad_rgb.data_ptr<T>(), grad_log_t.data_ptr<T>(), grad_color.data_ptr<T>(),
                               grad_density.data_ptr<T>(), marks, static_cast<int>(std::max<int64_t>(1, op.threads)));
}

}  // namespace plenoxel
