#include "semantic_flow/geometry/flow_triangulation.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <sstream>

#include <opencv2/calib3d.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/fundamental_estimation.h"

namespace semantic_flow {

namespace {

constexpr double kRadToDeg = 180.0 / 3.14159265358979323846;

bool isZero(const Eigen::Matrix3d& F) {
  return !(F.cwiseAbs().maxCoeff() > 0.0);
}

cv::Mat toCv(const Eigen::Matrix3d& M) {
  cv::Mat out(3, 3, CV_64F);
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) out.at<double>(r, c) = M(r, c);
  return out;
}

Eigen::Matrix3d matFromCv(const cv::Mat& M) {
  Eigen::Matrix3d out;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) out(r, c) = M.at<double>(r, c);
  return out;
}

double median(std::vector<double> v) {
  if (v.empty()) return 0;
  const auto mid = v.begin() + static_cast<std::ptrdiff_t>(v.size() / 2);
  std::nth_element(v.begin(), mid, v.end());
  return *mid;
}

Eigen::Vector2d flowAt(const FlowField& flow, int x, int y) {
  const cv::Vec2f f = flow.flow.at<cv::Vec2f>(y, x);
  return Eigen::Vector2d(f[0], f[1]);
}

bool validAt(const FlowField& flow, int x, int y) {
  if (!flow.valid.empty() && !flow.valid.at<uchar>(y, x)) return false;
  const cv::Vec2f f = flow.flow.at<cv::Vec2f>(y, x);
  return std::isfinite(f[0]) && std::isfinite(f[1]);
}

bool inRegion(const cv::Mat& region, int x, int y) {
  return region.empty() || region.at<uchar>(y, x) != 0;
}

void checkFlow(const FlowField& flow, const char* who) {
  if (flow.empty() || flow.flow.type() != CV_32FC2 ||
      (!flow.valid.empty() && (flow.valid.size() != flow.size() || flow.valid.type() != CV_8UC1))) {
    throw Error(std::string(who) + ": flow must be CV_32FC2 with an image-sized CV_8U valid mask");
  }
}

void checkK(const Eigen::Matrix3d& K, const char* who) {
  if (!K.allFinite() || std::abs(K.determinant()) < 1e-12) {
    throw Error(std::string(who) + ": K must be a finite, invertible intrinsics matrix");
  }
}

// One part's geometry at unit scale, with what the per-pixel tests need.
struct PartModel {
  RigidMotion unit;  // |t| = 1
  Eigen::Matrix3d F;
  Eigen::Matrix3d K_inv;
  Eigen::Vector2d e1 = Eigen::Vector2d::Zero();  // image-1 epipole (pixels) unless at infinity
  bool e1_finite = false;
};

enum class Outcome { kOk, kBehind, kNearEpipole, kLowParallax, kOffEpipolar };

// The unit-scale point of pixel (x, y) with flow u, or why not. The checks run in the order
// off-epipolar, near-epipole, parallax, cheirality (the first failing one is reported).
Outcome classify(const PartModel& m, const TriangulationOptions& o, int x, int y,
                 const Eigen::Vector2d& u, Eigen::Vector3d* X) {
  const Eigen::Vector2d p(x, y);
  if (symmetricEpipolarDistance(m.F, p, p + u) > o.max_epipolar_error_px) {
    return Outcome::kOffEpipolar;
  }
  if (m.e1_finite && (p - m.e1).norm() < o.min_epipole_distance_px) return Outcome::kNearEpipole;
  double parallax = 0;
  if (!triangulateMidpoint(m.unit, m.K_inv, p, u, X, &parallax) || parallax < o.min_parallax_deg) {
    return Outcome::kLowParallax;
  }
  if (!(X->z() > 0) || !((m.unit.R * *X + m.unit.t).z() > 0)) return Outcome::kBehind;
  return Outcome::kOk;
}

void count(Outcome r, PartTriangulation* part) {
  switch (r) {
    case Outcome::kBehind:
      ++part->rejected.behind;
      break;
    case Outcome::kNearEpipole:
      ++part->rejected.near_epipole;
      break;
    case Outcome::kLowParallax:
      ++part->rejected.low_parallax;
      break;
    case Outcome::kOffEpipolar:
      ++part->rejected.off_epipolar;
      break;
    case Outcome::kOk:
      break;
  }
}

