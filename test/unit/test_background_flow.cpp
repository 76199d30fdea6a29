#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <functional>
#include <limits>
#include <random>

#include <opencv2/imgproc.hpp>

#include "semantic_flow/background/background_flow.h"
#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/geometry/rigid_motion.h"

namespace sf = semantic_flow;

namespace {

constexpr double kInf = 1e30;

// A street canyon of planes in camera-1 coordinates (x right, y down, z forward): the road
// y = 1.5, walls x = -5 and x = 6, a far wall z = 70. Frames 1 and 2 are rendered by ray casting
// (no sky: every pixel has a depth), so flow, depth and omega are exact. The image is a
// multi-octave value noise of the 3D point (SIFT finds blobs in it); the features are a smooth
// random function of the 3D point, so corresponding pixels share features (as in
// test_sgm_object_flow.cpp).
struct Street {
  cv::Size size{320, 120};
  Eigen::Matrix3d K;
  sf::RigidMotion motion;
  // Channels of amplitude 1/2: a true match scores dim / 8 = 2 above an uncorrelated one on
  // average, a contrast of the order of the network's logits, in whose units the background's
  // cost scale (BackgroundFlowOptions::cost) is set.
  int dim = 16;
  std::vector<Eigen::Vector4d> freq;  // per channel (fx, fy, fz, phase)
  // Points where this is true have weak features: `weak_contrast` times the usual ones (a
  // nearly texture-less surface to the matcher; the image, and so SIFT, keeps its texture).
  std::function<bool(const Eigen::Vector3d&)> weak;
  double weak_contrast = 0.5;

  explicit Street(const sf::RigidMotion& m) : motion(m) {
    K << 180, 0, 159.5, 0, 180, 59.5, 0, 0, 1;
    std::mt19937 rng(3);
    std::uniform_real_distribution<double> u(-1, 1), ph(0, 6.28), lg(std::log(0.7), std::log(9.0));
    for (int c = 0; c < dim; ++c) {
      Eigen::Vector3d d(u(rng), u(rng), u(rng));
      d = d.normalized() * std::exp(lg(rng));
      freq.emplace_back(d.x(), d.y(), d.z(), ph(rng));
    }
  }
  // Nearest hit of o + s v, s > 0, with the planes.
  static Eigen::Vector3d cast(const Eigen::Vector3d& o, const Eigen::Vector3d& v) {
    double best = kInf;
    auto plane = [&](int axis, double value) {
      if (std::abs(v(axis)) < 1e-12) return;
      const double s = (value - o(axis)) / v(axis);
      if (s > 1e-9 && s < best) best = s;
    };
    plane(1, 1.5);
    plane(0, -5.0);
    plane(0, 6.0);
    plane(2, 70.0);
    return o + best * v;
  }
  Eigen::Vector3d hit1(double x, double y) const {
    return cast(Eigen::Vector3d::Zero(), K.inverse() * Eigen::Vector3d(x, y, 1));
  }
  Eigen::Vector3d hit2(double x, double y) const {
    const sf::RigidMotion back = motion.inverse();
    return cast(back.t, back.R * (K.inverse() * Eigen::Vector3d(x, y, 1)));
  }
  static double hash(int x, int y, int z, int octave) {
    uint32_t h = static_cast<uint32_t>(x) * 73856093u ^ static_cast<uint32_t>(y) * 19349663u ^
                 static_cast<uint32_t>(z) * 83492791u ^ static_cast<uint32_t>(octave) * 2654435761u;
    h ^= h >> 13;
    h *= 0x5bd1e995u;
    h ^= h >> 15;
    return (h & 0xffff) / 65535.0;
  }
  static double noise(const Eigen::Vector3d& p, int octave) {
    const Eigen::Vector3d f(std::floor(p.x()), std::floor(p.y()), std::floor(p.z()));
    Eigen::Vector3d t = p - f;
    for (int i = 0; i < 3; ++i) t(i) = t(i) * t(i) * (3 - 2 * t(i));
    double v = 0;
    for (int c = 0; c < 8; ++c) {
      const int dx = c & 1, dy = (c >> 1) & 1, dz = (c >> 2) & 1;
      const double w =
          (dx ? t.x() : 1 - t.x()) * (dy ? t.y() : 1 - t.y()) * (dz ? t.z() : 1 - t.z());
      v += w * hash(static_cast<int>(f.x()) + dx, static_cast<int>(f.y()) + dy,
                    static_cast<int>(f.z()) + dz, octave);
    }
    return v;
  }
  static uchar intensity(const Eigen::Vector3d& X) {
    double v = 0.5 * noise(X / 0.15, 0) + 0.3 * noise(X / 0.5, 1) + 0.2 * noise(X / 2.0, 2);
    return cv::saturate_cast<uchar>(40 + 180 * v);
  }
  cv::Mat image(bool second) const {
    cv::Mat im(size, CV_8U);
    for (int y = 0; y < size.height; ++y)
      for (int x = 0; x < size.width; ++x)
        im.at<uchar>(y, x) = intensity(second ? hit2(x, y) : hit1(x, y));
    return im;
  }
  sf::FeatureMap features(bool second) const {
    sf::FeatureMap f(size.width, size.height, dim);
    for (int y = 0; y < size.height; ++y) {
      for (int x = 0; x < size.width; ++x) {
        const Eigen::Vector3d X = second ? hit2(x, y) : hit1(x, y);
        float* out = f.at(x, y);
        const double contrast = weak && weak(X) ? weak_contrast : 1.0;
        for (int c = 0; c < dim; ++c)
          out[c] =
              static_cast<float>(contrast * std::sin(freq[c].head<3>().dot(X) + freq[c](3)) / 2.0);
      }
    }
    return f;
  }
  Eigen::Vector2d project2(int x, int y) const {
    const Eigen::Vector3d p = K * motion.apply(hit1(x, y));
    return p.head<2>() / p.z();
  }
  cv::Vec2f trueFlow(int x, int y) const {
    const Eigen::Vector2d q = project2(x, y);
    return cv::Vec2f(static_cast<float>(q.x() - x), static_cast<float>(q.y() - y));
  }
  bool inView2(int x, int y) const {
    const Eigen::Vector2d q = project2(x, y);
    return q.x() >= 0 && q.y() >= 0 && q.x() <= size.width - 1 && q.y() <= size.height - 1;
  }
  // omega = -t_z / Z' with Z' the depth of R X (see epipolar_lines.h: p' - o' = (q - o') /
  // (1 - omega) for q the de-rotated point).
  float trueOmega(int x, int y) const {
    const Eigen::Vector3d Y = motion.R * hit1(x, y);
    return static_cast<float>(-motion.t.z() / Y.z());
  }
  cv::Mat omegaMap() const {
    cv::Mat w(size, CV_32F);
    for (int y = 0; y < size.height; ++y)
      for (int x = 0; x < size.width; ++x) w.at<float>(y, x) = trueOmega(x, y);
    return w;
  }
  Eigen::Matrix3d F() const { return sf::fundamentalFromMotion(K, motion); }
};

sf::RigidMotion forwardDrive() {
  return sf::RigidMotion(sf::rotationY(0.01) * sf::rotationX(-0.004),
                         Eigen::Vector3d(0.03, 0.0, -1.0));
}

// The forward drive seen by a camera of twice the resolution: its 2x area-reduced images are
// Street(forwardDrive())'s (x_lo = (x_hi + 0.5) / 2 - 0.5), for SIFT on the input resolution.
Street forwardDriveAt2x() {
  Street hi(forwardDrive());
  hi.size = cv::Size(640, 240);
  hi.K << 360, 0, 319.5, 0, 360, 119.5, 0, 0, 1;
  return hi;
}

// Share (%) of `region` pixels (with flow in view) whose estimate is invalid or off by > 3 px.
struct Score {
  double fl = 0, density = 0;
};
Score score(const Street& s, const sf::FlowField& est, const cv::Mat& region, bool only_valid) {
  int n = 0, valid = 0, bad = 0;
  for (int y = 0; y < s.size.height; ++y) {
    for (int x = 0; x < s.size.width; ++x) {
      if (!region.at<uchar>(y, x) || !s.inView2(x, y)) continue;
      ++n;
      const bool v = est.valid.at<uchar>(y, x) != 0;
      valid += v;
      if (!v) {
        bad += only_valid ? 0 : 1;
        continue;
      }
      bad += cv::norm(est.flow.at<cv::Vec2f>(y, x) - s.trueFlow(x, y)) > 3.0;
    }
  }
  Score r;
  r.density = 100.0 * valid / std::max(1, n);
  r.fl = 100.0 * bad / std::max(1, only_valid ? valid : n);
  return r;
}

}  // namespace

