// sf_object_bench: figures of the per-object stage (paper section 4.2) on a synthetic set with
// ground-truth masks and motions (sf_scenes writes instance/, motion/<id>.json, flow_occ/,
// flow_noc/, calib/). The whole pipeline runs on each pair once per mask-erosion setting (the
// masks are the ground truth's, eroded or dilated by the pipeline's own parameter, as a
// segmenter's masks would be too small or bleed); every figure is scored on the ground-truth
// masks at the input resolution:
//  - F error of an object: the mean distance (px) of its ground-truth correspondences (flow_occ
//    on its mask) from their epipolar lines F x1 in image 2 under the estimated F -- how far the
//    1D search line misses the true match; only for objects whose F was used (status ok);
//  - Fl-fg (occ, noc) of the semi-dense object output (SGM after the left-right check, or the
//    fallback matches) on the pixels it covers, with its density (share of the objects' pixels
//    with ground truth that it covers), and Fl-fg of the pipeline's dense output;
//  - the objects that fell back, by reason; seconds per object and per frame.
// Objects are split by size (> 2000 px of the ground-truth mask, or smaller) and state
// (moving, parked).
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_metrics.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/io/calib_io.h"
#include "semantic_flow/io/cli_args.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/kitti_layout.h"
#include "semantic_flow/io/mask_io.h"
#include "semantic_flow/matcher/census_descriptor.h"
#include "semantic_flow/matcher/feature_extractor.h"
#include "semantic_flow/pipeline/flow_pipeline.h"
#include "semantic_flow/pipeline/pipeline_config.h"
#include "semantic_flow/sgm/epipolar_cost_volume.h"
#include "semantic_flow/sgm/object_flow.h"

namespace sf = semantic_flow;

