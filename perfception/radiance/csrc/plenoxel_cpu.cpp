// Fused CPU Plenoxel rendering and training step (OpenMP, one thread per ray).
//
// Mirrors perfception/radiance/render_torch.py sample for sample: rays in grid
// coordinates clipped to [-0.5, R-0.5]^3 and t >= 0, samples at
// t = tmin + k * step, positions clamped to [0, R-1], trilinear density and
// degree-2 SH (channel-major), colour max(0, SH . Y(d) + 0.5), alpha
// 1 - exp(-sigma * delta) for sigma > sigma_thresh, stop when T < stop_thresh
// (the background then gets nothing, as in svox2).
//
// Empty space is skipped with a cell occupancy byte grid (a cell is the cube
// between 8 voxel centres; occupied if any corner has a voxel) and a block
// grid of 8^3 cells; an empty block is left in one jump, landing on the next
// lattice sample, so the samples evaluated are exactly the PyTorch path's.
//
// The backward walks each ray's contributing samples again (svox2's CUDA
// kernels re-march; here the forward keeps each sample's corners, weights,
// density and colour, so the second pass does no marching and no gathers):
// with the forward colour C and accum = C . g, each sample k gets
//   dL/dsigma_k = delta * (T_{k+1} c_k . g - accum_k),  accum_k = accum - sum_{i<=k} w_i c_i . g
//   dL/dsh_k    = w_k * g * [c_k > 0] * Y(d),
// spread over the 8 corners with the trilinear weights. Gradients go to
// per-thread buffers, summed at the end in a fixed order over the rows each
// thread touched, so a run is reproducible for a given thread count. Rays are
// marched in a spatially sorted order (locality_order) for cache reuse.

#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace {

constexpr int SH_DIM = 9;
constexpr int SH_CH = 27;

template <typename T>
inline void sh_basis(const T* d, T* y) {
    const T x = d[0], yy = d[1], z = d[2];
    y[0] = T(0.28209479177387814);
    y[1] = T(-0.4886025119029199) * yy;
    y[2] = T(0.4886025119029199) * z;
    y[3] = T(-0.4886025119029199) * x;
    y[4] = T(1.0925484305920792) * x * yy;
    y[5] = T(-1.0925484305920792) * yy * z;
    y[6] = T(0.31539156525252005) * (T(2) * z * z - x * x - yy * yy);
    y[7] = T(-1.0925484305920792) * x * z;
    y[8] = T(0.5462742152960396) * (x * x - yy * yy);
}

template <typename T>
struct Grid {
    const int32_t* links;
    const T* density;
    const T* sh;
    const uint8_t* cells;
    const uint8_t* blocks;
    int R;
    int block;
    int nb;
};

struct Opts {
    double delta, step, sigma_thresh, stop_thresh;
};

// svox2's bounds: the slab test against [-0.5, R-0.5], clipped to t >= 0.
template <typename T>
inline bool ray_bounds(const T* o, const T* d, int R, T& tmin, T& tmax) {
    const T lo = T(-0.5), hi = T(R) - T(0.5);
    tmin = T(0);
    tmax = std::numeric_limits<T>::max();
    for (int i = 0; i < 3; ++i) {
        if (std::abs(d[i]) <= T(1e-12)) {
            if (o[i] < lo || o[i] > hi) return false;
            continue;
        }
        const T inv = T(1) / d[i];
        T t1 = (lo - o[i]) * inv, t2 = (hi - o[i]) * inv;
        if (t1 > t2) std::swap(t1, t2);
        tmin = std::max(tmin, t1);
        tmax = std::min(tmax, t2);
    }
    return tmin <= tmax;
}

template <typename T>
struct Sample {
    int64_t base;  // linear index of the lowest corner
    int l[3];
    T f[3];
};

template <typename T>
inline void locate(const Grid<T>& g, const T* o, const T* d, T t, Sample<T>& s) {
    const int R = g.R;
    for (int i = 0; i < 3; ++i) {
        T p = o[i] + t * d[i];
        p = std::min(std::max(p, T(0)), T(R - 1));
        int l = std::min(static_cast<int>(std::floor(p)), R - 2);
        s.l[i] = l;
        s.f[i] = p - T(l);
    }
    s.base = (static_cast<int64_t>(s.l[0]) * R + s.l[1]) * R + s.l[2];
}

template <typename T>
inline bool cell_occupied(const Grid<T>& g, const Sample<T>& s) {
    const int64_t R1 = g.R - 1;
    return g.cells[(s.l[0] * R1 + s.l[1]) * R1 + s.l[2]] != 0;
}

