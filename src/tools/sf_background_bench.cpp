// sf_background_bench: figures of the background stage (paper section 4.3).
//  --input SET_DIR  (KITTI layout): Fl-bg (noc, occ) after SGM, + extrapolation, + slanted planes;
//                   Fl-all; the same pairs' OpenCV DIS and DeepFlow; seconds per step.
//  --odometry DIR   (KITTI odometry clip: calib.txt, poses.txt, image_0/): per consecutive pair
//                   the translation-direction and rotation errors of F (8-point) and E (5-point).
// Features: the network (--model FILE) or, without one, the census descriptor.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <memory>
#include <string>
#include <vector>

#include <Eigen/Dense>
#include <opencv2/calib3d.hpp>
#include <opencv2/core/eigen.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/optflow.hpp>
#include <opencv2/video/tracking.hpp>

#include "semantic_flow/background/background_flow.h"
#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_metrics.h"
#include "semantic_flow/eval/flow_visualization.h"
#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/io/calib_io.h"
#include "semantic_flow/io/cli_args.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/kitti_layout.h"
#include "semantic_flow/io/mask_io.h"
#include "semantic_flow/matcher/census_descriptor.h"
#include "semantic_flow/matcher/feature_extractor.h"

namespace sf = semantic_flow;
namespace fs = std::filesystem;

