// The sparse-convolution kernel's entry points (the pybind module): the
// neighbour table, the fused gather - GEMM - scatter and its weight gradient
// (sparse/conv.h), and batch norm + residual + ReLU (sparse/norm.h).  Every
// entry point checks devices, dtypes, shapes and contiguity and raises a
// RuntimeError; the headers trust what reaches them.

#include "sparse/conv.h"
#include "sparse/norm.h"

namespace {

void check_table(const torch::Tensor& table, int64_t n_rows, int64_t K) {
    TORCH_CHECK(table.device().is_cpu() && table.dtype() == torch::kInt32 && table.is_contiguous(),
                "the neighbour table must be a contiguous CPU int32 tensor");
    TORCH_CHECK(table.dim() == 2 && table.size(0) == n_rows && table.size(1) == K, "the neighbour table must be (rows, K)");
}

void check_dense(const torch::Tensor& a, const torch::Tensor& b, const torch::Tensor& c) {
    TORCH_CHECK(a.device().is_cpu() && b.device().is_cpu() && c.device().is_cpu(), "CPU tensors only");
    TORCH_CHECK(a.is_contiguous() && b.is_contiguous() && c.is_contiguous(), "tensors must be contiguous");
    TORCH_CHECK(a.dtype() == b.dtype() && a.dtype() == c.dtype(), "tensors must share a dtype");
    TORCH_CHECK(a.scalar_type() == torch::kFloat32 || a.scalar_type() == torch::kFloat64, "float32 or float64 only");
}

}  // namespace

// (n_rows, K) int32: table[r, k] = the input row paired with row r at offset
// k, -1 where none; from the pairs of each offset laid end to end (bounds:
// the K + 1 run boundaries).  `identity` >= 0 names an offset whose pairs
// are (r, r) for every row (not stored in the pairs).
torch::Tensor neighbour_table(torch::Tensor in_idx, torch::Tensor out_idx, std::vector<int64_t> bounds, int64_t n_rows,
                              int64_t identity) {
    TORCH_CHECK(in_idx.dtype() == torch::kInt64 && out_idx.dtype() == torch::kInt64, "pair indices must be int64");
    TORCH_CHECK(in_idx.is_contiguous() && out_idx.is_contiguous(), "pair indices must be contiguous");
    TORCH_CHECK(bounds.size() >= 2 && bounds.back() == in_idx.numel() && in_idx.numel() == out_idx.numel(),
                "bounds do not match the pairs");
    const int64_t K = (int64_t)bounds.size() - 1;
    auto table = torch::full({n_rows, K}, -1, torch::dtype(torch::kInt32));
    int32_t* t = table.data_ptr<int32_t>();
    const int64_t* in = in_idx.data_ptr<int64_t>();
    const int64_t* out = out_idx.data_ptr<int64_t>();
    bool bad = false;
    for (int64_t k = 0; k < K; ++k) {
        const int64_t b = bounds[k], e = bounds[k + 1];
#pragma omp parallel for num_threads(nthreads()) schedule(static) reduction(|| : bad)
        for (int64_t p = b; p < e; ++p) {
            if (out[p] < 0 || out[p] >= n_rows || in[p] < 0 || in[p] > INT32_MAX) {
                bad = true;
                continue;
            }
            t[out[p] * K + k] = (int32_t)in[p];
        }
    }
    TORCH_CHECK(!bad, "a pair's row is out of range");
    if (identity >= 0 && identity < K)
        for (int64_t r = 0; r < n_rows; ++r) t[r * K + identity] = (int32_t)r;
    return table;
}

// y (n_rows, C_out) = sum over k of x[table[:, k]] @ w[k] (rows with table -1 add nothing).
void conv(torch::Tensor y, torch::Tensor x, torch::Tensor w, torch::Tensor table) {
    check_dense(y, x, w);
    TORCH_CHECK(w.dim() == 3 && x.size(1) == w.size(1) && y.size(1) == w.size(2), "shapes do not match");
    check_table(table, y.size(0), w.size(0));
    if (y.scalar_type() == torch::kFloat32)
        conv_impl<float>(y, x, w, table);
    else
        conv_impl<double>(y, x, w, table);
}