// If the sample's block is empty, the lattice index of the first sample past it (else -1).
template <typename T>
inline int64_t skip_block(const Grid<T>& g, const Sample<T>& s, const T* o, const T* d, T tmin, T step, int64_t k) {
    const int b[3] = {s.l[0] / g.block, s.l[1] / g.block, s.l[2] / g.block};
    if (g.blocks[(static_cast<int64_t>(b[0]) * g.nb + b[1]) * g.nb + b[2]]) return -1;
    T texit = std::numeric_limits<T>::max();
    const T inf = std::numeric_limits<T>::max() / 4;
    for (int i = 0; i < 3; ++i) {
        // Positions whose (clamped) cell lies in this block; the outer blocks
        // also own the clamped half voxel beyond the grid.
        const T lo = b[i] == 0 ? -inf : T(b[i] * g.block);
        const T hi = (b[i] + 1) * g.block >= g.R - 1 ? inf : T((b[i] + 1) * g.block);
        if (d[i] > T(1e-12)) texit = std::min(texit, (hi - o[i]) / d[i]);
        else if (d[i] < T(-1e-12)) texit = std::min(texit, (lo - o[i]) / d[i]);
    }
    int64_t kn = static_cast<int64_t>(std::ceil((texit - tmin) / step));
    return std::max(kn, k + 1);
}

template <typename T>
inline void corners(const Grid<T>& g, const Sample<T>& s, int32_t* rows, T* w) {
    const int64_t R = g.R;
    const int64_t off[8] = {0, 1, R, R + 1, R * R, R * R + 1, R * R + R, R * R + R + 1};
    for (int c = 0; c < 8; ++c) {
        rows[c] = g.links[s.base + off[c]];
        const int i = (c >> 2) & 1, j = (c >> 1) & 1, k = c & 1;
        w[c] = (i ? s.f[0] : T(1) - s.f[0]) * (j ? s.f[1] : T(1) - s.f[1]) * (k ? s.f[2] : T(1) - s.f[2]);
    }
}

template <typename T>
struct RayResult {
    T rgb[3];
    T log_t;
    T depth;
    bool stopped;
    int64_t evaluated;
};

// What the backward needs of a contributing sample, kept from the forward so
// the backward does no second march and no second gather.
template <typename T>
struct CachedSample {
    int64_t base;  // the cell
    int32_t rows[8];
    T w[8];
    T sigma;
    T v[3];  // colour before the clamp at 0
};

// The 8 corner voxels of the current cell and their values; consecutive
// samples (two or more per cell at half-voxel steps) reuse them.
template <typename T>
struct CellCache {
    int64_t base = -1;
    int32_t rows[8];
    T dens[8];
    T sh[8][SH_CH];
    bool sh_loaded = false;
    inline void load(const Grid<T>& g, int64_t b) {
        base = b;
        sh_loaded = false;
        const int64_t R = g.R;
        const int64_t off[8] = {0, 1, R, R + 1, R * R, R * R + 1, R * R + R, R * R + R + 1};
        for (int c = 0; c < 8; ++c) {
            rows[c] = g.links[b + off[c]];
            dens[c] = rows[c] >= 0 ? g.density[rows[c]] : T(0);
        }
    }
    inline void load_sh(const Grid<T>& g) {
        for (int c = 0; c < 8; ++c) {
            if (rows[c] >= 0) std::memcpy(sh[c], g.sh + static_cast<int64_t>(rows[c]) * SH_CH, sizeof(T) * SH_CH);
            else std::memset(sh[c], 0, sizeof(T) * SH_CH);
        }
        sh_loaded = true;
    }
};

template <typename T>
inline void weights(const Sample<T>& s, T* w) {
    const T fx = s.f[0], fy = s.f[1], fz = s.f[2];
    const T gx = T(1) - fx, gy = T(1) - fy, gz = T(1) - fz;
    w[0] = gx * gy * gz;
    w[1] = gx * gy * fz;
    w[2] = gx * fy * gz;
    w[3] = gx * fy * fz;
    w[4] = fx * gy * gz;
    w[5] = fx * gy * fz;
    w[6] = fx * fy * gz;
    w[7] = fx * fy * fz;
}

