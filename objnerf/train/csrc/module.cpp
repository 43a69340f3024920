// The Python module of the fused CPU kernels (objnerf/train/fused.py builds it).
#include <torch/extension.h>
#include <vector>

torch::Tensor hashgrid_forward(torch::Tensor points, torch::Tensor tables, std::vector<int64_t> resolutions,
                               std::vector<bool> dense);
std::vector<torch::Tensor> hashgrid_backward(torch::Tensor grad_out, torch::Tensor points, torch::Tensor tables,
                                             std::vector<int64_t> resolutions, std::vector<bool> dense,
                                             bool want_point_grad);
std::vector<torch::Tensor> march(torch::Tensor origins, torch::Tensor directions, torch::Tensor t_near, torch::Tensor t_far,
                                 torch::Tensor offsets, double step, int64_t max_samples, torch::Tensor occupied,
                                 torch::Tensor aabb, int64_t resolution);
torch::Tensor hashgrid_backward_accumulate(torch::Tensor grad_out, torch::Tensor points, torch::Tensor tables,
                                           std::vector<int64_t> resolutions, std::vector<bool> dense, bool want_point_grad,
                                           torch::Tensor grad_tables, torch::Tensor line_marks);
void lazy_adam_step(torch::Tensor params, torch::Tensor grads, torch::Tensor line_marks, torch::Tensor exp_avg,
                    torch::Tensor exp_avg_sq, torch::Tensor steps, torch::Tensor step_size, torch::Tensor bias2_sqrt,
                    double beta1, double beta2, double eps);
torch::Tensor point_mesh_distance(torch::Tensor points, torch::Tensor triangles);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &hashgrid_forward, "hash grid encoding forward (CPU, OpenMP)");
  m.def("backward", &hashgrid_backward, "hash grid encoding backward (CPU, OpenMP)");
  m.def("backward_accumulate", &hashgrid_backward_accumulate,
        "hash grid encoding backward into a kept gradient, marking the lines it touches (CPU, OpenMP)");
  m.def("lazy_adam_step", &lazy_adam_step, "Adam over the marked lines' values with nonzero gradients (CPU, OpenMP)");
  m.def("march", &march, "ray marching through the occupancy grid, packed samples (CPU, OpenMP)");
  m.def("point_mesh_distance", &point_mesh_distance, "exact point-to-mesh distances through a BVH (CPU, OpenMP)");
}