TEST(BackgroundFlow, OmegaFlowOmegaRoundTripOnExactGeometry) {
  const Street s(forwardDrive());
  const sf::EpipolarLineField field(s.F(), s.size, s.K);
  ASSERT_FALSE(field.epipoleAtInfinity());
  const cv::Mat omega = s.omegaMap();
  const sf::FlowField flow = sf::flowFromOmega(field, omega);
  const cv::Mat all(s.size, CV_8U, cv::Scalar(255));
  double worst_flow = 0, worst_omega = 0;
  sf::FlowField truth(cv::Mat(s.size, CV_32FC2), all.clone());
  for (int y = 0; y < s.size.height; ++y)
    for (int x = 0; x < s.size.width; ++x) truth.flow.at<cv::Vec2f>(y, x) = s.trueFlow(x, y);
  const cv::Mat omega_back = sf::omegaFromFlow(field, truth);
  for (int y = 0; y < s.size.height; ++y) {
    for (int x = 0; x < s.size.width; ++x) {
      ASSERT_TRUE(flow.valid.at<uchar>(y, x));
      worst_flow = std::max(worst_flow, cv::norm(flow.flow.at<cv::Vec2f>(y, x) - s.trueFlow(x, y)));
      // Compare omegas as what they mean in pixels: delta * |omega error|.
      const double d = field.delta(Eigen::Vector2d(x, y));
      worst_omega =
          std::max(worst_omega, d * std::abs(omega_back.at<float>(y, x) - omega.at<float>(y, x)));
    }
  }
  EXPECT_LT(worst_flow, 0.05);   // omega -> flow is the exact geometry
  EXPECT_LT(worst_omega, 0.05);  // flow -> omega inverts it
}

// The road of the street scene with the pixels that leave the view when driving forward (the
// bottom rows and the bottom-left corner) removed, a "car" in the middle whose garbage omega the
// extrapolation must skip, and the extrapolation's mean / worst disparity error (px) on them.
struct ExtrapolationCase {
  double mean = 0, worst = 0;
  int n = 0, filled = 0, finite = 0;
  int unfilled_clear = 0;  // left unfilled though their segment misses the foreground box
  bool all_finite = true, measured_kept = true;
};
ExtrapolationCase extrapolateRoad(sf::ExtrapolationModel model, double noise_px,
                                  bool stop_at_foreground = false) {
  const Street s(forwardDrive());
  const sf::EpipolarLineField field(s.F(), s.size, s.K);
  const cv::Mat truth = s.omegaMap();
  cv::Mat delta(s.size, CV_32F);
  for (int y = 0; y < s.size.height; ++y)
    for (int x = 0; x < s.size.width; ++x)
      delta.at<float>(y, x) = static_cast<float>(field.delta(Eigen::Vector2d(x, y)));
  // The road only (y > horizon + 10, 1 m or more from the walls: next to a wall the segment to
  // the epipole runs along the wall's foot, with too few road samples).
  cv::Mat road = cv::Mat::zeros(s.size, CV_8U);
  for (int y = 70; y < s.size.height; ++y)
    for (int x = 0; x < s.size.width; ++x)
      road.at<uchar>(y, x) =
          std::abs(s.hit1(x, y).y() - 1.5) < 1e-9 && std::abs(s.hit1(x, y).x()) < 4 ? 255 : 0;
  cv::Mat omega(s.size, CV_32F, cv::Scalar(std::nanf("")));
  truth.copyTo(omega, road);
  // Measurement noise as a disparity error of noise_px (sigma), constant over 8x8 blocks as
  // SGM's errors come in patches, fixed seed; the blocks beyond 1.15 sigma (a quarter) are
  // gross errors, four times that.
  cv::RNG rng(7);
  cv::Mat block_noise(s.size.height / 8 + 1, s.size.width / 8 + 1, CV_64F);
  rng.fill(block_noise, cv::RNG::NORMAL, 0.0, noise_px);
  for (int y = 0; y < s.size.height && noise_px > 0; ++y) {
    for (int x = 0; x < s.size.width; ++x) {
      float& w = omega.at<float>(y, x);
      if (!std::isfinite(w)) continue;
      const double d = delta.at<float>(y, x);
      const double e = block_noise.at<double>(y / 8, x / 8);
      const double gross = std::abs(e) > 1.15 * noise_px ? 4.0 * e : e;
      w = static_cast<float>(sf::omegaFromDisparity(d, sf::disparityFromOmega(d, w) + gross));
    }
  }
  cv::Mat missing = cv::Mat::zeros(s.size, CV_8U);
  missing(cv::Rect(0, 100, s.size.width, 20)).setTo(255);
  missing(cv::Rect(0, 80, 90, 40)).setTo(255);
  omega.setTo(std::nanf(""), missing);
  cv::Mat background = road.clone();
  const cv::Rect box(150, 85, 40, 12);
  background(box).setTo(0);
  omega(box).setTo(0.9f);  // foreground: must not be used
  const Eigen::Vector3d e1 = sf::epipoles(s.F()).e1;
  sf::ExtrapolationOptions o;
  o.model = model;
  o.stop_at_foreground = stop_at_foreground;
  ExtrapolationCase c;
  const cv::Mat out =
      sf::extrapolateOmega(omega, delta, background, e1.head<2>() / e1.z(), o, &c.filled);
  double sum = 0;
  for (int y = 0; y < s.size.height; ++y) {
    for (int x = 0; x < s.size.width; ++x) {
      // Pixels within 0.5 m of the region's side edges may have too few samples on their
      // segment (it runs along the edge, which also points to the vanishing point).
      if (!missing.at<uchar>(y, x) || !background.at<uchar>(y, x) ||
          std::abs(s.hit1(x, y).x()) > 3.5) {
        continue;
      }
      ++c.n;
      if (!std::isfinite(out.at<float>(y, x))) {
        c.all_finite = false;
        // Not filled: its segment to the epipole should run into the foreground box.
        cv::Point a(x, y), b(static_cast<int>(std::lround(e1.x() / e1.z())),
                             static_cast<int>(std::lround(e1.y() / e1.z())));
        if (!cv::clipLine(box, a, b)) ++c.unfilled_clear;
        continue;
      }
      ++c.finite;
      const double w = out.at<float>(y, x), t = truth.at<float>(y, x), d = delta.at<float>(y, x);
      const double e = std::abs(sf::disparityFromOmega(d, w) - sf::disparityFromOmega(d, t));
      c.worst = std::max(c.worst, e);
      sum += e;
    }
  }
  c.mean = c.finite ? sum / c.finite : 0;
  c.measured_kept = out.at<float>(75, 200) == omega.at<float>(75, 200);
  return c;
}

TEST(BackgroundFlow, ExtrapolationRecoversAPlane) {
  for (const auto model :
       {sf::ExtrapolationModel::kAffine, sf::ExtrapolationModel::kProportional}) {
    SCOPED_TRACE(sf::toString(model));
    // Skipping the foreground every pixel gets samples; stopping at it, the pixels whose
    // segment meets the foreground box first have none (the planes fill them).
    const ExtrapolationCase stopped = extrapolateRoad(model, 0.0, true);
    EXPECT_EQ(stopped.unfilled_clear, 0);
    EXPECT_GT(stopped.finite, stopped.n / 2);
    EXPECT_LT(stopped.finite, stopped.n);
    const ExtrapolationCase c = extrapolateRoad(model, 0.0);
    EXPECT_TRUE(c.all_finite);
    EXPECT_GE(c.filled, c.n);
    EXPECT_GT(c.n, 2000);
    EXPECT_TRUE(c.measured_kept);
    // Where it fills, stopping gives what skipping gives: the same samples up to the box.
    EXPECT_LE(stopped.mean, c.mean + 0.05);
    if (model == sf::ExtrapolationModel::kAffine) {
      // A plane's omega is affine in delta along each line; what remains is the samples'
      // rounding to pixels off the exact line (up to 0.5 px across it), amplified by
      // extrapolating over tens of pixels.
      EXPECT_LT(c.mean, 0.15);
      EXPECT_LT(c.worst, 1.0);
    } else {
      // The road's vanishing line passes through the epipole, so omega is proportional to the
      // distance from it -- up to the linearised de-rotation (this drive turns by 0.01 rad),
      // which moves where omega = 0 on each line by a fraction of a pixel.
      EXPECT_LT(c.mean, 0.5);
      EXPECT_LT(c.worst, 1.5);
    }
  }
}

