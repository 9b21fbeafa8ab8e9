// Fused CPU gather - GEMM - scatter for sparse convolution (OpenMP).
//
// Computes what perfception/learn/sparse/conv.py's PyTorch path computes,
// from a neighbour table instead of per-offset pair lists: table[r, k] is the
// input row feeding output row r through W[k] (-1 where none, the identity
// offset included), so
//     y[r]  = sum_k x[table[r, k]] @ W[k]
//     gW[k] = sum_r x[table[r, k]]^T g[r]
// and the input gradient is the first line on the transposed map's table
// with W[k]^T.  Threads own output rows, so there are no atomics; nothing is
// gathered into temporary blocks and nothing is scattered afterwards (the
// PyTorch path's index_select / index_add_ traffic, once per offset, was
// where its time went: the features are read about once here).
//
// The micro-kernels take R pairs at once and a tile of 2 vectors of output
// channels, keeping R x 2 accumulators in registers over the C_in loop, so
// each weight row loaded is used R times.
//
// float32 and float64; any channel counts (tiles of 2 vectors, then 1 vector,
// then scalars).  Results differ from the PyTorch path only by the order of
// floating-point sums; for a given thread count a run is reproducible.

#pragma once

#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cstdint>
#include <climits>
#include <cmath>
#include <type_traits>
#include <vector>