// The road-contact scale of an object (see the header): median over the columns of its mask
// of the background depth just below its lowest pixel over its own unit-scale depth there.
bool contactScale(const PartModel& object, const cv::Mat& mask, const cv::Mat& ids,
                  const PartModel& background, double background_scale, const FlowField& flow,
                  const TriangulationOptions& o, double* scale, int* columns) {
  const cv::Rect box = cv::boundingRect(mask);
  // The lowest mask pixel of each column; only the columns reaching down to within
  // contact_height_fraction of the object's height of its lowest row stand on the road (the
  // wheels; higher bottoms are bumpers and sills with road seen under them).
  std::vector<int> bottoms(static_cast<size_t>(box.width), -1);
  int lowest = -1;
  for (int x = box.x; x < box.x + box.width; ++x) {
    for (int y = box.y + box.height - 1; y >= box.y; --y) {
      if (mask.at<uchar>(y, x)) {
        bottoms[static_cast<size_t>(x - box.x)] = y;
        lowest = std::max(lowest, y);
        break;
      }
    }
  }
  const int tolerance =
      std::max(1, static_cast<int>(std::lround(o.contact_height_fraction * box.height)));
  std::vector<double> ratios;
  for (int x = box.x; x < box.x + box.width; ++x) {
    const int bottom = bottoms[static_cast<size_t>(x - box.x)];
    if (bottom < 0 || bottom < lowest - tolerance || bottom + 1 >= mask.rows) continue;
    // The object's depth at its lowest pixels (the bottom three of the column, the first that
    // triangulates: the boundary pixel's flow is often mixed with the road's).
    double z_object = 0;
    for (int y = bottom; y > bottom - 3 && y >= 0 && mask.at<uchar>(y, x); --y) {
      Eigen::Vector3d X;
      if (validAt(flow, x, y) &&
          classify(object, o, x, y, flowAt(flow, x, y), &X) == Outcome::kOk) {
        z_object = X.z();
        break;
      }
    }
    if (!(z_object > 0)) continue;
    double z_road = 0;
    for (int y = bottom + 1; y <= bottom + o.contact_band_px && y < mask.rows; ++y) {
      if (ids.at<uint16_t>(y, x) != 0) break;  // another object below: no road contact here
      Eigen::Vector3d X;
      if (validAt(flow, x, y) &&
          classify(background, o, x, y, flowAt(flow, x, y), &X) == Outcome::kOk) {
        z_road = X.z() * background_scale;
        break;
      }
    }
    if (z_road > 0) ratios.push_back(z_road / z_object);
  }
  *columns = static_cast<int>(ratios.size());
  if (*columns < o.min_contact_columns) return false;
  *scale = median(ratios);
  return *scale > 0 && std::isfinite(*scale);
}

}  // namespace

bool triangulateMidpoint(const RigidMotion& motion, const Eigen::Matrix3d& K_inv,
                         const Eigen::Vector2d& p, const Eigen::Vector2d& u, Eigen::Vector3d* X,
                         double* parallax_deg) {
  // Rays X = l1 a (camera 1) and X = c + l2 b (camera 2's centre c = -R^T t), camera-1 frame.
  const Eigen::Vector3d a = K_inv * p.homogeneous();
  const Eigen::Vector3d b = motion.R.transpose() * (K_inv * (p + u).homogeneous());
  const Eigen::Vector3d c = -(motion.R.transpose() * motion.t);
  const double A = a.dot(a), B = a.dot(b), C = b.dot(b), D = a.dot(c), E = b.dot(c);
  // Normal equations of min |l1 a - c - l2 b|^2: [A -B; B -C] (l1, l2) = (D, E).
  const double det = B * B - A * C;  // -|a x b|^2
  if (parallax_deg) {
    *parallax_deg = std::acos(std::clamp(B / std::sqrt(A * C), -1.0, 1.0)) * kRadToDeg;
  }
  if (!(std::abs(det) > 1e-14 * A * C)) return false;
  const double l1 = (B * E - C * D) / det;
  const double l2 = (A * E - B * D) / det;
  *X = 0.5 * (l1 * a + c + l2 * b);
  return X->allFinite();
}

