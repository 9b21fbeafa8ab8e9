// The fused training step: forward, loss gradient, backward into per-thread
// accumulators, reduction over the touched rows. Included by plenoxel_cpu.cpp.
#pragma once

#include "march.h"

namespace plenoxel {

// What `target` holds (pybind enum `Target`): the target colours (the loss
// is their mean squared error) or dL/dC given by the caller (autograd).
enum class Target { COLOR = 0, GRAD_COLOR = 1 };

// The step's gradient outputs and scratch (pybind class `StepBuffers`):
// grad_density (N), grad_sh (N, 27), zero except on `dirty_rows` (cleared
// first); slots (threads, N) int32, -1 on entry and left -1; marks (N)
// uint8, zeroed on entry and left zeroed.
struct StepBuffers {
    torch::Tensor grad_density, grad_sh, slots, marks, dirty_rows;
};

// Where one thread sums its gradients. Thread 0 adds into the outputs
// directly; every other thread into a compact buffer of the rows it touched
// (28 values per row, `slot` maps a row to its place), summed into the
// outputs after the march. So the scratch costs 4 bytes per voxel and thread
// plus 112 bytes per touched row, not 112 bytes per voxel and thread (a
// 256^3 object grid has millions of voxels; one step touches a few percent).
template <typename T>
struct Accumulator {
    int32_t* slot;            // (N), -1 where untouched
    std::vector<int64_t> rows;  // touched rows, in first-touch order
    T* gd = nullptr;          // direct: the outputs (thread 0)
    T* gs = nullptr;
    std::vector<T>* local = nullptr;  // compact: (rows, 28)

    inline void touch(int64_t r) {
        if (slot[r] >= 0) return;
        slot[r] = static_cast<int32_t>(rows.size());
        rows.push_back(r);
        if (local) local->resize(local->size() + SH_CH + 1, T(0));
    }
    // The row's density gradient and its 27 SH gradients (touched first).
    inline T* density(int64_t r) { return local ? local->data() + int64_t(slot[r]) * (SH_CH + 1) : gd + r; }
    inline T* sh(int64_t r) { return local ? local->data() + int64_t(slot[r]) * (SH_CH + 1) + 1 : gs + r * SH_CH; }
};

// A thread's compact buffer, kept between steps so a step does not allocate
// (and page-fault) it again; it holds at most the rows of the largest step.
template <typename T>
inline std::vector<T>& thread_workspace() {
    static thread_local std::vector<T> v;
    return v;
}

// Backward of one ray from its cached samples, given dL/dC (gout).
template <typename T>
inline void backward_cached(const std::vector<CachedSample<T>>& cache, const Options& op, const T* d, const RayResult<T>& fwd, const T* gout,
                            T lambda_sparsity, T beta_grad, Accumulator<T>& acc) {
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
                if (s.rows[c] >= 0) acc.touch(s.rows[c]);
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
            *acc.density(row) += wc * gsig;
            T* dst = acc.sh(row);
            for (int q = 0; q < SH_CH; ++q) dst[q] += wc * gy[q];
        }
    }
}

template <typename T>
void forward_backward_impl(const torch::Tensor& origins, const torch::Tensor& dirs, const torch::Tensor& background, const torch::Tensor& target,
                           Target mode, const Grid<T>& g, const Options& op, torch::Tensor& grad_density, torch::Tensor& grad_sh,
                           torch::Tensor& slots, torch::Tensor& marks, const torch::Tensor& prev_rows, double lambda_sparsity,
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
    int32_t* sl = slots.data_ptr<int32_t>();
    uint8_t* gmark = marks.data_ptr<uint8_t>();
    const int64_t* prev = prev_rows.data_ptr<int64_t>();
    const int64_t n_prev = prev_rows.numel();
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
    std::vector<std::vector<T>*> thread_local_sums(n_threads, nullptr);
    int used_threads = 1;
    const std::vector<int64_t> order = locality_order(g, o, d, B);
#pragma omp parallel num_threads(n_threads) reduction(+ : sse, in_box, evaluated)
    {
        const int tid = omp_get_thread_num();
#pragma omp single
        used_threads = omp_get_num_threads();
        Accumulator<T> acc{sl + tid * N, {}};
        acc.rows.reserve(1 << 16);
        if (tid == 0) {
            acc.gd = gd0;
            acc.gs = gs0;
        } else {
            acc.local = &thread_workspace<T>();
            acc.local->clear();
            thread_local_sums[tid] = acc.local;
        }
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
            backward_cached(cache, op, d + 3 * i, r, gout, T(lambda_sparsity), beta_grad, acc);
        }
        thread_rows[tid] = std::move(acc.rows);
    }
    // Sum the other threads' rows into the outputs, thread by thread
    // (reproducible: the same order of additions as one buffer per thread).
    for (int t = 1; t < used_threads; ++t) {
        const std::vector<int64_t>& rows = thread_rows[t];
        const T* src0 = thread_local_sums[t]->data();
        const int64_t n = static_cast<int64_t>(rows.size());
#pragma omp parallel for schedule(static) num_threads(n_threads)
        for (int64_t k = 0; k < n; ++k) {
            const int64_t r = rows[k];
            const T* src = src0 + k * (SH_CH + 1);
            gd0[r] += src[0];
            T* dst = gs0 + r * SH_CH;
            for (int q = 0; q < SH_CH; ++q) dst[q] += src[1 + q];
        }
    }
    // The union of the threads' rows, each once; the slots back to -1.
    for (int t = 0; t < used_threads; ++t) {
        int32_t* s = sl + t * N;
        for (int64_t r : thread_rows[t]) {
            s[r] = -1;
            if (!gmark[r]) {
                gmark[r] = 1;
                rows_out.push_back(r);
            }
        }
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
    TORCH_CHECK(N < std::numeric_limits<int32_t>::max(), "at most 2^31 - 1 voxels");
    TORCH_CHECK(buf.slots.is_contiguous() && buf.slots.scalar_type() == torch::kInt32 && buf.slots.numel() >= op.threads * N,
                "slots must be (threads, N) int32, -1 everywhere");
    TORCH_CHECK(buf.marks.is_contiguous() && buf.marks.scalar_type() == torch::kUInt8 && buf.marks.numel() >= N, "marks must be (N) uint8");
    check_row_list(buf.dirty_rows, N, "dirty_rows");
    auto rgb = torch::empty({origins.size(0), 3}, origins.options());
    auto log_t = torch::empty({origins.size(0)}, origins.options());
    auto stats = torch::zeros({3}, torch::dtype(torch::kFloat64));
    std::vector<int64_t> rows;
    int bad = 0;
    AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "plenoxel_forward_backward", [&] {
        const Grid<scalar_t> g = make_grid<scalar_t>(grid, op, &bad);
        forward_backward_impl<scalar_t>(origins, dirs, background, target, mode, g, op, buf.grad_density, buf.grad_sh, buf.slots, buf.marks,
                                        buf.dirty_rows, op.lambda_sparsity, op.lambda_beta, op.threads, rgb, log_t, stats, rows);
    });
    check_links_read(bad);
    auto rows_t = torch::from_blob(rows.data(), {static_cast<int64_t>(rows.size())}, torch::dtype(torch::kInt64)).clone();
    return {rgb, stats, rows_t, log_t};
}

}  // namespace plenoxel