template <typename T>
inline RayResult<T> march_forward(const Grid<T>& g, const Opts& op, const T* o, const T* d, const T* bg, T tmin, T tmax,
                                  std::vector<CachedSample<T>>* cache = nullptr) {
    RayResult<T> r{{0, 0, 0}, 0, 0, false, 0};
    T Y[SH_DIM];
    sh_basis(d, Y);
    const T step = T(op.step), delta = T(op.delta);
    T w[8];
    T trans = 1;
    Sample<T> s;
    CellCache<T> cell;
    for (int64_t k = 0;; ++k) {
        const T t = tmin + T(k) * step;
        if (t > tmax) break;
        locate(g, o, d, t, s);
        if (!cell_occupied(g, s)) {
            const int64_t kn = skip_block(g, s, o, d, tmin, step, k);
            if (kn > 0) k = kn - 1;
            continue;
        }
        ++r.evaluated;
        if (s.base != cell.base) cell.load(g, s.base);
        weights(s, w);
        T sigma = 0;
        for (int c = 0; c < 8; ++c) sigma += w[c] * cell.dens[c];
        if (!(sigma > T(op.sigma_thresh))) continue;
        T coef[SH_CH] = {0};
        for (int c = 0; c < 8; ++c) {
            if (cell.rows[c] < 0) continue;
            const T wc = w[c];
            const T* src = g.sh + static_cast<int64_t>(cell.rows[c]) * SH_CH;
            for (int q = 0; q < SH_CH; ++q) coef[q] += wc * src[q];
        }
        const T a = sigma * delta;
        const T e = std::exp(-a);
        const T weight = trans * (T(1) - e);
        trans *= e;
        r.log_t -= a;
        T v[3];
        for (int ch = 0; ch < 3; ++ch) {
            v[ch] = T(0.5);
            for (int j = 0; j < SH_DIM; ++j) v[ch] += coef[ch * SH_DIM + j] * Y[j];
            r.rgb[ch] += weight * std::max(v[ch], T(0));
        }
        if (cache != nullptr) {
            CachedSample<T> cs;
            cs.base = cell.base;
            std::memcpy(cs.rows, cell.rows, sizeof(cs.rows));
            std::memcpy(cs.w, w, sizeof(w));
            cs.sigma = sigma;
            cs.v[0] = v[0];
            cs.v[1] = v[1];
            cs.v[2] = v[2];
            cache->push_back(cs);
        }
        r.depth += weight * t;
        if (trans < T(op.stop_thresh)) {
            r.stopped = true;
            break;
        }
    }
    const T tr = r.stopped ? T(0) : trans;
    for (int ch = 0; ch < 3; ++ch) r.rgb[ch] += tr * bg[ch];
    return r;
}

// Backward of one ray from its cached samples, given dL/dC (gout).
// The rows a thread has written this step: its buffers are zeroed and summed
// only there, so a step costs O(touched voxels), not O(all voxels).
struct Touched {
    uint8_t* mark;
    std::vector<int64_t> rows;
    inline void add(int64_t r) {
        if (!mark[r]) {
            mark[r] = 1;
            rows.push_back(r);
        }
    }
};

template <typename T>
inline void backward_cached(const std::vector<CachedSample<T>>& cache, const Opts& op, const T* d, const RayResult<T>& fwd, const T* gout,
                            T lambda_sparsity, T beta_grad, T* gden, T* gsh, Touched& touched) {
    T Y[SH_DIM];
    sh_basis(d, Y);
    const T delta = T(op.delta);
    T accum = fwd.rgb[0] * gout[0] + fwd.rgb[1] * gout[1] + fwd.rgb[2] * gout[2] + beta_grad;
    T trans = 1;
    int64_t last_base = -1;
    for (const CachedSample<T>& s : cache) {
        // Consecutive samples in one cell share its corners: mark them once.
        if (s.base != last_base) {
            for (int c = 0; c < 8; ++c)
                if (s.rows[c] >= 0) touched.add(s.rows[c]);
            last_base = s.base;
        }
        const T a = s.sigma * delta;
        const T e = std::exp(-a);
        const T weight = trans * (T(1) - e);
        trans *= e;
        T total = 0;
        T gcol[3];
        for (int ch = 0; ch < 3; ++ch) {
            const bool pos = s.v[ch] > T(0);
            total += (pos ? s.v[ch] : T(0)) * gout[ch];
            gcol[ch] = pos ? weight * gout[ch] : T(0);
        }
        accum -= weight * total;
        T gsig = delta * (total * trans - accum);
        if (lambda_sparsity != T(0)) gsig += lambda_sparsity * (T(4) * s.sigma / (T(1) + T(2) * s.sigma * s.sigma));
        T gy[SH_CH];
        for (int ch = 0; ch < 3; ++ch)
            for (int j = 0; j < SH_DIM; ++j) gy[ch * SH_DIM + j] = gcol[ch] * Y[j];
        for (int c = 0; c < 8; ++c) {
            if (s.rows[c] < 0) continue;
            const int64_t row = s.rows[c];
            const T wc = s.w[c];
            gden[row] += wc * gsig;
            T* dst = gsh + row * SH_CH;
            for (int q = 0; q < SH_CH; ++q) dst[q] += wc * gy[q];
        }
    }
}

template <typename T>
Grid<T> make_grid(const torch::Tensor& links, const torch::Tensor& density, const torch::Tensor& sh, const torch::Tensor& cells,
                  const torch::Tensor& blocks, int64_t block) {
    Grid<T> g;
    g.links = links.data_ptr<int32_t>();
    g.density = density.data_ptr<T>();
    g.sh = sh.data_ptr<T>();
    g.cells = cells.data_ptr<uint8_t>();
    g.blocks = blocks.data_ptr<uint8_t>();
    g.R = static_cast<int>(links.size(0));
    g.block = static_cast<int>(block);
    g.nb = static_cast<int>(blocks.size(0));
    return g;
}