TEST(BackgroundFlow, ProportionalExtrapolationResistsPatchesOfGrossErrors) {
  // SGM's wrong omegas come in patches (a wrong surface, a repetitive texture): they tilt the
  // line's slope, which a wide gap then amplifies, while the median ratio of the one-parameter
  // model ignores them. (With small Gaussian noise alone the line is as good: 1.15 px against
  // the proportional model's 1.30 px mean in this scene at 1 px sigma, measured.)
  const ExtrapolationCase affine = extrapolateRoad(sf::ExtrapolationModel::kAffine, 1.0);
  const ExtrapolationCase proportional =
      extrapolateRoad(sf::ExtrapolationModel::kProportional, 1.0);
  ASSERT_GT(proportional.n, 2000);
  EXPECT_LT(proportional.mean, 0.75 * affine.mean) << proportional.mean << " vs " << affine.mean;
}

// The extrapolation in a hole on the outer side of an object: a facade with omega = a delta on
// the whole line through the epipole, an object between the hole and the epipole, and beyond the
// object a farther, fronto-parallel surface (constant omega) around the epipole, which is all
// that the segment towards the epipole reaches. Mean disparity error (px) over the hole's
// filled pixels and how many of them were filled.
struct HoleFill {
  double mean_error = 0;
  int filled = 0, pixels = 0;
};
HoleFill extrapolateBesideAnObject(bool both_sides, bool stop_at_foreground) {
  const cv::Size size(240, 100);
  const Eigen::Vector2d epipole(140, 50);
  const double a = 0.002, far_omega = 0.05, far_radius = 38;
  cv::Mat delta(size, CV_32F), truth(size, CV_32F);
  for (int y = 0; y < size.height; ++y) {
    for (int x = 0; x < size.width; ++x) {
      const double d = (Eigen::Vector2d(x, y) - epipole).norm();
      delta.at<float>(y, x) = static_cast<float>(d);
      truth.at<float>(y, x) = static_cast<float>(d < far_radius ? far_omega : a * d);
    }
  }
  cv::Mat background(size, CV_8U, cv::Scalar(255));
  const cv::Rect object(80, 30, 23, 41), hole(60, 40, 20, 21);
  background(object).setTo(0);
  cv::Mat omega = truth.clone();
  omega(object).setTo(0.9f);  // foreground: must not be used
  omega(hole).setTo(std::nanf(""));
  sf::ExtrapolationOptions o;
  o.both_sides = both_sides;
  o.stop_at_foreground = stop_at_foreground;
  const cv::Mat out = sf::extrapolateOmega(omega, delta, background, epipole, o);
  HoleFill f;
  double sum = 0;
  for (int y = hole.y; y < hole.br().y; ++y) {
    for (int x = hole.x; x < hole.br().x; ++x) {
      ++f.pixels;
      const double d = delta.at<float>(y, x);
      const double w = out.at<float>(y, x);
      if (!std::isfinite(w)) continue;
      sum +=
          std::abs(sf::disparityFromOmega(d, w) - sf::disparityFromOmega(d, truth.at<float>(y, x)));
      ++f.filled;
    }
  }
  f.mean_error = f.filled ? sum / f.filled : 0;
  return f;
}

TEST(BackgroundFlow, ExtrapolationBesideAnObjectSamplesBothSides) {
  for (const bool stop : {true, false}) {
    SCOPED_TRACE(stop ? "stop at foreground" : "skip foreground");
    // Beyond p the facade goes on, so the nearest samples are its own.
    const HoleFill both = extrapolateBesideAnObject(true, stop);
    std::cout << "both sides: mean disparity error " << both.mean_error << " px\n";
    EXPECT_EQ(both.filled, both.pixels);
    EXPECT_LT(both.mean_error, 0.3);
  }
  // The paper's search: the segment alone, across the object, sees only the far surface, whose
  // omega / delta overshoots.
  const HoleFill skip = extrapolateBesideAnObject(false, false);
  std::cout << "towards the epipole, skipping the object: " << skip.mean_error << " px\n";
  EXPECT_EQ(skip.filled, skip.pixels);
  EXPECT_GT(skip.mean_error, 2.0);
  // Stopping at the object, the segment has no samples: the hole is left to the planes.
  EXPECT_EQ(extrapolateBesideAnObject(false, true).filled, 0);
}

TEST(BackgroundFlow, SgmExtrapolationAndPlanesOnAStreet) {
  const Street s(forwardDrive());
  cv::Mat foreground = cv::Mat::zeros(s.size, CV_8U);
  foreground(cv::Rect(200, 60, 40, 25)).setTo(255);  // an "instance": excluded everywhere
  const cv::Mat background = foreground == 0;
  const sf::BackgroundFlowResult r = sf::estimateBackgroundFlow(
      s.image(false), s.image(true), s.features(false), s.features(true), foreground, s.K, true);
  ASSERT_EQ(r.status, sf::BackgroundStatus::kOk) << r.status_text;
  EXPECT_GT(r.sift_matches, 50);
  EXPECT_TRUE(r.has_essential);
  // The epipole is where the translation points.
  const Eigen::Vector3d e = s.K * s.motion.t;
  // (~190 SIFT matches on a 320 x 120 image determine it to a few pixels.)
  EXPECT_LT((r.epipole - e.head<2>() / e.z()).norm(), 6.0) << r.status_text;
  // Nothing on the foreground.
  EXPECT_EQ(cv::countNonZero(r.flow_dense.valid & foreground), 0);
  const Score sgm = score(s, r.flow_sgm, background, true);
  const Score ext = score(s, r.flow_extrapolated, background, false);
  const Score dense = score(s, r.flow_dense, background, false);
  std::cout << "SGM: Fl " << sgm.fl << " % of " << sgm.density << " %; + extrapolation: Fl "
            << ext.fl << " %, density " << ext.density << " %; + planes: Fl " << dense.fl
            << " %, density " << dense.density << " %\n";
  EXPECT_LT(sgm.fl, 2.0) << r.status_text;
  EXPECT_GT(sgm.density, 60.0) << r.status_text;
  EXPECT_GT(ext.density, sgm.density);
  EXPECT_LT(ext.fl, 3.0) << r.status_text;
  EXPECT_GT(dense.density, 99.0);
  EXPECT_LT(dense.fl, 3.0) << r.status_text;
}

