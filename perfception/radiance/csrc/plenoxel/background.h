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
// atomics (bg_backward_cached_impl). The training step's entry points
// (backward with marks, TV, RMSProp on the marked texels) keep the MSI-sized
// gradients zero except on the texels a step touched, which they mark (one
// byte per texel): a fox-sized MSI (16 x 512 x 1024, 134 MB of gradients)
// is never zeroed or copied whole in a step, and only its marks are
// scanned. The update walks the marked texels in ascending order, which the
// hardware prefetches; from a list in touch order it took twice as long.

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
