#pragma once
// Photographs used as world-anchored textures (facades, billboards): loaded once, converted to
// linear RGB and kept as a mip pyramid so a sample can be band-limited to the pixel footprint.
#include <string>
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

namespace semantic_flow {
namespace synthetic {

class PhotoTextureSet {
 public:
  PhotoTextureSet() = default;
  // Loads every .jpg/.jpeg/.png/.webp/.bmp file of `dir` (sorted by name, not recursive),
  // downscaled so the longer side is at most `max_side` px. Throws semantic_flow::Error when the
  // folder does not exist or holds no readable image; unreadable files are skipped.
  static PhotoTextureSet load(const std::string& dir, int max_side = 512);
  // From images already in memory (BGR CV_8UC3), e.g. for tests.
  static PhotoTextureSet fromImages(const std::vector<cv::Mat>& bgr, int max_side = 512);

  int size() const { return static_cast<int>(pyramids_.size()); }
  bool empty() const { return pyramids_.empty(); }
  // Width / height of photo i.
  float aspect(int i) const;
  // Linear RGB albedo of photo i tiled over the plane: (s, t) in units of the photo's width
  // (the photo repeats every 1.0 in s and every 1/aspect in t); `footprint` in the same units.
  Eigen::Vector3f sample(int i, float s, float t, float footprint) const;

 private:
  std::vector<std::vector<cv::Mat>> pyramids_;  // CV_32FC3 linear RGB, level 0 = full size
};

}  // namespace synthetic
}  // namespace semantic_flow
