// Fused CPU gather - GEMM - scatter for sparse convolution (OpenMP).
//
// Mirrors perfception/learn/sparse/conv.py: for each kernel offset k the
// pairs (in_k[j], out_k[j]) add  x[in_k[j]] @ W[k]  to  y[out_k[j]].  Within
// one offset no output row repeats (kernel_map.py guarantees it), so the
// pairs of one offset are split over threads with no atomics and no
// per-thread buffers; offsets follow one another with a barrier.  What this
// saves over the PyTorch path is the gathered (n_k, C_in) block and the
// (n_k, C_out) product block per offset, and index_add_'s scatter: rows
// are read from x and accumulated into y straight from the caches.
//
// The micro-kernel takes R pairs at once and a tile of TW output channels,
// keeping R x TW accumulators in vector registers over the C_in loop, so each
// weight row loaded is used R times.  The weight gradient is the same walk
// with the roles of the operands exchanged: gW[k] += x[in]^T g[out] over the
// pairs of k, accumulated per thread in R x TW register tiles of gW[k].
//
// float32 and float64; any channel counts (tiles of 2 vectors, then 1 vector,
// then scalars).  Results differ from the PyTorch path only by the order of
// floating-point sums.

#include <torch/extension.h>
#include <omp.h>

#include <algorithm>
#include <cstdint>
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

template <typename T, int R>
inline void weight_rows(const T* x, const T* g, T* gw, const int64_t* in, const int64_t* out, int64_t n, int64_t cin,
                        int64_t cout, int64_t ci0) {
    constexpr int L = Vec<T>::lanes;
    int64_t c0 = 0;
    for (; c0 + 2 * L <= cout; c0 += 2 * L) tile_weight<T, R, 2>(x, g, gw, in, out, n, cin, cout, ci0, c0);
    for (; c0 + L <= cout; c0 += L) tile_weight<T, R, 1>(x, g, gw, in, out, n, cin, cout, ci0, c0);
    for (; c0 < cout; ++c0)
        for (int r = 0; r < R; ++r) {
            T s = 0;
            for (int64_t p = 0; p < n; ++p) s += x[in[p] * cin + ci0 + r] * g[out[p] * cout + c0];
            gw[(ci0 + r) * cout + c0] += s;
        }
}

#ifndef RF_
#define RF_ 4
#endif
#ifndef RW_
#define RW_ 4
#endif
constexpr int RF = RF_;          // pairs per forward micro-tile
constexpr int RW = RW_;          // weight-gradient rows (input channels) per micro-tile
constexpr int64_t CHUNK = 64;  // pairs per scheduling unit (forward)
constexpr int64_t WCHUNK = 256;  // pairs per weight-gradient unit: their rows stay in L1/L2

void check_pairs(const torch::Tensor& in_idx, const torch::Tensor& out_idx, const std::vector<int64_t>& offsets,
                 int64_t K) {
    TORCH_CHECK(in_idx.dtype() == torch::kInt64 && out_idx.dtype() == torch::kInt64, "pair indices must be int64");
    TORCH_CHECK(in_idx.is_contiguous() && out_idx.is_contiguous(), "pair indices must be contiguous");
    TORCH_CHECK((int64_t)offsets.size() == K + 1, "offsets must have K + 1 entries");
    TORCH_CHECK(offsets.back() == in_idx.numel() && in_idx.numel() == out_idx.numel(), "offsets do not match the pairs");
}

template <typename T>
void accumulate_impl(torch::Tensor y, const torch::Tensor& x, const torch::Tensor& w, const int64_t* in,
                     const int64_t* out, const std::vector<int64_t>& offsets, int64_t skip) {
    const int64_t K = w.size(0), cin = w.size(1), cout = w.size(2);
    const T* xp = x.data_ptr<T>();
    const T* wp = w.data_ptr<T>();
    T* yp = y.data_ptr<T>();
    const int nthreads = std::max(1, at::get_num_threads());
#pragma omp parallel num_threads(nthreads)
    for (int64_t k = 0; k < K; ++k) {
        const int64_t b = offsets[k], e = offsets[k + 1];
        if (k == skip || e == b) continue;
        const T* Wk = wp + k * cin * cout;
#pragma omp for schedule(static)
        for (int64_t s = b; s < e; s += CHUNK) {
            const int64_t stop = std::min(e, s + CHUNK);
            int64_t p = s;
            for (; p + RF <= stop; p += RF) pairs_rows<T, RF>(xp, yp, Wk, in + p, out + p, cin, cout);
            for (; p < stop; ++p) pairs_rows<T, 1>(xp, yp, Wk, in + p, out + p, cin, cout);
        }
    }
}

