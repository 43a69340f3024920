// Exact distance from points to a triangle mesh, through a bounding-volume hierarchy (BVH).
//
// The surface metrics (objnerf/evaluation/surface.py) need, for tens of thousands of points, the distance
// to the nearest of up to a few hundred thousand triangles. The hierarchy is built once: each
// node holds the box around its triangles, and splits them at the median of their centroids
// along the box's longest axis, down to leaves of at most kLeafSize triangles. A query walks it
// nearer child first and skips every node whose box lies farther than the best triangle found
// so far, so it is exact (no triangle is skipped that could be nearer) for every point, near
// the surface or far from it.
//
// The point-to-triangle distance is Ericson's closest-point test (Real-Time Collision
// Detection, 5.1.5) with the same arithmetic and the same order of regions as the numpy
// reference objnerf.mesh._closest_on_triangles (corners before edges before the face), so the
// two agree to rounding on the same triangles (within 1e-12 m in tests/test_surface.py; a node
// pruned by its box can hide a triangle that ties the best one to the last bit).
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

namespace {

constexpr int kLeafSize = 4;

struct Vec3 {
  double x, y, z;
};
inline Vec3 sub(Vec3 a, Vec3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
inline double dot(Vec3 a, Vec3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }

struct Node {
  double lo[3], hi[3];
  int32_t first;  // leaf: where its triangles start in `order`; inner node: its left child
  int32_t count;  // leaf: how many triangles it holds; inner node: 0
  int32_t right;  // inner node: its right child
};

struct Bvh {
  const double* triangles;  // F x 3 x 3
  std::vector<int32_t> order;
  std::vector<Node> nodes;

  Vec3 corner(int32_t t, int k) const {
    const double* v = triangles + 9 * static_cast<int64_t>(t) + 3 * k;
    return {v[0], v[1], v[2]};
  }
  double centroid(int32_t t, int axis) const {
    const double* v = triangles + 9 * static_cast<int64_t>(t) + axis;
    return (v[0] + v[3] + v[6]) / 3.0;
  }

  int32_t build(int32_t begin, int32_t end) {
    int32_t index = static_cast<int32_t>(nodes.size());
    nodes.push_back({});
    Node node{};
    double clo[3], chi[3];
    for (int a = 0; a < 3; ++a) {
      node.lo[a] = clo[a] = std::numeric_limits<double>::infinity();
      node.hi[a] = chi[a] = -std::numeric_limits<double>::infinity();
    }
    for (int32_t i = begin; i < end; ++i) {
      const double* v = triangles + 9 * static_cast<int64_t>(order[i]);
      for (int a = 0; a < 3; ++a) {
        for (int k = 0; k < 3; ++k) {
          node.lo[a] = std::min(node.lo[a], v[3 * k + a]);
          node.hi[a] = std::max(node.hi[a], v[3 * k + a]);
        }
        double c = centroid(order[i], a);
        clo[a] = std::min(clo[a], c);
        chi[a] = std::max(chi[a], c);
      }
    }
    if (end - begin <= kLeafSize) {
      node.first = begin;
      node.count = end - begin;
      nodes[index] = node;
      return index;
    }
    int axis = 0;
    for (int a = 1; a < 3; ++a)
      if (chi[a] - clo[a] > chi[axis] - clo[axis]) axis = a;
    int32_t middle = begin + (end - begin) / 2;
    std::nth_element(order.begin() + begin, order.begin() + middle, order.begin() + end,
                     [&](int32_t s, int32_t t) { return centroid(s, axis) < centroid(t, axis); });
    node.count = 0;
    node.first = build(begin, middle);
    node.right = build(middle, end);
    nodes[index] = node;
    return index;
  }

  double box_distance2(const Node& node, Vec3 p) const {
    const double q[3] = {p.x, p.y, p.z};
    double d2 = 0.0;
    for (int a = 0; a < 3; ++a) {
      double d = std::max({node.lo[a] - q[a], 0.0, q[a] - node.hi[a]});
      d2 += d * d;
    }
    return d2;
  }

  // squared distance from p to triangle t: objnerf.mesh._closest_on_triangles, op for op
  double triangle_distance2(int32_t t, Vec3 p) const {
    Vec3 a = corner(t, 0), b = corner(t, 1), c = corner(t, 2);
    Vec3 ab = sub(b, a), ac = sub(c, a), ap = sub(p, a);
    double d1 = dot(ab, ap), d2 = dot(ac, ap);
    Vec3 bp = sub(p, b);
    double d3 = dot(ab, bp), d4 = dot(ac, bp);
    Vec3 cp = sub(p, c);
    double d5 = dot(ab, cp), d6 = dot(ac, cp);
    double va = d3 * d6 - d5 * d4, vb = d5 * d2 - d1 * d6, vc = d1 * d4 - d3 * d2;
    Vec3 q;
    if (d1 <= 0 && d2 <= 0) {
      q = a;
    } else if (d3 >= 0 && d4 <= d3) {
      q = b;
    } else if (d6 >= 0 && d5 <= d6) {
      q = c;
    } else if (vc <= 0 && d1 >= 0 && d3 <= 0) {
      double s = d1 / (d1 - d3);
      q = {a.x + ab.x * s, a.y + ab.y * s, a.z + ab.z * s};
    } else if (vb <= 0 && d2 >= 0 && d6 <= 0) {
      double s = d2 / (d2 - d6);
      q = {a.x + ac.x * s, a.y + ac.y * s, a.z + ac.z * s};
    } else if (va <= 0 && d4 - d3 >= 0 && d5 - d6 >= 0) {
      double s = (d4 - d3) / ((d4 - d3) + (d5 - d6));
      Vec3 bc = sub(c, b);
      q = {b.x + bc.x * s, b.y + bc.y * s, b.z + bc.z * s};
    } else {
      double denom = va + vb + vc;
      double v = denom != 0 ? vb / denom : 0.0, w = denom != 0 ? vc / denom : 0.0;
      q = {a.x + ab.x * v + ac.x * w, a.y + ab.y * v + ac.y * w, a.z + ab.z * v + ac.z * w};
    }
    Vec3 d = sub(q, p);
    return dot(d, d);
  }

  double nearest2(Vec3 p) const {
    double best = std::numeric_limits<double>::infinity();
    int32_t stack[128];
    int depth = 0;
    stack[depth++] = 0;
    while (depth) {
      const Node& node = nodes[stack[--depth]];
      if (box_distance2(node, p) >= best) continue;
      if (node.count) {
        for (int32_t i = node.first; i < node.first + node.count; ++i) best = std::min(best, triangle_distance2(order[i], p));
        continue;
      }
      int32_t near = node.first, far = node.right;
      double near2 = box_distance2(nodes[near], p), far2 = box_distance2(nodes[far], p);
      if (far2 < near2) {
        std::swap(near, far);
        std::swap(near2, far2);
      }
      if (far2 < best) stack[depth++] = far;  // popped after the nearer one, by then often pruned
      if (near2 < best) stack[depth++] = near;
    }
    return best;
  }
};

}  // namespace

torch::Tensor point_mesh_distance(torch::Tensor points, torch::Tensor triangles) {
  TORCH_CHECK(points.dtype() == torch::kFloat64 && triangles.dtype() == torch::kFloat64, "float64 points and triangles");
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3, "points must be P x 3");
  TORCH_CHECK(triangles.dim() == 3 && triangles.size(1) == 3 && triangles.size(2) == 3, "triangles must be F x 3 x 3");
  TORCH_CHECK(triangles.size(0) > 0 && triangles.size(0) < (int64_t{1} << 30), "between 1 and 2^30 triangles");
  points = points.contiguous();
  triangles = triangles.contiguous();
  Bvh bvh;
  bvh.triangles = triangles.data_ptr<double>();
  bvh.order.resize(triangles.size(0));
  for (int32_t i = 0; i < static_cast<int32_t>(bvh.order.size()); ++i) bvh.order[i] = i;
  bvh.nodes.reserve(2 * bvh.order.size() / kLeafSize + 2);
  bvh.build(0, static_cast<int32_t>(bvh.order.size()));  // depth ~log2(F / kLeafSize): far below the stack's 128

  auto result = torch::empty({points.size(0)}, points.options());
  const double* p = points.data_ptr<double>();
  double* out = result.data_ptr<double>();
  const int64_t n = points.size(0);
#pragma omp parallel for schedule(dynamic, 256)
  for (int64_t i = 0; i < n; ++i) out[i] = std::sqrt(bvh.nearest2({p[3 * i], p[3 * i + 1], p[3 * i + 2]}));
  return result;
}