// A band of the road and of the right facade (8-16 m ahead) with weak features (half the
// contrast, a quarter of the score contrast). Along the road's columns and the facade's rows
// the true vz-ratio changes at every few pixels: plain vz-ratio labels have to step there, P1
// at each step, which the weak scores cannot pay, and the left-right check then rejects what
// SGM made of the band. Labels normalised to planes through the epipole hold one label along
// both, so more of the band is matched. Neither lets wrong matches through. Both label families
// (kAuto without masks) match as much of the band, and the far wall at constant depth too.
TEST(BackgroundFlow, PlaneNormalisedLabelsMatchMoreOfAWeaklyTexturedRoadAndFacade) {
  Street s(forwardDrive());
  const auto weak = [](const Eigen::Vector3d& X) {
    return X.z() > 8.0 && X.z() < 16.0 &&
           (std::abs(X.y() - 1.5) < 1e-6 || std::abs(X.x() - 6.0) < 1e-6);
  };
  s.weak = weak;
  cv::Mat band = cv::Mat::zeros(s.size, CV_8U);
  for (int y = 0; y < s.size.height; ++y)
    for (int x = 0; x < s.size.width; ++x)
      if (weak(s.hit1(x, y))) band.at<uchar>(y, x) = 255;
  ASSERT_GT(cv::countNonZero(band), 3000);
  sf::BackgroundFlowOptions o;
  o.run_extrapolation = false;  // SGM's own output
  const auto run = [&](sf::BackgroundFlowOptions::LabelFrame frame) {
    o.label_frame = frame;
    return sf::estimateBackgroundFlow(s.image(false), s.image(true), s.features(false),
                                      s.features(true), cv::Mat(), s.K, true, o);
  };
  using Frame = sf::BackgroundFlowOptions::LabelFrame;
  const sf::BackgroundFlowResult omega = run(Frame::kOmega);
  const sf::BackgroundFlowResult planes = run(Frame::kPlanesThroughEpipole);
  ASSERT_EQ(omega.status, sf::BackgroundStatus::kOk) << omega.status_text;
  ASSERT_EQ(planes.status, sf::BackgroundStatus::kOk) << planes.status_text;
  EXPECT_EQ(planes.label_frame, Frame::kPlanesThroughEpipole);
  EXPECT_NE(planes.status_text.find("plane-normalised"), std::string::npos);
  // Without instance masks kAuto adds the plain labels as a second family (the background may
  // hold cars, at nearly constant depth).
  const sf::BackgroundFlowResult both = run(Frame::kAuto);
  EXPECT_EQ(both.label_frame, Frame::kBoth);
  EXPECT_NE(both.status_text.find("plane-normalised + omega"), std::string::npos)
      << both.status_text;
  const cv::Mat rest = band == 0;
  const Score a = score(s, omega.flow_sgm, band, true), b = score(s, planes.flow_sgm, band, true);
  const Score ra = score(s, omega.flow_sgm, rest, true), rb = score(s, planes.flow_sgm, rest, true);
  std::cout << "weak band: omega labels Fl " << a.fl << " % at density " << a.density
            << " %, plane-normalised Fl " << b.fl << " % at " << b.density << " %; elsewhere "
            << ra.fl << " % at " << ra.density << " % / " << rb.fl << " % at " << rb.density
            << " %\n";
  // Measured: 31.7 against 57.5 % of the band matched, none of it wrong.
  EXPECT_LT(a.density, 45.0);
  EXPECT_GT(b.density, 50.0);
  EXPECT_LT(a.fl, 2.0);
  EXPECT_LT(b.fl, 2.0);
  // Elsewhere both match nearly everything right (0.6 against 0.07 % wrong with normalised
  // labels: they are first order in omega, and the far wall, at constant depth, is no plane
  // through the epipole).
  EXPECT_LT(ra.fl, 2.0);
  EXPECT_LT(rb.fl, 2.0);
  EXPECT_GT(rb.density, 50.0);
  const Score c = score(s, both.flow_sgm, band, true), rc = score(s, both.flow_sgm, rest, true);
  std::cout << "both families: band Fl " << c.fl << " % at " << c.density << " %, elsewhere "
            << rc.fl << " % at " << rc.density << " %\n";
  // Measured: 60.8 % of the band, none wrong; elsewhere 0.03 % wrong: the far wall takes the
  // plain family.
  EXPECT_GT(c.density, 50.0);
  EXPECT_LT(c.fl, 2.0);
  EXPECT_LT(rc.fl, rb.fl);
  EXPECT_GT(rc.density, 50.0);
}

TEST(BackgroundFlow, MatchesNextToTheForegroundOrTheBorderAreDroppedBeforeTheFill) {
  const Street s(forwardDrive());
  cv::Mat foreground = cv::Mat::zeros(s.size, CV_8U);
  foreground(cv::Rect(200, 60, 40, 25)).setTo(255);
  sf::BackgroundFlowOptions o;
  o.sgm_border_margin_px = 0;      // the mask's band alone (the border's: below)
  o.sgm_depth_edge_margin_px = 0;  // its own test below: which matches it sees depends on these
  const auto run = [&](int margin) {
    o.sgm_foreground_margin_px = margin;
    return sf::estimateBackgroundFlow(s.image(false), s.image(true), s.features(false),
                                      s.features(true), foreground, s.K, true, o);
  };
  const sf::BackgroundFlowResult keep = run(0), drop = run(6);
  ASSERT_EQ(keep.status, sf::BackgroundStatus::kOk) << keep.status_text;
  ASSERT_EQ(drop.status, sf::BackgroundStatus::kOk) << drop.status_text;
  // The band: background pixels within 6 px of the box (an elliptic dilation).
  cv::Mat band;
  cv::dilate(foreground, band, cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(13, 13)));
  band &= foreground == 0;
  const cv::Mat matched_keep = keep.omega_sgm == keep.omega_sgm;
  const cv::Mat matched_drop = drop.omega_sgm == drop.omega_sgm;
  const int in_band = cv::countNonZero(matched_keep & band);
  EXPECT_GT(in_band, 200);
  EXPECT_EQ(cv::countNonZero(matched_drop & band), 0);
  EXPECT_EQ(drop.margin_dropped, in_band);
  EXPECT_EQ(keep.margin_dropped, 0);
  // Outside the band the matches are the same, and the band is filled again.
  EXPECT_EQ(cv::countNonZero((matched_keep != matched_drop) & ~band), 0);
  EXPECT_EQ(cv::countNonZero(drop.flow_dense.valid & band), cv::countNonZero(band));

  // The border's band: its matches go too, the rest stays.
  o.sgm_border_margin_px = 6;
  const sf::BackgroundFlowResult edge = run(0);
  ASSERT_EQ(edge.status, sf::BackgroundStatus::kOk) << edge.status_text;
  cv::Mat border(s.size, CV_8U, cv::Scalar(255));
  border(cv::Rect(6, 6, s.size.width - 12, s.size.height - 12)).setTo(0);
  const cv::Mat matched_edge = edge.omega_sgm == edge.omega_sgm;
  EXPECT_GT(cv::countNonZero(matched_keep & border), 200);
  EXPECT_EQ(cv::countNonZero(matched_edge & border), 0);
  EXPECT_EQ(edge.margin_dropped, cv::countNonZero(matched_keep & border));
  EXPECT_EQ(cv::countNonZero((matched_keep != matched_edge) & ~border), 0);
}

// In the pipeline: with instance masks the matches nearSideOfDepthEdges flags go, the others
// stay; without masks nothing goes.
TEST(BackgroundFlow, MatchesOnTheNearSideOfDepthEdgesAreDroppedWithMasks) {
  const Street s(forwardDrive());
  cv::Mat foreground = cv::Mat::zeros(s.size, CV_8U);
  foreground(cv::Rect(200, 60, 40, 25)).setTo(255);
  sf::BackgroundFlowOptions o;
  const auto run = [&](int margin, const cv::Mat& fg) {
    o.sgm_depth_edge_margin_px = margin;
    return sf::estimateBackgroundFlow(s.image(false), s.image(true), s.features(false),
                                      s.features(true), fg, s.K, true, o);
  };
  const sf::BackgroundFlowResult keep = run(0, foreground), drop = run(6, foreground);
  ASSERT_EQ(keep.status, sf::BackgroundStatus::kOk) << keep.status_text;
  ASSERT_EQ(drop.status, sf::BackgroundStatus::kOk) << drop.status_text;
  const cv::Mat flagged = sf::nearSideOfDepthEdges(keep.omega_sgm, 6, o.sgm_depth_edge_ratio);
  const cv::Mat matched_keep = keep.omega_sgm == keep.omega_sgm;
  const cv::Mat matched_drop = drop.omega_sgm == drop.omega_sgm;
  EXPECT_GT(cv::countNonZero(flagged), 0);
  EXPECT_EQ(drop.depth_edge_dropped, cv::countNonZero(flagged));
  EXPECT_EQ(keep.depth_edge_dropped, 0);
  EXPECT_EQ(cv::countNonZero(matched_drop != (matched_keep & ~flagged)), 0);
  const sf::BackgroundFlowResult none = run(6, cv::Mat());
  ASSERT_EQ(none.status, sf::BackgroundStatus::kOk) << none.status_text;
  EXPECT_EQ(none.depth_edge_dropped, 0);
}

