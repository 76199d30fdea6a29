// sf_match_bench: accuracy, recall and cost of the matching stage (paper Sec. 3.3) on a
// KITTI-layout set. For each descriptor (the learned features, when a model is given, and the
// census baseline through the same top-K search, aggregation and confidence selection) it prints:
//  - at the confident fraction (60 %): the share of confident matches within 3 px of the ground
//    truth and their KITTI Fl outlier rate, pooled over the pairs; the same for the paper's
//    comparison, thresholds on the raw top-K's entropy and best softmax score (no aggregation);
//  - the recall of the fast top-K search against the exhaustive one on 3 crops per set;
//  - wall and CPU time of the features and of top-K + aggregation, and the peak memory.
// CPU time (getrusage) is printed beside wall time because the machine is usually shared.
#include <sys/resource.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/core/utility.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_metrics.h"
#include "semantic_flow/io/cli_args.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/kitti_layout.h"
#include "semantic_flow/io/mask_io.h"
#include "semantic_flow/matcher/census_descriptor.h"
#include "semantic_flow/matcher/confidence.h"
#include "semantic_flow/matcher/cost_aggregation.h"
#include "semantic_flow/matcher/feature_extractor.h"
#include "semantic_flow/matcher/topk_matches.h"

namespace sf = semantic_flow;
namespace fs = std::filesystem;

namespace {

// Wall and CPU (all threads, user + system) seconds of a code section.
class Stopwatch {
 public:
  Stopwatch() : wall0_(std::chrono::steady_clock::now()), cpu0_(cpuSeconds()) {}
  double wall() const {
    return std::chrono::duration<double>(std::chrono::steady_clock::now() - wall0_).count();
  }
  double cpu() const { return cpuSeconds() - cpu0_; }
  static double cpuSeconds() {
    rusage u{};
    getrusage(RUSAGE_SELF, &u);
    return u.ru_utime.tv_sec + u.ru_stime.tv_sec + 1e-6 * (u.ru_utime.tv_usec + u.ru_stime.tv_usec);
  }

 private:
  std::chrono::steady_clock::time_point wall0_;
  double cpu0_;
};

double peakRssMb() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return u.ru_maxrss / 1024.0;  // KiB on Linux
}

struct Timing {
  double wall = 0, cpu = 0;
  double last = 0;  // wall seconds of the latest add
  int n = 0;
  void add(const Stopwatch& s) {
    last = s.wall();
    wall += last;
    cpu += s.cpu();
    ++n;
  }
  std::string text() const {
    if (n == 0) return "n/a";
    char buf[64];
    std::snprintf(buf, sizeof buf, "%.3f / %.3f", wall / n, cpu / n);
    return buf;
  }
};

// Accuracy of the confident matches against the ground truth, pooled over pairs.
struct Accuracy {
  long long confident = 0;  // confident matches with ground truth
  long long within3 = 0;
  long long outliers = 0;  // KITTI Fl outliers among them
  long long queried = 0;   // pixels with any candidate
  long long confident_all = 0;
  double within3Pct() const { return confident ? 100.0 * within3 / confident : NAN; }
  double flPct() const { return confident ? 100.0 * outliers / confident : NAN; }
};

struct Recall {
  double top1 = 0, within1 = 0, overlap = 0, exhaustive_s = 0;
  int crops = 0, pixels = 0;
};

struct DescriptorReport {
  std::string name;
  std::string note;  // why it was skipped, when it was
  Accuracy acc;
  // The paper's comparison, same density, on the raw (not aggregated) top-K: threshold on minus
  // the entropy of the softmax over the K candidates, and on the best softmax probability.
  Accuracy entropy_acc, raw_best_acc;
  Recall recall;
  Timing features, topk, aggregation, match_total;
  sf::TopKTimings topk_steps;  // seconds summed over the pairs; levels of the last pair
};

