// The core's float32 peak, measured: a register-blocked loop of independent
// fused multiply-adds on the widest vectors the compiler targets (-march=native),
// one loop per OpenMP thread. No memory traffic, so it bounds what any float32
// engine's products can reach on this machine (a BLAS sgemm reaches less).
#include <torch/extension.h>
#include <omp.h>
#include <chrono>

#if defined(__AVX512F__)
constexpr int WIDTH = 16;
#else
constexpr int WIDTH = 8;
#endif
typedef float vec __attribute__((vector_size(WIDTH * 4)));
// Enough accumulators to cover the FMA latency x throughput on current cores
// (4-5 cycles x 2 ports): fewer would measure latency, not peak.
constexpr int ACC = 12;

static float chain(long iters, float seed) {
    vec acc[ACC];
    for (int i = 0; i < ACC; ++i) acc[i] = (vec){} + seed * (i + 1);
    const vec a = (vec){} + 0.999999f, b = (vec){} + 1e-7f;
    for (long n = 0; n < iters; ++n) {
#pragma GCC unroll 12
        for (int i = 0; i < ACC; ++i) acc[i] = acc[i] * a + b;
    }
    float s = 0.f;
    for (int i = 0; i < ACC; ++i)
        for (int j = 0; j < WIDTH; ++j) s += acc[i][j];
    return s;
}

// GFLOP/s of `threads` threads each running `iters` rounds (2 flops per lane per FMA).
double fma_gflop_per_s(long iters, int threads) {
    double sink = 0.0;
    auto t0 = std::chrono::steady_clock::now();
#pragma omp parallel for num_threads(threads) reduction(+ : sink)
    for (int t = 0; t < threads; ++t) sink += chain(iters, 1e-3f * (t + 1));
    double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (sink == 42.0) s += 1e-12;  // keeps the loop live
    return 2.0 * ACC * WIDTH * double(iters) * threads / s / 1e9;
}

int vector_width() { return WIDTH; }

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    m.def("fma_gflop_per_s", &fma_gflop_per_s, "GFLOP/s of a register-blocked FMA loop on `threads` threads");
    m.def("vector_width", &vector_width, "float32 lanes per vector the loop uses");
}