// A tree crown (near: omega 0.3) before a facade (far: 0.1), and holes in the matches. The
// crown's matched pixels within the radius of the facade's are flagged, the facade's never,
// nor missing pixels, nor crown pixels whose only far neighbours are missing ones. The scene is
// drawn `shift` columns to the right in an image `width` wide: a wide image puts the holes where
// OpenCV compares in SIMD registers (its vectorised CMP_NE says NaN != NaN is false, which once
// let the holes' NaN into the erosion, and a NaN minimum flags nothing).
namespace {
cv::Mat crownBeforeFacade(int width, int shift) {
  const float nan = std::numeric_limits<float>::quiet_NaN();
  cv::Mat omega(20, width, CV_32F, cv::Scalar(0.1f));
  omega.colRange(15 + shift, width).setTo(0.3f);
  omega(cv::Rect(10 + shift, 0, 5, 5)).setTo(nan);  // missing facade pixels next to the crown
  omega.at<float>(10, 16 + shift) = nan;
  // Missing pixels on the far side whose windows also hold matched facade pixels: they must not
  // hide them.
  omega(cv::Rect(13 + shift, 8, 2, 2)).setTo(nan);
  omega(cv::Rect(12 + shift, 14, 3, 1)).setTo(nan);
  // A hole inside the crown, 2 px behind its band: OpenCV's float erosion hands a NaN in the
  // window on to the output two columns to its left, a band pixel that must stay flagged.
  omega.at<float>(5, 17 + shift) = nan;
  return omega;
}

void expectNearBandFlagged(const cv::Mat& omega, const cv::Mat& flagged) {
  ASSERT_EQ(flagged.type(), CV_8UC1);
  for (int y = 0; y < omega.rows; ++y) {
    for (int x = 0; x < omega.cols; ++x) {
      // A facade pixel with omega 0.1 within 2 px (the square window) and not missing.
      bool far_near = false;
      for (int v = std::max(0, y - 2); v <= std::min(omega.rows - 1, y + 2); ++v) {
        for (int u = std::max(0, x - 2); u <= std::min(omega.cols - 1, x + 2); ++u) {
          far_near |= omega.at<float>(v, u) == 0.1f;
        }
      }
      const bool expected = omega.at<float>(y, x) == 0.3f && far_near;
      EXPECT_EQ(flagged.at<uchar>(y, x) != 0, expected) << "at (" << x << ", " << y << ")";
    }
  }
}
}  // namespace

TEST(BackgroundFlow, NearSideOfDepthEdgesFlagsTheNearBandOnly) {
  const cv::Mat omega = crownBeforeFacade(30, 0);
  const cv::Mat flagged = sf::nearSideOfDepthEdges(omega, 2, 2.0);
  expectNearBandFlagged(omega, flagged);
  EXPECT_EQ(cv::countNonZero(flagged.colRange(0, 15)), 0);
  EXPECT_EQ(cv::countNonZero(flagged.colRange(18, 30)), 0);
  EXPECT_EQ(flagged.at<uchar>(10, 16), 0);
  EXPECT_EQ(flagged.at<uchar>(0, 15), 0);  // its window's facade pixels are all missing
  EXPECT_NE(flagged.at<uchar>(10, 15), 0);
  EXPECT_NE(flagged.at<uchar>(9, 15), 0);  // missing pixels beside it, a matched one behind
  // Contraction (negative omega) is the same by |omega|; a ratio the edge does not reach flags
  // nothing.
  EXPECT_EQ(cv::countNonZero(sf::nearSideOfDepthEdges(-omega, 2, 2.0) != flagged), 0);
  EXPECT_EQ(cv::countNonZero(sf::nearSideOfDepthEdges(omega, 2, 3.5)), 0);
  EXPECT_THROW(sf::nearSideOfDepthEdges(cv::Mat(4, 4, CV_64F, cv::Scalar(0)), 2, 2.0), sf::Error);
  EXPECT_THROW(sf::nearSideOfDepthEdges(omega, -1, 2.0), sf::Error);
  EXPECT_THROW(sf::nearSideOfDepthEdges(omega, 2, 0.5), sf::Error);
}

TEST(BackgroundFlow, NearSideOfDepthEdgesKeepsHolesOutOfTheErosionInWideImages) {
  for (const int shift : {40, 61, 100}) {
    SCOPED_TRACE("shift " + std::to_string(shift));
    const cv::Mat omega = crownBeforeFacade(160, shift);
    expectNearBandFlagged(omega, sf::nearSideOfDepthEdges(omega, 2, 2.0));
  }
}

TEST(BackgroundFlow, PureRotationIsDegenerateAndUsesTheHomography) {
  const Street s(
      sf::RigidMotion(sf::rotationY(0.02) * sf::rotationX(0.005), Eigen::Vector3d::Zero()));
  const sf::BackgroundFlowResult r = sf::estimateBackgroundFlow(
      s.image(false), s.image(true), s.features(false), s.features(true), cv::Mat(), s.K, false);
  ASSERT_EQ(r.status, sf::BackgroundStatus::kDegenerate) << r.status_text;
  EXPECT_NE(r.status_text.find("homography"), std::string::npos);
  const cv::Mat all(s.size, CV_8U, cv::Scalar(255));
  const Score dense = score(s, r.flow_dense, all, false);
  EXPECT_GT(dense.density, 99.0);
  EXPECT_LT(dense.fl, 0.5);
  EXPECT_TRUE(cv::countNonZero(r.omega_dense == r.omega_dense) == 0);  // no omega: all NaN
}

TEST(BackgroundFlow, AnEgoMotionPriorJoinsTheRansacAndStandsInWhenSiftFails) {
  const Street s(forwardDrive());
  const cv::Mat all(s.size, CV_8U, cv::Scalar(255));
  // The F of the true motion (t at another scale: only its direction matters).
  const Eigen::Matrix3d prior =
      sf::fundamentalFromMotion(s.K, sf::RigidMotion(s.motion.R, 2.5 * s.motion.t));
  sf::BackgroundFlowOptions o;
  o.run_slanted_planes = false;  // the SGM and extrapolation steps tell enough
  const sf::BackgroundFlowResult plain = sf::estimateBackgroundFlow(
      s.image(false), s.image(true), s.features(false), s.features(true), cv::Mat(), s.K, true, o);
  ASSERT_EQ(plain.status, sf::BackgroundStatus::kOk) << plain.status_text;
  EXPECT_EQ(plain.prior_use, sf::EgoPriorUse::kNone);
  const sf::BackgroundFlowResult ranked =
      sf::estimateBackgroundFlow(s.image(false), s.image(true), s.features(false), s.features(true),
                                 cv::Mat(), s.K, true, o, &prior);
  ASSERT_EQ(ranked.status, sf::BackgroundStatus::kOk) << ranked.status_text;
  EXPECT_NE(ranked.prior_use, sf::EgoPriorUse::kNone);
  EXPECT_NE(ranked.prior_use, sf::EgoPriorUse::kFallback);
  // SIFT's F fails (more matches demanded than there are): the prior's F is used as it is.
  o.fundamental.min_matches = 100000;
  const sf::BackgroundFlowResult fallback =
      sf::estimateBackgroundFlow(s.image(false), s.image(true), s.features(false), s.features(true),
                                 cv::Mat(), s.K, true, o, &prior);
  ASSERT_EQ(fallback.status, sf::BackgroundStatus::kOk) << fallback.status_text;
  EXPECT_EQ(fallback.prior_use, sf::EgoPriorUse::kFallback);
  EXPECT_NE(fallback.status_text.find("prior"), std::string::npos);
  EXPECT_EQ(fallback.fit.status, sf::FitStatus::TooFewMatches);
  EXPECT_LT(std::min((fallback.F_used - prior / prior.norm()).norm(),
                     (fallback.F_used + prior / prior.norm()).norm()),
            1e-12);
  const Score sgm = score(s, fallback.flow_sgm, all, true);
  EXPECT_LT(sgm.fl, 2.0) << fallback.status_text;
  EXPECT_GT(sgm.density, 60.0) << fallback.status_text;
  // Without a prior the same options fail.
  const sf::BackgroundFlowResult none = sf::estimateBackgroundFlow(
      s.image(false), s.image(true), s.features(false), s.features(true), cv::Mat(), s.K, true, o);
  EXPECT_EQ(none.status, sf::BackgroundStatus::kFailed) << none.status_text;
}

