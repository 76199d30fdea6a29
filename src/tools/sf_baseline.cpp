// sf_baseline: runs one of OpenCV 4.6's dense flow methods on every pair of a KITTI-layout set
// and writes KITTI flow PNGs (for sf_eval) plus Middlebury colour pictures. These are the
// "peers" of ../shared/notes/peers.md, reproduced in C++ with the same settings.
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <functional>
#include <iostream>
#include <map>
#include <string>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/optflow.hpp>
#include <opencv2/video/tracking.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_visualization.h"
#include "semantic_flow/io/cli_args.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/kitti_layout.h"

namespace sf = semantic_flow;
namespace fs = std::filesystem;

namespace {

using FlowMethod = std::function<cv::Mat(const cv::Mat& grey1, const cv::Mat& grey2)>;

FlowMethod disMethod(int preset) {
  cv::Ptr<cv::DISOpticalFlow> dis = cv::DISOpticalFlow::create(preset);
  return [dis](const cv::Mat& a, const cv::Mat& b) {
    cv::Mat flow;
    dis->calc(a, b, flow);
    return flow;
  };
}

// The methods with OpenCV 4.6's default settings; "dis" is the medium preset.
FlowMethod makeMethod(const std::string& name) {
  if (name == "dis" || name == "dis_medium") return disMethod(cv::DISOpticalFlow::PRESET_MEDIUM);
  if (name == "dis_fast") return disMethod(cv::DISOpticalFlow::PRESET_FAST);
  if (name == "deepflow") {
    cv::Ptr<cv::DenseOpticalFlow> deep = cv::optflow::createOptFlow_DeepFlow();
    return [deep](const cv::Mat& a, const cv::Mat& b) {
      cv::Mat flow;
      deep->calc(a, b, flow);
      return flow;
    };
  }
  if (name == "farneback") {
    // pyr_scale 0.5, 5 levels, window 15, 5 iterations, poly_n 7, poly_sigma 1.5 (peers.md).
    return [](const cv::Mat& a, const cv::Mat& b) {
      cv::Mat flow;
      cv::calcOpticalFlowFarneback(a, b, flow, 0.5, 5, 15, 5, 7, 1.5, 0);
      return flow;
    };
  }
  throw sf::Error("unknown method '" + name +
                  "' (want dis, dis_fast, dis_medium, deepflow or farneback)");
}

cv::Mat readGrey(const std::string& path) {
  const cv::Mat img = cv::imread(path, cv::IMREAD_COLOR);
  if (img.empty()) throw sf::Error("cannot read image " + path);
  cv::Mat grey;
  cv::cvtColor(img, grey, cv::COLOR_BGR2GRAY);
  return grey;
}

int run(int argc, char** argv) {
  sf::CliArgs args("sf_baseline",
                   "Runs an OpenCV dense flow method on every pair of a KITTI-layout set and "
                   "writes DIR/<id>_10.png (KITTI flow PNG) and DIR/<id>_10_color.png.");
  args.option("method", "NAME", "dis | dis_fast | dis_medium | deepflow | farneback", true)
      .option("input", "SET_DIR", "set with image_2/<id>_10.png and <id>_11.png", true)
      .option("output", "DIR", "output folder (created if missing)", true);
  if (!args.parse(argc, argv)) return 0;
  const std::string method_name = args.get("method");
  const FlowMethod method = makeMethod(method_name);
  const auto pairs = sf::listKittiPairs(args.get("input"));
  const fs::path out_dir = args.get("output");
  std::error_code ec;
  fs::create_directories(out_dir, ec);
  if (ec) throw sf::Error("cannot create " + out_dir.string() + ": " + ec.message());

  double total_s = 0.0;
  for (const auto& pair : pairs) {
    const cv::Mat a = readGrey(pair.image1), b = readGrey(pair.image2);
    if (a.size() != b.size()) {
      throw sf::Error("pair " + pair.id + ": the two frames differ in size");
    }
    const auto t0 = std::chrono::steady_clock::now();
    const cv::Mat flow = method(a, b);
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    if (flow.type() != CV_32FC2 || flow.size() != a.size()) {
      throw sf::Error("pair " + pair.id + ": " + method_name + " returned no valid flow");
    }
    total_s += s;
    const sf::FlowField field = sf::FlowField::dense(flow);
    sf::writeKittiFlow((out_dir / (pair.id + "_10.png")).string(), field);
    const std::string color = (out_dir / (pair.id + "_10_color.png")).string();
    if (!cv::imwrite(color, sf::flowToColor(field))) throw sf::Error("cannot write " + color);
    std::printf("%-24s %5dx%-4d %8.3f s\n", pair.id.c_str(), a.cols, a.rows, s);
    std::fflush(stdout);
  }
  std::printf("%s: %zu pair(s), %.3f s in total, %.3f s per pair (flow computation only)\n",
              method_name.c_str(), pairs.size(), total_s, total_s / pairs.size());
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return sf::runTool("sf_baseline", run, argc, argv);
}
