#pragma once
// Dense per-pixel descriptors at a stage boundary: the network's features (or a classical
// descriptor) for every pixel of one image, without any torch type so that the matching,
// SGM and background stages need no libtorch headers.
#include <cstddef>
#include <vector>

namespace semantic_flow {

struct FeatureMap {
  int width = 0;
  int height = 0;
  int dim = 0;              // 128 for the paper's network
  std::vector<float> data;  // row-major: (y * width + x) * dim + c

  FeatureMap() = default;
  FeatureMap(int w, int h, int d)
      : width(w), height(h), dim(d), data(static_cast<size_t>(w) * h * d, 0.f) {}
  bool empty() const { return data.empty(); }
  const float* at(int x, int y) const {
    return data.data() + (static_cast<size_t>(y) * width + x) * dim;
  }
  float* at(int x, int y) { return data.data() + (static_cast<size_t>(y) * width + x) * dim; }
};

}  // namespace semantic_flow