// SIFT on a 2x input (SiftSource) for flow on the reduced images: the matches come back in the
// reduced images' pixels (on the true F of that grid), and there are more of them.
TEST(BackgroundFlow, SiftOnTheInputResolutionMapsToTheFlowsPixels) {
  const Street lo(forwardDrive());
  const Street hi = forwardDriveAt2x();
  const sf::SiftSource source{hi.image(false), hi.image(true)};
  const sf::BackgroundGeometry plain =
      sf::estimateBackgroundGeometry(lo.image(false), lo.image(true), cv::Mat(), lo.K, true);
  const sf::BackgroundGeometry sharp = sf::estimateBackgroundGeometry(
      lo.image(false), lo.image(true), cv::Mat(), lo.K, true, {}, nullptr, &source);
  // Each match against the true correspondence of its first point on lo's grid: median 0.056 px;
  // a mapping without the half-pixel shift (both points off by 0.25 px) gave 0.100.
  std::vector<double> d;
  for (size_t i = 0; i < sharp.p1.size(); ++i) {
    EXPECT_TRUE(cv::Rect2f(-0.5f, -0.5f, 320.f, 120.f).contains(sharp.p1[i]));
    const Eigen::Vector3d X2 = lo.motion.apply(lo.hit1(sharp.p1[i].x, sharp.p1[i].y));
    const Eigen::Vector3d q = lo.K * X2;
    d.push_back((q.head<2>() / q.z() - Eigen::Vector2d(sharp.p2[i].x, sharp.p2[i].y)).norm());
  }
  ASSERT_GT(d.size(), 20u);
  std::nth_element(d.begin(), d.begin() + d.size() / 2, d.end());
  EXPECT_LT(d[d.size() / 2], 0.08) << "median error of the matches";
  EXPECT_GT(sharp.p1.size(), 2 * plain.p1.size());
  EXPECT_EQ(sharp.fit.status, sf::FitStatus::Ok) << sharp.fit.reason;
  // A SIFT image smaller than the flow's is refused.
  const sf::SiftSource small{cv::Mat(60, 160, CV_8U, cv::Scalar(0)), cv::Mat(60, 160, CV_8U)};
  EXPECT_THROW(sf::estimateBackgroundGeometry(lo.image(false), lo.image(true), cv::Mat(), lo.K,
                                              true, {}, nullptr, &small),
               sf::Error);
}

// The SIFT fits' inlier threshold is at least sift_min_threshold_px pixels of the image SIFT
// runs on per 1242 px of its width: on the flow's own 320 px images a 4 px floor is 1.03 px, and
// with a 2x SiftSource it is 2.06 SIFT px, again 1.03 flow px. The fit's inliers are the matches
// within the threshold in force of its lines.
TEST(BackgroundFlow, TheSiftThresholdHasAFloorThatScalesWithTheSiftImage) {
  const Street lo(forwardDrive());
  const Street hi = forwardDriveAt2x();
  const sf::SiftSource source{hi.image(false), hi.image(true)};
  sf::BackgroundFlowOptions o;
  o.fundamental.inlier_threshold_px = 0.05;  // far below the keypoints' noise
  o.fundamental.min_inlier_ratio = 0.0;      // report the fit whatever its inlier share
  const auto inliersWithin = [](const sf::BackgroundGeometry& g, double px) {
    std::vector<Eigen::Vector2d> a, b;
    for (size_t i = 0; i < g.p1.size(); ++i) {
      a.emplace_back(g.p1[i].x, g.p1[i].y);
      b.emplace_back(g.p2[i].x, g.p2[i].y);
    }
    int n = 0;
    for (double e : sf::squaredEpipolarErrors(g.fit.F, a, b)) n += e <= px * px;
    return n;
  };
  for (const double floor_px : {0.0, 4.0}) {
    o.sift_min_threshold_px = floor_px;
    const sf::BackgroundGeometry plain =
        sf::estimateBackgroundGeometry(lo.image(false), lo.image(true), cv::Mat(), lo.K, true, o);
    const sf::BackgroundGeometry sharp = sf::estimateBackgroundGeometry(
        lo.image(false), lo.image(true), cv::Mat(), lo.K, true, o, nullptr, &source);
    ASSERT_GT(plain.fit.num_matches, 20);
    ASSERT_GT(sharp.fit.num_matches, 20);
    const double in_force = floor_px > 0 ? floor_px * 320 / 1242.0 : 0.05;  // flow pixels
    EXPECT_EQ(plain.fit.num_inliers, inliersWithin(plain, in_force));
    EXPECT_EQ(sharp.fit.num_inliers, inliersWithin(sharp, in_force));
    if (floor_px > 0) {
      EXPECT_EQ(plain.fit.status, sf::FitStatus::Ok) << plain.fit.reason;
      EXPECT_GT(plain.fit.num_inliers, plain.fit.num_matches / 2);
    } else {
      EXPECT_LT(plain.fit.num_inliers, inliersWithin(plain, 1.03));  // the floor matters
    }
  }
  o.sift_min_threshold_px = -1;
  EXPECT_THROW(
      sf::estimateBackgroundGeometry(lo.image(false), lo.image(true), cv::Mat(), lo.K, true, o),
      sf::Error);
}

// A frame's SIFT found once on the whole image and filtered by the mask afterwards gives the
// matches (and so the geometry) that a detection with the mask gives: cv::SIFT keeps its best
// keypoints before it applies a mask.
TEST(BackgroundFlow, CachedSiftGivesWhatAMaskedDetectionGives) {
  const Street s(forwardDrive());
  cv::Mat foreground = cv::Mat::zeros(s.size, CV_8U);
  foreground(cv::Rect(120, 30, 60, 50)).setTo(255);
  const sf::BackgroundFlowOptions o;
  const cv::Mat im1 = s.image(false), im2 = s.image(true);
  const sf::SiftKeypoints k1 = sf::detectSift(im1, o.sift_features);
  const sf::SiftKeypoints k2 = sf::detectSift(im2, o.sift_features);
  const sf::SiftCache cache{&k1, &k2};
  const sf::BackgroundGeometry fresh =
      sf::estimateBackgroundGeometry(im1, im2, foreground, s.K, true, o);
  const sf::BackgroundGeometry cached =
      sf::estimateBackgroundGeometry(im1, im2, foreground, s.K, true, o, nullptr, nullptr, &cache);
  ASSERT_GT(fresh.p1.size(), 50u);
  ASSERT_EQ(cached.p1.size(), fresh.p1.size());
  for (size_t i = 0; i < fresh.p1.size(); ++i) {
    EXPECT_EQ(cached.p1[i], fresh.p1[i]);
    EXPECT_EQ(cached.p2[i], fresh.p2[i]);
  }
  EXPECT_EQ((cached.fit.F - fresh.fit.F).norm(), 0.0);
  // Keypoints found with other settings, or on another image, are refused.
  const sf::SiftKeypoints other = sf::detectSift(im1, o.sift_features / 2);
  const sf::SiftCache stale{&other, &k2};
  EXPECT_THROW(
      sf::estimateBackgroundGeometry(im1, im2, foreground, s.K, true, o, nullptr, nullptr, &stale),
      sf::Error);
  cv::Mat big;
  cv::resize(im1, big, cv::Size(), 2, 2);
  const sf::SiftKeypoints wrong_image = sf::detectSift(big, o.sift_features);
  const sf::SiftCache wrong{&wrong_image, &k2};
  EXPECT_THROW(
      sf::estimateBackgroundGeometry(im1, im2, foreground, s.K, true, o, nullptr, nullptr, &wrong),
      sf::Error);
}

// selectByMask keeps a keypoint where the mask is set at its rounded position, with its
// descriptor row.
TEST(BackgroundFlow, SelectByMaskKeepsTheKeypointsOnTheMask) {
  sf::SiftKeypoints k;
  k.image_size = cv::Size(10, 8);
  k.max_features = 7;
  for (const cv::Point2f p : {cv::Point2f(2.4f, 3.0f), cv::Point2f(2.6f, 3.0f),
                              cv::Point2f(9.7f, 7.6f), cv::Point2f(0.f, 0.f)}) {
    k.keypoints.emplace_back(p, 1.f);
  }
  k.descriptors = (cv::Mat_<float>(4, 2) << 0, 1, 10, 11, 20, 21, 30, 31);
  cv::Mat mask = cv::Mat::zeros(k.image_size, CV_8U);
  mask.at<uchar>(3, 3) = 255;  // (2.6, 3) rounds here, (2.4, 3) to (2, 3)
  mask.at<uchar>(7, 9) = 255;  // (9.7, 7.6) rounds outside the image: clamped to the last pixel
  const sf::SiftKeypoints kept = sf::selectByMask(k, mask);
  ASSERT_EQ(kept.keypoints.size(), 2u);
  EXPECT_EQ(kept.keypoints[0].pt, cv::Point2f(2.6f, 3.0f));
  EXPECT_EQ(kept.keypoints[1].pt, cv::Point2f(9.7f, 7.6f));
  EXPECT_EQ(kept.descriptors.at<float>(0, 0), 10.f);
  EXPECT_EQ(kept.descriptors.at<float>(1, 1), 21.f);
  EXPECT_EQ(kept.max_features, 7);
  EXPECT_THROW(sf::selectByMask(k, cv::Mat::zeros(4, 4, CV_8U)), sf::Error);
}

