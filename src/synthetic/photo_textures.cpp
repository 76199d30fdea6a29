#include "semantic_flow/synthetic/photo_textures.h"

#include <algorithm>
#include <cmath>
#include <filesystem>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace synthetic {

namespace {

std::vector<cv::Mat> buildPyramid(const cv::Mat& bgr, int max_side) {
  cv::Mat img = bgr;
  const int side = std::max(img.cols, img.rows);
  if (side > max_side) {
    const double s = static_cast<double>(max_side) / side;
    cv::resize(img, img, cv::Size(), s, s, cv::INTER_AREA);
  }
  cv::Mat rgb, linear;
  cv::cvtColor(img, rgb, cv::COLOR_BGR2RGB);
  rgb.convertTo(linear, CV_32FC3, 1.0 / 255.0);
  cv::pow(linear, 2.2, linear);  // sRGB-ish to linear: shading and filtering happen in linear
  std::vector<cv::Mat> levels{linear};
  while (std::min(levels.back().cols, levels.back().rows) > 2) {
    cv::Mat down;
    cv::resize(levels.back(), down,
               cv::Size((levels.back().cols + 1) / 2, (levels.back().rows + 1) / 2), 0, 0,
               cv::INTER_AREA);
    levels.push_back(down);
  }
  return levels;
}

// Bilinear, wrapping sample of one level at texel coordinates (x, y).
Eigen::Vector3f bilinearWrap(const cv::Mat& m, float x, float y) {
  const float fx = std::floor(x), fy = std::floor(y);
  const float tx = x - fx, ty = y - fy;
  auto wrap = [](int v, int n) { return ((v % n) + n) % n; };
  const int x0 = wrap(static_cast<int>(fx), m.cols), x1 = wrap(x0 + 1, m.cols);
  const int y0 = wrap(static_cast<int>(fy), m.rows), y1 = wrap(y0 + 1, m.rows);
  const cv::Vec3f a = m.at<cv::Vec3f>(y0, x0), b = m.at<cv::Vec3f>(y0, x1);
  const cv::Vec3f c = m.at<cv::Vec3f>(y1, x0), d = m.at<cv::Vec3f>(y1, x1);
  const cv::Vec3f v = (a * (1 - tx) + b * tx) * (1 - ty) + (c * (1 - tx) + d * tx) * ty;
  return Eigen::Vector3f(v[0], v[1], v[2]);
}

}  // namespace

PhotoTextureSet PhotoTextureSet::fromImages(const std::vector<cv::Mat>& bgr, int max_side) {
  PhotoTextureSet set;
  for (const cv::Mat& img : bgr) {
    if (img.empty() || img.type() != CV_8UC3)
      throw Error("PhotoTextureSet: images must be non-empty CV_8UC3");
    set.pyramids_.push_back(buildPyramid(img, max_side));
  }
  return set;
}

PhotoTextureSet PhotoTextureSet::load(const std::string& dir, int max_side) {
  namespace fs = std::filesystem;
  if (!fs::is_directory(dir)) throw Error("texture folder '" + dir + "' does not exist");
  std::vector<std::string> files;
  for (const auto& e : fs::directory_iterator(dir)) {
    if (!e.is_regular_file()) continue;
    std::string ext = e.path().extension().string();
    std::transform(ext.begin(), ext.end(), ext.begin(), ::tolower);
    if (ext == ".jpg" || ext == ".jpeg" || ext == ".png" || ext == ".webp" || ext == ".bmp")
      files.push_back(e.path().string());
  }
  std::sort(files.begin(), files.end());
  std::vector<cv::Mat> images;
  for (const std::string& f : files) {
    cv::Mat img = cv::imread(f, cv::IMREAD_COLOR);
    if (!img.empty() && img.cols >= 8 && img.rows >= 8) images.push_back(img);
  }
  if (images.empty()) throw Error("texture folder '" + dir + "' holds no readable image");
  return fromImages(images, max_side);
}

float PhotoTextureSet::aspect(int i) const {
  const cv::Mat& m = pyramids_.at(i).front();
  return static_cast<float>(m.cols) / static_cast<float>(m.rows);
}

Eigen::Vector3f PhotoTextureSet::sample(int i, float s, float t, float footprint) const {
  const std::vector<cv::Mat>& pyr = pyramids_.at(i);
  const float width = static_cast<float>(pyr.front().cols);
  // Level whose texel matches the footprint (trilinear between the two nearest levels).
  const float texels = std::max(footprint * width, 1e-6f);
  const float level = std::clamp(std::log2(texels), 0.f, static_cast<float>(pyr.size() - 1));
  const int l0 = static_cast<int>(level);
  const int l1 = std::min(l0 + 1, static_cast<int>(pyr.size()) - 1);
  const float a = level - static_cast<float>(l0);
  auto at = [&](int l) {
    const cv::Mat& m = pyr[l];
    // Texel centres at half-integers; row 0 is the top of the photo (t grows downwards, like y).
    return bilinearWrap(m, s * m.cols - 0.5f, t * m.cols - 0.5f);  // square texels
  };
  const Eigen::Vector3f c0 = at(l0);
  return a > 0.f ? Eigen::Vector3f(c0 * (1.f - a) + at(l1) * a) : c0;
}

}  // namespace synthetic
}  // namespace semantic_flow
