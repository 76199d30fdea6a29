// sf_run: the semantic_flow pipeline on every pair of a KITTI-layout folder.
// For each image_2/<id>_10.png, <id>_11.png writes OUT/<id>_10.png (KITTI flow PNG, dense),
// OUT/<id>_10_color.png (Middlebury wheel), OUT/<id>_10_source.png (each pixel's FlowSource) and
// OUT/<id>_10.json (per-object F, status, inliers, epipole, per-stage seconds). Masks come from
// instance/ (or obj_map/) when present, K from calib/ when present (otherwise K is assumed from the
// image size). With --sequence DIR instead (a KITTI-odometry-style clip: image_2/ or image_0/
// frames in name order, optional instance/<frame name> masks and calib.txt), the frames are
// streamed through the pipeline as the node does (each frame's features computed once) and the flow
// of frames i -> i+1 is written as OUT/<frame i's name>_10.*: the per-frame seconds are then the
// node's.
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_visualization.h"
#include "semantic_flow/io/calib_io.h"
#include "semantic_flow/io/cli_args.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/kitti_layout.h"
#include "semantic_flow/io/mask_io.h"
#include "semantic_flow/pipeline/flow_pipeline.h"
#include "semantic_flow/pipeline/pipeline_config.h"

namespace sf = semantic_flow;
namespace fs = std::filesystem;