// The geometry hook is called once, with the F the dense stages then use, when the stage ends
// ok; never when it degenerates.
TEST(BackgroundFlow, TheGeometryHookSeesTheFinalF) {
  const Street s(forwardDrive());
  int calls = 0;
  Eigen::Matrix3d seen = Eigen::Matrix3d::Zero();
  const auto hook = [&](const Eigen::Matrix3d& F) {
    ++calls;
    seen = F;
  };
  const sf::BackgroundFlowResult r = sf::estimateBackgroundFlow(
      s.image(false), s.image(true), s.features(false), s.features(true), cv::Mat(), s.K, true, {},
      nullptr, nullptr, nullptr, nullptr, hook);
  ASSERT_EQ(r.status, sf::BackgroundStatus::kOk) << r.status_text;
  EXPECT_EQ(calls, 1);
  EXPECT_EQ((seen - r.F_used).norm(), 0.0);
  const Street turn(
      sf::RigidMotion(sf::rotationY(0.02) * sf::rotationX(0.005), Eigen::Vector3d::Zero()));
  calls = 0;
  const sf::BackgroundFlowResult d = sf::estimateBackgroundFlow(
      turn.image(false), turn.image(true), turn.features(false), turn.features(true), cv::Mat(),
      turn.K, false, {}, nullptr, nullptr, nullptr, nullptr, hook);
  ASSERT_EQ(d.status, sf::BackgroundStatus::kDegenerate) << d.status_text;
  EXPECT_EQ(calls, 0);
}

// Without calibrated intrinsics the background still estimates E (with the K it is handed) for
// kBestOnMatches, where the network matches choose; never for F or E alone without calibration.
TEST(BackgroundFlow, EssentialWithAssumedIntrinsicsOnlyForTheCheckedChoice) {
  const Street s(forwardDrive());
  const cv::Mat a = s.image(false), b = s.image(true);
  sf::BackgroundFlowOptions o;
  const sf::BackgroundGeometry best =
      sf::estimateBackgroundGeometry(a, b, cv::Mat(), s.K, false, o);
  ASSERT_TRUE(best.has_essential);
  EXPECT_TRUE(best.essential.ok()) << best.essential.reason;
  o.essential_with_assumed_intrinsics = false;
  EXPECT_FALSE(sf::estimateBackgroundGeometry(a, b, cv::Mat(), s.K, false, o).has_essential);
  o.essential_with_assumed_intrinsics = true;
  o.geometry = sf::BackgroundFlowOptions::Geometry::kFundamental;
  EXPECT_FALSE(sf::estimateBackgroundGeometry(a, b, cv::Mat(), s.K, false, o).has_essential);
  o.geometry = sf::BackgroundFlowOptions::Geometry::kEssential;
  EXPECT_FALSE(sf::estimateBackgroundGeometry(a, b, cv::Mat(), s.K, false, o).has_essential);
  EXPECT_TRUE(sf::estimateBackgroundGeometry(a, b, cv::Mat(), s.K, true, o).has_essential);
}

TEST(BackgroundFlow, BadInputsThrow) {
  const Street s(forwardDrive());
  const sf::FeatureMap f = s.features(false);
  const cv::Mat im = s.image(false);
  EXPECT_THROW(sf::estimateBackgroundFlow(im, cv::Mat(10, 10, CV_8U), f, f, cv::Mat(), s.K, false),
               sf::Error);
  EXPECT_THROW(
      sf::estimateBackgroundFlow(im, im, sf::FeatureMap(10, 10, 4), f, cv::Mat(), s.K, false),
      sf::Error);
  EXPECT_THROW(sf::estimateBackgroundFlow(im, im, f, f, cv::Mat(5, 5, CV_8U), s.K, false),
               sf::Error);
  const sf::FlowField wrong_size(cv::Mat(5, 5, CV_32FC2), cv::Mat(5, 5, CV_8U));
  EXPECT_THROW(sf::estimateBackgroundFlow(im, im, f, f, cv::Mat(), s.K, true, {}, nullptr, nullptr,
                                          &wrong_size),
               sf::Error);
}

// Geometry::kBestOnMatches: the independent matches decide between the 8-point F and the
// 5-point E. Matches placed exactly on one model's epipolar lines must choose that model; the
// true flow must choose one whose epipole is right; kFundamental ignores the matches.
TEST(BackgroundFlow, IndependentMatchesChooseBetweenFAndE) {
  const Street s(forwardDrive());
  const cv::Mat i1 = s.image(false), i2 = s.image(true);
  const sf::FeatureMap f1 = s.features(false), f2 = s.features(true);
  // The true flow on a 3-px grid (pixels that stay in view).
  sf::FlowField truth(cv::Mat(s.size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(s.size, CV_8U));
  for (int y = 0; y < s.size.height; y += 3)
    for (int x = 0; x < s.size.width; x += 3) {
      if (!s.inView2(x, y)) continue;
      truth.flow.at<cv::Vec2f>(y, x) = s.trueFlow(x, y);
      truth.valid.at<uchar>(y, x) = 255;
    }
  sf::BackgroundFlowOptions only_f;
  only_f.geometry = sf::BackgroundFlowOptions::Geometry::kFundamental;
  const sf::BackgroundFlowResult rf = sf::estimateBackgroundFlow(
      i1, i2, f1, f2, cv::Mat(), s.K, true, only_f, nullptr, nullptr, &truth);
  ASSERT_EQ(rf.status, sf::BackgroundStatus::kOk) << rf.status_text;
  ASSERT_TRUE(rf.has_essential && rf.essential.ok());
  EXPECT_EQ(rf.check_matches, 0);
  EXPECT_FALSE(rf.used_essential);
  const Eigen::Matrix3d F = rf.fit.F;
  const Eigen::Matrix3d F_e = sf::fundamentalFromEssential(rf.essential.E, s.K, s.K);

  // The true matches moved onto one model's epipolar lines in image 2.
  auto onLinesOf = [&](const Eigen::Matrix3d& G) {
    sf::FlowField m = truth;
    m.flow = truth.flow.clone();
    for (int y = 0; y < s.size.height; ++y)
      for (int x = 0; x < s.size.width; ++x) {
        if (!m.valid.at<uchar>(y, x)) continue;
        cv::Vec2f& u = m.flow.at<cv::Vec2f>(y, x);
        const Eigen::Vector3d l = G * Eigen::Vector3d(x, y, 1);
        const Eigen::Vector2d q(x + u[0], y + u[1]);
        const double d = (l.dot(Eigen::Vector3d(q.x(), q.y(), 1))) / l.head<2>().squaredNorm();
        u[0] -= static_cast<float>(d * l.x());
        u[1] -= static_cast<float>(d * l.y());
      }
    return m;
  };
  const sf::FlowField on_e = onLinesOf(F_e), on_f = onLinesOf(F);
  const sf::BackgroundFlowResult re =
      sf::estimateBackgroundFlow(i1, i2, f1, f2, cv::Mat(), s.K, true, {}, nullptr, nullptr, &on_e);
  EXPECT_GT(re.check_matches, 1000);
  EXPECT_LT(re.check_median_E_px, re.check_median_F_px);
  EXPECT_TRUE(re.used_essential) << re.status_text;
  EXPECT_NE(re.status_text.find("chosen on"), std::string::npos) << re.status_text;
  const sf::BackgroundFlowResult rF =
      sf::estimateBackgroundFlow(i1, i2, f1, f2, cv::Mat(), s.K, true, {}, nullptr, nullptr, &on_f);
  EXPECT_LT(rF.check_median_F_px, rF.check_median_E_px);
  EXPECT_FALSE(rF.used_essential) << rF.status_text;

  // With the true flow: whichever is chosen agrees with the matches better, and is right.
  const sf::BackgroundFlowResult rt = sf::estimateBackgroundFlow(
      i1, i2, f1, f2, cv::Mat(), s.K, true, {}, nullptr, nullptr, &truth);
  EXPECT_EQ(rt.used_essential, rt.check_median_E_px < rt.check_median_F_px);
  const Eigen::Vector3d e = s.K * s.motion.t;
  EXPECT_LT((rt.epipole - e.head<2>() / e.z()).norm(), 6.0) << rt.status_text;
}

// The ground below the horizon: omega = b (y - e_y) over a road, a sidewalk 10 % steeper over
// more pixels than the road, a parked-car-sized patch nearer than the road, a texture-less patch
// matched as far away (omega 0), missing pixels and a masked object. groundSlope finds the
// road's b (the farthest well-supported surface, not the commonest) within its 2 % bins;
// raiseToGround lifts what lies under
// factor * b (y - e_y) -- the far-matched patch -- and leaves the nearer patch, the rows within
// the horizon margin, the object and the missing pixels alone. Contraction mirrors it.
TEST(BackgroundFlow, TheGroundBoundsTheBackgroundBelowTheHorizon) {
  const int w = 120, h = 80;
  const double ey = 30.5, b = 0.004;
  cv::Mat omega(h, w, CV_32F, cv::Scalar(std::numeric_limits<float>::quiet_NaN()));
  for (int y = 31; y < h; ++y) {
    omega(cv::Rect(0, y, 50, 1)).setTo(static_cast<float>(b * (y - ey)));
    omega(cv::Rect(50, y, w - 50, 1)).setTo(static_cast<float>(1.1 * b * (y - ey)));
  }
  const cv::Rect nearer(10, 50, 20, 15), far(70, 55, 30, 20), object(40, 40, 15, 15);
  for (int y = nearer.y; y < nearer.br().y; ++y) {
    omega(cv::Rect(nearer.x, y, nearer.width, 1)).setTo(static_cast<float>(2.5 * b * (y - ey)));
  }
  omega(far).setTo(0.f);
  omega(cv::Rect(0, 70, 8, 4)).setTo(std::numeric_limits<float>::quiet_NaN());
  cv::Mat background(h, w, CV_8U, cv::Scalar(255));
  background(object).setTo(0);
  omega(object).setTo(0.f);

  const double found = sf::groundSlope(omega, background, ey, 1.0, 4);
  EXPECT_NEAR(found, b, 0.02 * b);
  EXPECT_EQ(sf::groundSlope(omega, background, ey, 1.0, 4, h * w), 0.0);  // too few samples

  const sf::GroundPlane ground = sf::GroundPlane::fromSlope(found, ey);
  cv::Mat raised = omega.clone();
  const int n = sf::raiseToGround(raised, background, ey, 1.0, ground, 0.9, 4);
  EXPECT_EQ(n, far.area());
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      const float before = omega.at<float>(y, x), after = raised.at<float>(y, x);
      if (far.contains(cv::Point(x, y))) {
        EXPECT_NEAR(after, 0.9 * found * (y - ey), 1e-6) << "at (" << x << ", " << y << ")";
      } else if (std::isnan(before)) {
        EXPECT_TRUE(std::isnan(after)) << "at (" << x << ", " << y << ")";
      } else {
        EXPECT_EQ(after, before) << "at (" << x << ", " << y << ")";
      }
    }
  }
  // Within the margin below the horizon nothing moves.
  cv::Mat margin = omega.clone();
  margin(cv::Rect(0, 31, w, 10)).setTo(0.f);
  cv::Mat margin_raised = margin.clone();
  sf::raiseToGround(margin_raised, background, ey, 1.0, ground, 0.9, 11);
  EXPECT_EQ(cv::countNonZero(margin_raised.rowRange(31, 41) != margin.rowRange(31, 41)), 0);

  // Contraction: omega = -b (y - e_y); the far patch is raised towards -0.9 b (y - e_y).
  const cv::Mat neg = -omega;
  EXPECT_NEAR(sf::groundSlope(neg, background, ey, -1.0, 4), b, 0.02 * b);
  cv::Mat neg_raised = neg.clone();
  EXPECT_EQ(sf::raiseToGround(neg_raised, background, ey, -1.0, ground, 0.9, 4), far.area());
  EXPECT_NEAR(neg_raised.at<float>(60, 80), -0.9 * found * (60 - ey), 1e-6);

  EXPECT_THROW(sf::groundSlope(cv::Mat(h, w, CV_64F), background, ey, 1.0, 4), sf::Error);
  EXPECT_THROW(sf::groundSlope(omega, background, ey, 0.5, 4), sf::Error);
  EXPECT_THROW(sf::raiseToGround(raised, background, ey, 1.0, ground, 0.9, 0), sf::Error);
  EXPECT_THROW(sf::raiseToGround(raised, background, ey, 1.0, ground, -0.5, 4), sf::Error);
  const sf::GroundPlane bad{std::numeric_limits<double>::infinity(), b, 0.0};
  EXPECT_THROW(sf::raiseToGround(raised, background, ey, 1.0, bad, 0.9, 4), sf::Error);
}