void check_inputs(const torch::Tensor& origins, const torch::Tensor& dirs, const torch::Tensor& links, const torch::Tensor& density,
                  const torch::Tensor& sh) {
    TORCH_CHECK(origins.device().is_cpu(), "the fused kernel runs on CPU tensors");
    TORCH_CHECK(origins.is_contiguous() && dirs.is_contiguous() && density.is_contiguous() && sh.is_contiguous() && links.is_contiguous(),
                "inputs must be contiguous");
    TORCH_CHECK(links.scalar_type() == torch::kInt32, "links must be int32");
    TORCH_CHECK(sh.size(1) == SH_CH, "sh must be (N, 27)");
}

// Rays in an order that keeps neighbours in space together: sorted by the
// Morton code of their midpoint inside the grid box on a 32^3 lattice. A
// training batch is random pixels of random views; marching them in that
// order makes every ray's voxels cold in cache, while rays through the same
// region one after the other (both threads sweep the same region at once)
// reuse the SH rows and gradient rows already fetched. Per-ray results do
// not depend on the order; gradient sums do only in rounding, and the order
// is deterministic.
inline uint32_t spread_bits(uint32_t v) {
    v &= 0x3ff;
    v = (v | (v << 16)) & 0x030000FF;
    v = (v | (v << 8)) & 0x0300F00F;
    v = (v | (v << 4)) & 0x030C30C3;
    v = (v | (v << 2)) & 0x09249249;
    return v;
}

template <typename T>
std::vector<int64_t> locality_order(const Grid<T>& g, const T* o, const T* d, int64_t B) {
    std::vector<int64_t> order(B);
    for (int64_t i = 0; i < B; ++i) order[i] = i;
    std::vector<uint32_t> key(B, 0xffffffffu);
    const T scale = T(32) / T(g.R);
    for (int64_t i = 0; i < B; ++i) {
        T tmin, tmax;
        if (!ray_bounds(o + 3 * i, d + 3 * i, g.R, tmin, tmax)) continue;
        const T t = T(0.5) * (tmin + tmax);
        uint32_t c[3];
        for (int k = 0; k < 3; ++k) {
            const T p = std::min(std::max((o[3 * i + k] + t * d[3 * i + k] + T(0.5)) * scale, T(0)), T(31));
            c[k] = static_cast<uint32_t>(p);
        }
        key[i] = (spread_bits(c[0]) << 2) | (spread_bits(c[1]) << 1) | spread_bits(c[2]);
    }
    std::stable_sort(order.begin(), order.end(), [&](int64_t a, int64_t b) { return key[a] < key[b]; });
    return order;
}

template <typename T>
void render_impl(const torch::Tensor& origins, const torch::Tensor& dirs, const torch::Tensor& background, const Grid<T>& g, const Opts& op,
                 torch::Tensor& rgb, torch::Tensor& log_t, torch::Tensor& depth, torch::Tensor& counts, int64_t n_threads) {
    const int64_t B = origins.size(0);
    const T* o = origins.data_ptr<T>();
    const T* d = dirs.data_ptr<T>();
    const T* bg = background.data_ptr<T>();
    T* out = rgb.data_ptr<T>();
    T* lt = log_t.data_ptr<T>();
    T* dp = depth.data_ptr<T>();
    const T step = T(op.step);
    int64_t in_box = 0, evaluated = 0;
    const std::vector<int64_t> order = locality_order(g, o, d, B);
#pragma omp parallel for schedule(static, 16) num_threads(n_threads) reduction(+ : in_box, evaluated)
    for (int64_t ii = 0; ii < B; ++ii) {
        const int64_t i = order[ii];
        T tmin, tmax;
        if (!ray_bounds(o + 3 * i, d + 3 * i, g.R, tmin, tmax)) {
            for (int c = 0; c < 3; ++c) out[3 * i + c] = bg[3 * i + c];
            lt[i] = 0;
            dp[i] = 0;
            continue;
        }
        in_box += static_cast<int64_t>(std::floor((tmax - tmin) / step)) + 1;
        const RayResult<T> r = march_forward(g, op, o + 3 * i, d + 3 * i, bg + 3 * i, tmin, tmax);
        for (int c = 0; c < 3; ++c) out[3 * i + c] = r.rgb[c];
        lt[i] = r.log_t;
        dp[i] = r.depth;
        evaluated += r.evaluated;
    }
    counts[0] = in_box;
    counts[1] = evaluated;
}