// Loads an image pair and its ground truth at `scale` (flow values scaled, GT resampled by
// nearest neighbour so that sparse KITTI GT stays sparse).
struct Pair {
  std::string id;
  cv::Mat im1, im2;
  sf::FlowField gt;
  cv::Mat mask;  // instance / obj_map > 0 (empty when the set has none)
};

Pair loadPair(const sf::KittiPair& p, double scale) {
  Pair out;
  out.id = p.id;
  out.im1 = cv::imread(p.image1, cv::IMREAD_COLOR);
  out.im2 = cv::imread(p.image2, cv::IMREAD_COLOR);
  if (out.im1.empty() || out.im2.empty()) throw sf::Error("cannot read the images of " + p.id);
  if (out.im1.size() != out.im2.size()) throw sf::Error("pair " + p.id + ": images differ in size");
  const std::string gt_path = !p.flow_occ.empty() ? p.flow_occ : p.flow_noc;
  if (!gt_path.empty()) out.gt = sf::readFlow(gt_path);
  const std::string mask_path = !p.instance.empty() ? p.instance : p.obj_map;
  if (!mask_path.empty()) out.mask = sf::readInstanceMask(mask_path) > 0;
  if (scale != 1.0) {
    const cv::Size s(std::max(1, static_cast<int>(std::lround(out.im1.cols * scale))),
                     std::max(1, static_cast<int>(std::lround(out.im1.rows * scale))));
    cv::resize(out.im1, out.im1, s, 0, 0, cv::INTER_AREA);
    cv::resize(out.im2, out.im2, s, 0, 0, cv::INTER_AREA);
    if (!out.gt.empty()) {
      cv::Mat f, v;
      cv::resize(out.gt.flow, f, s, 0, 0, cv::INTER_NEAREST);
      cv::resize(out.gt.valid, v, s, 0, 0, cv::INTER_NEAREST);
      if (!out.mask.empty()) cv::resize(out.mask, out.mask, s, 0, 0, cv::INTER_NEAREST);
      f *= scale;
      out.gt = sf::FlowField(f, v);
    }
  }
  if (!out.gt.empty() && out.gt.size() != out.im1.size()) {
    throw sf::Error("pair " + p.id + ": ground truth size differs from the image");
  }
  return out;
}

void scoreConfident(const sf::ConfidentMatches& c, const sf::TopKMatches& m,
                    const sf::FlowField& gt, Accuracy& acc) {
  for (int y = 0; y < m.height(); ++y) {
    const auto* f = c.matches.flow.ptr<cv::Vec2f>(y);
    const auto* v = c.matches.valid.ptr<uint8_t>(y);
    for (int x = 0; x < m.width(); ++x) {
      if (m.count(x, y) > 0) ++acc.queried;
      if (!v[x]) continue;
      ++acc.confident_all;
      if (gt.empty() || !gt.valid.at<uint8_t>(y, x)) continue;
      const cv::Vec2f g = gt.flow.at<cv::Vec2f>(y, x);
      const float du = f[x][0] - g[0], dv = f[x][1] - g[1];
      ++acc.confident;
      acc.within3 += std::sqrt(du * du + dv * dv) <= 3.f;
      acc.outliers += sf::isFlOutlier(du, dv, g[0], g[1]);
    }
  }
}

// Three crops across the image (left, centre, right thirds, vertically centred).
std::vector<cv::Rect> recallCrops(cv::Size image, int side) {
  const int w = std::min(side, image.width), h = std::min(side, image.height);
  const int y = (image.height - h) / 2;
  std::vector<cv::Rect> crops;
  for (int i = 0; i < 3; ++i) {
    const int cx = image.width * (2 * i + 1) / 6;
    crops.emplace_back(std::clamp(cx - w / 2, 0, image.width - w), y, w, h);
  }
  return crops;
}

std::string fmt(double v, const char* f = "%.2f") {
  if (std::isnan(v)) return "n/a";
  char buf[32];
  std::snprintf(buf, sizeof buf, f, v);
  return buf;
}

}  // namespace