// gw (K, C_in, C_out) += sum over rows r and offsets k of x[table[r, k]]^T g[r].
void weight_grad(torch::Tensor gw, torch::Tensor x, torch::Tensor g, torch::Tensor table) {
    check_dense(gw, x, g);
    TORCH_CHECK(gw.dim() == 3 && x.size(1) == gw.size(1) && g.size(1) == gw.size(2), "shapes do not match");
    check_table(table, g.size(0), gw.size(0));
    if (g.scalar_type() == torch::kFloat32)
        weight_grad_impl<float>(gw, x, g, table);
    else
        weight_grad_impl<double>(gw, x, g, table);
}

void check_norm(const torch::Tensor& x, const torch::Tensor& out, const torch::Tensor& w) {
    check_dense(x, out, w);
    TORCH_CHECK(x.dim() == 2 && out.sizes() == x.sizes() && w.dim() == 1 && w.size(0) == x.size(1), "shapes do not match");
}

const void* optional_rows(const torch::Tensor& r, const torch::Tensor& x) {
    if (!r.defined() || r.numel() == 0) return nullptr;
    check_dense(r, x, x);
    TORCH_CHECK(r.sizes() == x.sizes(), "the residual's shape does not match");
    return r.data_ptr();
}

// y = act(batchnorm(x) + r); fills the batch's mean, biased var and 1/sqrt(var + eps) (C each).
void norm_act_forward(torch::Tensor y, torch::Tensor mean, torch::Tensor var, torch::Tensor invstd, torch::Tensor x,
                      torch::Tensor w, torch::Tensor b, torch::Tensor r, bool relu, double eps) {
    check_norm(x, y, w);
    check_dense(mean, var, invstd);
    check_dense(b, w, mean);
    TORCH_CHECK(x.size(0) > 0, "no rows");
    const void* rp = optional_rows(r, x);
    if (x.scalar_type() == torch::kFloat32)
        norm_act_forward_impl<float>(y, mean, var, invstd, x, w, b, (const float*)rp, relu, eps);
    else
        norm_act_forward_impl<double>(y, mean, var, invstd, x, w, b, (const double*)rp, relu, eps);
}

// The gradients of norm_act_forward: gx, gw, gb, and gr (the residual's, when given: the masked gy).
void norm_act_backward(torch::Tensor gx, torch::Tensor gw, torch::Tensor gb, torch::Tensor gr, torch::Tensor gy,
                       torch::Tensor x, torch::Tensor y, torch::Tensor w, torch::Tensor mean, torch::Tensor invstd,
                       bool relu) {
    check_norm(x, gx, w);
    check_norm(x, gy, gw);
    check_norm(x, y, gb);
    check_dense(mean, invstd, w);
    void* rp = const_cast<void*>(optional_rows(gr, x));
    if (x.scalar_type() == torch::kFloat32)
        norm_act_backward_impl<float>(gx, gw, gb, (float*)rp, gy, x, y, w, mean, invstd, relu);
    else
        norm_act_backward_impl<double>(gx, gw, gb, (double*)rp, gy, x, y, w, mean, invstd, relu);
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("neighbour_table", &neighbour_table, "(rows, K) int32 input row per output row and offset, -1 where none");
    m.def("conv", &conv, "y = sum_k x[table[:, k]] @ w[k]");
    m.def("weight_grad", &weight_grad, "gw[k] += x[table[:, k]]^T g");
    m.def("norm_act_forward", &norm_act_forward, "y = relu?(batchnorm(x) + r), with the batch's statistics");
    m.def("norm_act_backward", &norm_act_backward, "the gradients of norm_act_forward");
}
