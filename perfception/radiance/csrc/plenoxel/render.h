// Forward rendering (no gradients). Included by plenoxel_cpu.cpp.
#pragma once

#include "march.h"

namespace plenoxel {

template <typename T>
void render_impl(const torch::Tensor& origins, const torch::Tensor& dirs, const torch::Tensor& background, const Grid<T>& g, const Options& op,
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
        if (!ray_bounds(o + 3 * i, d + 3 * i, g.R, tmin, tmax, op.near_clip)) {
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


// rgb (B, 3), log transmittance (B,), expected t (B,), counts [in_box, evaluated].
inline std::vector<torch::Tensor> render(torch::Tensor origins, torch::Tensor dirs, torch::Tensor background, const GridTensors& grid,
                                         const Options& op) {
    check_grid(grid, op);
    check_rays(origins, dirs, background, grid);
    const int64_t B = origins.size(0);
    auto rgb = torch::empty({B, 3}, origins.options());
    auto log_t = torch::empty({B}, origins.options());
    auto depth = torch::empty({B}, origins.options());
    auto counts = torch::zeros({2}, torch::dtype(torch::kInt64));
    int bad = 0;
    AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "plenoxel_render", [&] {
        const Grid<scalar_t> g = make_grid<scalar_t>(grid, op, &bad);
        render_impl<scalar_t>(origins, dirs, background, g, op, rgb, log_t, depth, counts, op.threads);
    });
    check_links_read(bad);
    return {rgb, log_t, depth, counts};
}

}  // namespace plenoxel
