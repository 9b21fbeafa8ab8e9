// The fused training step: forward, loss gradient, backward into per-thread
// buffers, reduction over the touched rows. Included by plenoxel_cpu.cpp.
#pragma once

#include "march.h"

namespace plenoxel {

// What `target` holds (pybind enum `Target`): the target colours (the loss
// is their mean squared error) or dL/dC given by the caller (autograd).
enum class Target { COLOR = 0, GRAD_COLOR = 1 };

// The step's gradient outputs and scratch (pybind class `StepBuffers`):
// grad_density (N), grad_sh (N, 27), zero except on `dirty_rows` (cleared
// first); workspace (threads, N * 28) and marks (threads + 1, N) uint8,
// zeroed on entry and left zeroed.
struct StepBuffers {
    torch::Tensor grad_density, grad_sh, workspace, marks, dirty_rows;
};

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
inline void backward_cached(const std::vector<CachedSample<T>>& cache, const Options& op, const T* d, const RayResult<T>& fwd, const T* gout,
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
void forward_backward_impl(const torch::Tensor& origins, const torch::Tensor& dirs, const torch::Tensor& background, const torch::Tensor& target,
                           Target mode, const Grid<T>& g, const Options& op, torch::Tensor& grad_density, torch::Tensor& grad_sh,
                           torch::Tensor& workspace, torch::Tensor& marks, const torch::Tensor& prev_rows, double lambda_sparsity,
                           double lambda_beta, int64_t n_threads, torch::Tensor& rgb, torch::Tensor& log_t_out, torch::Tensor& stats,
                           std::vector<int64_t>& rows_out) {
    const int64_t B = origins.size(0);
    const int64_t N = grad_density.size(0);
    const T* o = origins.data_ptr<T>();
    const T* d = dirs.data_ptr<T>();
    const T* bg = background.data_ptr<T>();
    const T* tg = target.data_ptr<T>();
    T* out = rgb.data_ptr<T>();
    T* lt_out = log_t_out.data_ptr<T>();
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
            const bool hit = ray_bounds(o + 3 * i, d + 3 * i, g.R, tmin, tmax, op.near_clip);
            RayResult<T> r{{bg[3 * i], bg[3 * i + 1], bg[3 * i + 2]}, 0, 0, false, 0};
            cache.clear();
            if (hit) {
                in_box += static_cast<int64_t>(std::floor((tmax - tmin) / step)) + 1;
                r = march_forward(g, op, o + 3 * i, d + 3 * i, bg + 3 * i, tmin, tmax, &cache);
                evaluated += r.evaluated;
            }
            lt_out[i] = r.log_t;
            T gout[3];
            for (int c = 0; c < 3; ++c) {
                out[3 * i + c] = r.rgb[c];
                if (mode == Target::COLOR) {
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


// Returns rgb (B, 3), stats [sum of squared errors, samples in box, samples
// evaluated], the rows written (each once) and each ray's foreground log
// transmittance (B,) (0 for a ray that misses the grid).
inline std::vector<torch::Tensor> forward_backward(torch::Tensor origins, torch::Tensor dirs, torch::Tensor background, torch::Tensor target,
                                                   Target mode, const GridTensors& grid, StepBuffers& buf, const Options& op) {
    check_grid(grid, op);
    check_rays(origins, dirs, background, grid);
    check_rows3(target, origins.size(0), grid.density, "target");
    const int64_t N = grid.density.numel();
    TORCH_CHECK(buf.grad_density.sizes() == grid.density.sizes() && buf.grad_sh.sizes() == grid.sh.sizes() &&
                    buf.grad_density.scalar_type() == grid.density.scalar_type() && buf.grad_sh.scalar_type() == grid.sh.scalar_type() &&
                    buf.grad_density.is_contiguous() && buf.grad_sh.is_contiguous(),
                "grad_density (N,) and grad_sh (N, 27) must be contiguous, of density's dtype");
    TORCH_CHECK(buf.workspace.is_contiguous() && buf.workspace.scalar_type() == grid.density.scalar_type() &&
                    buf.workspace.numel() >= op.threads * N * (SH_CH + 1),
                "workspace must hold threads x N x 28 values of density's dtype");
    TORCH_CHECK(buf.marks.is_contiguous() && buf.marks.scalar_type() == torch::kUInt8 && buf.marks.numel() >= (op.threads + 1) * N,
                "marks must be (threads + 1, N) uint8");
    check_row_list(buf.dirty_rows, N, "dirty_rows");
    auto rgb = torch::empty({origins.size(0), 3}, origins.options());
    auto log_t = torch::empty({origins.size(0)}, origins.options());
    auto stats = torch::zeros({3}, torch::dtype(torch::kFloat64));
    std::vector<int64_t> rows;
    int bad = 0;
    AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "plenoxel_forward_backward", [&] {
        const Grid<scalar_t> g = make_grid<scalar_t>(grid, op, &bad);
        forward_backward_impl<scalar_t>(origins, dirs, background, target, mode, g, op, buf.grad_density, buf.grad_sh, buf.workspace, buf.marks,
                                        buf.dirty_rows, op.lambda_sparsity, op.lambda_beta, op.threads, rgb, log_t, stats, rows);
    });
    check_links_read(bad);
    auto rows_t = torch::from_blob(rows.data(), {static_cast<int64_t>(rows.size())}, torch::dtype(torch::kInt64)).clone();
    return {rgb, stats, rows_t, log_t};
}

}  // namespace plenoxel