template <typename T>
void forward_backward_impl(const torch::Tensor& origins, const torch::Tensor& dirs, const torch::Tensor& background, const torch::Tensor& target,
                           int64_t mode, const Grid<T>& g, const Opts& op, torch::Tensor& grad_density, torch::Tensor& grad_sh,
                           torch::Tensor& workspace, torch::Tensor& marks, const torch::Tensor& prev_rows, double lambda_sparsity,
                           double lambda_beta, int64_t n_threads, torch::Tensor& rgb, torch::Tensor& stats, std::vector<int64_t>& rows_out) {
    const int64_t B = origins.size(0);
    const int64_t N = grad_density.size(0);
    const T* o = origins.data_ptr<T>();
    const T* d = dirs.data_ptr<T>();
    const T* bg = background.data_ptr<T>();
    const T* tg = target.data_ptr<T>();
    T* out = rgb.data_ptr<T>();
    T* gd0 = grad_density.data_ptr<T>();
    T* gs0 = grad_sh.data_ptr<T>();
    T* ws = workspace.data_ptr<T>();
    uint8_t* mk = marks.data_ptr<uint8_t>();
    const int64_t* prev = prev_rows.data_ptr<int64_t>();
    const int64_t n_prev = prev_rows.numel();
    const int64_t stride = N * (SH_CH + 1);
    // The outputs hold last step's rows: clear exactly those.
#pragma omp parallel for schedule(static) num_threads(n_threads)
    for (int64_t k = 0; k < n_prev; ++k) {
        const int64_t r = prev[k];
        gd0[r] = 0;
        std::memset(gs0 + r * SH_CH, 0, sizeof(T) * SH_CH);
    }
    const T step = T(op.step);
    const T norm = T(2) / T(3 * std::max<int64_t>(B, 1));
    const T beta_scale = T(lambda_beta) / T(std::max<int64_t>(B, 1));
    double sse = 0;
    int64_t in_box = 0, evaluated = 0;
    std::vector<std::vector<int64_t>> thread_rows(n_threads);
    int used_threads = 1;
    const std::vector<int64_t> order = locality_order(g, o, d, B);
#pragma omp parallel num_threads(n_threads) reduction(+ : sse, in_box, evaluated)
    {
        const int tid = omp_get_thread_num();
#pragma omp single
        used_threads = omp_get_num_threads();
        T* gden = ws + tid * stride;  // zero on entry (an invariant kept below)
        T* gsh = gden + N;
        Touched touched{mk + tid * N, {}};
        touched.rows.reserve(1 << 16);
        std::vector<CachedSample<T>> cache;
        cache.reserve(256);
#pragma omp for schedule(static, 4)
        for (int64_t ii = 0; ii < B; ++ii) {
            const int64_t i = order[ii];
            T tmin, tmax;
            const bool hit = ray_bounds(o + 3 * i, d + 3 * i, g.R, tmin, tmax);
            RayResult<T> r{{bg[3 * i], bg[3 * i + 1], bg[3 * i + 2]}, 0, 0, false, 0};
            cache.clear();
            if (hit) {
                in_box += static_cast<int64_t>(std::floor((tmax - tmin) / step)) + 1;
                r = march_forward(g, op, o + 3 * i, d + 3 * i, bg + 3 * i, tmin, tmax, &cache);
                evaluated += r.evaluated;
            }
            T gout[3];
            for (int c = 0; c < 3; ++c) {
                out[3 * i + c] = r.rgb[c];
                if (mode == 0) {
                    const T e = r.rgb[c] - tg[3 * i + c];
                    sse += double(e) * double(e);
                    gout[c] = e * norm;
                } else {
                    gout[c] = tg[3 * i + c];
                }
            }
            if (!hit) continue;
            T beta_grad = 0;
            if (beta_scale != T(0)) {
                const T tr = std::exp(r.log_t);  // d/dlogT of log T + log(1 - T + 1e-3)
                beta_grad = beta_scale * (T(1) - tr / (T(1) - tr + T(1e-3)));
            }
            backward_cached(cache, op, d + 3 * i, r, gout, T(lambda_sparsity), beta_grad, gden, gsh, touched);
        }
        thread_rows[tid] = std::move(touched.rows);
    }
    // Sum each thread's rows into the outputs, thread by thread (reproducible),
    // and restore the zero invariant of the thread buffers and marks.
    for (int t = 0; t < used_threads; ++t) {
        const std::vector<int64_t>& rows = thread_rows[t];
        T* wd = ws + t * stride;
        T* wsh = wd + N;
        uint8_t* m = mk + t * N;
        const int64_t n = static_cast<int64_t>(rows.size());
#pragma omp parallel for schedule(static) num_threads(n_threads)
        for (int64_t k = 0; k < n; ++k) {
            const int64_t r = rows[k];
            gd0[r] += wd[r];
            wd[r] = 0;
            T* src = wsh + r * SH_CH;
            T* dst = gs0 + r * SH_CH;
            for (int q = 0; q < SH_CH; ++q) {
                dst[q] += src[q];
                src[q] = 0;
            }
            m[r] = 0;
        }
    }
    uint8_t* gmark = mk + n_threads * N;
    for (int t = 0; t < used_threads; ++t)
        for (int64_t r : thread_rows[t])
            if (!gmark[r]) {
                gmark[r] = 1;
                rows_out.push_back(r);
            }
    for (int64_t r : rows_out) gmark[r] = 0;
    stats[0] = sse;
    stats[1] = static_cast<double>(in_box);
    stats[2] = static_cast<double>(evaluated);
}

}  // namespace