int main(int argc, char** argv) {
  sf::CliArgs args("sf_match_bench",
                   "Accuracy at the confident fraction, fast-vs-exhaustive recall and cost of the "
                   "matching stage (learned features and the census baseline).");
  args.option("input", "SET_DIR", "KITTI-layout set (image_2/, flow_occ/ or flow_noc/)", true);
  args.option("model", "FILE", "feature network model (learned features are skipped without)");
  args.option("max-pairs", "N", "use at most N pairs (0 = all)", false, "0");
  args.option("scale", "S", "resize the images (and GT) by S before matching", false, "1");
  args.option("fraction", "F", "confident fraction", false, "0.6");
  args.option("crop", "PX", "side of the recall crops (exhaustive search on them)", false, "24");
  args.option("census-window", "WxH", "census window (11x11 gives 128-d vectors)", false, "9x7");
  args.option("precision", "P", "learned features: fp32, bf16 or int8", false, "fp32");
  args.option("stride", "N",
              "query every N-th pixel (plus every pixel of the pair's instance/obj_map mask); "
              "aggregation on the same grid",
              false, "1");
  args.option("refine-parents", "N", "TopKSearchOptions::refine_parents", false, "-1");
  args.option("neighbour-parents", "N", "TopKSearchOptions::neighbour_parents", false, "-1");
  args.option("union-top", "N", "AggregationOptions::union_top (0 = exact union)", false, "-1");
  args.flag("compare-exact", "also run the exact aggregation and compare with it");
  try {
    if (!args.parse(argc, argv)) return 0;
    const double scale = args.getDouble("scale");
    const double fraction = args.getDouble("fraction");
    const int max_pairs = args.getInt("max-pairs");
    const int crop_side = args.getInt("crop");
    if (!(scale > 0) || crop_side < 1 || max_pairs < 0)
      throw sf::Error("bad --scale/--crop/--max-pairs");
    sf::CensusOptions census;
    if (std::sscanf(args.get("census-window").c_str(), "%dx%d", &census.window_width,
                    &census.window_height) != 2) {
      throw sf::Error("--census-window must be WxH, e.g. 9x7");
    }

    const int stride = args.getInt("stride");
    sf::TopKSearchOptions search;
    search.query_stride = stride;
    if (args.getInt("refine-parents") >= 0) search.refine_parents = args.getInt("refine-parents");
    if (args.getInt("neighbour-parents") >= 0) {
      search.neighbour_parents = args.getInt("neighbour-parents");
    }
    const int union_top = args.getInt("union-top");
    const bool compare_exact = args.getFlag("compare-exact");
    long long exact_pixels = 0, exact_same = 0;
    double exact_dscore = 0;
    Accuracy exact_acc;

    std::vector<sf::KittiPair> pairs = sf::listKittiPairs(args.get("input"));
    if (max_pairs > 0 && static_cast<int>(pairs.size()) > max_pairs) pairs.resize(max_pairs);

    std::unique_ptr<sf::FeatureExtractor> extractor;
    std::string learned_note;
    if (args.has("model")) {
      const std::string model = args.get("model");
      if (!fs::exists(model)) throw sf::Error("model file " + model + " does not exist");
      sf::FeatureExtractorOptions fo;
      fo.precision = sf::parseFeaturePrecision(args.get("precision"));
      extractor = std::make_unique<sf::FeatureExtractor>(model, fo);
    } else {
      learned_note = "skipped: no --model given";
    }

    std::vector<DescriptorReport> reports(2);
    reports[0].name = "learned";
    reports[0].note = learned_note;
    reports[1].name = "census " + args.get("census-window");

    cv::Size size;
    for (size_t pi = 0; pi < pairs.size(); ++pi) {
      const Pair pair = loadPair(pairs[pi], scale);
      size = pair.im1.size();
      for (size_t d = 0; d < reports.size(); ++d) {
        DescriptorReport& rep = reports[d];
        if (!rep.note.empty()) continue;
        const bool learned = d == 0;
        sf::FeatureMap fa, fb;
        {
          Stopwatch sw;
          fa = learned ? extractor->compute(pair.im1) : sf::censusDescriptor(pair.im1, census);
          fb = learned ? extractor->compute(pair.im2) : sf::censusDescriptor(pair.im2, census);
          rep.features.add(sw);
        }
        sf::AggregationOptions agg;
        if (!learned) agg.temperature = 0.05f;  // census scores are in [-1, 1] (as the pipeline)
        agg.stride = stride;
        if (union_top >= 0) agg.union_top = union_top;
        sf::TopKSearchOptions so = search;
        if (stride > 1) so.query_mask = pair.mask;
        const sf::SearchWindow window = sf::SearchWindow::forImageWidth(size.width);
        Stopwatch total;
        sf::TopKMatches topk;
        sf::TopKTimings steps;
        {
          Stopwatch sw;
          topk = sf::fastTopK(fa, fb, window, so, &steps);
          rep.topk.add(sw);
          rep.topk_steps.pyramid += steps.pyramid;
          rep.topk_steps.coarsest += steps.coarsest;
          rep.topk_steps.coarse_levels += steps.coarse_levels;
          rep.topk_steps.finest += steps.finest;
          rep.topk_steps.levels = steps.levels;
        }
        sf::TopKMatches aggregated;
        {
          Stopwatch sw;
          aggregated = sf::aggregateCosts(topk, agg);
          rep.aggregation.add(sw);
        }
        rep.match_total.add(total);
        const sf::ConfidentMatches conf =
            sf::selectConfidentFraction(aggregated, sf::bestScoreConfidence(aggregated), fraction);
        scoreConfident(conf, aggregated, pair.gt, rep.acc);
        scoreConfident(sf::selectConfidentFraction(
                           topk, sf::negativeEntropyConfidence(topk, agg.temperature), fraction),
                       topk, pair.gt, rep.entropy_acc);
        scoreConfident(
            sf::selectConfidentFraction(
                topk, sf::bestScoreConfidence(sf::softmaxNormalise(topk, agg.temperature)),
                fraction),
            topk, pair.gt, rep.raw_best_acc);
        if (compare_exact && d == 1) {
          sf::AggregationOptions exact = agg;
          exact.union_top = 0;
          const sf::TopKMatches ref = sf::aggregateCosts(topk, exact);
          for (int y = 0; y < ref.height(); ++y) {
            for (int x = 0; x < ref.width(); ++x) {
              if (ref.count(x, y) == 0) continue;
              ++exact_pixels;
              exact_same +=
                  aggregated.count(x, y) && aggregated.labels(x, y)[0] == ref.labels(x, y)[0];
              if (aggregated.count(x, y)) {
                exact_dscore += std::fabs(aggregated.scores(x, y)[0] - ref.scores(x, y)[0]);
              }
            }
          }
          scoreConfident(sf::selectConfidentFraction(ref, sf::bestScoreConfidence(ref), fraction),
                         ref, pair.gt, exact_acc);
        }
        if (pi == 0 && stride == 1) {
          for (const cv::Rect& c : recallCrops(size, crop_side)) {
            const sf::TopKRecall r = sf::measureRecall(fa, fb, topk, c);
            rep.recall.top1 += r.top1;
            rep.recall.within1 += r.top1_within1;
            rep.recall.overlap += r.topk_overlap;
            rep.recall.exhaustive_s += r.exhaustive_seconds;
            rep.recall.pixels += r.pixels;
            ++rep.recall.crops;
          }
        }
        // This pair's own times (the first pair's include first-touch page faults: the learned
        // pyramid took 0.40 s on the first pair and 0.10 s on the next one).
        std::fprintf(stderr,
                     "  %s %s: top-K %.2fs (pyramid %.2f, coarsest %.2f, between %.2f, finest "
                     "%.2f), aggregation %.2fs wall\n",
                     pair.id.c_str(), rep.name.c_str(), rep.topk.last, steps.pyramid,
                     steps.coarsest, steps.coarse_levels, steps.finest, rep.aggregation.last);
      }
    }

    std::printf("set %s: %zu pairs at %dx%d (scale %g), window %dx%d, %d threads\n",
                args.get("input").c_str(), pairs.size(), size.width, size.height, scale,
                sf::SearchWindow::forImageWidth(size.width).labelsX(),
                sf::SearchWindow::forImageWidth(size.width).labelsY(), cv::getNumThreads());
    std::printf("%-14s %9s %8s %7s | %6s %7s %7s | %15s %15s %15s\n", "descriptor", "conf/GT",
                "<=3px%", "Fl%", "top1", "top1+-1", "topK", "features s", "top-K s",
                "aggregation s");
    std::printf("%-14s %9s %8s %7s | %6s %7s %7s | %15s %15s %15s\n", "", "", "", "", "", "", "",
                "(wall / cpu)", "(wall / cpu)", "(wall / cpu)");
    for (const DescriptorReport& r : reports) {
      if (!r.note.empty()) {
        std::printf("%-14s %s\n", r.name.c_str(), r.note.c_str());
        continue;
      }
      const double nc = std::max(1, r.recall.crops);
      std::printf("%-14s %9lld %8s %7s | %6s %7s %7s | %15s %15s %15s\n", r.name.c_str(),
                  r.acc.confident, fmt(r.acc.within3Pct()).c_str(), fmt(r.acc.flPct()).c_str(),
                  fmt(100 * r.recall.top1 / nc, "%.1f").c_str(),
                  fmt(100 * r.recall.within1 / nc, "%.1f").c_str(),
                  fmt(100 * r.recall.overlap / nc, "%.1f").c_str(), r.features.text().c_str(),
                  r.topk.text().c_str(), r.aggregation.text().c_str());
    }
    for (const DescriptorReport& r : reports) {
      if (!r.note.empty()) continue;
      std::printf(
          "%s without aggregation, same density: entropy threshold <=3px %s %%, Fl %s %%; best "
          "softmax score <=3px %s %%, Fl %s %%\n",
          r.name.c_str(), fmt(r.entropy_acc.within3Pct()).c_str(),
          fmt(r.entropy_acc.flPct()).c_str(), fmt(r.raw_best_acc.within3Pct()).c_str(),
          fmt(r.raw_best_acc.flPct()).c_str());
    }
    for (const DescriptorReport& r : reports) {
      if (!r.note.empty() || r.topk.n == 0) continue;
      const double n = r.topk.n;
      std::printf(
          "%s top-K steps (wall s per pair): pyramid %.3f, coarsest level (exhaustive) %.3f, "
          "%d level(s) between %.3f, finest level %.3f\n",
          r.name.c_str(), r.topk_steps.pyramid / n, r.topk_steps.coarsest / n,
          std::max(0, r.topk_steps.levels - 1), r.topk_steps.coarse_levels / n,
          r.topk_steps.finest / n);
    }
    std::printf(
        "recall: %% of %d-px crops (3 per set, first pair) where the fast search's best "
        "label equals / is within 1 px of the exhaustive one, mean top-K overlap\n",
        crop_side);
    if (stride > 1) std::printf("recall: not measured for strided queries\n");
    if (compare_exact && exact_pixels > 0) {
      std::printf(
          "census, exact union aggregation: best label equal on %.2f %% of the pixels, "
          "mean |best score diff| %.4f; exact: <=3px %s %%, Fl %s %% (%lld conf/GT)\n",
          100.0 * exact_same / exact_pixels, exact_dscore / exact_pixels,
          fmt(exact_acc.within3Pct()).c_str(), fmt(exact_acc.flPct()).c_str(), exact_acc.confident);
    }
    std::printf(
        "queried pixels per pair: %.0f\n",
        reports[1].match_total.n ? double(reports[1].acc.queried) / reports[1].match_total.n : 0.0);
    std::printf("peak memory (ru_maxrss): %.0f MB\n", peakRssMb());
    return 0;
  } catch (const std::exception& e) {
    std::cerr << "sf_match_bench: " << e.what() << "\n";
    return 1;
  }
}
