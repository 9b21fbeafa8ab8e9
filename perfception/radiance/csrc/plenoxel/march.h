// The shared ray march of the fused CPU Plenoxel kernel: grid view, sample
// lattice, empty-space skipping, the forward march (with the per-sample
// cache the backward uses) and the ray order. Included by plenoxel_cpu.cpp.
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

#pragma once

#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace plenoxel {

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
    int64_t N;           // rows in density / sh
    int* bad_link;       // set when links hold a row outside [-1, N)
};

// Every scalar option of a call (pybind class `Options`): the sample
// spacing `step` in voxels and `delta`, its length in the units density is
// per; thresholds; the block edge of the occupancy pyramid; threads; the
// sparsity and beta loss weights (training step only).
struct Options {
    double delta = 0, step = 0.5, sigma_thresh = 1e-10, stop_thresh = 1e-7;
    int64_t block = 8, threads = 1;
    double lambda_sparsity = 0, lambda_beta = 0;
    double near_clip = 0;  // samples start at near_clip x the ray origin's distance to the grid centre
};

// svox2's bounds: the slab test against [-0.5, R-0.5], clipped to t >= 0.
template <typename T>
inline bool ray_bounds(const T* o, const T* d, int R, T& tmin, T& tmax, double near_clip = 0) {
    const T lo = T(-0.5), hi = T(R) - T(0.5);
    // The near clip: t >= near_clip x the origin's distance to the grid's centre.
    tmin = T(0);
    if (near_clip > 0) {
        const T c = T(0.5) * T(R - 1);
        const T dx = o[0] - c, dy = o[1] - c, dz = o[2] - c;
        tmin = T(near_clip) * std::sqrt(dx * dx + dy * dy + dz * dz);
    }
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
            if (rows[c] >= g.N || rows[c] < -1) {  // never read outside the data arrays
                *g.bad_link = 1;
                rows[c] = -1;
            }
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
inline RayResult<T> march_forward(const Grid<T>& g, const Options& op, const T* o, const T* d, const T* bg, T tmin, T tmax,
                                  std::vector<CachedSample<T>>* cache = nullptr, const T* view_dir = nullptr, T step_scale = T(1)) {
    // view_dir and step_scale: a box grid's (GridRays.view_dirs, .step_scale);
    // a cube reads the SH at the grid direction and steps op.delta long.
    RayResult<T> r{{0, 0, 0}, 0, 0, false, 0};
    T Y[SH_DIM];
    sh_basis(view_dir != nullptr ? view_dir : d, Y);
    const T step = T(op.step), delta = T(op.delta) * step_scale;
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


// The tensors of a grid as one argument (pybind class `GridTensors`).
struct GridTensors {
    torch::Tensor links, density, sh, cells, blocks;
};

// Shapes, dtypes and devices of a grid and a ray batch, checked before any
// pointer is taken; links' values are checked where they are read.
inline void check_grid(const GridTensors& t, const Options& op) {
    TORCH_CHECK(t.links.defined() && t.density.defined() && t.sh.defined() && t.cells.defined() && t.blocks.defined(), "every grid tensor must be set");
    for (const torch::Tensor* x : {&t.links, &t.density, &t.sh, &t.cells, &t.blocks})
        TORCH_CHECK(x->device().is_cpu() && x->is_contiguous(), "the fused kernel takes contiguous CPU tensors");
    TORCH_CHECK(t.links.dim() == 3 && t.links.size(0) == t.links.size(1) && t.links.size(1) == t.links.size(2) && t.links.size(0) >= 2 &&
                    t.links.scalar_type() == torch::kInt32,
                "links must be a cubic (R, R, R) int32 grid with R >= 2, got ", t.links.sizes(), " ", t.links.scalar_type());
    const int64_t R = t.links.size(0), N = t.density.numel();
    TORCH_CHECK(t.density.dim() == 1 && (t.density.scalar_type() == torch::kFloat32 || t.density.scalar_type() == torch::kFloat64),
                "density must be (N,) float32 or float64");
    TORCH_CHECK(t.sh.dim() == 2 && t.sh.size(0) == N && t.sh.size(1) == SH_CH && t.sh.scalar_type() == t.density.scalar_type(),
                "sh must be (N, 27) of density's dtype, got ", t.sh.sizes());
    TORCH_CHECK(t.cells.dim() == 3 && t.cells.size(0) == R - 1 && t.cells.size(1) == R - 1 && t.cells.size(2) == R - 1 && t.cells.scalar_type() == torch::kUInt8,
                "cells must be (R-1)^3 uint8, got ", t.cells.sizes());
    TORCH_CHECK(op.block >= 1, "block must be positive");
    const int64_t nb = (R - 1 + op.block - 1) / op.block;
    TORCH_CHECK(t.blocks.dim() == 3 && t.blocks.size(0) == nb && t.blocks.size(1) == nb && t.blocks.size(2) == nb && t.blocks.scalar_type() == torch::kUInt8,
                "blocks must be (ceil((R-1)/block))^3 = ", nb, "^3 uint8, got ", t.blocks.sizes());
    TORCH_CHECK(op.threads >= 1, "threads must be positive");
}

inline void check_rows3(const torch::Tensor& x, int64_t B, const torch::Tensor& like, const char* what) {
    TORCH_CHECK(x.dim() == 2 && x.size(0) == B && x.size(1) == 3, what, " must be (B, 3) with B = ", B, ", got ", x.sizes());
    TORCH_CHECK(x.scalar_type() == like.scalar_type() && x.device().is_cpu() && x.is_contiguous(), what, " must be contiguous CPU tensors of density's dtype");
}

inline void check_rays(const torch::Tensor& origins, const torch::Tensor& dirs, const torch::Tensor& background, const GridTensors& t) {
    TORCH_CHECK(origins.dim() == 2, "origins must be (B, 3), got ", origins.sizes());
    const int64_t B = origins.size(0);
    check_rows3(origins, B, t.density, "origins");
    check_rows3(dirs, B, t.density, "dirs");
    check_rows3(background, B, t.density, "background");
}

// Rows given from Python (int64, contiguous, each in [0, N)).
inline void check_row_list(const torch::Tensor& rows, int64_t N, const char* what) {
    TORCH_CHECK(rows.scalar_type() == torch::kInt64 && rows.dim() == 1 && rows.is_contiguous() && rows.device().is_cpu(), what, " must be a contiguous (M,) int64 CPU tensor");
    if (rows.numel() == 0) return;
    const int64_t* r = rows.data_ptr<int64_t>();
    const auto mm = std::minmax_element(r, r + rows.numel());
    TORCH_CHECK(*mm.first >= 0 && *mm.second < N, what, " must lie in [0, N) = [0, ", N, "), got [", *mm.first, ", ", *mm.second, "]");
}

template <typename T>
Grid<T> make_grid(const GridTensors& t, const Options& op, int* bad_link) {
    Grid<T> g;
    g.links = t.links.data_ptr<int32_t>();
    g.density = t.density.data_ptr<T>();
    g.sh = t.sh.data_ptr<T>();
    g.cells = t.cells.data_ptr<uint8_t>();
    g.blocks = t.blocks.data_ptr<uint8_t>();
    g.R = static_cast<int>(t.links.size(0));
    g.block = static_cast<int>(op.block);
    g.nb = static_cast<int>(t.blocks.size(0));
    g.N = t.density.numel();
    g.bad_link = bad_link;
    return g;
}

inline void check_links_read(int bad_link) {
    TORCH_CHECK(bad_link == 0, "links hold rows outside [-1, N): the grid's links and data arrays do not belong together");
}

}  // namespace plenoxel
