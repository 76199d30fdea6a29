#include <gtest/gtest.h>

#include <cmath>
#include <map>
#include <random>

#include "semantic_flow/background/slanted_planes.h"
#include "semantic_flow/error.h"

namespace sf = semantic_flow;

namespace {

// Three planar regions in omega: A (x < 80) and B (80 <= x < 140) meet along x = 80 with
// different slopes (a hinge: continuous omega), C (x >= 140) is far behind B (an occlusion: B
// is closer, larger omega, on the whole boundary: by 0.022 or more, i.e. >= 4.4 px). delta = 200
// px, so 0.005 of omega is ~1 px. Each region has its own grey level (plus noise) so superpixels
// can align with the regions.
struct PiecewisePlanar {
  cv::Size size{200, 120};
  int region(int x, int) const { return x < 80 ? 0 : (x < 140 ? 1 : 2); }
  double omega(int x, int y) const {
    switch (region(x, y)) {
      case 0:
        return 0.07 + 0.0006 * (x - 80) + 0.0002 * (y - 60);
      case 1:
        return 0.07 - 0.0006 * (x - 80) + 0.0002 * (y - 60);
      default:
        return 0.0 + 0.00005 * (x - 140);
    }
  }
};

}  // namespace

TEST(SlantedPlanes, HingeAndOcclusionOnAPiecewisePlanarMap) {
  const PiecewisePlanar s;
  std::mt19937 rng(1);
  std::normal_distribution<double> noise(0, 1.0);
  cv::Mat image(s.size, CV_8U), omega(s.size, CV_32F), delta(s.size, CV_32F, cv::Scalar(200.f));
  const uchar grey[3] = {70, 130, 190};
  for (int y = 0; y < s.size.height; ++y) {
    for (int x = 0; x < s.size.width; ++x) {
      image.at<uchar>(y, x) = cv::saturate_cast<uchar>(grey[s.region(x, y)] + 4 * noise(rng));
      // 0.5 px of matching noise, and 3 % gross outliers.
      double w = s.omega(x, y) + 0.0025 * noise(rng);
      if (rng() % 100 < 3) w += 0.05;
      omega.at<float>(y, x) = static_cast<float>(w);
    }
  }
  // A texture-less hole without any omega inside A and one inside B: the planes fill them.
  omega(cv::Rect(20, 30, 30, 30)).setTo(std::nanf(""));
  omega(cv::Rect(95, 70, 25, 30)).setTo(std::nanf(""));
  const cv::Mat region(s.size, CV_8U, cv::Scalar(255));
  sf::SlantedPlaneOptions o;
  const sf::SlantedPlaneResult r =
      sf::fitSlantedPlanes(image, omega, cv::Mat(), delta, region, +1.0, o);
  ASSERT_EQ(r.omega.size(), s.size);
  EXPECT_GT(r.stats.superpixels, 30);

  // Dense and accurate: disparity error (delta * omega error) below 1 px nearly everywhere.
  int bad = 0;
  for (int y = 0; y < s.size.height; ++y) {
    for (int x = 0; x < s.size.width; ++x) {
      const float w = r.omega.at<float>(y, x);
      ASSERT_TRUE(std::isfinite(w));
      bad += 200.0 * std::abs(w - s.omega(x, y)) > 1.0;
    }
  }
  EXPECT_LT(bad, 0.02 * s.size.area()) << bad;

  // Boundary types between superpixels that lie (>= 90 %) inside one region each.
  std::vector<std::map<int, int>> hist(r.stats.superpixels);
  std::vector<int> count(r.stats.superpixels, 0);
  for (int y = 0; y < s.size.height; ++y) {
    for (int x = 0; x < s.size.width; ++x) {
      const int l = r.labels.at<int>(y, x);
      ++hist[l][s.region(x, y)];
      ++count[l];
    }
  }
  auto pureRegion = [&](int l) {
    for (const auto& kv : hist[l])
      if (kv.second >= 0.9 * count[l]) return kv.first;
    return -1;
  };
  int same = 0, same_coplanar = 0, ab = 0, ab_hinge = 0, bc = 0, bc_occ = 0;
  for (const sf::SlantedPlaneBoundary& b : r.boundaries) {
    const int ri = pureRegion(b.i), rj = pureRegion(b.j);
    if (ri < 0 || rj < 0 || b.length < 6) continue;
    if (ri == rj) {
      ++same;
      same_coplanar += b.type == sf::BoundaryType::kCoplanar;
    } else if (std::min(ri, rj) == 0 && std::max(ri, rj) == 1) {
      ++ab;
      ab_hinge += b.type == sf::BoundaryType::kHinge;
    } else if (std::min(ri, rj) == 1 && std::max(ri, rj) == 2) {
      ++bc;
      const int occluder = b.occluder == b.i ? ri : rj;
      bc_occ += b.type == sf::BoundaryType::kOcclusion && occluder == 1;
    }
  }
  std::cout << "pairs: same " << same_coplanar << "/" << same << ", hinge " << ab_hinge << "/" << ab
            << ", occlusion " << bc_occ << "/" << bc << ", bad px " << bad << "\n";
  ASSERT_GT(ab, 2);
  ASSERT_GT(bc, 2);
  EXPECT_GE(same_coplanar, 0.9 * same) << same_coplanar << "/" << same;
  EXPECT_GE(ab_hinge, 0.75 * ab) << ab_hinge << "/" << ab;
  EXPECT_GE(bc_occ, 0.9 * bc) << bc_occ << "/" << bc;
}

TEST(SlantedPlanes, RejectsMismatchedInputs) {
  const cv::Mat im(20, 20, CV_8U, cv::Scalar(0)), w(20, 20, CV_32F, cv::Scalar(0));
  EXPECT_THROW(
      sf::fitSlantedPlanes(im, w, cv::Mat(), cv::Mat(10, 10, CV_32F), cv::Mat(20, 20, CV_8U), 1.0),
      sf::Error);
}
