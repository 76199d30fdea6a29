#include "semantic_flow/pipeline/pipeline_config.h"

#include <filesystem>
#include <sstream>
#include <string>
#include <vector>

#include "semantic_flow/error.h"

#ifndef SF_MODEL_DIR
#define SF_MODEL_DIR "models"
#endif

namespace semantic_flow {

std::string defaultModelPath() {
  return std::string(SF_MODEL_DIR) + "/matcher_synthetic.sfnet";
}

namespace {

// A list of numbers as the options print it ("none" when empty).
std::string joinNumbers(const std::vector<double>& values) {
  if (values.empty()) return "none";
  std::ostringstream s;
  for (size_t i = 0; i < values.size(); ++i) s << (i ? "," : "") << values[i];
  return s.str();
}

// Comma-separated numbers for --`option`, each accepted by `ok` (`range` says which in the
// error); an empty list is an error.
template <class Accept>
std::vector<double> parseNumbers(const std::string& text, const std::string& option,
                                 const std::string& range, const Accept& ok) {
  std::vector<double> out;
  std::istringstream in(text);
  std::string item;
  while (std::getline(in, item, ',')) {
    size_t used = 0;
    double v = 0;
    try {
      v = std::stod(item, &used);
    } catch (const std::exception&) {
      used = 0;
    }
    if (item.empty() || used != item.size() || !ok(v)) {
      throw Error("--" + option + " must be " + range + " (got '" + text + "')");
    }
    out.push_back(v);
  }
  if (out.empty()) throw Error("--" + option + " is empty");
  return out;
}

std::vector<double> parseScales(const std::string& text) {
  if (text == "none") return {};
  return parseNumbers(text, "object-scales", "'none' or comma-separated factors in (1, 8)",
                      [](double v) { return v > 1.0 && v < 8.0; });
}

}  // namespace

std::vector<double> parseObjectScaleRules(const std::string& text) {
  return parseNumbers(text, "object-scale-rules", "comma-separated exponents in [0, 4]",
                      [](double v) { return v >= 0.0 && v <= 4.0; });
}

namespace {

// True for `yes`, false for `no`, an Error naming the option for anything else.
bool twoWayChoice(const CliArgs& args, const std::string& name, const std::string& yes,
                  const std::string& no) {
  const std::string v = args.get(name);
  if (v != yes && v != no) {
    throw Error("--" + name + " must be " + yes + " or " + no + " (got '" + v + "')");
  }
  return v == yes;
}

}  // namespace

void addPipelineArguments(CliArgs& args) {
  const PipelineOptions d;
  args.option("model", "FILE",
              "matcher weights (default: the committed models/matcher_synthetic.sfnet)", false,
              defaultModelPath())
      .option("descriptor", "network|census", "matching features", false, "network")
      .option("precision", "fp32|bf16|int8", "network precision", false, "int8")
      .option("cost-precision", "int8|fp32",
              "scores of the epipolar SGM cost volumes (int8: VNNI dot products, ~1 unit off)",
              false, "int8")
      .option("background-geometry", "F|E|best",
              "background epipolar geometry: the 8-point F, the 5-point E (K known), or the one "
              "the confident network matches agree with better",
              false, "best")
      .option("sift-resolution", "input|processing",
              "background SIFT on the input images or on the reduced ones (with --scale < 1)",
              false, "input")
      .option("check-truncation", "PX",
              "background F / E choice: the median distance of the network matches decides "
              "while one median is within this many processing pixels, else the truncated "
              "score (0 = the median always)",
              false, std::to_string(d.background.check_truncation_px))
      .option("sift-min-threshold", "PX",
              "background's SIFT RANSAC threshold at least this many pixels of the image SIFT "
              "runs on per 1242 px of its width (0 = off)",
              false, std::to_string(d.background.sift_min_threshold_px))
      .option("scale", "S", "processing scale of the input (1 = full resolution)", false,
              std::to_string(d.processing_scale))
      .option("top-k", "K", "candidates per pixel (paper: 30)", false, std::to_string(d.topk.k))
      .option("aggregation-iterations", "N", "cost aggregation iterations (paper: 4)", false,
              std::to_string(d.aggregation.iterations))
      .option("aggregation-window", "W", "cost aggregation window (paper: 5)", false,
              std::to_string(d.aggregation.window))
      .option("confident-fraction", "F", "share of confident pixels (paper: 0.6)", false,
              std::to_string(d.confident_fraction))
      .option("match-stride", "N",
              "network matches outside the instance masks on an N-pixel grid (1 = every pixel)",
              false, std::to_string(d.match_stride))
      .option("p1", "P1", "SGM small-step penalty (paper: 32)", false,
              std::to_string(d.object.sgm.p1))
      .option("p2", "P2", "SGM jump penalty (paper: 256)", false, std::to_string(d.object.sgm.p2))
      .option("background-cost-scale", "X",
              "background SGM cost units per unit of network score (smaller = smoother; census "
              "features keep 256)",
              false, std::to_string(d.background.cost.cost_per_score))
      .option("object-cost-scale", "X",
              "objects' SGM cost units per unit of network score (smaller = smoother; census "
              "features keep 256)",
              false, std::to_string(d.object.cost.cost_per_score))
      .option("ransac-threshold", "PX", "RANSAC inlier distance to the epipolar line", false,
              std::to_string(d.object.fundamental.inlier_threshold_px))
      .option("essential-refine-scale", "PX",
              "Cauchy scale of the 5-point E's robust refinement, in pixels of the matches' image "
              "(SIFT: the input image); 0 = OpenCV's RANSAC E as it comes",
              false, std::to_string(d.background.fundamental.essential_refine_scale_px))
      .option("mask-erosion", "PX", "erode (>0) / dilate (<0) instance masks", false,
              std::to_string(d.mask_erosion_px))
      .option("superpixel-size", "PX", "slanted-plane superpixel size", false,
              std::to_string(d.background.planes.superpixel_size))
      .option("plane-solve", "joint|sweeps",
              "slanted planes: all planes in one sparse system (Yamaguchi et al.) or one "
              "superpixel at a time, its neighbours fixed",
              false, d.background.planes.joint_planes ? "joint" : "sweeps")
      .option("sgm-foreground-margin", "PX",
              "background matches within this many processing pixels of an instance mask are "
              "dropped before the extrapolation (0 = keep them)",
              false, std::to_string(d.background.sgm_foreground_margin_px))
      .option("sgm-border-margin", "PX",
              "background matches within this many processing pixels of the image border are "
              "dropped before the extrapolation (0 = keep them)",
              false, std::to_string(d.background.sgm_border_margin_px))
      .option("sgm-depth-edge-margin", "PX",
              "with instance masks, background matches on the near side of a depth edge (|omega| "
              "over twice that of a match within this many processing pixels) are dropped before "
              "the extrapolation (0 = keep them)",
              false, std::to_string(d.background.sgm_depth_edge_margin_px))
      .option("ground-bound", "F",
              "with instance masks, dense background pixels below the horizon are raised to F "
              "times the vz-ratio of the ground (the farthest surface a ray below the horizon "
              "can see; 0 = off)",
              false, std::to_string(d.background.ground_bound_factor))
      .option("ground-model", "plane|slope",
              "the ground bound's model: a plane whose horizon is tilted about the epipole, "
              "refitted to the pavement (the camera's roll), or the slope below the epipole's "
              "row only",
              false, d.background.ground_plane_fit ? "plane" : "slope")
      .option("background-labels", "auto|planes|omega|both",
              "background SGM labels: a run of one label is a plane through the epipole (the road, "
              "the facades) or a constant depth (omega, the paper), or both label sets for SGM to "
              "choose from; auto: planes when instance masks are given, both without",
              false, toString(d.background.label_frame))
      .option("extrapolation-samples", "N",
              "vz-ratio samples on the line through the epipole (paper: 50)", false,
              std::to_string(d.background.extrapolation_samples))
      .option("extrapolation-model", "proportional|affine",
              "missing vz-ratios from omega = a delta (the paper) or a line a delta + b", false,
              toString(d.background.extrapolation_model))
      .option("extrapolation-sides", "both|towards",
              "vz-ratio samples from both sides of the pixel on its line through the epipole, "
              "nearest first, or from the segment towards the epipole only (the paper)",
              false, d.background.extrapolation_both_sides ? "both" : "towards")
      .option("extrapolation-foreground", "stop|skip",
              "a foreground pixel ends the extrapolation's walk along the line, or is skipped "
              "(the paper)",
              false, d.background.extrapolation_stop_at_foreground ? "stop" : "skip")
      .option("object-min-threshold", "PX",
              "objects' RANSAC threshold at least this many input-image pixels (0 = off)", false,
              std::to_string(d.object_min_threshold_input_px))
      .option("upsampling", "labels|bilinear",
              "back to the input size below --scale 1 with masks: each pixel from its own "
              "object or the background only (labels), or a plain bilinear resize",
              false, d.upsample_within_labels ? "labels" : "bilinear")
      .option("object-fill", "planes|epic",
              "objects' dense flow: the slanted planes over their SGM vz-ratios, or the EpicFlow "
              "fill of their holes (the paper)",
              false, d.object_planes ? "planes" : "epic")
      .option("object-rows", "static|all|planes",
              "with --object-fill planes: each row of an object raised to its envelope (a "
              "vehicle's horizontal sections are convex: a window mirroring the far street is "
              "bridged) on the objects that take the background's F (static) or on all, or the "
              "planes as they are",
              false, toString(d.object_row_envelope))
      .option("object-labels", "delta|walls|both",
              "objects' SGM labels: a run of one label is a constant depth (delta), a vertical "
              "plane through the object's epipole (walls: a car's side; not for objects across "
              "it), or both label sets for SGM to choose from",
              false, toString(d.object.label_frame))
      .option("held-out-margin", "F",
              "objects: the background's F is taken when it explains held-out matches no worse "
              "than the object's own F, less this share of the matches (0 = no worse)",
              false, std::to_string(d.object.held_out_margin))
      .option("object-fallback", "background|matches",
              "objects whose own F fails and whose matches fail the background F inlier share: "
              "the background F all the same (background), or the network matches (matches: "
              "the paper)",
              false, d.object.background_last_resort ? "background" : "matches")
      .option("object-paths", "auto|4|8",
              "objects' SGM directions: the paper's 4 (left, right, up, down), 8 with the "
              "diagonals, or auto: 4 below --scale 1, 8 at it",
              false, d.object_sgm_paths == 0 ? "auto" : std::to_string(d.object_sgm_paths))
      .option("object-lr-tolerance", "PX",
              "objects' left-right check: the round trip may miss the pixel by this many "
              "processing-image pixels",
              false, std::to_string(d.object.lr_tolerance_px))
      .option("disparity-margin", "PX",
              "objects' disparity range: the inlier matches' quantiles widened by this many "
              "processing-image pixels on each side",
              false, std::to_string(d.object.disparity_margin_px))
      .option("disparity-percentile", "Q",
              "objects' disparity range from the Q..1-Q quantiles of the inlier matches", false,
              std::to_string(d.object.disparity_percentile))
      .option("object-scales", "LIST|none",
              "shrink factors of the scale-adaptive object costs, comma-separated (none = the "
              "paper's plain costs)",
              false, joinNumbers(d.object_scales))
      .option("object-scale-rules", "LIST",
              "with object scales: the objects run under each rule a (0 = each label on the copy "
              "nearest to its expansion e, a > 0 = the better of the copies nearest to e and e^a), "
              "sharing the F fit, the searches and the scores, each object keeping the flow with "
              "the lowest census cost against image 2; one value is faster still",
              false, joinNumbers(d.object_scale_rules));
}

PipelineOptions pipelineOptionsFromArguments(const CliArgs& args) {
  PipelineOptions o;
  const std::string descriptor = args.get("descriptor");
  if (descriptor == "network") {
    o.descriptor = Descriptor::kNetwork;
    o.model_path = args.get("model");
    if (!std::filesystem::exists(o.model_path)) {
      throw Error("model file '" + o.model_path +
                  "' not found (train one with sf_train, or use --descriptor census)");
    }
  } else if (descriptor == "census") {
    o.descriptor = Descriptor::kCensus;
  } else {
    throw Error("--descriptor must be network or census (got '" + descriptor + "')");
  }
  o.precision = parseFeaturePrecision(args.get("precision"));
  o.object.cost.int8 = o.background.cost.int8 =
      twoWayChoice(args, "cost-precision", "int8", "fp32");
  o.sift_at_input_resolution = twoWayChoice(args, "sift-resolution", "input", "processing");
  o.background.geometry = parseBackgroundGeometry(args.get("background-geometry"));
  o.processing_scale = args.getDouble("scale");
  o.topk.k = args.getInt("top-k");
  o.topk.coarse_k = std::max(o.topk.coarse_k, o.topk.k);
  o.aggregation.iterations = args.getInt("aggregation-iterations");
  o.aggregation.window = args.getInt("aggregation-window");
  o.confident_fraction = args.getDouble("confident-fraction");
  o.match_stride = args.getInt("match-stride");
  if (o.match_stride < 1) throw Error("--match-stride must be >= 1");
  for (SgmParams* sgm : {&o.object.sgm, &o.background.sgm}) {
    sgm->p1 = args.getInt("p1");
    sgm->p2 = args.getInt("p2");
  }
  o.background.cost.cost_per_score = static_cast<float>(args.getDouble("background-cost-scale"));
  o.object.cost.cost_per_score = static_cast<float>(args.getDouble("object-cost-scale"));
  if (!(o.background.cost.cost_per_score > 0) || !(o.object.cost.cost_per_score > 0)) {
    throw Error("--background-cost-scale and --object-cost-scale must be > 0");
  }
  o.object.fundamental.inlier_threshold_px = args.getDouble("ransac-threshold");
  o.background.fundamental.inlier_threshold_px = args.getDouble("ransac-threshold");
  const double refine_scale = args.getDouble("essential-refine-scale");
  if (!(refine_scale >= 0)) throw Error("--essential-refine-scale must be >= 0");
  o.object.fundamental.essential_refine_scale_px = refine_scale;
  o.background.fundamental.essential_refine_scale_px = refine_scale;
  o.object.cost.aggregation_iterations = o.aggregation.iterations;
  o.object.cost.aggregation_window = o.aggregation.window;
  o.background.cost.aggregation_iterations = o.aggregation.iterations;
  o.background.cost.aggregation_window = o.aggregation.window;
  o.mask_erosion_px = args.getInt("mask-erosion");
  o.background.planes.superpixel_size = args.getInt("superpixel-size");
  o.background.planes.joint_planes = twoWayChoice(args, "plane-solve", "joint", "sweeps");
  o.background.sgm_foreground_margin_px = args.getInt("sgm-foreground-margin");
  o.background.sgm_border_margin_px = args.getInt("sgm-border-margin");
  o.background.sgm_depth_edge_margin_px = args.getInt("sgm-depth-edge-margin");
  o.background.ground_bound_factor = args.getDouble("ground-bound");
  if (!(o.background.ground_bound_factor >= 0 && o.background.ground_bound_factor <= 1)) {
    throw Error("--ground-bound must be in [0, 1]");
  }
  if (o.background.sgm_foreground_margin_px < 0 || o.background.sgm_border_margin_px < 0 ||
      o.background.sgm_depth_edge_margin_px < 0) {
    throw Error(
        "--sgm-foreground-margin, --sgm-border-margin and --sgm-depth-edge-margin must be >= 0");
  }
  o.background.ground_plane_fit = twoWayChoice(args, "ground-model", "plane", "slope");
  o.background.label_frame = parseLabelFrame(args.get("background-labels"));
  o.background.extrapolation_samples = args.getInt("extrapolation-samples");
  o.background.extrapolation_model = parseExtrapolationModel(args.get("extrapolation-model"));
  o.background.extrapolation_both_sides =
      twoWayChoice(args, "extrapolation-sides", "both", "towards");
  o.background.extrapolation_stop_at_foreground =
      twoWayChoice(args, "extrapolation-foreground", "stop", "skip");
  o.object_scales = parseScales(args.get("object-scales"));
  o.object_scale_rules = parseObjectScaleRules(args.get("object-scale-rules"));
  o.object_planes = twoWayChoice(args, "object-fill", "planes", "epic");
  o.object_row_envelope = parseObjectRowEnvelope(args.get("object-rows"));
  o.upsample_within_labels = twoWayChoice(args, "upsampling", "labels", "bilinear");
  o.object.label_frame = parseObjectLabelFrame(args.get("object-labels"));
  o.object.disparity_margin_px = static_cast<float>(args.getDouble("disparity-margin"));
  o.object.background_last_resort = twoWayChoice(args, "object-fallback", "background", "matches");
  const std::string paths = args.get("object-paths");
  if (paths == "auto") {
    o.object_sgm_paths = 0;
  } else if (paths == "4" || paths == "8") {
    o.object_sgm_paths = std::stoi(paths);
  } else {
    throw Error("--object-paths must be auto, 4 or 8 (got '" + paths + "')");
  }
  o.object.lr_tolerance_px = static_cast<float>(args.getDouble("object-lr-tolerance"));
  if (!(o.object.lr_tolerance_px > 0)) throw Error("--object-lr-tolerance must be > 0");
  o.object.held_out_margin = args.getDouble("held-out-margin");
  if (!(o.object.held_out_margin >= 0 && o.object.held_out_margin <= 1)) {
    throw Error("--held-out-margin must be in [0, 1]");
  }
  o.object.disparity_percentile = args.getDouble("disparity-percentile");
  if (!(o.object.disparity_margin_px >= 0) || !(o.object.disparity_percentile >= 0) ||
      !(o.object.disparity_percentile < 0.5)) {
    throw Error("--disparity-margin must be >= 0 and --disparity-percentile in [0, 0.5)");
  }
  o.background.check_truncation_px = args.getDouble("check-truncation");
  if (!(o.background.check_truncation_px >= 0)) throw Error("--check-truncation must be >= 0");
  o.background.sift_min_threshold_px = args.getDouble("sift-min-threshold");
  if (!(o.background.sift_min_threshold_px >= 0)) throw Error("--sift-min-threshold must be >= 0");
  o.object_min_threshold_input_px = args.getDouble("object-min-threshold");
  if (!(o.object_min_threshold_input_px >= 0)) throw Error("--object-min-threshold must be >= 0");
  if (o.topk.k < 1 || o.aggregation.window < 1 || o.aggregation.window % 2 == 0) {
    throw Error("--top-k must be >= 1 and --aggregation-window odd and >= 1");
  }
  if (o.object.sgm.p1 < 0 || o.object.sgm.p2 < o.object.sgm.p1) throw Error("need 0 <= P1 <= P2");
  return o;
}

}  // namespace semantic_flow