namespace {

using Clock = std::chrono::steady_clock;

struct Features {
  std::unique_ptr<sf::FeatureExtractor> net;
  std::string name;
  sf::FeatureMap compute(const cv::Mat& image) const {
    return net ? net->compute(image) : sf::censusDescriptor(image);
  }
};

struct Pooled {
  sf::FlowErrorSummary occ, noc;
  bool has_noc = false;
};

void addScores(Pooled& p, const sf::KittiPair& pair, const sf::FlowField& est,
               const cv::Mat& obj_map) {
  if (!pair.flow_occ.empty())
    p.occ.add(sf::evaluateFlow(sf::readKittiFlow(pair.flow_occ), est, obj_map));
  if (!pair.flow_noc.empty()) {
    p.noc.add(sf::evaluateFlow(sf::readKittiFlow(pair.flow_noc), est, obj_map));
    p.has_noc = true;
  }
}

std::string pct(double v) {
  char b[32];
  if (!std::isfinite(v)) return "     -";
  std::snprintf(b, sizeof b, "%6.2f", v);
  return b;
}

void printRow(const std::string& name, const Pooled& p) {
  std::cout << "  " << name;
  for (size_t i = name.size(); i < 22; ++i) std::cout << ' ';
  std::cout << pct(p.has_noc ? p.noc.bg.fl() : NAN) << " " << pct(p.occ.bg.fl()) << " "
            << pct(p.occ.all.fl()) << " " << pct(p.occ.bg.density()) << " " << pct(p.occ.bg.epe())
            << "\n";
}

cv::Mat foregroundOf(const sf::KittiPair& pair, cv::Mat* obj_map) {
  cv::Mat ids;
  if (!pair.instance.empty()) {
    ids = sf::readInstanceMask(pair.instance);
  } else if (!pair.obj_map.empty()) {
    ids = sf::readInstanceMask(pair.obj_map);
  }
  if (ids.empty()) {
    *obj_map = cv::Mat();
    return cv::Mat();
  }
  cv::Mat fg = ids != 0;
  *obj_map = fg;  // 255 = foreground for evaluateFlow's split
  return fg;
}

int runSet(const sf::CliArgs& args, const Features& feats, double cost_per_score) {
  const std::vector<sf::KittiPair> pairs = sf::listKittiPairs(args.get("input"));
  const int max_pairs = args.getInt("max-pairs");
  sf::BackgroundFlowOptions o;
  o.cost.cost_per_score = static_cast<float>(cost_per_score);
  // No network matches here to choose with: F unless E is asked for.
  o.geometry = args.getFlag("use-essential") ? sf::BackgroundFlowOptions::Geometry::kEssential
                                             : sf::BackgroundFlowOptions::Geometry::kFundamental;
  o.label_frame = sf::parseLabelFrame(args.get("labels"));
  const bool baselines = !args.getFlag("no-baselines");
  Pooled sgm, ext, dense, dis, deep;
  double t_match = 0, t_sgm = 0, t_ext = 0, t_planes = 0, t_feat = 0;
  int n = 0, failed = 0;
  std::vector<std::string> sizes;
  cv::Ptr<cv::DISOpticalFlow> dis_m = cv::DISOpticalFlow::create(cv::DISOpticalFlow::PRESET_MEDIUM);
  cv::Ptr<cv::DenseOpticalFlow> deep_m = cv::optflow::createOptFlow_DeepFlow();
  for (const sf::KittiPair& pair : pairs) {
    if (max_pairs > 0 && n >= max_pairs) break;
    const cv::Mat im1 = cv::imread(pair.image1, cv::IMREAD_COLOR);
    const cv::Mat im2 = cv::imread(pair.image2, cv::IMREAD_COLOR);
    if (im1.empty() || im2.empty() || im1.size() != im2.size()) {
      throw sf::Error("cannot read the pair " + pair.id);
    }
    cv::Mat obj_map;
    const cv::Mat fg = foregroundOf(pair, &obj_map);
    const bool known = !pair.calib.empty();
    const Eigen::Matrix3d K =
        known ? sf::readIntrinsics(pair.calib) : sf::assumedIntrinsics(im1.size());
    auto t0 = Clock::now();
    const sf::FeatureMap f1 = feats.compute(im1), f2 = feats.compute(im2);
    t_feat += std::chrono::duration<double>(Clock::now() - t0).count();
    const sf::BackgroundFlowResult r =
        sf::estimateBackgroundFlow(im1, im2, f1, f2, fg, K, known, o);
    ++n;
    t_match += r.seconds.matching;
    t_sgm += r.seconds.sgm;
    t_ext += r.seconds.extrapolation;
    t_planes += r.seconds.slanted_planes;
    if (r.status == sf::BackgroundStatus::kFailed) ++failed;
    addScores(sgm, pair, r.flow_sgm, obj_map);
    addScores(ext, pair, r.flow_extrapolated, obj_map);
    addScores(dense, pair, r.flow_dense, obj_map);
    if (args.has("out")) {
      fs::create_directories(args.get("out"));
      const std::string base = (fs::path(args.get("out")) / pair.id).string();
      sf::writeKittiFlow(base + "_sgm.png", r.flow_sgm);
      sf::writeKittiFlow(base + "_extrapolated.png", r.flow_extrapolated);
      sf::writeKittiFlow(base + "_dense.png", r.flow_dense);
      if (!pair.flow_occ.empty()) {
        const sf::FlowField gt = sf::readKittiFlow(pair.flow_occ);
        cv::Mat err = sf::flowErrorImage(gt, r.flow_dense), stack;
        cv::vconcat(im1, err, stack);
        cv::imwrite(base + "_dense_error.png", stack);
      }
    }
    Pooled one;
    addScores(one, pair, r.flow_dense, obj_map);
    std::cout << pair.id << " " << im1.cols << "x" << im1.rows << " " << toString(r.status)
              << " Fl-bg occ " << pct(one.occ.bg.fl()) << " | " << r.status_text << "\n";
    if (r.has_essential) {
      std::cout << "    F: " << r.fit.num_inliers << "/" << r.fit.num_matches << " inliers, rms "
                << r.fit.inlier_rms_px << " px; E: " << r.essential.num_inliers << "/"
                << r.essential.num_matches << " inliers, rms " << r.essential.inlier_rms_px
                << " px (" << toString(r.essential.status) << ")\n";
    }
    std::cout << "    seconds: features "
              << std::chrono::duration<double>(Clock::now() - t0).count() - r.seconds.matching -
                     r.seconds.sgm - r.seconds.extrapolation - r.seconds.slanted_planes
              << " (incl. overhead), matching " << r.seconds.matching << ", sgm " << r.seconds.sgm
              << ", extrapolation " << r.seconds.extrapolation << ", planes "
              << r.seconds.slanted_planes << std::endl;
    if (baselines) {
      cv::Mat g1, g2, flow;
      cv::cvtColor(im1, g1, cv::COLOR_BGR2GRAY);
      cv::cvtColor(im2, g2, cv::COLOR_BGR2GRAY);
      dis_m->calc(g1, g2, flow);
      addScores(dis, pair, sf::FlowField::dense(flow.clone()), obj_map);
      deep_m->calc(g1, g2, flow);
      addScores(deep, pair, sf::FlowField::dense(flow.clone()), obj_map);
    }
  }
  std::cout << "\nset " << args.get("input") << ": " << n << " pairs (" << failed
            << " failed), features: " << feats.name << "\n";
  std::cout << "  step                  Fl-bg-noc Fl-bg-occ Fl-all-occ density(bg) EPE-bg(occ)\n";
  printRow("SGM (+LR check)", sgm);
  printRow("+ extrapolation", ext);
  printRow("+ slanted planes", dense);
  if (baselines) {
    printRow("OpenCV DIS (medium)", dis);
    printRow("OpenCV DeepFlow", deep);
  }
  if (n > 0) {
    std::cout << "  mean seconds per pair: features " << t_feat / n << ", matching " << t_match / n
              << ", sgm " << t_sgm / n << ", extrapolation " << t_ext / n << ", planes "
              << t_planes / n << ", background total " << (t_match + t_sgm + t_ext + t_planes) / n
              << "\n";
  }
  return 0;
}

double angleDeg(const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
  const double c = a.normalized().dot(b.normalized());
  return std::acos(std::clamp(c, -1.0, 1.0)) * 180.0 / M_PI;
}
double rotationErrorDeg(const Eigen::Matrix3d& a, const Eigen::Matrix3d& b) {
  const double c = ((a * b.transpose()).trace() - 1) / 2;
  return std::acos(std::clamp(c, -1.0, 1.0)) * 180.0 / M_PI;
}
double median(std::vector<double> v) {
  if (v.empty()) return NAN;
  std::sort(v.begin(), v.end());
  return v.size() % 2 ? v[v.size() / 2] : 0.5 * (v[v.size() / 2 - 1] + v[v.size() / 2]);
}

int runOdometry(const sf::CliArgs& args) {
  const fs::path dir = args.get("odometry");
  const Eigen::Matrix<double, 3, 4> P0 = sf::readOdometryP0((dir / "calib.txt").string());
  const Eigen::Matrix3d K = P0.leftCols<3>();
  const auto poses = sf::readOdometryPoses((dir / "poses.txt").string());
  std::vector<fs::path> frames;
  for (const auto& e : fs::directory_iterator(dir / "image_0"))
    if (e.path().extension() == ".png") frames.push_back(e.path());
  std::sort(frames.begin(), frames.end());
  if (frames.size() < 2 || poses.size() < frames.size()) {
    throw sf::Error("odometry: need >= 2 frames in image_0 and a pose per frame");
  }
  sf::BackgroundFlowOptions o;
  std::vector<double> tF, rF, tE, rE;
  int skipped = 0;
  std::cout << "odometry " << dir.string() << ": " << frames.size() << " frames\n"
            << "  pair   |t| m   F: t-dir deg  rot deg  inl   E: t-dir deg  rot deg  inl\n";
  for (size_t i = 0; i + 1 < frames.size(); ++i) {
    const cv::Mat a = cv::imread(frames[i].string(), cv::IMREAD_GRAYSCALE);
    const cv::Mat b = cv::imread(frames[i + 1].string(), cv::IMREAD_GRAYSCALE);
    const Eigen::Matrix3d R1 = poses[i].leftCols<3>(), R2 = poses[i + 1].leftCols<3>();
    const Eigen::Vector3d t1 = poses[i].col(3), t2 = poses[i + 1].col(3);
    const Eigen::Matrix3d R = R2.transpose() * R1;  // X_cam2 = R X_cam1 + t
    const Eigen::Vector3d t = R2.transpose() * (t1 - t2);
    if (t.norm() < 0.05) {
      ++skipped;
      continue;
    }
    const sf::BackgroundGeometry g = sf::estimateBackgroundGeometry(a, b, cv::Mat(), K, true, o);
    char line[256];
    double ft = NAN, fr = NAN, et = NAN, er = NAN;
    if (g.fit.ok()) {
      std::vector<cv::Point2f> q1, q2;
      for (size_t k = 0; k < g.p1.size(); ++k)
        if (g.fit.inliers[k]) q1.push_back(g.p1[k]), q2.push_back(g.p2[k]);
      const Eigen::Matrix3d E = sf::essentialFromFundamental(g.fit.F, K, K);
      cv::Mat Ecv, Kcv, Rcv, tcv;
      cv::eigen2cv(E, Ecv);
      cv::eigen2cv(K, Kcv);
      cv::recoverPose(Ecv, q1, q2, Kcv, Rcv, tcv);
      Eigen::Matrix3d Rf;
      Eigen::Vector3d tf;
      cv::cv2eigen(Rcv, Rf);
      cv::cv2eigen(tcv, tf);
      ft = angleDeg(tf, t);
      fr = rotationErrorDeg(Rf, R);
      tF.push_back(ft);
      rF.push_back(fr);
    }
    if (g.essential.ok()) {
      et = angleDeg(g.essential.t, t);
      er = rotationErrorDeg(g.essential.R, R);
      tE.push_back(et);
      rE.push_back(er);
    }
    std::snprintf(line, sizeof line, "  %3zu  %6.3f   %8.3f  %8.4f  %4d   %8.3f  %8.4f  %4d\n", i,
                  t.norm(), ft, fr, g.fit.num_inliers, et, er, g.essential.num_inliers);
    std::cout << line << std::flush;
  }
  std::printf(
      "  median t-dir error: F %.3f deg, E %.3f deg; median rotation error: F %.4f deg, "
      "E %.4f deg (%zu / %zu pairs; %d stationary pairs skipped)\n",
      median(tF), median(tE), median(rF), median(rE), tF.size(), tE.size(), skipped);
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    sf::CliArgs args("sf_background_bench",
                     "Background-flow figures: Fl-bg per step on a KITTI-layout set (with DIS and "
                     "DeepFlow), and F vs E ego-motion on a KITTI odometry clip.");
    args.option("input", "DIR",
                "set in KITTI layout (image_2, flow_occ/noc, instance/obj_map, calib)");
    args.option("odometry", "DIR", "KITTI odometry clip (calib.txt, poses.txt, image_0/)");
    args.option("model", "FILE", "feature network (default: census descriptor)");
    args.option("max-pairs", "N", "at most N pairs of the set (0 = all)", false, "0");
    args.option("cost-per-score", "X",
                "SGM cost units per unit of feature score (network logits: the pipeline's "
                "background default; census similarity: 128; default by features)",
                false, "0");
    args.option("out", "DIR", "write each pair's flows (KITTI PNG: <id>_sgm/_extrapolated/_dense)");
    args.option("labels", "auto|planes|omega",
                "what one SGM label means: a plane through the epipole, a constant depth, or "
                "planes when the set has instance masks",
                false, "auto");
    args.flag("use-essential", "flow from E (with calib) instead of F");
    args.flag("no-baselines", "skip DIS and DeepFlow");
    if (!args.parse(argc, argv)) return 0;
    if (!args.has("input") && !args.has("odometry"))
      throw sf::Error("give --input and/or --odometry");
    Features feats;
    if (args.has("model")) {
      feats.net = std::make_unique<sf::FeatureExtractor>(args.get("model"));
      feats.name = "network " + args.get("model");
    } else {
      feats.name = "census 9x7 (no model)";
    }
    if (args.has("input")) {
      // Census scores are similarities in [-1, 1]: the kernel's 128 units per unit; network
      // scores are logits: BackgroundFlowOptions' default.
      double cps = args.getDouble("cost-per-score");
      if (cps <= 0) cps = feats.net ? sf::BackgroundFlowOptions().cost.cost_per_score : 128.0;
      feats.name += ", " + std::to_string(cps) + " cost units / score";
      runSet(args, feats, cps);
    }
    if (args.has("odometry")) runOdometry(args);
    return 0;
  } catch (const std::exception& e) {
    std::cerr << "sf_background_bench: " << e.what() << "\n";
    return 1;
  }
}