namespace {

#if defined(__AVX512F__)
constexpr int VBYTES = 64;
#else
constexpr int VBYTES = 32;
#endif

template <typename T>
struct Vec {
    // aligned(sizeof(T)) lets a vector be loaded from any row position.
    typedef T type __attribute__((vector_size(VBYTES), aligned(sizeof(T))));
    static constexpr int lanes = VBYTES / sizeof(T);
};

// y[out[p]] += x[in[p]] @ W for R pairs, output channels [c0, c0 + NV*L).
template <typename T, int R, int NV>
inline void tile_rows(const T* x, T* y, const T* W, const int64_t* in, const int64_t* out, int64_t cin, int64_t cout,
                      int64_t c0) {
    using V = typename Vec<T>::type;
    constexpr int L = Vec<T>::lanes;
    const T* xr[R];
    V* yr[R];
    V acc[R][NV];
    for (int r = 0; r < R; ++r) {
        xr[r] = x + in[r] * cin;
        yr[r] = reinterpret_cast<V*>(y + out[r] * cout + c0);
        for (int v = 0; v < NV; ++v) acc[r][v] = yr[r][v];
    }
    const T* w = W + c0;
    for (int64_t ci = 0; ci < cin; ++ci, w += cout) {
        V wv[NV];
        for (int v = 0; v < NV; ++v) wv[v] = *reinterpret_cast<const V*>(w + v * L);
        for (int r = 0; r < R; ++r) {
            const T a = xr[r][ci];
            for (int v = 0; v < NV; ++v) acc[r][v] += a * wv[v];
        }
    }
    for (int r = 0; r < R; ++r)
        for (int v = 0; v < NV; ++v) yr[r][v] = acc[r][v];
}

template <typename T, int R>
inline void pairs_rows(const T* x, T* y, const T* W, const int64_t* in, const int64_t* out, int64_t cin, int64_t cout) {
    constexpr int L = Vec<T>::lanes;
    int64_t c0 = 0;
    for (; c0 + 2 * L <= cout; c0 += 2 * L) tile_rows<T, R, 2>(x, y, W, in, out, cin, cout, c0);
    for (; c0 + L <= cout; c0 += L) tile_rows<T, R, 1>(x, y, W, in, out, cin, cout, c0);
    for (; c0 < cout; ++c0)
        for (int r = 0; r < R; ++r) {
            const T* xr = x + in[r] * cin;
            T s = 0;
            for (int64_t ci = 0; ci < cin; ++ci) s += xr[ci] * W[ci * cout + c0];
            y[out[r] * cout + c0] += s;
        }
}

// gW[ci0 .. ci0+R) x [c0, c0 + NV*L) += sum over pairs p of x[in[p], ci] g[out[p], c].
template <typename T, int R, int NV>
inline void tile_weight(const T* x, const T* g, T* gw, const int64_t* in, const int64_t* out, int64_t n, int64_t cin,
                        int64_t cout, int64_t ci0, int64_t c0) {
    using V = typename Vec<T>::type;
    constexpr int L = Vec<T>::lanes;
    V acc[R][NV];
    for (int r = 0; r < R; ++r)
        for (int v = 0; v < NV; ++v) acc[r][v] = *reinterpret_cast<V*>(gw + (ci0 + r) * cout + c0 + v * L);
    for (int64_t p = 0; p < n; ++p) {
        const T* xr = x + in[p] * cin + ci0;
        const V* gr = reinterpret_cast<const V*>(g + out[p] * cout + c0);
        V gv[NV];
        for (int v = 0; v < NV; ++v) gv[v] = gr[v];
        for (int r = 0; r < R; ++r) {
            const T a = xr[r];
            for (int v = 0; v < NV; ++v) acc[r][v] += a * gv[v];
        }
    }
    for (int r = 0; r < R; ++r)
        for (int v = 0; v < NV; ++v) *reinterpret_cast<V*>(gw + (ci0 + r) * cout + c0 + v * L) = acc[r][v];
}

// Rows per micro-tile: R x 2 vector accumulators, plus 2 weight vectors and a
// broadcast, must stay in registers (32 with AVX-512, 16 with AVX2). Measured
// on AVX-512 at 32-256 channels: R = 8 gives 160-180 GF/s on 2 cores,
// R = 4 140-165, R = 2 85-135.  On AVX2 (Zen 3, one thread, 110k voxels,
// 96 -> 96 channels) R = 6 (the 6 x 16 tile of BLIS's AVX2 kernels, 12 of
// the 16 registers) gives 67 GF/s forward against 47 for R = 4.
#if defined(__AVX512F__)
constexpr int RF = 8;  // pairs per forward micro-tile
constexpr int RW = 8;  // weight-gradient rows (input channels) per micro-tile
#else
constexpr int RF = 6;
constexpr int RW = 6;
#endif

// Calls f(std::integral_constant<int, m>) for the remainder m in [1, M] (nothing
// for 0): a micro-tile's leftover rows run as one shorter tile, not one by one
// (a single row is latency-bound: 2 accumulator chains for 2 FMA pipes).
template <int M, typename F>
inline void tail(int64_t m, F&& f) {
    if constexpr (M > 0) {
        if (m == M) {
            f(std::integral_constant<int, M>{});
            return;
        }
        tail<M - 1>(m, f);
    }
}
// Two loop orders, chosen by which operand is larger:
//
// * rows outer (activations larger than the weights: the fine levels of a
//   network): blocks of output rows, each block's accumulators (BLOCK x
//   C_out) kept in L2 over all offsets; its inputs, being spatial
//   neighbours, are mostly shared with the previous block's.  Features are
//   read about once instead of once per offset.
// * offsets outer (weights larger: the coarse levels, a few hundred rows at
//   256 channels, where all K weight matrices are megabytes): each W[k] is
//   loaded once and used for every row before the next.
constexpr int64_t BLOCK = 128;

inline int nthreads() { return std::max(1, at::get_num_threads()); }

inline bool weights_outer(int64_t K, int64_t cin, int64_t cout, int64_t n_rows) {
    return K * cin * cout > n_rows * (cin + cout);
}

// The rows of block [r0, r1) (at most BLOCK) that have a neighbour at offset
// k, as (input, output) pairs.
inline int64_t block_pairs(const int32_t* table, int64_t K, int64_t k, int64_t r0, int64_t r1, int64_t* in, int64_t* out) {
    int64_t n = 0;
    for (int64_t r = r0; r < r1; ++r) {
        const int32_t j = table[r * K + k];
        if (j >= 0) {
            in[n] = j;
            out[n] = r;
            ++n;
        }
    }
    return n;
}

// y[r0:r1] += the pairs of offset k through Wk.
template <typename T>
inline void conv_block(const T* x, T* y, const T* Wk, const int32_t* table, int64_t K, int64_t k, int64_t r0, int64_t r1,
                       int64_t cin, int64_t cout) {
    int64_t in[BLOCK], out[BLOCK];
    const int64_t n = block_pairs(table, K, k, r0, r1, in, out);
    int64_t p = 0;
    for (; p + RF <= n; p += RF) pairs_rows<T, RF>(x, y, Wk, in + p, out + p, cin, cout);
    tail<RF - 1>(n - p, [&](auto r) { pairs_rows<T, decltype(r)::value>(x, y, Wk, in + p, out + p, cin, cout); });
}

// gk += the pairs of offset k in rows [r0:r1]: x[in]^T g[out].  Output
// channels outer, input channels inner: the pairs' g segments of one column
// tile (n x 2 vectors) stay in L1 while their x rows stream from L2 once per
// column tile (the other order streamed the g rows once per 6 input channels:
// 2.7x the L2 traffic at 96 -> 96).
template <typename T, int NV>
inline void weight_cols(const T* x, const T* g, T* gk, const int64_t* in, const int64_t* out, int64_t n, int64_t cin,
                        int64_t cout, int64_t c0) {
    int64_t ci0 = 0;
    for (; ci0 + RW <= cin; ci0 += RW) tile_weight<T, RW, NV>(x, g, gk, in, out, n, cin, cout, ci0, c0);
    tail<RW - 1>(cin - ci0, [&](auto r) { tile_weight<T, decltype(r)::value, NV>(x, g, gk, in, out, n, cin, cout, ci0, c0); });
}

template <typename T>
inline void weight_block(const T* x, const T* g, T* gk, const int32_t* table, int64_t K, int64_t k, int64_t r0, int64_t r1,
                         int64_t cin, int64_t cout) {
    constexpr int L = Vec<T>::lanes;
    int64_t in[BLOCK], out[BLOCK];
    const int64_t n = block_pairs(table, K, k, r0, r1, in, out);
    if (n == 0) return;
    int64_t c0 = 0;
    for (; c0 + 2 * L <= cout; c0 += 2 * L) weight_cols<T, 2>(x, g, gk, in, out, n, cin, cout, c0);
    for (; c0 + L <= cout; c0 += L) weight_cols<T, 1>(x, g, gk, in, out, n, cin, cout, c0);
    for (; c0 < cout; ++c0)
        for (int64_t ci = 0; ci < cin; ++ci) {
            T s = 0;
            for (int64_t p = 0; p < n; ++p) s += x[in[p] * cin + ci] * g[out[p] * cout + c0];
            gk[ci * cout + c0] += s;
        }
}

template <typename T>
void conv_impl(torch::Tensor y, const torch::Tensor& x, const torch::Tensor& w, const torch::Tensor& table) {
    const int64_t K = w.size(0), cin = w.size(1), cout = w.size(2), n_rows = y.size(0);
    const T* xp = x.data_ptr<T>();
    const T* wp = w.data_ptr<T>();
    const int32_t* tp = table.data_ptr<int32_t>();
    T* yp = y.data_ptr<T>();
    if (weights_outer(K, cin, cout, n_rows)) {
#pragma omp parallel num_threads(nthreads())
        {
            // One contiguous range of rows per thread, all offsets over it in turn.
            const int64_t t = omp_get_thread_num(), nt = omp_get_num_threads();
            const int64_t lo = n_rows * t / nt, hi = n_rows * (t + 1) / nt;
            std::fill(yp + lo * cout, yp + hi * cout, T(0));
            for (int64_t k = 0; k < K; ++k)
                for (int64_t r0 = lo; r0 < hi; r0 += BLOCK)
                    conv_block<T>(xp, yp, wp + k * cin * cout, tp, K, k, r0, std::min(hi, r0 + BLOCK), cin, cout);
        }
        return;
    }
    const int64_t nblocks = (n_rows + BLOCK - 1) / BLOCK;
#pragma omp parallel for num_threads(nthreads()) schedule(dynamic, 1)
    for (int64_t b = 0; b < nblocks; ++b) {
        const int64_t r0 = b * BLOCK, r1 = std::min(n_rows, r0 + BLOCK);
        std::fill(yp + r0 * cout, yp + r1 * cout, T(0));
        for (int64_t k = 0; k < K; ++k) conv_block<T>(xp, yp, wp + k * cin * cout, tp, K, k, r0, r1, cin, cout);
    }
}

template <typename T>
void weight_grad_impl(torch::Tensor gw, const torch::Tensor& x, const torch::Tensor& g, const torch::Tensor& table) {
    const int64_t K = gw.size(0), cin = gw.size(1), cout = gw.size(2), n_rows = g.size(0);
    const T* xp = x.data_ptr<T>();
    const T* gp = g.data_ptr<T>();
    const int32_t* tp = table.data_ptr<int32_t>();
    T* o = gw.data_ptr<T>();
    if (weights_outer(K, cin, cout, n_rows)) {
        // One thread per offset: gW[k] is summed in row order by its own thread.
#pragma omp parallel for num_threads(nthreads()) schedule(dynamic, 1)
        for (int64_t k = 0; k < K; ++k)
            for (int64_t r0 = 0; r0 < n_rows; r0 += BLOCK)
                weight_block<T>(xp, gp, o + k * cin * cout, tp, K, k, r0, std::min(n_rows, r0 + BLOCK), cin, cout);
        return;
    }
    const int64_t nblocks = (n_rows + BLOCK - 1) / BLOCK;
    const int nt = (int)std::max<int64_t>(1, std::min<int64_t>(nthreads(), nblocks));
    const int64_t wsize = K * cin * cout;
    // Each thread sums into its own copy of gW over a fixed (static) share of
    // the blocks; the copies are added in thread order, so a run is
    // reproducible for a given thread count.
    std::vector<std::vector<T>> part(nt);
#pragma omp parallel num_threads(nt)
    {
        std::vector<T>& mine = part[omp_get_thread_num()];
        mine.assign(wsize, T(0));
#pragma omp for schedule(static)
        for (int64_t b = 0; b < nblocks; ++b) {
            const int64_t r0 = b * BLOCK, r1 = std::min(n_rows, r0 + BLOCK);
            for (int64_t k = 0; k < K; ++k) weight_block<T>(xp, gp, mine.data() + k * cin * cout, tp, K, k, r0, r1, cin, cout);
        }
    }
    const int64_t nchunks = (wsize + 4095) / 4096;
#pragma omp parallel for num_threads(nthreads()) schedule(static)
    for (int64_t c = 0; c < nchunks; ++c) {
        const int64_t lo = c * 4096, hi = std::min(wsize, lo + 4096);
        for (int t = 0; t < nt; ++t) {
            const T* src = part[t].data();
            for (int64_t i = lo; i < hi; ++i) o[i] += src[i];
        }
    }
}

}  // namespace