MotionFromFlow motionFromFundamental(const Eigen::Matrix3d& F, const Eigen::Matrix3d& K,
                                     const FlowField& flow, const cv::Mat& region,
                                     int max_samples) {
  checkFlow(flow, "motionFromFundamental");
  checkK(K, "motionFromFundamental");
  if (!region.empty() && (region.size() != flow.size() || region.type() != CV_8UC1)) {
    throw Error("motionFromFundamental: region must be an image-sized CV_8U mask");
  }
  MotionFromFlow out;
  if (isZero(F) || !F.allFinite()) {
    out.reason = "no epipolar geometry (zero F)";
    return out;
  }
  // The correspondences: a grid over the region fine enough for about max_samples of them.
  const int usable = region.empty() ? flow.size().area() : cv::countNonZero(region);
  const int step = std::max(
      1, static_cast<int>(std::sqrt(static_cast<double>(usable) / std::max(1, max_samples))));
  std::vector<Eigen::Vector2d> p, u;
  for (int y = 0; y < flow.size().height; y += step) {
    for (int x = 0; x < flow.size().width; x += step) {
      if (!inRegion(region, x, y) || !validAt(flow, x, y)) continue;
      p.emplace_back(x, y);
      u.push_back(flowAt(flow, x, y));
    }
  }
  out.samples = static_cast<int>(p.size());
  if (out.samples < 8) {
    out.reason = "fewer than 8 flow correspondences to decide the cheirality";
    return out;
  }
  // E = K^T F K on the essential manifold; its four (R, t) candidates.
  const Eigen::Matrix3d E = essentialFromFundamental(F, K, K);
  cv::Mat R1, R2, t;
  cv::decomposeEssentialMat(toCv(E), R1, R2, t);
  const Eigen::Vector3d te(t.at<double>(0), t.at<double>(1), t.at<double>(2));
  const Eigen::Matrix3d K_inv = K.inverse();
  const RigidMotion candidates[4] = {
      RigidMotion(matFromCv(R1), te), RigidMotion(matFromCv(R1), -te),
      RigidMotion(matFromCv(R2), te), RigidMotion(matFromCv(R2), -te)};
  for (const RigidMotion& m : candidates) {
    int in_front = 0;
    for (size_t i = 0; i < p.size(); ++i) {
      Eigen::Vector3d X;
      if (!triangulateMidpoint(m, K_inv, p[i], u[i], &X)) continue;
      in_front += X.z() > 0 && (m.R * X + m.t).z() > 0;
    }
    if (in_front > out.in_front) {
      out.in_front = in_front;
      out.motion = m;
      out.motion.t.normalize();
    }
  }
  if (2 * out.in_front <= out.samples) {
    std::ostringstream s;
    s << "no decomposition of E puts most correspondences in front of both cameras (best "
      << out.in_front << " of " << out.samples << ")";
    out.reason = s.str();
    return out;
  }
  out.ok = true;
  return out;
}