namespace {

constexpr int kBigObjectPx = 2000;

struct TruthObject {
  int id = 0;
  bool parked = false;
  int pixels = 0;
  Eigen::Matrix3d F = Eigen::Matrix3d::Zero();  // ground truth, input resolution
};

// motion/<id>.json: the objects' ids and states.
std::map<int, TruthObject> readTruthObjects(const std::string& path) {
  std::ifstream f(path);
  if (!f) throw sf::Error("cannot read '" + path + "'");
  nlohmann::json j;
  try {
    f >> j;
  } catch (const std::exception& e) {
    throw sf::Error("'" + path + "' is not valid JSON: " + e.what());
  }
  std::map<int, TruthObject> out;
  if (!j.contains("objects") || !j["objects"].is_array()) {
    throw sf::Error("'" + path + "' has no \"objects\" array");
  }
  for (const auto& o : j["objects"]) {
    TruthObject t;
    t.id = o.at("instance_id").get<int>();
    t.parked = o.at("state").get<std::string>() == "parked";
    const std::vector<double> F = o.at("F").get<std::vector<double>>();
    if (F.size() != 9) throw sf::Error("'" + path + "': an object's F must have 9 entries");
    for (int i = 0; i < 9; ++i) t.F(i / 3, i % 3) = F[i];
    out[t.id] = t;
  }
  return out;
}

std::vector<int> parseErosionList(const std::string& text) {
  std::vector<int> out;
  size_t start = 0;
  while (start <= text.size()) {
    const size_t comma = text.find(',', start);
    const std::string item =
        text.substr(start, comma == std::string::npos ? std::string::npos : comma - start);
    size_t used = 0;
    int v = 0;
    try {
      v = std::stoi(item, &used);
    } catch (const std::exception&) {
      used = 0;
    }
    if (item.empty() || used != item.size()) {
      throw sf::Error("--erosion must be a comma-separated list of integers (got '" + text + "')");
    }
    out.push_back(v);
    if (comma == std::string::npos) break;
    start = comma + 1;
  }
  return out;
}

struct FlCount {
  long long pixels = 0, outliers = 0;
  void add(bool outlier) {
    ++pixels;
    outliers += outlier;
  }
  void add(const FlCount& o) {
    pixels += o.pixels;
    outliers += o.outliers;
  }
  double fl() const { return pixels ? 100.0 * outliers / pixels : NAN; }
};

// One object of one pair under one erosion setting.
struct ObjectScore {
  std::string pair;
  TruthObject truth;
  std::string status = "vanished";  // "ok", "fallback", or "vanished" (eroded away)
  std::string reason;               // fallback reason class
  std::string status_text;
  double f_error_px = NAN;  // mean over the GT correspondences (status ok only)
  FlCount semi_occ, semi_noc, dense_occ, dense_noc;
  long long gt_pixels = 0;  // mask pixels with occ ground truth (density denominator)
  double seconds = 0;
  double gt_median_flow_px = NAN;  // median |ground-truth flow| on the mask
  double gt_outside_window = NAN;  // share of it beyond the matcher's 400x200 window (%)
  double gt_leaves_image = NAN;    // share of it whose match lies outside image 2 (%)
};

struct Group {
  explicit Group(std::string n) : name(std::move(n)) {}
  std::string name;
  int objects = 0, ok = 0, fallback = 0, vanished = 0;
  std::vector<double> f_errors;
  FlCount semi_occ, semi_noc, dense_occ, dense_noc;
  long long gt_pixels = 0;
  void add(const ObjectScore& s) {
    ++objects;
    ok += s.status == "ok";
    fallback += s.status == "fallback";
    vanished += s.status == "vanished";
    if (std::isfinite(s.f_error_px)) f_errors.push_back(s.f_error_px);
    semi_occ.add(s.semi_occ);
    semi_noc.add(s.semi_noc);
    dense_occ.add(s.dense_occ);
    dense_noc.add(s.dense_noc);
    gt_pixels += s.gt_pixels;
  }
};

struct SettingResult {
  int erosion = 0;
  std::vector<ObjectScore> objects;
  double frame_seconds = 0, object_stage_seconds = 0;
  int frames = 0;
  std::vector<double> background_f_errors;  // per pair whose background F was estimated
};

// "fallback: bad_fit: ..." -> "bad_fit"; degenerate cases split by their cause.
std::string reasonClass(const std::string& status_text) {
  const std::string prefix = "fallback: ";
  std::string rest =
      status_text.compare(0, prefix.size(), prefix) == 0 ? status_text.substr(prefix.size()) : "";
  const std::string head = rest.substr(0, rest.find(':'));
  if (head == "degenerate") {
    if (rest.find("homography") != std::string::npos) return "degenerate (homography)";
    if (rest.find("no motion") != std::string::npos) return "degenerate (no motion)";
    if (rest.find("collinear") != std::string::npos) return "degenerate (collinear)";
    return "degenerate (samples)";
  }
  return head.empty() ? "?" : head;
}

double meanEpipolarError(const Eigen::Matrix3d& F, const cv::Mat& mask, const sf::FlowField& gt) {
  double sum = 0;
  long long n = 0;
  for (int y = 0; y < mask.rows; ++y) {
    const uchar* m = mask.ptr<uchar>(y);
    const uchar* v = gt.valid.ptr<uchar>(y);
    const cv::Vec2f* g = gt.flow.ptr<cv::Vec2f>(y);
    for (int x = 0; x < mask.cols; ++x) {
      if (!m[x] || !v[x]) continue;
      const double e =
          sf::epipolarDistance(F, Eigen::Vector2d(x, y), Eigen::Vector2d(x + g[x][0], y + g[x][1]));
      if (!std::isfinite(e)) continue;  // the pixel is the epipole: every line passes
      sum += e;
      ++n;
    }
  }
  return n ? sum / static_cast<double>(n) : NAN;
}

// Fl outliers of `est` (valid pixels only) against `gt` on `mask`.
FlCount flOnMask(const sf::FlowField& est, const sf::FlowField& gt, const cv::Mat& mask) {
  FlCount c;
  if (gt.empty()) return c;
  for (int y = 0; y < mask.rows; ++y) {
    const uchar* m = mask.ptr<uchar>(y);
    const uchar* gv = gt.valid.ptr<uchar>(y);
    const uchar* ev = est.valid.ptr<uchar>(y);
    const cv::Vec2f* g = gt.flow.ptr<cv::Vec2f>(y);
    const cv::Vec2f* e = est.flow.ptr<cv::Vec2f>(y);
    for (int x = 0; x < mask.cols; ++x) {
      if (!m[x] || !gv[x] || !ev[x]) continue;
      c.add(sf::isFlOutlier(e[x][0] - g[x][0], e[x][1] - g[x][1], g[x][0], g[x][1]));
    }
  }
  return c;
}

// Median ground-truth flow length on `mask`, and the share (%) of its pixels whose flow leaves
// the matcher's search window (the paper's 400x200 at 1242 px, scaled with the width) and of
// those whose match lies outside image 2 (no matcher can see it there).
void flowStats(const sf::FlowField& gt, const cv::Mat& mask, double* median_px, double* outside_pct,
               double* leaves_pct) {
  const double rx = 200.0 * gt.size().width / 1242.0, ry = 100.0 * gt.size().width / 1242.0;
  std::vector<double> len;
  long long outside = 0, leaves = 0;
  for (int y = 0; y < mask.rows; ++y) {
    for (int x = 0; x < mask.cols; ++x) {
      if (!mask.at<uchar>(y, x) || !gt.valid.at<uchar>(y, x)) continue;
      const cv::Vec2f f = gt.flow.at<cv::Vec2f>(y, x);
      len.push_back(std::hypot(f[0], f[1]));
      outside += std::abs(f[0]) > rx || std::abs(f[1]) > ry;
      const float x2 = x + f[0], y2 = y + f[1];
      leaves += !(x2 >= 0 && y2 >= 0 && x2 <= mask.cols - 1 && y2 <= mask.rows - 1);
    }
  }
  if (len.empty()) return;
  std::nth_element(len.begin(), len.begin() + len.size() / 2, len.end());
  *median_px = len[len.size() / 2];
  *outside_pct = 100.0 * outside / len.size();
  *leaves_pct = 100.0 * leaves / len.size();
}

struct PairInput {
  sf::KittiPair files;
  sf::FramePair frames;
  sf::FlowField occ, noc;
  std::map<int, TruthObject> truth;
};

PairInput loadPair(const sf::KittiPair& p) {
  if (p.instance.empty() || p.motion.empty() || p.flow_occ.empty()) {
    throw sf::Error("pair " + p.id +
                    " lacks instance/, motion/ or flow_occ/ (sf_object_bench needs a synthetic "
                    "set written by sf_scenes)");
  }
  PairInput in;
  in.files = p;
  in.frames.image1 = cv::imread(p.image1, cv::IMREAD_COLOR);
  in.frames.image2 = cv::imread(p.image2, cv::IMREAD_COLOR);
  if (in.frames.image1.empty() || in.frames.image2.empty())
    throw sf::Error("cannot read the images of pair " + p.id);
  in.frames.instances1 = sf::readInstanceMask(p.instance);
  if (!p.calib.empty()) {
    in.frames.K = sf::readIntrinsics(p.calib);
    in.frames.intrinsics_known = true;
  }
  in.occ = sf::readKittiFlow(p.flow_occ);
  if (!p.flow_noc.empty()) in.noc = sf::readKittiFlow(p.flow_noc);
  in.truth = readTruthObjects(p.motion);
  cv::Mat ids;
  in.frames.instances1.convertTo(ids, CV_32S);
  for (auto& [id, t] : in.truth) t.pixels = cv::countNonZero(ids == id);
  return in;
}

std::vector<ObjectScore> scorePair(const PairInput& in, const sf::PipelineResult& r) {
  std::map<int, const sf::ObjectReport*> reports;
  for (size_t i = 1; i < r.objects.size(); ++i) reports[r.objects[i].instance_id] = &r.objects[i];
  cv::Mat ids;
  in.frames.instances1.convertTo(ids, CV_32S);
  std::vector<ObjectScore> out;
  for (const auto& [id, truth] : in.truth) {
    if (truth.pixels == 0) continue;
    ObjectScore s;
    s.pair = in.files.id;
    s.truth = truth;
    const cv::Mat mask = ids == id;
    const auto it = reports.find(id);
    if (it != reports.end()) {
      const sf::ObjectReport& rep = *it->second;
      // "empty": the erosion removed every pixel of the mask.
      s.status = rep.status == "empty" ? "vanished" : rep.status;
      s.status_text = rep.status_text;
      s.seconds = rep.seconds;
      if (rep.status == "ok") s.f_error_px = meanEpipolarError(rep.F, mask, in.occ);
      if (rep.status == "fallback") s.reason = reasonClass(rep.status_text);
    }
    s.gt_pixels = cv::countNonZero(mask & in.occ.valid);
    flowStats(in.occ, mask, &s.gt_median_flow_px, &s.gt_outside_window, &s.gt_leaves_image);
    s.semi_occ = flOnMask(r.objects_semi_dense, in.occ, mask);
    s.semi_noc = flOnMask(r.objects_semi_dense, in.noc, mask);
    s.dense_occ = flOnMask(r.flow, in.occ, mask);
    s.dense_noc = flOnMask(r.flow, in.noc, mask);
    out.push_back(s);
  }
  return out;
}

double mean(const std::vector<double>& v) {
  if (v.empty()) return NAN;
  double s = 0;
  for (double x : v) s += x;
  return s / static_cast<double>(v.size());
}
double median(std::vector<double> v) {
  if (v.empty()) return NAN;
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

void printSetting(const SettingResult& res, bool per_object) {
  std::printf("\n== mask erosion %+d px (%s) ==\n", res.erosion,
              res.erosion > 0 ? "eroded" : (res.erosion < 0 ? "dilated" : "ground-truth masks"));
  std::vector<Group> groups;
  for (const char* name : {"> 2000 px, moving", "> 2000 px, parked", "<= 2000 px, moving",
                           "<= 2000 px, parked", "> 2000 px", "<= 2000 px", "all"})
    groups.emplace_back(name);
  std::map<std::string, int> reasons;
  std::vector<double> object_seconds;
  for (const ObjectScore& s : res.objects) {
    const int g = (s.truth.pixels > kBigObjectPx ? 0 : 2) + (s.truth.parked ? 1 : 0);
    groups[g].add(s);
    groups[s.truth.pixels > kBigObjectPx ? 4 : 5].add(s);
    groups.back().add(s);
    if (s.status == "fallback") ++reasons[s.reason];
    if (s.status != "vanished") object_seconds.push_back(s.seconds);
  }
  std::printf(
      "| objects | n | ok | fallback | vanished | F err mean px | F err median px | "
      "semi Fl-fg occ | semi Fl-fg noc | semi density | dense Fl-fg occ | dense Fl-fg noc |\n"
      "|---|---|---|---|---|---|---|---|---|---|---|---|\n");
  for (const Group& g : groups) {
    const double density = g.gt_pixels ? 100.0 * g.semi_occ.pixels / g.gt_pixels : NAN;
    std::printf("| %s | %d | %d | %d | %d | %.2f | %.2f | %.2f | %.2f | %.1f | %.2f | %.2f |\n",
                g.name.c_str(), g.objects, g.ok, g.fallback, g.vanished, mean(g.f_errors),
                median(g.f_errors), g.semi_occ.fl(), g.semi_noc.fl(), density, g.dense_occ.fl(),
                g.dense_noc.fl());
  }
  std::printf("background F error (its ground-truth pixels): mean %.2f px over %zu pairs\n",
              mean(res.background_f_errors), res.background_f_errors.size());
  std::printf("fallback reasons:");
  if (reasons.empty()) std::printf(" none");
  for (const auto& [why, n] : reasons) std::printf("  %s %d", why.c_str(), n);
  std::printf(
      "\nseconds: %.3f per object (F + SGM + LR, mean of %zu), objects stage %.2f and "
      "total %.2f per frame (%d frames)\n",
      mean(object_seconds), object_seconds.size(),
      res.frames ? res.object_stage_seconds / res.frames : NAN,
      res.frames ? res.frame_seconds / res.frames : NAN, res.frames);
  if (!per_object) return;
  std::printf(
      "| pair | id | state | px | GT flow median px | beyond window %% | leaves image %% | status "
      "| F err px | semi Fl occ | semi px | dense Fl occ | s | status text |\n"
      "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n");
  for (const ObjectScore& s : res.objects) {
    std::printf(
        "| %s | %d | %s | %d | %.1f | %.1f | %.1f | %s | %.2f | %.1f | %lld | %.1f | %.2f | %s |\n",
        s.pair.c_str(), s.truth.id, s.truth.parked ? "parked" : "moving", s.truth.pixels,
        s.gt_median_flow_px, s.gt_outside_window, s.gt_leaves_image, s.status.c_str(), s.f_error_px,
        s.semi_occ.fl(), s.semi_occ.pixels, s.dense_occ.fl(), s.seconds, s.status_text.c_str());
  }
}

// The matcher's ceiling for the object stage: SGM along the ground-truth epipolar lines of each
// object > 2000 px, over the ground truth's disparity range (widened by the stage's margin), with
// the plain and the scale-adaptive costs, no left-right check. Fl on every pixel of the object
// with ground truth (an invalid SGM label counts as an outlier).
struct OracleCounts {
  FlCount plain, adaptive;
};

class Oracle {
 public:
  explicit Oracle(const sf::PipelineOptions& o) : o_(o) {
    if (o.descriptor == sf::Descriptor::kNetwork) {
      sf::FeatureExtractorOptions fo;
      fo.precision = o.precision;
      net_ = std::make_unique<sf::FeatureExtractor>(o.model_path, fo);
    }
    if (o.descriptor == sf::Descriptor::kCensus) o_.object.cost.cost_per_score = 256.f;
  }

  // Adds the pair's big objects to `moving` / `parked`; one line per object when `print`.
  void score(const PairInput& in, OracleCounts& moving, OracleCounts& parked, bool print) const {
    const double s = o_.processing_scale;
    cv::Mat a1, a2, ids;
    cv::resize(in.frames.image1, a1, cv::Size(), s, s, cv::INTER_AREA);
    cv::resize(in.frames.image2, a2, cv::Size(), s, s, cv::INTER_AREA);
    in.frames.instances1.convertTo(ids, CV_32S);
    cv::resize(ids, ids, a1.size(), 0, 0, cv::INTER_NEAREST);
    const sf::FeatureMap f1 = features(a1), f2 = features(a2);
    std::vector<sf::FeatureMap> small1, small2;
    for (double f : o_.object_scales) {
      cv::Mat b1, b2;
      cv::resize(a1, b1, cv::Size(), 1.0 / f, 1.0 / f, cv::INTER_AREA);
      cv::resize(a2, b2, cv::Size(), 1.0 / f, 1.0 / f, cv::INTER_AREA);
      small1.push_back(features(b1));
      small2.push_back(features(b2));
    }
    std::vector<sf::ScaledFeatures> levels1, levels2;
    for (size_t k = 0; k < o_.object_scales.size(); ++k) {
      levels1.push_back({o_.object_scales[k], &small1[k]});
      levels2.push_back({o_.object_scales[k], &small2[k]});
    }
    Eigen::Matrix3d K =
        in.frames.intrinsics_known ? in.frames.K : sf::assumedIntrinsics(in.frames.image1.size());
    K.row(0) *= s;
    K.row(1) *= s;
    const Eigen::DiagonalMatrix<double, 3> unscale(1 / s, 1 / s, 1.0);
    for (const auto& [id, truth] : in.truth) {
      if (truth.pixels <= kBigObjectPx || truth.F.norm() == 0) continue;
      const cv::Mat mask = ids == id;
      const sf::EpipolarLineField field(unscale * truth.F * unscale, a1.size(), K, mask);
      // Ground-truth disparity (processing scale) and flow length (input) per pixel.
      cv::Mat d_gt(a1.size(), CV_32F, cv::Scalar(NAN)), len_gt(a1.size(), CV_32F);
      std::vector<float> ds;
      for (int y = 0; y < mask.rows; ++y)
        for (int x = 0; x < mask.cols; ++x) {
          const int xi = std::min(in.occ.flow.cols - 1, static_cast<int>(std::lround(x / s)));
          const int yi = std::min(in.occ.flow.rows - 1, static_cast<int>(std::lround(y / s)));
          if (!mask.at<uchar>(y, x) || !in.occ.valid.at<uchar>(yi, xi)) continue;
          const cv::Vec2f g = in.occ.flow.at<cv::Vec2f>(yi, xi);
          const double d =
              field.disparity(Eigen::Vector2d(x, y), Eigen::Vector2d(x + s * g[0], y + s * g[1]));
          d_gt.at<float>(y, x) = static_cast<float>(d);
          len_gt.at<float>(y, x) = std::hypot(g[0], g[1]);
          ds.push_back(static_cast<float>(d));
        }
      if (ds.empty()) continue;
      const auto [lo, hi] = std::minmax_element(ds.begin(), ds.end());
      const float margin = o_.object.disparity_margin_px;
      const cv::Rect roi = cv::boundingRect(mask);
      const sf::EpipolarSearch search = sf::makeEpipolarSearch(
          field, roi, mask(roi),
          sf::disparitySteps(*lo - margin, *hi + margin, o_.object.max_labels), false);
      auto fl = [&](const cv::Mat& labels) {
        FlCount c;
        for (int y = 0; y < roi.height; ++y)
          for (int x = 0; x < roi.width; ++x) {
            const float d = d_gt.at<float>(y + roi.y, x + roi.x);
            if (!(d == d)) continue;
            const float l = labels.at<float>(y, x);
            if (!(l >= 0)) {
              c.add(true);
              continue;
            }
            // Both points lie on the same line: the end-point error is the disparity error.
            const float err = static_cast<float>(std::abs(search.disparity(x, y, l) - d) / s);
            c.add(err > 3.f && err > 0.05f * len_gt.at<float>(y + roi.y, x + roi.x));
          }
        return c;
      };
      // The SGM the pipeline runs on objects at this scale (its paths follow the scale).
      sf::SgmParams sgm = o_.object.sgm;
      sgm.paths = sf::objectSgmPaths(o_);
      const FlCount plain =
          fl(sf::semiGlobalMatching(sf::buildEpipolarCostVolume(f1, f2, search, o_.object.cost),
                                    search.mask, sgm)
                 .subpixel);
      FlCount adaptive = plain;
      if (!levels1.empty()) {
        adaptive = fl(sf::semiGlobalMatching(sf::buildEpipolarCostVolume(
                                                 f1, f2, search, o_.object.cost, levels1, levels2),
                                             search.mask, sgm)
                          .subpixel);
      }
      OracleCounts& g = truth.parked ? parked : moving;
      g.plain.add(plain);
      g.adaptive.add(adaptive);
      if (print) {
        std::printf(
            "oracle %s id %d (%s, %d px, %zu labels): Fl %.1f %% plain, %.1f %% "
            "scale-adaptive\n",
            in.files.id.c_str(), id, truth.parked ? "parked" : "moving", truth.pixels,
            search.steps.size(), plain.fl(), adaptive.fl());
      }
    }
  }

 private:
  sf::FeatureMap features(const cv::Mat& bgr) const {
    return net_ ? net_->compute(bgr) : sf::censusDescriptor(bgr);
  }
  sf::PipelineOptions o_;
  std::unique_ptr<sf::FeatureExtractor> net_;
};

int run(int argc, char** argv) {
  sf::CliArgs args("sf_object_bench",
                   "per-object flow figures (F error, semi-dense and dense Fl-fg, fallbacks, "
                   "time) on a synthetic set with ground-truth masks and motions");
  args.option("input", "SET_DIR", "synthetic KITTI-layout folder written by sf_scenes", true)
      .option("erosion", "LIST",
              "mask erosion settings in px, comma-separated (> 0 erodes, < 0 dilates)", false, "0")
      .option("count", "N", "use the first N pairs (0 = all)", false, "0")
      .flag("per-object", "also print one line per object")
      .flag("oracle",
            "also run SGM along the ground-truth epipolar lines of the objects > 2000 px (perfect "
            "F and disparity range): the matcher's ceiling, plain and scale-adaptive costs");
  sf::addPipelineArguments(args);
  if (!args.parse(argc, argv)) return 0;
  if (args.has("mask-erosion")) throw sf::Error("use --erosion LIST instead of --mask-erosion");
  sf::PipelineOptions options = sf::pipelineOptionsFromArguments(args);
  const std::vector<int> erosions = parseErosionList(args.get("erosion"));
  const int count = args.getInt("count");
  if (count < 0) throw sf::Error("--count must be >= 0");
  std::vector<sf::KittiPair> pairs = sf::listKittiPairs(args.get("input"));
  if (count > 0 && static_cast<size_t>(count) < pairs.size()) pairs.resize(count);

  sf::FlowPipeline pipeline(options);
  std::unique_ptr<Oracle> oracle;
  if (args.getFlag("oracle")) oracle = std::make_unique<Oracle>(options);
  OracleCounts oracle_moving, oracle_parked;
  std::vector<SettingResult> results(erosions.size());
  for (size_t e = 0; e < erosions.size(); ++e) results[e].erosion = erosions[e];
  double gt_f_error_sum = 0;
  int gt_f_objects = 0;
  cv::Size size;
  for (const sf::KittiPair& p : pairs) {
    const PairInput in = loadPair(p);
    size = in.frames.image1.size();
    // Sanity check of the metric: the ground-truth F on the ground-truth correspondences.
    {
      std::ifstream f(p.motion);
      nlohmann::json j;
      f >> j;
      cv::Mat ids;
      in.frames.instances1.convertTo(ids, CV_32S);
      for (const auto& o : j["objects"]) {
        const std::vector<double> v = o.at("F").get<std::vector<double>>();
        Eigen::Matrix3d F;
        for (int i = 0; i < 9; ++i) F(i / 3, i % 3) = v.at(i);
        const double err = meanEpipolarError(F, ids == o.at("instance_id").get<int>(), in.occ);
        if (F.norm() > 0 && std::isfinite(err)) {
          gt_f_error_sum += err;
          ++gt_f_objects;
        }
      }
    }
    if (oracle) oracle->score(in, oracle_moving, oracle_parked, args.getFlag("per-object"));
    for (size_t e = 0; e < erosions.size(); ++e) {
      options.mask_erosion_px = erosions[e];
      pipeline.setOptions(options);
      const sf::PipelineResult r = pipeline.process(in.frames);
      std::vector<ObjectScore> scores = scorePair(in, r);
      SettingResult& res = results[e];
      int ok = 0;
      for (const ObjectScore& s : scores) ok += s.status == "ok";
      // The background's F on the background's ground truth: parked objects inherit its error.
      const double bg_error =
          r.objects[0].status == "ok"
              ? meanEpipolarError(r.objects[0].F, in.frames.instances1 == 0, in.occ)
              : NAN;
      std::fprintf(stderr,
                   "%s erosion %+d: %.2f s, background %s (F error %.2f px), %zu objects, %d "
                   "ok\n",
                   p.id.c_str(), erosions[e], r.seconds.total, r.objects[0].status.c_str(),
                   bg_error, scores.size(), ok);
      if (std::isfinite(bg_error)) res.background_f_errors.push_back(bg_error);
      res.objects.insert(res.objects.end(), scores.begin(), scores.end());
      res.frame_seconds += r.seconds.total;
      res.object_stage_seconds += r.seconds.objects;
      ++res.frames;
    }
  }
  std::printf("sf_object_bench: %zu pairs %dx%d from %s, descriptor %s, scale %.2f\n", pairs.size(),
              size.width, size.height, args.get("input").c_str(), args.get("descriptor").c_str(),
              options.processing_scale);
  std::printf(
      "F error: mean distance of the ground-truth matches from their epipolar lines in "
      "image 2 at input resolution (ground-truth F on the same pixels: %.3f px over %d "
      "objects)\n",
      gt_f_objects ? gt_f_error_sum / gt_f_objects : NAN, gt_f_objects);
  for (const SettingResult& res : results) printSetting(res, args.getFlag("per-object"));
  if (oracle) {
    std::printf(
        "\n== SGM along the ground-truth epipolar lines (objects > 2000 px, no LR check, "
        "every pixel scored) ==\n| objects | pixels | Fl plain costs | Fl scale-adaptive "
        "costs |\n|---|---|---|---|\n");
    OracleCounts all = oracle_moving;
    all.plain.add(oracle_parked.plain);
    all.adaptive.add(oracle_parked.adaptive);
    for (const auto& [name, c] :
         {std::pair<const char*, const OracleCounts*>{"moving", &oracle_moving},
          {"parked", &oracle_parked},
          {"all", &all}}) {
      std::printf("| %s | %lld | %.2f | %.2f |\n", name, c->plain.pixels, c->plain.fl(),
                  c->adaptive.fl());
    }
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return sf::runTool("sf_object_bench", run, argc, argv);
}