// Forward rendering: rgb (B,3), log transmittance (B,), expected t (B,), counts [in_box, evaluated].
std::vector<torch::Tensor> render(torch::Tensor origins, torch::Tensor dirs, torch::Tensor background, torch::Tensor links, torch::Tensor density,
                                  torch::Tensor sh, torch::Tensor cells, torch::Tensor blocks, int64_t block, double delta, double step,
                                  double sigma_thresh, double stop_thresh, int64_t n_threads) {
    check_inputs(origins, dirs, links, density, sh);
    const int64_t B = origins.size(0);
    auto rgb = torch::empty({B, 3}, origins.options());
    auto log_t = torch::empty({B}, origins.options());
    auto depth = torch::empty({B}, origins.options());
    auto counts = torch::zeros({2}, torch::dtype(torch::kInt64));
    const Opts op{delta, step, sigma_thresh, stop_thresh};
    AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "plenoxel_render", [&] {
        const Grid<scalar_t> g = make_grid<scalar_t>(links, density, sh, cells, blocks, block);
        render_impl<scalar_t>(origins, dirs, background, g, op, rgb, log_t, depth, counts, n_threads);
    });
    return {rgb, log_t, depth, counts};
}

// Forward + backward. With mode 0, `target` holds target colours and the loss
// is the mean squared error (gradient 2 (C - target) / (3 B)); with mode 1 it
// holds dL/dC. Gradients land in grad_density (N) and grad_sh (N, 27), which
// must be zero except on `prev_rows` (cleared first); workspace (threads, N*28)
// and marks (threads + 1, N) uint8 are scratch that must start zeroed and are
// left zeroed. Returns rgb, stats [sum of squared errors, samples in box,
// samples evaluated] and the rows written (each once).
std::vector<torch::Tensor> forward_backward(torch::Tensor origins, torch::Tensor dirs, torch::Tensor background, torch::Tensor target,
                                            int64_t mode, torch::Tensor links, torch::Tensor density, torch::Tensor sh, torch::Tensor cells,
                                            torch::Tensor blocks, int64_t block, torch::Tensor grad_density, torch::Tensor grad_sh,
                                            torch::Tensor workspace, torch::Tensor marks, torch::Tensor prev_rows, double delta, double step,
                                            double sigma_thresh, double stop_thresh, double lambda_sparsity, double lambda_beta,
                                            int64_t n_threads) {
    check_inputs(origins, dirs, links, density, sh);
    TORCH_CHECK(grad_density.is_contiguous() && grad_sh.is_contiguous() && workspace.is_contiguous() && marks.is_contiguous(),
                "gradient buffers must be contiguous");
    const int64_t N = density.size(0);
    TORCH_CHECK(workspace.numel() >= n_threads * N * (SH_CH + 1), "workspace too small for the thread count");
    TORCH_CHECK(marks.numel() >= (n_threads + 1) * N && marks.scalar_type() == torch::kUInt8, "marks must be (threads + 1, N) uint8");
    TORCH_CHECK(prev_rows.scalar_type() == torch::kInt64 && prev_rows.is_contiguous(), "prev_rows must be contiguous int64");
    auto rgb = torch::empty({origins.size(0), 3}, origins.options());
    auto stats = torch::zeros({3}, torch::dtype(torch::kFloat64));
    std::vector<int64_t> rows;
    const Opts op{delta, step, sigma_thresh, stop_thresh};
    AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "plenoxel_forward_backward", [&] {
        const Grid<scalar_t> g = make_grid<scalar_t>(links, density, sh, cells, blocks, block);
        forward_backward_impl<scalar_t>(origins, dirs, background, target, mode, g, op, grad_density, grad_sh, workspace, marks, prev_rows,
                                        lambda_sparsity, lambda_beta, n_threads, rgb, stats, rows);
    });
    auto rows_t = torch::from_blob(rows.data(), {static_cast<int64_t>(rows.size())}, torch::dtype(torch::kInt64)).clone();
    return {rgb, stats, rows_t};
}