namespace {

nlohmann::json reportJson(const sf::PipelineResult& r) {
  nlohmann::json j;
  j["seconds"] = {{"features", r.seconds.features},           {"matching", r.seconds.matching},
                  {"background", r.seconds.background},       {"objects", r.seconds.objects},
                  {"interpolation", r.seconds.interpolation}, {"total", r.seconds.total}};
  const auto& bg = r.seconds.background_parts;
  j["seconds"]["background_parts"] = {{"sift", bg.matching},
                                      {"sgm", bg.sgm},
                                      {"extrapolation", bg.extrapolation},
                                      {"slanted_planes", bg.slanted_planes}};
  for (const auto& o : r.objects) {
    nlohmann::json e;
    e["instance_id"] = o.instance_id;
    e["status"] = o.status;
    e["status_text"] = o.status_text;
    std::vector<double> F(9);
    for (int i = 0; i < 9; ++i) F[i] = o.F(i / 3, i % 3);
    e["F"] = F;
    e["inliers"] = o.inliers;
    e["matches"] = o.matches;
    e["residual_px"] = o.residual_px;
    e["pixels"] = o.pixels;
    e["seconds"] = o.seconds;
    if (o.epipole_at_infinity) {
      e["epipole"] = nullptr;
    } else {
      e["epipole"] = {o.epipole.x(), o.epipole.y()};
    }
    j["objects"].push_back(e);
  }
  return j;
}

cv::Mat readMasks(const sf::KittiPair& p, const std::string& mode) {
  if (mode == "none") return cv::Mat();
  if (mode == "instance") return p.instance.empty() ? cv::Mat() : sf::readInstanceMask(p.instance);
  if (mode == "obj_map") return p.obj_map.empty() ? cv::Mat() : sf::readInstanceMask(p.obj_map);
  throw sf::Error("--masks must be instance, obj_map or none (got '" + mode + "')");
}

// Writes the result of one pair as OUT/<name>_10.{png,json}, <name>_10_color.png,
// <name>_10_source.png and prints its line.
void writeResult(const sf::PipelineResult& r, const fs::path& out_dir, const std::string& name) {
  const fs::path out = out_dir / (name + "_10");
  sf::writeKittiFlow(out.string() + ".png", r.flow);
  cv::imwrite(out.string() + "_color.png", sf::flowToColor(r.flow));
  // Where each pixel's flow came from (FlowSource values, 8-bit): `sf_eval --by-source` splits
  // the error by it.
  if (!r.source.empty()) cv::imwrite(out.string() + "_source.png", r.source);
  std::ofstream(out.string() + ".json") << reportJson(r).dump(2) << "\n";
  int ok = 0, fallback = 0;
  for (size_t i = 1; i < r.objects.size(); ++i) {
    ok += r.objects[i].status == "ok";
    fallback += r.objects[i].status == "fallback";
  }
  std::printf(
      "%s  %.2f s (features %.2f, matching %.2f, background %.2f, objects %.2f, "
      "interpolation %.2f)  background %s  objects %d ok / %d fallback\n",
      name.c_str(), r.seconds.total, r.seconds.features, r.seconds.matching, r.seconds.background,
      r.seconds.objects, r.seconds.interpolation, r.objects[0].status.c_str(), ok, fallback);
  std::fflush(stdout);
}

// The frames of a clip: image_2/*.png, else image_0/*.png, in name order.
std::vector<fs::path> sequenceFrames(const fs::path& dir) {
  for (const char* sub : {"image_2", "image_0"}) {
    if (!fs::is_directory(dir / sub)) continue;
    std::vector<fs::path> frames;
    for (const auto& e : fs::directory_iterator(dir / sub)) {
      if (e.path().extension() == ".png") frames.push_back(e.path());
    }
    std::sort(frames.begin(), frames.end());
    if (frames.size() < 2) {
      throw sf::Error("--sequence: " + (dir / sub).string() + " holds fewer than 2 PNG frames");
    }
    return frames;
  }
  throw sf::Error("--sequence: " + dir.string() + " has no image_2/ or image_0/ folder");
}

int runSequence(const sf::CliArgs& args, sf::FlowPipeline& pipeline) {
  const fs::path dir = args.get("sequence");
  const fs::path out_dir = args.get("output");
  const std::vector<fs::path> frames = sequenceFrames(dir);
  const std::string mode = args.get("masks");
  if (mode != "instance" && mode != "none") {
    throw sf::Error("--masks must be instance or none with --sequence (got '" + mode + "')");
  }
  Eigen::Matrix3d K = Eigen::Matrix3d::Identity();
  const bool calibrated = fs::exists(dir / "calib.txt");
  if (calibrated) K = sf::readOdometryP0((dir / "calib.txt").string()).leftCols<3>();
  fs::create_directories(out_dir);
  double total = 0;
  int done = 0;
  std::string previous;
  for (const fs::path& f : frames) {
    const cv::Mat image = cv::imread(f.string(), cv::IMREAD_COLOR);
    if (image.empty()) throw sf::Error("cannot read frame " + f.string());
    const fs::path mask = dir / "instance" / f.filename();
    const cv::Mat instances =
        mode == "instance" && fs::exists(mask) ? sf::readInstanceMask(mask.string()) : cv::Mat();
    const auto r = pipeline.push(image, instances, K, calibrated);
    if (r) {
      writeResult(*r, out_dir, previous);
      total += r->seconds.total;
      ++done;
    }
    previous = f.stem().string();
  }
  std::printf("sf_run: %d frames streamed, %.2f s per frame -> %s\n", done,
              done ? total / done : 0.0, out_dir.c_str());
  return 0;
}

int run(int argc, char** argv) {
  sf::CliArgs args("sf_run", "semantic_flow on every pair of a KITTI-layout folder");
  args.option("input", "SET_DIR",
              "KITTI-layout folder (image_2/<id>_10.png, <id>_11.png); or --sequence")
      .option("sequence", "DIR",
              "a clip instead: image_2/ or image_0/ frames in name order, optional "
              "instance/<frame name> and calib.txt (KITTI odometry P0), streamed as the node "
              "streams them")
      .option("output", "OUT_DIR", "where the flow PNGs, colour images and JSON reports go", true)
      .option("masks", "instance|obj_map|none", "instance masks to use (when the folder has them)",
              false, "instance");
  sf::addPipelineArguments(args);
  if (!args.parse(argc, argv)) return 0;
  if (args.has("input") == args.has("sequence")) {
    throw sf::Error("give exactly one of --input SET_DIR and --sequence DIR");
  }
  sf::PipelineOptions options = sf::pipelineOptionsFromArguments(args);
  sf::FlowPipeline pipeline(options);
  if (args.has("sequence")) return runSequence(args, pipeline);
  const std::string mode = args.get("masks");
  const auto pairs = sf::listKittiPairs(args.get("input"));
  fs::create_directories(args.get("output"));
  double total = 0;
  int done = 0;
  for (const auto& p : pairs) {
    sf::FramePair in;
    in.image1 = cv::imread(p.image1, cv::IMREAD_COLOR);
    in.image2 = cv::imread(p.image2, cv::IMREAD_COLOR);
    if (in.image1.empty() || in.image2.empty())
      throw sf::Error("cannot read the images of pair " + p.id);
    in.instances1 = readMasks(p, mode);
    if (!p.calib.empty()) {
      in.K = sf::readIntrinsics(p.calib);
      in.intrinsics_known = true;
    }
    const sf::PipelineResult r = pipeline.process(in);
    writeResult(r, args.get("output"), p.id);
    total += r.seconds.total;
    ++done;
  }
  std::printf("sf_run: %d pairs, %.2f s per pair -> %s\n", done, done ? total / done : 0.0,
              args.get("output").c_str());
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return sf::runTool("sf_run", run, argc, argv);
}
