// The Python module of the fused CPU kernels (objnerf/kernels/__init__.py builds and loads it).
#include <torch/extension.h>
#include <string>
#include <vector>

torch::Tensor hashgrid_forward(torch::Tensor points, torch::Tensor tables, std::vector<int64_t> resolutions,
                               std::vector<bool> dense, bool vectorised);
std::string hashgrid_vector_isa();
std::vector<torch::Tensor> hashgrid_backward(torch::Tensor grad_out, torch::Tensor points, torch::Tensor tables,
                                             std::vector<int64_t> resolutions, std::vector<bool> dense,
                                             bool want_point_grad, bool vectorised);
std::vector<torch::Tensor> hashgrid_backward_adam(torch::Tensor grad_out, torch::Tensor points, torch::Tensor tables,
                                                  std::vector<int64_t> resolutions, std::vector<bool> dense,
                                                  bool want_point_grad, bool vectorised, torch::Tensor exp_avg,
                                                  torch::Tensor exp_avg_sq, std::vector<int64_t> live_rows, double lr,
                                                  double beta1, double beta2, double eps, double step);
std::vector<torch::Tensor> march(torch::Tensor origins, torch::Tensor directions, torch::Tensor t_near, torch::Tensor t_far,
                                 torch::Tensor offsets, double step, int64_t max_samples, torch::Tensor occupied,
                                 torch::Tensor aabb, int64_t resolution);
torch::Tensor point_mesh_distance(torch::Tensor points, torch::Tensor triangles);
std::vector<bool> flush_subnormals_everywhere(bool on);
bool mlp_amx();
std::vector<torch::Tensor> density_in_rounds(torch::Tensor origins, torch::Tensor directions, torch::Tensor t_starts,
                                             torch::Tensor t_ends, torch::Tensor ray_indices, torch::Tensor aabb,
                                             torch::Tensor tables, std::vector<int64_t> resolutions, std::vector<bool> dense,
                                             std::vector<torch::Tensor> weights, double stop_optical,
                                             double min_transmittance, int64_t first_round, std::string float32_kernel,
                                             double raw_density_offset);
std::vector<torch::Tensor> composite_forward(torch::Tensor sigmas, torch::Tensor colours, torch::Tensor deltas,
                                             torch::Tensor t_mid, torch::Tensor ray_indices, int64_t n_rays);
std::vector<torch::Tensor> composite_backward(torch::Tensor grad_colour, torch::Tensor grad_opacity, torch::Tensor grad_depth,
                                              torch::Tensor grad_final, torch::Tensor grad_surface, torch::Tensor sigmas,
                                              torch::Tensor colours, torch::Tensor deltas, torch::Tensor t_mid,
                                              torch::Tensor ray_indices, torch::Tensor weights, torch::Tensor opacity,
                                              torch::Tensor final_transmittance);
torch::Tensor mlp_forward(torch::Tensor x, std::vector<torch::Tensor> weights);
std::vector<torch::Tensor> mlp_backward(torch::Tensor x, std::vector<torch::Tensor> weights, torch::Tensor grad_out,
                                        bool want_input_grad);
std::vector<std::string> mlp_f32_kernels_built();
torch::Tensor mlp_forward_f32(torch::Tensor x, std::vector<torch::Tensor> weights, std::string kernel);
std::vector<torch::Tensor> mlp_forward_f32_keeping(torch::Tensor x, std::vector<torch::Tensor> weights, std::string kernel);
std::vector<torch::Tensor> mlp_backward_f32(torch::Tensor x, std::vector<torch::Tensor> weights, torch::Tensor grad_out,
                                            bool want_input_grad, std::string kernel, std::vector<torch::Tensor> kept,
                                            int64_t input_grad_columns);