namespace {
template <typename T>
int64_t rmsprop_impl(T* p, const T* g, T* a, T* ps, const T* gs, T* as, int64_t N, double lr_density, double lr_sh, double beta, double eps,
                     int64_t n_threads) {
    const T b = T(beta), ib = T(1) - T(beta), e = T(eps), ld = T(lr_density), ls = T(lr_sh);
    int64_t count = 0;
#pragma omp parallel for schedule(static, 1024) num_threads(n_threads) reduction(+ : count)
    for (int64_t i = 0; i < N; ++i) {
        const T* gr = gs + i * SH_CH;
        bool touched = g[i] != T(0);
        for (int q = 0; q < SH_CH && !touched; ++q) touched = gr[q] != T(0);
        if (!touched) continue;
        ++count;
        a[i] = b * a[i] + ib * g[i] * g[i];
        p[i] -= ld * g[i] / (std::sqrt(a[i]) + e);
        T* ar = as + i * SH_CH;
        T* pr = ps + i * SH_CH;
        for (int q = 0; q < SH_CH; ++q) {
            ar[q] = b * ar[q] + ib * gr[q] * gr[q];
            pr[q] -= ls * gr[q] / (std::sqrt(ar[q]) + e);
        }
    }
    return count;
}
template <typename T>
void rmsprop_rows_impl(const int64_t* rr, int64_t n, T* p, const T* g, T* a, T* ps, const T* gs, T* as, double lr_density, double lr_sh,
                       double beta, double eps, int64_t n_threads) {
    const T b = T(beta), ib = T(1) - T(beta), e = T(eps), ld = T(lr_density), ls = T(lr_sh);
#pragma omp parallel for schedule(static, 256) num_threads(n_threads)
    for (int64_t k = 0; k < n; ++k) {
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
}  // namespace

// RMSProp on the voxels a step touched (any non-zero density or SH gradient),
// both parameter groups in one pass (svox2 updates only touched voxels too):
//   avg = beta * avg + (1 - beta) * g^2;  p -= lr * g / (sqrt(avg) + eps).
// Returns how many voxels were updated.
int64_t rmsprop_touched(torch::Tensor density, torch::Tensor grad_density, torch::Tensor avg_density, torch::Tensor sh, torch::Tensor grad_sh,
                        torch::Tensor avg_sh, double lr_density, double lr_sh, double beta, double eps, int64_t n_threads) {
    TORCH_CHECK(density.is_contiguous() && grad_density.is_contiguous() && avg_density.is_contiguous() && sh.is_contiguous() &&
                    grad_sh.is_contiguous() && avg_sh.is_contiguous(),
                "rmsprop_touched needs contiguous tensors");
    int64_t updated = 0;
    AT_DISPATCH_FLOATING_TYPES(density.scalar_type(), "rmsprop_touched", [&] {
        updated = rmsprop_impl<scalar_t>(density.data_ptr<scalar_t>(), grad_density.data_ptr<scalar_t>(), avg_density.data_ptr<scalar_t>(),
                                         sh.data_ptr<scalar_t>(), grad_sh.data_ptr<scalar_t>(), avg_sh.data_ptr<scalar_t>(), density.size(0),
                                         lr_density, lr_sh, beta, eps, n_threads);
    });
    return updated;
}

// RMSProp on the given rows (each once) of both groups.
int64_t rmsprop_rows(torch::Tensor rows, torch::Tensor density, torch::Tensor grad_density, torch::Tensor avg_density, torch::Tensor sh,
                     torch::Tensor grad_sh, torch::Tensor avg_sh, double lr_density, double lr_sh, double beta, double eps, int64_t n_threads) {
    TORCH_CHECK(rows.scalar_type() == torch::kInt64 && rows.is_contiguous(), "rows must be contiguous int64");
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
        rmsprop_rows_impl<T>(rr, n, p, g, a, ps, gs, as, lr_density, lr_sh, beta, eps, n_threads);
    });
    return n;
}

namespace {
// svox2's sparse TV on one set of channels (see radiance/losses.py): for each
// base row b and channel ch, forward differences d_a = v[n_a] - v[b] to the
// +x/+y/+z neighbours n_a (0 where empty or outside), r = sqrt(1e-9 + sum d_a^2),
// and with k = scale * weight / r: grad[n_a] += k d_a, grad[b] -= k sum d_a.
// Single-threaded: a step draws a few thousand rows, and repeats must add up.
template <typename T>
void tv_channels(const int32_t* links, const int64_t* coords, int64_t R, const int64_t* base, int64_t m, const T* v, T* grad, int C,
                 T k_scale) {
    std::vector<T> d(3 * C);
    for (int64_t i = 0; i < m; ++i) {
        const int64_t b = base[i];
        const int64_t* c = coords + 3 * b;
        int64_t nbr[3];
        for (int a = 0; a < 3; ++a) {
            int64_t q[3] = {c[0], c[1], c[2]};
            q[a] += 1;
            nbr[a] = q[a] < R ? links[(q[0] * R + q[1]) * R + q[2]] : -1;
        }
        const T* v0 = v + b * C;
        for (int a = 0; a < 3; ++a)
            for (int ch = 0; ch < C; ++ch) d[a * C + ch] = (nbr[a] >= 0 ? v[nbr[a] * C + ch] : T(0)) - v0[ch];
        T* g0 = grad + b * C;
        for (int ch = 0; ch < C; ++ch) {
            const T d0 = d[ch], d1 = d[C + ch], d2 = d[2 * C + ch];
            const T k = k_scale / std::sqrt(T(1e-9) + d0 * d0 + d1 * d1 + d2 * d2);
            g0[ch] -= k * (d0 + d1 + d2);
            for (int a = 0; a < 3; ++a)
                if (nbr[a] >= 0) grad[nbr[a] * C + ch] += k * d[a * C + ch];
        }
    }
}
}  // namespace