// A camera rolled by 0.02 rad tilts the ground's omega: b (y - e_y) + a (x - e_x) with
// a = -0.02 b (the road's horizon through the epipole, rising to the right). The slope alone
// leaves the left side's far-matched pavement ~15 % under the road near the horizon;
// fitGroundPlane recovers a and b from the histogram's slope, and the bound then lifts the patch
// onto the tilted road. A sidewalk 10 % steeper on the right, where the tilt lowers the road,
// starts inside the 4 % band of the slope-only model: it pulls a towards 0, by about a quarter.
TEST(BackgroundFlow, TheGroundPlaneFollowsTheCamerasRoll) {
  const int w = 300, h = 100;
  const Eigen::Vector2d e(140.0, 30.5);
  const double b = 0.004, a = -0.02 * b;
  const auto road = [&](int x, int y) { return a * (x - e.x()) + b * (y - e.y()); };
  const cv::Rect far(5, 40, 30, 15);
  const auto scene = [&](bool sidewalk) {
    cv::Mat omega(h, w, CV_32F, cv::Scalar(std::numeric_limits<float>::quiet_NaN()));
    cv::RNG rng(7);
    for (int y = 32; y < h; ++y) {
      for (int x = 0; x < w; ++x) {
        const double v = sidewalk && x >= 240 ? 1.1 * road(x, y) : road(x, y);
        omega.at<float>(y, x) = static_cast<float>(v * (1.0 + rng.gaussian(0.005)));
      }
    }
    omega(far).setTo(0.f);
    return omega;
  };
  const cv::Mat background(h, w, CV_8U, cv::Scalar(255));
  {
    const cv::Mat omega = scene(false);
    const double slope = sf::groundSlope(omega, background, e.y(), 1.0, 4);
    const sf::GroundPlane plane = sf::fitGroundPlane(omega, background, e, 1.0, 4, slope);
    EXPECT_NEAR(plane.b, b, 0.01 * b);
    EXPECT_NEAR(plane.a, a, 0.05 * std::abs(a));
  }
  const cv::Mat omega = scene(true);
  const double slope = sf::groundSlope(omega, background, e.y(), 1.0, 4);
  ASSERT_GT(slope, 0.0);
  const sf::GroundPlane plane = sf::fitGroundPlane(omega, background, e, 1.0, 4, slope);
  EXPECT_NEAR(plane.b, b, 0.02 * b);
  EXPECT_NEAR(plane.a, a, 0.3 * std::abs(a));
  EXPECT_NEAR(plane.at(e.x(), e.y()), 0.0, 1e-9);  // the horizon passes through the epipole
  // No rounds: groundSlope's model.
  const sf::GroundPlane flat = sf::fitGroundPlane(omega, background, e, 1.0, 4, slope, 0.04, 0);
  EXPECT_EQ(flat.a, 0.0);
  EXPECT_EQ(flat.b, slope);

  cv::Mat raised = omega.clone();
  EXPECT_GE(sf::raiseToGround(raised, background, e.y(), 1.0, plane, 1.0, 4), far.area());
  const cv::Point in_far(10, 45);
  EXPECT_NEAR(raised.at<float>(in_far), road(in_far.x, in_far.y), 0.03 * road(in_far.x, in_far.y));
  cv::Mat flat_raised = omega.clone();
  sf::raiseToGround(flat_raised, background, e.y(), 1.0, flat, 1.0, 4);
  EXPECT_LT(flat_raised.at<float>(in_far), 0.9 * road(in_far.x, in_far.y));

  // Contraction mirrors it.
  const sf::GroundPlane neg = sf::fitGroundPlane(-omega, background, e, -1.0, 4, slope);
  EXPECT_NEAR(neg.a, plane.a, 1e-12);
  EXPECT_NEAR(neg.b, plane.b, 1e-12);
  // Too few pixels in the band: the slope-only plane.
  const sf::GroundPlane few =
      sf::fitGroundPlane(omega, background, e, 1.0, 4, slope, 0.04, 4, h * w);
  EXPECT_EQ(few.a, 0.0);
  EXPECT_THROW(sf::fitGroundPlane(omega, background, e, 1.0, 4, 0.0), sf::Error);
  EXPECT_THROW(sf::fitGroundPlane(omega, background, Eigen::Vector2d(NAN, 30.0), 1.0, 4, slope),
               sf::Error);
}