template <typename T>
void weight_grad_impl(torch::Tensor gw, const torch::Tensor& x, const torch::Tensor& g, const int64_t* in,
                      const int64_t* out, const std::vector<int64_t>& offsets, int64_t skip) {
    const int64_t K = gw.size(0), cin = gw.size(1), cout = gw.size(2);
    const T* xp = x.data_ptr<T>();
    const T* gp = g.data_ptr<T>();
    // Work units: (offset, chunk of pairs). Each thread sums into its own
    // copy of gW; the copies are added in thread order, so a run is
    // reproducible for a given thread count.
    std::vector<std::pair<int64_t, int64_t>> units;
    for (int64_t k = 0; k < K; ++k)
        if (k != skip)
            for (int64_t s = offsets[k]; s < offsets[k + 1]; s += WCHUNK) units.emplace_back(k, s);
    const int nthreads = std::max(1, std::min<int>(at::get_num_threads(), (int)units.size()));
    const int64_t wsize = K * cin * cout;
    std::vector<std::vector<T>> part(nthreads);
#pragma omp parallel num_threads(nthreads)
    {
        const int t = omp_get_thread_num();
        std::vector<T>& mine = part[t];
        mine.assign(wsize, T(0));
#pragma omp for schedule(dynamic, 4)
        for (int64_t u = 0; u < (int64_t)units.size(); ++u) {
            const int64_t k = units[u].first, s = units[u].second;
            const int64_t n = std::min(offsets[k + 1], s + WCHUNK) - s;
            T* gk = mine.data() + k * cin * cout;
            int64_t ci0 = 0;
            for (; ci0 + RW <= cin; ci0 += RW) weight_rows<T, RW>(xp, gp, gk, in + s, out + s, n, cin, cout, ci0);
            for (; ci0 < cin; ++ci0) weight_rows<T, 1>(xp, gp, gk, in + s, out + s, n, cin, cout, ci0);
        }
    }
    T* o = gw.data_ptr<T>();
    const int64_t nblk = (wsize + 1023) / 1024;
#pragma omp parallel for num_threads(std::max(1, at::get_num_threads())) schedule(static)
    for (int64_t b = 0; b < nblk; ++b) {
        const int64_t lo = b * 1024, hi = std::min(wsize, lo + 1024);
        for (int t = 0; t < nthreads; ++t) {
            const T* src = part[t].data();
            if (part[t].empty()) continue;
            for (int64_t i = lo; i < hi; ++i) o[i] += src[i];
        }
    }
}

}  // namespace

// y (n_out, C_out) += sum over offsets k != skip and their pairs of x[in] @ w[k].
void accumulate(torch::Tensor y, torch::Tensor x, torch::Tensor w, torch::Tensor in_idx, torch::Tensor out_idx,
                std::vector<int64_t> offsets, int64_t skip) {
    TORCH_CHECK(x.device().is_cpu() && y.device().is_cpu() && w.device().is_cpu(), "CPU tensors only");
    TORCH_CHECK(x.is_contiguous() && y.is_contiguous() && w.is_contiguous(), "x, y and w must be contiguous");
    TORCH_CHECK(x.dtype() == y.dtype() && w.dtype() == y.dtype(), "x, y and w must share a dtype");
    TORCH_CHECK(w.dim() == 3 && x.size(1) == w.size(1) && y.size(1) == w.size(2), "shapes do not match");
    check_pairs(in_idx, out_idx, offsets, w.size(0));
    const int64_t* in = in_idx.data_ptr<int64_t>();
    const int64_t* out = out_idx.data_ptr<int64_t>();
    if (y.scalar_type() == torch::kFloat32)
        accumulate_impl<float>(y, x, w, in, out, offsets, skip);
    else if (y.scalar_type() == torch::kFloat64)
        accumulate_impl<double>(y, x, w, in, out, offsets, skip);
    else
        TORCH_CHECK(false, "float32 or float64 only");
}

// gw (K, C_in, C_out) += sum over offsets k != skip and their pairs of x[in]^T g[out].
void weight_grad(torch::Tensor gw, torch::Tensor x, torch::Tensor g, torch::Tensor in_idx, torch::Tensor out_idx,
                 std::vector<int64_t> offsets, int64_t skip) {
    TORCH_CHECK(x.device().is_cpu() && g.device().is_cpu() && gw.device().is_cpu(), "CPU tensors only");
    TORCH_CHECK(x.is_contiguous() && g.is_contiguous() && gw.is_contiguous(), "x, g and gw must be contiguous");
    TORCH_CHECK(x.dtype() == g.dtype() && gw.dtype() == g.dtype(), "x, g and gw must share a dtype");
    TORCH_CHECK(gw.dim() == 3 && x.size(1) == gw.size(1) && g.size(1) == gw.size(2), "shapes do not match");
    check_pairs(in_idx, out_idx, offsets, gw.size(0));
    const int64_t* in = in_idx.data_ptr<int64_t>();
    const int64_t* out = out_idx.data_ptr<int64_t>();
    if (g.scalar_type() == torch::kFloat32)
        weight_grad_impl<float>(gw, x, g, in, out, offsets, skip);
    else if (g.scalar_type() == torch::kFloat64)
        weight_grad_impl<double>(gw, x, g, in, out, offsets, skip);
    else
        TORCH_CHECK(false, "float32 or float64 only");
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("accumulate", &accumulate, "y += sum_k gather(x, in_k) @ w[k] scattered to out_k");
    m.def("weight_grad", &weight_grad, "gw[k] += gather(x, in_k)^T gather(g, out_k)");
}