SceneTriangulation triangulateScene(const FlowField& flow, const cv::Mat& instances,
                                    const std::vector<RigidPartGeometry>& parts,
                                    const Eigen::Matrix3d& K, const TriangulationOptions& o) {
  checkFlow(flow, "triangulateScene");
  checkK(K, "triangulateScene");
  if (o.stride < 1 || !(o.max_depth > 0) || o.min_epipole_distance_px < 0 ||
      o.min_parallax_deg < 0 || !(o.max_epipolar_error_px > 0) || o.contact_band_px < 1 ||
      !(o.contact_height_fraction >= 0) || o.min_contact_columns < 1 || o.motion_samples < 8) {
    throw Error(
        "triangulateScene: invalid options (need stride >= 1, max_depth > 0, "
        "max_epipolar_error_px > 0, contact_band_px >= 1, min_contact_columns >= 1, "
        "motion_samples >= 8, non-negative epipole distance and parallax)");
  }
  const cv::Size size = flow.size();
  cv::Mat ids;
  if (instances.empty()) {
    ids = cv::Mat::zeros(size, CV_16U);
  } else {
    if (instances.size() != size || instances.channels() != 1 ||
        (instances.depth() != CV_16U && instances.depth() != CV_8U)) {
      throw Error("triangulateScene: instances must be image-sized 8- or 16-bit ids");
    }
    instances.convertTo(ids, CV_16U);
  }
  SceneTriangulation out;
  out.depth = cv::Mat(size, CV_32F, cv::Scalar(std::numeric_limits<float>::quiet_NaN()));
  const Eigen::Matrix3d K_inv = K.inverse();
  bool have_background = false;
  PartModel background;
  double background_scale = 0;
  bool background_metric = false;

  for (const RigidPartGeometry& g : parts) {
    PartTriangulation part;
    part.instance_id = g.instance_id;
    const cv::Mat mask = ids == g.instance_id;
    const MotionFromFlow motion = motionFromFundamental(g.F, K, flow, mask, o.motion_samples);
    if (!motion.ok) {
      part.reason = "left out: " + motion.reason;
      out.parts.push_back(part);
      continue;
    }
    part.has_motion = true;
    part.motion = motion.motion;
    PartModel model;
    model.unit = motion.motion;
    model.F = g.F;
    model.K_inv = K_inv;
    const Eigen::Vector3d e1 = epipoles(g.F).e1;
    model.e1_finite = e1.z() * 1e6 > e1.head<2>().norm();
    if (model.e1_finite) model.e1 = e1.head<2>() / e1.z();

    std::ostringstream how;
    if (g.translation_norm > 0) {
      part.scale = g.translation_norm;
      part.metric = true;
      how << "metric: |t| = " << g.translation_norm << " given";
    } else if (g.instance_id == 0) {
      part.scale = 1.0;
      how << "up to scale: |t| = 1";
    } else if (!o.place_objects) {
      part.reason = "left out: no scale for an object (place_objects is off)";
      out.parts.push_back(part);
      continue;
    } else if (!have_background) {
      part.reason = "left out: no triangulated background to take the object's scale from";
      out.parts.push_back(part);
      continue;
    } else {
      double scale = 0;
      if (!contactScale(model, mask, ids, background, background_scale, flow, o, &scale,
                        &part.contact_columns)) {
        part.reason = "left out: " + std::to_string(part.contact_columns) +
                      " columns of road contact below the mask (need " +
                      std::to_string(o.min_contact_columns) + ")";
        out.parts.push_back(part);
        continue;
      }
      part.scale = scale;
      part.metric = background_metric;
      how << "scaled by its road contact: |t| = " << scale << " from " << part.contact_columns
          << " columns";
    }
    part.motion = RigidMotion(model.unit.R, model.unit.t * part.scale);
    part.included = true;

    for (int y = 0; y < size.height; y += o.stride) {
      for (int x = 0; x < size.width; x += o.stride) {
        if (!mask.at<uchar>(y, x) || !validAt(flow, x, y)) continue;
        Eigen::Vector3d X;
        const Outcome r = classify(model, o, x, y, flowAt(flow, x, y), &X);
        if (r != Outcome::kOk) {
          count(r, &part);
          continue;
        }
        X *= part.scale;
        if (X.z() > o.max_depth) {
          ++part.rejected.too_far;
          continue;
        }
        ScenePoint pt;
        pt.X = X.cast<float>();
        pt.u = x;
        pt.v = y;
        pt.instance_id = g.instance_id;
        out.points.push_back(pt);
        out.depth.at<float>(y, x) = static_cast<float>(X.z());
        ++part.points;
      }
    }
    how << "; " << part.points << " points";
    part.reason = how.str();
    if (g.instance_id == 0) {
      have_background = true;
      background = model;
      background_scale = part.scale;
      background_metric = part.metric;
    }
    out.parts.push_back(part);
  }
  return out;
}

}  // namespace semantic_flow
