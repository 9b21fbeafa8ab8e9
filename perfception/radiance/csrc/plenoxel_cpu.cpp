// The fused CPU Plenoxel kernel (OpenMP), built on first use by
// perfception/radiance/kernel.py. The sources, by stage:
//   plenoxel/march.h   the shared ray march, grid view, checks and options
//   plenoxel/render.h  forward rendering
//   plenoxel/train.h   the fused training step (forward + backward)
//   plenoxel/optim.h   RMSProp on touched rows, sparse TV gradients
//   plenoxel/background.h  the background model (multi-sphere image), forward and backward
//   plenoxel/background_step.h  its training step: cached backward with marks, TV, RMSProp
// Every entry point checks shapes, dtypes and index ranges and raises a
// Python error (RuntimeError) instead of reading out of bounds.

#include "plenoxel/background.h"
#include "plenoxel/background_step.h"
#include "plenoxel/march.h"
#include "plenoxel/optim.h"
#include "plenoxel/render.h"
#include "plenoxel/train.h"

namespace py = pybind11;
using namespace plenoxel;

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
    py::class_<Options>(m, "Options", "Scalar options of a kernel call")
        .def(py::init<>())
        .def_readwrite("delta", &Options::delta)
        .def_readwrite("step", &Options::step)
        .def_readwrite("sigma_thresh", &Options::sigma_thresh)
        .def_readwrite("stop_thresh", &Options::stop_thresh)
        .def_readwrite("block", &Options::block)
        .def_readwrite("threads", &Options::threads)
        .def_readwrite("lambda_sparsity", &Options::lambda_sparsity)
        .def_readwrite("lambda_beta", &Options::lambda_beta)
        .def_readwrite("near_clip", &Options::near_clip);
    py::class_<GridTensors>(m, "GridTensors", "A grid's tensors: links, density, sh, cells, blocks")
        .def(py::init<>())
        .def_readwrite("links", &GridTensors::links)
        .def_readwrite("density", &GridTensors::density)
        .def_readwrite("sh", &GridTensors::sh)
        .def_readwrite("cells", &GridTensors::cells)
        .def_readwrite("blocks", &GridTensors::blocks);
    py::class_<StepBuffers>(m, "StepBuffers", "A training step's gradient outputs and scratch")
        .def(py::init<>())
        .def_readwrite("grad_density", &StepBuffers::grad_density)
        .def_readwrite("grad_sh", &StepBuffers::grad_sh)
        .def_readwrite("slots", &StepBuffers::slots)
        .def_readwrite("marks", &StepBuffers::marks)
        .def_readwrite("dirty_rows", &StepBuffers::dirty_rows);
    py::enum_<Target>(m, "Target", "What forward_backward's target holds")
        .value("COLOR", Target::COLOR)
        .value("GRAD_COLOR", Target::GRAD_COLOR);
    py::class_<BackgroundTensors>(m, "BackgroundTensors", "The background model: colour, density, active, brightness, delta")
        .def(py::init<>())
        .def_readwrite("color", &BackgroundTensors::color)
        .def_readwrite("density", &BackgroundTensors::density)
        .def_readwrite("active", &BackgroundTensors::active)
        .def_readwrite("brightness", &BackgroundTensors::brightness)
        .def_readwrite("delta", &BackgroundTensors::delta);
    py::class_<BackgroundCache>(m, "BackgroundCache", "A background training step's marched samples, kept for its backward")
        .def(py::init<>())
        .def_readonly("rays", &BackgroundCache::rays)
        .def_readonly("slots", &BackgroundCache::slots);
    m.def("background_forward", &background_forward, "Background model rendering (CPU)");
    m.def("background_forward_train", &background_forward_train, "Background model rendering, keeping the samples for the backward (CPU)");
    m.def("background_backward_cached", &background_backward_cached, "Background model gradients from a training forward's samples (CPU)");
    m.def("background_backward", &background_backward, "Background model gradients (CPU)");
    m.def("background_tv", &background_tv, "svox2's background TV gradients on drawn texels (CPU)");
    m.def("background_rmsprop_marked", &background_rmsprop_marked, "RMSProp on the marked touched texels of the background model, then clear them (CPU)");
    m.def("render", &render, "Plenoxel forward rendering (CPU)");
    m.def("forward_backward", &forward_backward, "Plenoxel fused forward + backward (CPU)");
    m.def("rmsprop_rows", &rmsprop_rows, "RMSProp on given voxel rows (CPU)");
    m.def("tv_grad", &tv_grad, "svox2 sparse TV gradients of density and SH on given rows (CPU)");
}
