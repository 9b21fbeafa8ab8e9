// Forward rendering (no gradients). Included by plenoxel_cpu.cpp.
#pragma once

#include "march.h"

namespace plenoxel {

template <typename T>
void render_impl(const torch::Tensor& origins, const torch::Tensor& dirs, const torch::Tensor& background, const torch::Tensor& view_dirs,
                 const torch::Tensor& step_scale, const Grid<T>& g, const Options& op, torch::Tensor& rgb, torch::Tensor& log_t, torch::Tensor& depth,
                 torch::Tensor& counts, int64_t n_threads) {
    const int64_t B = origins.size(0);
    const T* o = origins.data_ptr<T>();
    const T* d = dirs.data_ptr<T>();
    const T* vd = view_dirs.numel() ? view_dirs.data_ptr<T>() : nullptr;
    const T* sc = step_scale.numel() ? step_scale.data_ptr<T>() : nullptr;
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
        const RayResult<T> r = march_forward<T>(g, op, o + 3 * i, d + 3 * i, bg + 3 * i, tmin, tmax, nullptr, vd != nullptr ? vd + 3 * i : nullptr,
                                             sc != nullptr ? sc[i] : T(1));
        for (int c = 0; c < 3; ++c) out[3 * i + c] = r.rgb[c];
        lt[i] = r.log_t;
        dp[i] = r.depth;
        evaluated += r.evaluated;
    }
    counts[0] = in_box;
    counts[1] = evaluated;
}


// rgb (B, 3), log transmittance (B,), expected t (B,), counts [in_box, evaluated].
// view_dirs (B, 3) and step_scale (B,): a box grid's, or empty for a cube.
inline std::vector<torch::Tensor> render(torch::Tensor origins, torch::Tensor dirs, torch::Tensor background, torch::Tensor view_dirs,
                                         torch::Tensor step_scale, const GridTensors& grid, const Options& op) {
    check_grid(grid, op);
    check_rays(origins, dirs, background, grid);
    const int64_t B = origins.size(0);
    TORCH_CHECK(view_dirs.numel() == step_scale.numel() * 3, "view_dirs and step_scale are given together");
    if (view_dirs.numel()) {
        check_rows3(view_dirs, B, grid.density, "view_dirs");
        TORCH_CHECK(step_scale.dim() == 1 && step_scale.size(0) == B && step_scale.scalar_type() == grid.density.scalar_type() &&
                        step_scale.is_contiguous() && step_scale.device().is_cpu(),
                    "step_scale must be a contiguous (B,) CPU tensor of density's dtype");
    }
    auto rgb = torch::empty({B, 3}, origins.options());
    auto log_t = torch::empty({B}, origins.options());
    auto depth = torch::empty({B}, origins.options());
    auto counts = torch::zeros({2}, torch::dtype(torch::kInt64));
    int bad = 0;
    AT_DISPATCH_FLOATING_TYPES(origins.scalar_type(), "plenoxel_render", [&] {
        const Grid<scalar_t> g = make_grid<scalar_t>(grid, op, &bad);
        render_impl<scalar_t>(origins, dirs, background, view_dirs, step_scale, g, op, rgb, log_t, depth, counts, op.threads);
    });
    check_links_read(bad);
    return {rgb, log_t, depth, counts};
}

}  // namespace plenoxel