// The TV gradients of density and SH on the same base rows, added into
// grad_density (N) and grad_sh (N, 27): each group's `weight * scale`
// (scale = (R / 256) / norm). Returns the rows written (base rows and their
// present neighbours, with repeats), as losses.add_tv_grad_ does.
torch::Tensor tv_grad(torch::Tensor links, torch::Tensor coords, torch::Tensor base, torch::Tensor density, torch::Tensor sh,
                      torch::Tensor grad_density, torch::Tensor grad_sh, double scale_density, double scale_sh) {
    TORCH_CHECK(links.dim() == 3 && links.scalar_type() == torch::kInt32 && links.is_contiguous(), "links must be a contiguous (R, R, R) int32 grid");
    const int64_t R = links.size(0);
    const int64_t N = density.numel();
    TORCH_CHECK(coords.scalar_type() == torch::kInt64 && coords.is_contiguous() && coords.dim() == 2 && coords.size(0) == N && coords.size(1) == 3,
                "coords must be contiguous (N, 3) int64, one row per voxel");
    TORCH_CHECK(base.scalar_type() == torch::kInt64 && base.is_contiguous() && base.dim() == 1, "base rows must be contiguous int64 (M,)");
    TORCH_CHECK(sh.dim() == 2 && sh.size(0) == N && sh.size(1) == SH_CH && grad_sh.sizes() == sh.sizes() && grad_density.numel() == N,
                "density (N,), sh (N, 27) and their gradients must match");
    TORCH_CHECK(density.is_contiguous() && sh.is_contiguous() && grad_density.is_contiguous() && grad_sh.is_contiguous(), "inputs must be contiguous");
    TORCH_CHECK(sh.scalar_type() == density.scalar_type() && grad_density.scalar_type() == density.scalar_type() &&
                    grad_sh.scalar_type() == density.scalar_type(),
                "density, sh and gradients must share one dtype");
    const int64_t m = base.numel();
    const int64_t* bp = base.data_ptr<int64_t>();
    if (m > 0) {
        const auto mm = std::minmax_element(bp, bp + m);
        TORCH_CHECK(*mm.first >= 0 && *mm.second < N, "base rows must lie in [0, N)");
    }
    const int32_t* lk = links.data_ptr<int32_t>();
    const int64_t* cp = coords.data_ptr<int64_t>();
    AT_DISPATCH_FLOATING_TYPES(density.scalar_type(), "tv_grad", [&] {
        using T = scalar_t;
        if (scale_density != 0)
            tv_channels<T>(lk, cp, R, bp, m, density.data_ptr<T>(), grad_density.data_ptr<T>(), 1, T(scale_density));
        if (scale_sh != 0) tv_channels<T>(lk, cp, R, bp, m, sh.data_ptr<T>(), grad_sh.data_ptr<T>(), SH_CH, T(scale_sh));
    });
    std::vector<int64_t> rows(bp, bp + m);
    for (int64_t i = 0; i < m; ++i) {
        const int64_t* c = cp + 3 * bp[i];
        for (int a = 0; a < 3; ++a) {
            int64_t q[3] = {c[0], c[1], c[2]};
            q[a] += 1;
            if (q[a] < R) {
                const int32_t n = lk[(q[0] * R + q[1]) * R + q[2]];
                if (n >= 0) rows.push_back(n);
            }
        }
    }
    return torch::from_blob(rows.data(), {static_cast<int64_t>(rows.size())}, torch::dtype(torch::kInt64)).clone();
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("tv_grad", &tv_grad, "svox2 sparse TV gradients of density and SH on given rows (CPU)");
    m.def("rmsprop_rows", &rmsprop_rows, "RMSProp on given voxel rows (CPU)");
    m.def("rmsprop_touched", &rmsprop_touched, "RMSProp on touched voxels (CPU)");
    m.def("render", &render, "Plenoxel forward rendering (CPU)");
    m.def("forward_backward", &forward_backward, "Plenoxel fused forward + backward (CPU)");
}