std::vector<double> fma_peak(int64_t threads, int64_t iterations);
double copy_bandwidth(int64_t bytes, int64_t threads, int64_t repeats);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("fma_peak", &fma_peak,
        "[lanes, one thread's vector FMAs/s, the sum over `threads` at once], from thread CPU time (probes.h)",
        py::arg("threads"), py::arg("iterations"));
  m.def("copy_bandwidth", &copy_bandwidth, "bytes moved a second copying `bytes` in `threads` parts (best of `repeats`)",
        py::arg("bytes"), py::arg("threads"), py::arg("repeats"));
  m.def("forward", &hashgrid_forward, "hash grid encoding forward (CPU, OpenMP; AVX-512 or AVX2 where it applies unless vectorised=False)",
        py::arg("points"), py::arg("tables"), py::arg("resolutions"), py::arg("dense"), py::arg("vectorised") = true);
  m.def("backward", &hashgrid_backward, "hash grid encoding backward (CPU, OpenMP; AVX-512 or AVX2 where it applies unless vectorised=False)",
        py::arg("grad_out"), py::arg("points"), py::arg("tables"), py::arg("resolutions"), py::arg("dense"),
        py::arg("want_point_grad"), py::arg("vectorised") = true);
  m.def("backward_adam", &hashgrid_backward_adam,
        "the backward that takes the tables' Adam step level by level: [point gradient or empty, L x 8 tail gradients]",
        py::arg("grad_out"), py::arg("points"), py::arg("tables"), py::arg("resolutions"), py::arg("dense"),
        py::arg("want_point_grad"), py::arg("vectorised"), py::arg("exp_avg"), py::arg("exp_avg_sq"), py::arg("live_rows"),
        py::arg("lr"), py::arg("beta1"), py::arg("beta2"), py::arg("eps"), py::arg("step"));
  m.def("vector_isa", &hashgrid_vector_isa, "the hash grid's vector paths compiled in: 'avx512', 'avx2' or '' (none)");
  m.def("march", &march, "ray marching through the occupancy grid, packed samples (CPU, OpenMP)");
  m.def("flush_subnormals_everywhere", &flush_subnormals_everywhere,
        "set (or clear) flush-to-zero and denormals-are-zero in every OpenMP thread; which threads had them");
  m.def("mlp_amx", &mlp_amx, "whether the fused AMX MLP was compiled in and the OS grants the tiles");
  m.def("mlp_forward", &mlp_forward, "bias-free ReLU MLP forward in bfloat16 on AMX tiles (float32 in and out)",
        py::arg("x"), py::arg("weights"));
  m.def("mlp_backward", &mlp_backward, "its backward: [input gradient or empty, weight gradients], float32",
        py::arg("x"), py::arg("weights"), py::arg("grad_out"), py::arg("want_input_grad"));
  m.def("mlp_f32_kernels", &mlp_f32_kernels_built, "the fused float32 MLP kernels compiled in, fastest first ('avx512', 'avx2')");
  m.def("mlp_forward_f32", &mlp_forward_f32, "bias-free ReLU MLP forward in float32 (AVX-512 or AVX2), a block of rows at a time",
        py::arg("x"), py::arg("weights"), py::arg("kernel"));
  m.def("mlp_forward_f32_keeping", &mlp_forward_f32_keeping,
        "the same forward, keeping its hidden layers for the backward: [output, h_1, ..., h_{L-1}]", py::arg("x"),
        py::arg("weights"), py::arg("kernel"));
  m.def("mlp_backward_f32", &mlp_backward_f32,
        "its backward: [input gradient or empty, weight gradients], float32; kept: mlp_forward_f32_keeping's hidden "
        "layers, or empty to compute them again; input_grad_columns: the input gradient's first columns only (N x "
        "that), -1 for all",
        py::arg("x"), py::arg("weights"), py::arg("grad_out"), py::arg("want_input_grad"), py::arg("kernel"),
        py::arg("kept") = std::vector<torch::Tensor>(), py::arg("input_grad_columns") = -1);
  m.def("density_in_rounds", &density_in_rounds,
        "early termination's density pass in rounds a ray (fused encoding, AMX or fused float32 MLP) and its keep rule: "
        "[kept features, kept outputs, kept rows, evaluated]",
        py::arg("origins"), py::arg("directions"), py::arg("t_starts"), py::arg("t_ends"), py::arg("ray_indices"),
        py::arg("aabb"), py::arg("tables"), py::arg("resolutions"), py::arg("dense"), py::arg("weights"),
        py::arg("stop_optical"), py::arg("min_transmittance"), py::arg("first_round"), py::arg("float32_kernel"),
        py::arg("raw_density_offset") = 0.0);
  m.def("composite_forward", &composite_forward,
        "volume compositing of packed samples (CPU, OpenMP): [colour, opacity, depth, final, surface colour, weights]",
        py::arg("sigmas"), py::arg("colours"), py::arg("deltas"), py::arg("t_mid"), py::arg("ray_indices"), py::arg("n_rays"));
  m.def("composite_backward", &composite_backward, "its backward: [sigma gradient, colour gradient]",
        py::arg("grad_colour"), py::arg("grad_opacity"), py::arg("grad_depth"), py::arg("grad_final"), py::arg("grad_surface"),
        py::arg("sigmas"), py::arg("colours"), py::arg("deltas"), py::arg("t_mid"), py::arg("ray_indices"), py::arg("weights"),
        py::arg("opacity"), py::arg("final_transmittance"));
  m.def("point_mesh_distance", &point_mesh_distance, "exact point-to-mesh distances through a BVH (CPU, OpenMP)");
}
