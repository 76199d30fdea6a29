#include "semantic_flow/pipeline/flow_pipeline.h"
#include "semantic_flow/pipeline/flow_selection.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <exception>
#include <functional>
#include <future>
#include <iomanip>
#include <map>
#include <set>
#include <sstream>
#include <thread>

#include <opencv2/core/utility.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/geometry/epipolar_lines.h"
#include "semantic_flow/image_conversion.h"
#include "semantic_flow/interpolation/epic_interpolation.h"
#include "semantic_flow/interpolation/label_upsampling.h"
#include "semantic_flow/matcher/census_descriptor.h"
#include "semantic_flow/matcher/confidence.h"

namespace semantic_flow {

const char* toString(ObjectRowEnvelope e) {
  switch (e) {
    case ObjectRowEnvelope::kOff:
      return "planes";
    case ObjectRowEnvelope::kBackgroundF:
      return "static";
    case ObjectRowEnvelope::kAll:
      return "all";
  }
  return "?";
}

ObjectRowEnvelope parseObjectRowEnvelope(const std::string& s) {
  if (s == "planes") return ObjectRowEnvelope::kOff;
  if (s == "static") return ObjectRowEnvelope::kBackgroundF;
  if (s == "all") return ObjectRowEnvelope::kAll;
  throw Error("object rows must be planes, static or all (got '" + s + "')");
}

namespace {
// Objects with fewer pixels left after the left-right check get the EpicFlow fill, not planes.
constexpr int kMinPlanePixels = 50;

using Clock = std::chrono::steady_clock;
double since(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

// Runs independent jobs on the calling thread and one more (taking them in order), and rethrows
// the first job's error once all have finished. The network's forward pass runs on one thread
// here (torch's default on this kind of machine, and two oneDNN threads on one convolution were
// slower than one), so a frame's features, its shrunk copies and its SIFT keypoints are spread
// over the cores as whole jobs instead.
void runConcurrently(const std::vector<std::function<void()>>& jobs) {
  std::atomic<size_t> next{0};
  std::vector<std::exception_ptr> errors(jobs.size());
  const auto work = [&]() {
    for (size_t i = next++; i < jobs.size(); i = next++) {
      try {
        jobs[i]();
      } catch (...) {
        errors[i] = std::current_exception();
      }
    }
  };
  if (jobs.size() > 1 && std::thread::hardware_concurrency() > 1) {
    std::thread helper(work);
    work();
    helper.join();
  } else {
    work();
  }
  for (const std::exception_ptr& e : errors) {
    if (e) std::rethrow_exception(e);
  }
}

bool hasInstances(const cv::Mat& instances) {
  return !instances.empty() && cv::countNonZero(instances) > 0;
}

// F of the scaled images -> F of the input images: x_s = S x with S = diag(s, s, 1).
Eigen::Matrix3d unscaleF(const Eigen::Matrix3d& F, double s) {
  const Eigen::DiagonalMatrix<double, 3> S(s, s, 1.0);
  Eigen::Matrix3d G = S * F * S;
  const double n = G.norm();
  return n > 0 ? Eigen::Matrix3d(G / n) : G;
}

void fillEpipole(const Eigen::Matrix3d& F, ObjectReport& rep) {
  rep.epipole_at_infinity = true;
  if (F.norm() < 1e-12) return;
  const Eigen::Vector3d e2 = epipoles(F).e2;
  const double xy = e2.head<2>().norm();
  if (e2(2) * 1e6 >= xy) {
    rep.epipole = e2.head<2>() / e2(2);
    rep.epipole_at_infinity = false;
  }
}

// Instance ids present in the mask (excluding 0), sorted.
std::vector<int> instanceIds(const cv::Mat& ids) {
  std::set<int> found;
  for (int y = 0; y < ids.rows; ++y) {
    const uint16_t* row = ids.ptr<uint16_t>(y);
    for (int x = 0; x < ids.cols; ++x)
      if (row[x]) found.insert(row[x]);
  }
  return {found.begin(), found.end()};
}

cv::Mat objectMask(const cv::Mat& ids, int id, int erosion_px) {
  cv::Mat m = ids == id;
  if (erosion_px != 0) {
    const int k = 2 * std::abs(erosion_px) + 1;
    const cv::Mat se = cv::getStructuringElement(cv::MORPH_ELLIPSE, cv::Size(k, k));
    if (erosion_px > 0)
      cv::erode(m, m, se);
    else
      cv::dilate(m, m, se);
  }
  return m;
}

// Fills the holes of `mask` in `flow` from the seeds of that mask only (EpicFlow on the mask's
// bounding box), so an object's motion is interpolated from its own matches.
void interpolateInside(const cv::Mat& image, const cv::Mat& mask, const FlowField& seeds,
                       const EpicOptions& epic, FlowField& flow, cv::Mat& source) {
  const cv::Rect roi = cv::boundingRect(mask);
  if (roi.area() == 0) return;
  cv::Mat seed_valid = seeds.valid(roi) & mask(roi);
  if (cv::countNonZero(seed_valid) < kMinInterpolationMatches) return;
  const FlowField crop(seeds.flow(roi).clone(), seed_valid);
  const FlowField dense = epicInterpolate(image(roi).clone(), crop, epic);
  for (int y = 0; y < roi.height; ++y) {
    for (int x = 0; x < roi.width; ++x) {
      if (!mask.at<uchar>(y + roi.y, x + roi.x) || seed_valid.at<uchar>(y, x)) continue;
      flow.flow.at<cv::Vec2f>(y + roi.y, x + roi.x) = dense.flow.at<cv::Vec2f>(y, x);
      flow.valid.at<uchar>(y + roi.y, x + roi.x) = 255;
      source.at<uchar>(y + roi.y, x + roi.x) = static_cast<uchar>(FlowSource::kInterpolated);
    }
  }
}

// The objects' flows (each independent of the others) under each scale rule: results[i][r] is
// object i's (in the order of `masks`) under rules[r] (estimateObjectFlows).
// Objects that hold at least half of the pixels still to do run alone, with their stages' own
// parallel loops; the others run in parallel over the objects, largest first, each on one
// thread (OpenCV runs a nested parallel_for_ serially): the per-object SGM is sequential, and
// a frame has many small objects (a street of parked cars). Errors are rethrown here, on the
// calling thread.
std::vector<std::vector<ObjectFlowResult>> estimateObjects(
    const FeatureMap& f1, const FeatureMap& f2, const std::vector<cv::Mat>& masks,
    const std::vector<int>& ids, const FlowField& confident, const Eigen::Matrix3d& K,
    const ObjectFlowOptions& options, const ObjectFlowInputs& inputs,
    const std::vector<float>& rules) {
  const size_t n = masks.size();
  std::vector<std::vector<ObjectFlowResult>> results(n);
  std::vector<std::exception_ptr> errors(n);
  const auto run = [&](size_t i) {
    try {
      results[i] =
          estimateObjectFlows(f1, f2, masks[i], confident, K, ids[i], options, inputs, rules);
    } catch (...) {
      errors[i] = std::current_exception();
    }
  };
  std::vector<int> pixels(n);
  std::vector<size_t> order(n);
  long remaining = 0;
  for (size_t i = 0; i < n; ++i) {
    pixels[i] = cv::countNonZero(masks[i]);
    remaining += pixels[i];
    order[i] = i;
  }
  std::stable_sort(order.begin(), order.end(),
                   [&](size_t x, size_t y) { return pixels[x] > pixels[y]; });
  size_t next = 0;
  for (; next < n && 2L * pixels[order[next]] >= remaining; ++next) {
    run(order[next]);
    remaining -= pixels[order[next]];
  }
  cv::parallel_for_(
      cv::Range(static_cast<int>(next), static_cast<int>(n)),
      [&](const cv::Range& r) {
        for (int k = r.start; k < r.end; ++k) run(order[k]);
      },
      static_cast<double>(n - next));
  for (const std::exception_ptr& e : errors) {
    if (e) std::rethrow_exception(e);
  }
  return results;
}

// Each object keeps the scale rule (PipelineOptions::object_scale_rules) whose flow image 2
// confirms best: the lowest mean census cost over its mask (flow_selection.h) of its planes
// where it has them, else of its semi-dense SGM flow. On the first rule on a tie or when no
// rule has a pixel to compare. `runs[i][r]` / `run_planes[i][r]`: object i's result and planes
// under rules[r]; the chosen ones are moved into `results` / `planes`.
void chooseObjectRules(const cv::Mat& image1, const cv::Mat& image2,
                       const std::vector<cv::Mat>& masks, const std::vector<float>& rules,
                       std::vector<std::vector<ObjectFlowResult>>& runs,
                       std::vector<std::vector<FlowField>>& run_planes,
                       std::vector<ObjectFlowResult>& results, std::vector<FlowField>& planes) {
  const cv::Mat census1 = censusBits(toGrey8(image1)), census2 = censusBits(toGrey8(image2));
  results.assign(masks.size(), ObjectFlowResult());
  planes.assign(masks.size(), FlowField());
  for (size_t i = 0; i < masks.size(); ++i) {
    std::vector<const FlowField*> candidates;
    for (size_t v = 0; v < rules.size(); ++v) {
      candidates.push_back(run_planes[i][v].empty() ? &runs[i][v].flow : &run_planes[i][v]);
    }
    std::vector<double> costs;
    const int best = std::max(0, selectByCensus(census1, census2, masks[i], candidates, &costs));
    results[i] = std::move(runs[i][best]);
    planes[i] = std::move(run_planes[i][best]);
    std::ostringstream text;
    text << "; scale rule " << rules[best] << " chosen by census cost (";
    for (size_t v = 0; v < rules.size(); ++v) {
      text << (v ? ", " : "") << rules[v] << ": " << std::setprecision(4) << costs[v];
    }
    text << ")";
    results[i].status_text += text.str();
  }
}

}  // namespace

int objectSgmPaths(const PipelineOptions& options) {
  if (options.object_sgm_paths != 0) return options.object_sgm_paths;
  return options.processing_scale < 1.0 ? 4 : 8;
}

struct FlowPipeline::Frame {
  cv::Size input_size;
  cv::Mat image;            // BGR at the processing scale
  cv::Mat input;            // the input in BGR when processing_scale < 1 (the background's SIFT)
  cv::Mat instances;        // CV_16U at the processing scale (empty = none)
  cv::Mat input_instances;  // CV_16U at the input size when processing_scale < 1 (or empty)
  Eigen::Matrix3d K;        // at the processing scale
  bool intrinsics_known = false;
  FeatureMap features;
  // Features of the copies shrunk by each of options.object_scales, computed with the frame when
  // it or the frame before it has instances and kept with it: in push() a frame is the second of
  // one pair and the first of the next, so each frame's copies are computed once.
  std::vector<FeatureMap> shrunk;
  // SIFT of the image the background's SIFT runs on (`input` when it is set and the options say
  // so, else `image`), found once per frame beside its features.
  SiftKeypoints sift;
  const cv::Mat& siftImage(const PipelineOptions& o) const {
    return o.sift_at_input_resolution && !input.empty() ? input : image;
  }
};

FlowPipeline::FlowPipeline(PipelineOptions options) {
  setOptions(options);
}
FlowPipeline::~FlowPipeline() = default;

void FlowPipeline::setOptions(const PipelineOptions& options) {
  if (!(options.processing_scale > 0.05 && options.processing_scale <= 1.0)) {
    throw Error("FlowPipeline: processing_scale must be in (0.05, 1]");
  }
  if (!(options.confident_fraction > 0 && options.confident_fraction <= 1)) {
    throw Error("FlowPipeline: confident_fraction must be in (0, 1]");
  }
  if (!(options.object_min_threshold_input_px >= 0)) {
    throw Error("FlowPipeline: object_min_threshold_input_px must be >= 0");
  }
  for (double f : options.object_scales) {
    if (!(f > 1.0 && f < 8.0)) throw Error("FlowPipeline: object_scales must be in (1, 8)");
  }
  for (double a : options.object_scale_rules) {
    if (!(a >= 0.0 && a <= 4.0)) throw Error("FlowPipeline: object_scale_rules must be in [0, 4]");
  }
  if (options.object_sgm_paths != 0 && options.object_sgm_paths != 4 &&
      options.object_sgm_paths != 8) {
    throw Error("FlowPipeline: object_sgm_paths must be 0 (by the scale), 4 or 8");
  }
  const bool reload = options.descriptor == Descriptor::kNetwork &&
                      (!extractor_ || options.model_path != options_.model_path ||
                       options.precision != options_.precision);
  if (options.descriptor == Descriptor::kNetwork && options.model_path.empty()) {
    throw Error("FlowPipeline: the network descriptor needs a model file (model_path)");
  }
  if (reload) {
    FeatureExtractorOptions fo;
    fo.precision = options.precision;
    extractor_ = std::make_unique<FeatureExtractor>(options.model_path, fo);
  }
  if (options.descriptor == Descriptor::kCensus) extractor_.reset();
  // Scale, descriptor or shrink-factor changes invalidate the cached features (the previous
  // frame's own and those of its shrunk copies).
  if (options.processing_scale != options_.processing_scale ||
      options.descriptor != options_.descriptor || reload ||
      options.object_scales != options_.object_scales) {
    previous_.reset();
  }
  options_ = options;
}

void FlowPipeline::reset() {
  previous_.reset();
}

FeatureMap FlowPipeline::computeFeatures(const cv::Mat& bgr) const {
  return options_.descriptor == Descriptor::kCensus ? censusDescriptor(bgr)
                                                    : extractor_->compute(bgr);
}

FeatureMap FlowPipeline::shrunkFeatures(const cv::Mat& bgr, double factor) const {
  cv::Mat small;
  cv::resize(bgr, small, cv::Size(), 1.0 / factor, 1.0 / factor, cv::INTER_AREA);
  return computeFeatures(small);
}

std::shared_ptr<FlowPipeline::Frame> FlowPipeline::makeFrame(const cv::Mat& image,
                                                             const cv::Mat& instances,
                                                             const Eigen::Matrix3d& K,
                                                             bool intrinsics_known) const {
  if (image.empty()) throw Error("FlowPipeline: empty image");
  auto f = std::make_shared<Frame>();
  f->input_size = image.size();
  const double s = options_.processing_scale;
  const cv::Mat bgr = toBgr8(image);
  if (s < 1.0) {
    cv::resize(bgr, f->image, cv::Size(), s, s, cv::INTER_AREA);
    f->input = bgr;
  } else {
    f->image = bgr.clone();
  }
  if (!instances.empty()) {
    if (instances.size() != image.size()) {
      throw Error("FlowPipeline: instance mask size " + std::to_string(instances.cols) + "x" +
                  std::to_string(instances.rows) + " differs from the image's");
    }
    if (instances.channels() != 1 || (instances.depth() != CV_16U && instances.depth() != CV_8U)) {
      throw Error("FlowPipeline: instance masks must be single-channel 8- or 16-bit ids");
    }
    cv::Mat ids;
    instances.convertTo(ids, CV_16U);
    cv::resize(ids, f->instances, f->image.size(), 0, 0, cv::INTER_NEAREST);
    if (f->image.size() != image.size()) f->input_instances = ids;
  }
  f->intrinsics_known = intrinsics_known;
  const Eigen::Matrix3d K_in = intrinsics_known ? K : assumedIntrinsics(image.size());
  f->K = K_in;
  f->K.row(0) *= s;
  f->K.row(1) *= s;
  // Pixel centres: x_s = s * x + (s - 1) / 2 for area resampling; the half-pixel shift is far
  // below the matching precision and the inverse mapping below ignores it consistently.
  return f;
}

double FlowPipeline::computeFrames(const std::vector<Frame*>& frames, bool shrunk) const {
  const auto t0 = Clock::now();
  // Largest first, so that the two threads finish together: the frames' features, their SIFT,
  // then the shrunk copies from the largest.
  std::vector<std::function<void()>> jobs;
  for (Frame* f : frames) jobs.push_back([this, f] { f->features = computeFeatures(f->image); });
  for (Frame* f : frames) {
    jobs.push_back([this, f] {
      f->sift = detectSift(f->siftImage(options_), options_.background.sift_features);
    });
  }
  if (shrunk) {
    for (Frame* f : frames) f->shrunk.resize(options_.object_scales.size());
    for (size_t k = 0; k < options_.object_scales.size(); ++k) {
      for (Frame* f : frames) {
        jobs.push_back(
            [this, f, k] { f->shrunk[k] = shrunkFeatures(f->image, options_.object_scales[k]); });
      }
    }
  }
  runConcurrently(jobs);
  return since(t0);
}

PipelineResult FlowPipeline::process(const FramePair& pair) {
  if (pair.image1.size() != pair.image2.size()) {
    throw Error("FlowPipeline: the two images differ in size");
  }
  const auto a = makeFrame(pair.image1, pair.instances1, pair.K, pair.intrinsics_known);
  const auto b = makeFrame(pair.image2, cv::Mat(), pair.K, pair.intrinsics_known);
  const double feature_seconds = computeFrames({a.get(), b.get()}, hasInstances(pair.instances1));
  return run(*a, *b, feature_seconds, pair.ego_prior);
}

std::optional<PipelineResult> FlowPipeline::push(const cv::Mat& image, const cv::Mat& instances,
                                                 const Eigen::Matrix3d& K, bool intrinsics_known,
                                                 const std::optional<RigidMotion>& ego_prior) {
  const auto frame = makeFrame(image, instances, K, intrinsics_known);
  std::shared_ptr<const Frame> prev = previous_;
  const bool paired = prev && prev->input_size == frame->input_size;
  // Shrunk copies are needed as the second image of a pair with objects and as the first.
  const bool shrunk = hasInstances(frame->instances) || (paired && hasInstances(prev->instances));
  const double feature_seconds = computeFrames({frame.get()}, shrunk);
  previous_ = frame;
  if (!paired) return std::nullopt;
  return run(*prev, *frame, feature_seconds, ego_prior);
}

PipelineResult FlowPipeline::run(const Frame& a, const Frame& b, double feature_seconds,
                                 const std::optional<RigidMotion>& ego_prior) const {
  const auto t_start = Clock::now();
  const cv::Size size = a.image.size();
  const double s = options_.processing_scale;
  PipelineResult out;
  out.seconds.features = feature_seconds;

  // Instances of frame 1 (after the erosion / dilation parameter).
  const std::vector<int> ids = a.instances.empty() ? std::vector<int>() : instanceIds(a.instances);
  std::vector<cv::Mat> masks;
  cv::Mat foreground = cv::Mat::zeros(size, CV_8U);
  for (int id : ids) {
    masks.push_back(objectMask(a.instances, id, options_.mask_erosion_px));
    foreground |= masks.back();
  }
  // 2. Matching: top-K, aggregation, confident selection.
  auto t0 = Clock::now();
  AggregationOptions agg = options_.aggregation;
  ObjectFlowOptions object_opts = options_.object;
  object_opts.sgm.paths = objectSgmPaths(options_);
  object_opts.fundamental.inlier_threshold_px = std::max(
      object_opts.fundamental.inlier_threshold_px, options_.object_min_threshold_input_px * s);
  BackgroundFlowOptions background_opts = options_.background;
  // The background's plane smoothness is given for the input resolution: at processing scale s,
  // s^2 of it (px^2 of disparity). With the joint plane solve (twenty-fifth session; sf_run, Fl-bg
  // occ, validation seed 2002 24 pairs / seed 3003 12 pairs, at --scale 0.5): 150 10.97 / 13.23,
  // 75 10.70 / 12.86, 40 10.67 / 12.79, 20 10.63 / 12.85, 300 11.51 / 14.10; at --scale 1 on the
  // 1242x375 drive 150 1.92, 75 2.07, 40 2.23. The objects' planes keep 150 at every scale (75
  // and 300 at --scale 0.5: Fl-fg 15.21 / 20.70 and 15.62 / 22.06 against 15.21 / 19.58).
  background_opts.planes.lambda_smooth *= s * s;
  if (options_.descriptor == Descriptor::kCensus) {
    // Census scores live in [-1, 1] (1 - 2 Hamming / n), not in the network's logit units:
    // a sharper softmax, and 256 cost units per score unit (8 per census bit of 63).
    agg.temperature = 0.05f;
    object_opts.cost.cost_per_score = 256.f;
    background_opts.cost.cost_per_score = 256.f;
  }
  // Matches are needed densely inside the instance masks (each object's F and fallback) and
  // only sparsely elsewhere (the background's F comes from SIFT; its costs from the features):
  // query the masks (dilated) fully and the rest on a grid of match_stride pixels.
  TopKSearchOptions topk_opts = options_.topk;
  if (options_.match_stride > 1) {
    topk_opts.query_stride = options_.match_stride;
    cv::dilate(foreground, topk_opts.query_mask,
               cv::getStructuringElement(cv::MORPH_RECT, cv::Size(9, 9)));
  }
  const TopKMatches topk =
      fastTopK(a.features, b.features, SearchWindow::forImageWidth(size.width), topk_opts);
  const TopKMatches aggregated = aggregateCosts(topk, agg);
  cv::Mat confidence = bestScoreConfidence(aggregated);
  const ConfidentMatches confident =
      selectConfidentFraction(aggregated, confidence, options_.confident_fraction);
  out.seconds.matching = since(t0);

  // Features of shrunk copies of both frames for the scale-adaptive object costs: computeFrames
  // made them for both frames of every pair with objects (process and push).
  ObjectFlowInputs object_inputs;
  object_inputs.intrinsics_known = a.intrinsics_known;
  if (!ids.empty() && !options_.object_scales.empty()) {
    for (const Frame* frame : {&a, &b}) {
      if (frame->shrunk.size() != options_.object_scales.size()) {
        throw Error(
            "FlowPipeline: internal error: a frame of a pair with objects lacks its "
            "shrunk copies");
      }
    }
    for (size_t k = 0; k < options_.object_scales.size(); ++k) {
      object_inputs.levels1.push_back({options_.object_scales[k], &a.shrunk[k]});
      object_inputs.levels2.push_back({options_.object_scales[k], &b.shrunk[k]});
    }
  }

  // 4. Objects (the background's F, at the processing scale, is one of their hypotheses), each
  // with its slanted planes when it has enough pixels after the left-right check. They need only
  // the background's geometry, so they run beside its SGM, extrapolation and planes (step 3).
  std::vector<ObjectFlowResult> results;
  std::vector<FlowField> object_planes(ids.size());
  // background_F: zero without a background geometry.
  const auto run_objects = [&](const Eigen::Matrix3d& background_F) {
    const auto t = Clock::now();
    ObjectFlowInputs inputs = object_inputs;
    inputs.background_F = background_F;
    // The rules change the costs only where there are shrunk copies to choose from.
    std::vector<float> rules{0.f};
    if (!inputs.levels1.empty() && !options_.object_scale_rules.empty()) {
      rules.assign(options_.object_scale_rules.begin(), options_.object_scale_rules.end());
    }
    std::vector<std::vector<ObjectFlowResult>> runs = estimateObjects(
        a.features, b.features, masks, ids, confident.matches, a.K, object_opts, inputs, rules);
    // Each object's slanted planes under each rule, where it has enough pixels after the
    // left-right check.
    std::vector<std::vector<FlowField>> run_planes(ids.size(),
                                                   std::vector<FlowField>(rules.size()));
    for (size_t i = 0; i < ids.size(); ++i) {
      for (size_t v = 0; v < rules.size(); ++v) {
        const ObjectFlowResult& r = runs[i][v];
        const bool row_envelope =
            options_.object_row_envelope == ObjectRowEnvelope::kAll ||
            (options_.object_row_envelope == ObjectRowEnvelope::kBackgroundF && r.background_F);
        if (options_.object_planes && !r.kept_labels.empty() && r.lr_kept >= kMinPlanePixels) {
          run_planes[i][v] = slantedPlaneFlow(a.image, r.search, r.kept_labels, r.depth_sign,
                                              options_.background.planes, r.delta, row_envelope);
        }
      }
    }
    if (rules.size() == 1) {
      results.clear();
      for (size_t i = 0; i < ids.size(); ++i) {
        results.push_back(std::move(runs[i][0]));
        object_planes[i] = std::move(run_planes[i][0]);
      }
    } else {
      chooseObjectRules(a.image, b.image, masks, rules, runs, run_planes, results, object_planes);
    }
    out.seconds.objects = since(t);
  };
  // Declared after everything run_objects refers to: its destructor waits for the job.
  std::future<void> objects_job;
  const auto start_objects = [&](const Eigen::Matrix3d& F) {
    if (!ids.empty()) objects_job = std::async(std::launch::async, run_objects, F);
  };

  // 3. Background.
  t0 = Clock::now();
  // The prior's F at the processing scale (a.K is scaled); zero without translation.
  const Eigen::Matrix3d prior_F = ego_prior && a.intrinsics_known
                                      ? fundamentalFromMotion(a.K, *ego_prior)
                                      : Eigen::Matrix3d::Zero();
  // At a reduced scale SIFT still looks at the input resolution (background_flow.h).
  const SiftSource sift_input{a.input, b.input};
  // The frames' own SIFT when it was found on the image and with the settings used now.
  const auto cached = [&](const Frame& f) {
    return f.sift.foundWith(f.siftImage(options_).size(), background_opts.sift_features);
  };
  const SiftCache sift_cache{&a.sift, &b.sift};
  const BackgroundFlowResult bg = estimateBackgroundFlow(
      a.image, b.image, a.features, b.features, foreground, a.K, a.intrinsics_known,
      background_opts, &prior_F,
      options_.sift_at_input_resolution && !a.input.empty() ? &sift_input : nullptr,
      &confident.matches, cached(a) && cached(b) ? &sift_cache : nullptr, start_objects);
  out.seconds.background = since(t0);
  out.seconds.background_parts = bg.seconds;
  out.ego_prior = bg.prior_use;
  // Without a background geometry (failed, degenerate) the objects run now, on their own F.
  if (objects_job.valid()) {
    objects_job.get();
  } else if (!ids.empty()) {
    run_objects(Eigen::Matrix3d::Zero());
  }

  FlowField flow(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
  cv::Mat source = cv::Mat::zeros(size, CV_8U);
  if (!bg.flow_dense.empty()) {
    const cv::Mat bg_pixels = bg.flow_dense.valid & ~foreground;
    bg.flow_dense.flow.copyTo(flow.flow, bg_pixels);
    bg_pixels.copyTo(flow.valid, bg_pixels);
    source.setTo(static_cast<uchar>(FlowSource::kBackgroundGeometry), bg_pixels);
    if (!bg.flow_sgm.empty()) {
      source.setTo(static_cast<uchar>(FlowSource::kBackgroundMatched),
                   bg_pixels & bg.flow_sgm.valid);
    }
  }
  ObjectReport bg_rep;
  bg_rep.instance_id = 0;
  bg_rep.status = bg.status == BackgroundStatus::kOk
                      ? "ok"
                      : (bg.status == BackgroundStatus::kDegenerate ? "degenerate" : "failed");
  bg_rep.status_text = bg.status_text;
  bg_rep.F = unscaleF(bg.F_used, s);
  bg_rep.inliers = bg.fit.num_inliers;
  bg_rep.matches = bg.fit.num_matches;
  bg_rep.residual_px = bg.fit.inlier_rms_px / s;
  bg_rep.pixels = size.area() - cv::countNonZero(foreground);
  bg_rep.seconds = out.seconds.background;
  fillEpipole(bg_rep.F, bg_rep);
  out.objects.push_back(bg_rep);

  // The objects' flow over the background's.
  t0 = Clock::now();
  FlowField semi_dense(cv::Mat(size, CV_32FC2, cv::Scalar(0, 0)), cv::Mat::zeros(size, CV_8U));
  cv::Mat source_instance = cv::Mat::zeros(size, CV_16U);
  for (size_t i = 0; i < ids.size(); ++i) {
    const ObjectFlowResult& r = results[i];
    // Later objects overwrite earlier ones where dilated masks overlap, as their flow does.
    source_instance.setTo(ids[i], masks[i]);
    const uchar src =
        static_cast<uchar>(r.status == ObjectFlowStatus::kFallback ? FlowSource::kObjectFallback
                                                                   : FlowSource::kObjectMatched);
    const cv::Mat own = r.flow.valid & masks[i];
    r.flow.flow.copyTo(flow.flow, own);
    own.copyTo(flow.valid, own);
    source.setTo(src, own);
    r.flow.flow.copyTo(semi_dense.flow, own);
    own.copyTo(semi_dense.valid, own);
    ObjectReport rep;
    rep.instance_id = ids[i];
    rep.status = toString(r.status);
    rep.status_text = r.status_text;
    if (r.status == ObjectFlowStatus::kOk) rep.F = unscaleF(r.fit.F, s);
    rep.inliers = r.fit.num_inliers;
    rep.matches = r.fit.num_matches;
    rep.residual_px = r.fit.inlier_rms_px / s;
    rep.pixels = static_cast<int>(std::lround(r.pixels / (s * s)));
    rep.seconds = r.seconds;
    fillEpipole(rep.F, rep);
    out.objects.push_back(rep);
    if (!object_planes[i].empty()) {
      // The slanted planes cover the object; what they leave is filled below.
      const FlowField& dense = object_planes[i];
      const cv::Mat covered = dense.valid & masks[i];
      const cv::Mat filled = covered & ~own;
      dense.flow.copyTo(flow.flow, covered);
      filled.copyTo(flow.valid, filled);
      source.setTo(static_cast<uchar>(FlowSource::kInterpolated), filled);
    } else {
      // The paper: EpicFlow fills the object's holes.
      interpolateInside(a.image, masks[i], r.flow, options_.interpolation.epic, flow, source);
    }
  }
  out.seconds.objects += since(t0);

  // 5. Whatever is still missing (background holes, objects without enough matches): a global
  // EpicFlow fill from every pixel that has flow, then one variational step over the image.
  t0 = Clock::now();
  if (cv::countNonZero(flow.valid) < size.area()) {
    FlowField seeds = flow;
    if (cv::countNonZero(seeds.valid) < kMinInterpolationMatches) seeds = confident.matches;
    if (cv::countNonZero(seeds.valid) >= kMinInterpolationMatches) {
      InterpolationOptions fill = options_.interpolation;
      fill.variational_refinement = false;
      const FlowField dense = densifyFlow(a.image, b.image, seeds, fill);
      const cv::Mat holes = ~flow.valid;
      dense.flow.copyTo(flow.flow, holes);
      source.setTo(static_cast<uchar>(FlowSource::kInterpolated), holes);
      flow.valid.setTo(255);
    }
  }
  if (options_.interpolation.variational_refinement &&
      cv::countNonZero(flow.valid) == size.area()) {
    refineFlowVariational(a.image, b.image, flow.flow, options_.interpolation);
  }
  out.seconds.interpolation = since(t0);

  // Back to the input resolution.
  // Pixels off the query grid have no candidates: give them their grid pixel's confidence.
  const int st = std::max(1, options_.match_stride);
  for (int y = 0; y < confidence.rows; ++y) {
    float* c = confidence.ptr<float>(y);
    const float* g = confidence.ptr<float>(y - y % st);
    for (int x = 0; x < confidence.cols; ++x)
      if (c[x] != c[x]) c[x] = g[x - x % st];
  }
  if (agg.mode == AggregationMode::kRawScore) {
    // Over the pixels that have a score: pixels without one stay NaN here, so they neither set
    // the range nor take a value in it, and become 0 (no confidence) below.
    const cv::Mat scored = confidence == confidence;
    cv::normalize(confidence, confidence, 0, 1, cv::NORM_MINMAX, -1, scored);
  }
  cv::patchNaNs(confidence, 0.0);
  // Holes are left only when the global fill above had too few seeds; they stay marked
  // invalid, and take their nearest valid flow so the upsampling does not blend them in.
  if (a.input_size != size) spreadIntoHoles(flow);
  if (a.input_size != size && options_.upsample_within_labels && !ids.empty() &&
      !a.input_instances.empty()) {
    // Each input pixel's label: its object's input-resolution mask, eroded / dilated by the
    // same amount in input pixels, later objects over earlier ones as at the processing scale.
    cv::Mat labels = cv::Mat::zeros(a.input_size, CV_16U);
    const int erosion = static_cast<int>(std::lround(options_.mask_erosion_px / s));
    for (int id : ids) labels.setTo(id, objectMask(a.input_instances, id, erosion));
    const LabelUpsampled up = upsampleWithinLabels(flow.flow, source_instance, labels);
    out.flow.flow = up.flow * (1.0 / s);
    out.source.create(a.input_size, CV_8U);
    out.source_instance.create(a.input_size, CV_16U);
    out.flow.valid.create(a.input_size, CV_8U);
    for (int y = 0; y < a.input_size.height; ++y) {
      const cv::Vec2i* from = up.from.ptr<cv::Vec2i>(y);
      for (int x = 0; x < a.input_size.width; ++x) {
        const int fx = from[x][0], fy = from[x][1];
        out.source.at<uchar>(y, x) = source.at<uchar>(fy, fx);
        out.source_instance.at<uint16_t>(y, x) = source_instance.at<uint16_t>(fy, fx);
        out.flow.valid.at<uchar>(y, x) = flow.valid.at<uchar>(fy, fx);
      }
    }
  } else if (a.input_size != size) {
    cv::resize(flow.flow, out.flow.flow, a.input_size, 0, 0, cv::INTER_LINEAR);
    out.flow.flow *= 1.0 / s;
    cv::resize(flow.valid, out.flow.valid, a.input_size, 0, 0, cv::INTER_NEAREST);
    cv::resize(source, out.source, a.input_size, 0, 0, cv::INTER_NEAREST);
    cv::resize(source_instance, out.source_instance, a.input_size, 0, 0, cv::INTER_NEAREST);
  }
  if (a.input_size != size) {
    cv::resize(confidence, out.confidence, a.input_size, 0, 0, cv::INTER_LINEAR);
    cv::resize(semi_dense.flow, out.objects_semi_dense.flow, a.input_size, 0, 0, cv::INTER_NEAREST);
    out.objects_semi_dense.flow *= 1.0 / s;
    cv::resize(semi_dense.valid, out.objects_semi_dense.valid, a.input_size, 0, 0,
               cv::INTER_NEAREST);
  } else {
    out.flow = flow;
    out.source = source;
    out.source_instance = source_instance;
    out.confidence = confidence;
    out.objects_semi_dense = semi_dense;
  }
  out.seconds.total = feature_seconds + since(t_start);
  return out;
}

}  // namespace semantic_flow
