#pragma once
// The nearest-rank quantile the stages share (the background's vz-ratio range and F / E check,
// the objects' disparity range and depth sign).
#include <algorithm>
#include <cstddef>
#include <vector>

namespace semantic_flow {

// Element round(q * (n - 1)) of v in sorted order (q in [0, 1]; 0.5 picks element n / 2, the
// upper median for an even n); T(0) for an empty v. By value: nth_element reorders it.
template <typename T>
T percentile(std::vector<T> v, double q) {
  if (v.empty()) return T(0);
  const size_t i = std::min(v.size() - 1, static_cast<size_t>(q * (v.size() - 1) + 0.5));
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(i), v.end());
  return v[i];
}

}  // namespace semantic_flow
