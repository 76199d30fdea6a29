// sf_scenes: writes synthetic driving scenes with exact ground truth in KITTI flow layout.
//
//   sf_scenes --seed S --count N --out DIR [--size WxH] [--sequence] [--textures DIR]
//             [--first-id K]
//
// Independent pairs (default): pair k (ids K .. K+N-1, 6 digits) is generatePair(S, id).
// --sequence: N consecutive frames of one drive; pairs (i, i+1), i < N-1, in the KITTI layout
// and an odometry-style folder DIR/sequence/ (image_2/, instance/, calib.txt, poses.txt).
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <future>
#include <iostream>
#include <memory>
#include <string>

#include <opencv2/imgcodecs.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/io/cli_args.h"
#include "semantic_flow/io/mask_io.h"
#include "semantic_flow/synthetic/photo_textures.h"
#include "semantic_flow/synthetic/scene_generator.h"

namespace sf = semantic_flow;

namespace {

cv::Size parseSize(const std::string& text) {
  const cv::Size size = sf::parseImageSize(text);
  const int w = size.width, h = size.height;
  if (w < 32 || h < 16 || w > 8192 || h > 8192)
    throw sf::Error("--size " + text + " is outside 32x16 .. 8192x8192");
  return cv::Size(w, h);
}

std::string pairId(long long id) {
  char buf[32];
  std::snprintf(buf, sizeof(buf), "%06lld", id);
  return buf;
}

std::string poseLine(const sf::RigidMotion& m) {
  std::string s;
  char buf[64];
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 4; ++c) {
      std::snprintf(buf, sizeof(buf), "%s%.9e", s.empty() ? "" : " ", c < 3 ? m.R(r, c) : m.t(r));
      s += buf;
    }
  return s;
}

void writeImage(const std::filesystem::path& p, const cv::Mat& img) {
  if (!cv::imwrite(p.string(), img)) throw sf::Error("cannot write '" + p.string() + "'");
}

int run(int argc, char** argv) {
  sf::CliArgs args("sf_scenes",
                   "Writes synthetic driving scenes with exact optical-flow ground truth in KITTI "
                   "flow layout (image_2, flow_occ, flow_noc, obj_map, instance, calib, motion).");
  args.option("seed", "S", "random seed (scenes are deterministic for a seed)", true);
  args.option("count", "N", "number of pairs (with --sequence: frames)", true);
  args.option("out", "DIR", "output folder", true);
  args.option("size", "WxH", "image size", false, "1242x375");
  args.flag("sequence", "N consecutive frames of one drive instead of independent pairs");
  args.option("textures", "DIR", "folder of photos (jpg/png/webp) used as extra textures");
  args.option("first-id", "K", "id of the first pair", false, "0");
  if (!args.parse(argc, argv)) return 0;

  const std::string seed_text = args.get("seed");
  // std::stoull would accept "-3" (wrapping around) and "12abc" (stopping early).
  if (seed_text.empty() || seed_text.size() > 19 ||
      seed_text.find_first_not_of("0123456789") != std::string::npos)
    throw sf::Error("--seed must be a non-negative integer, got '" + seed_text + "'");
  const unsigned long long seed = std::stoull(seed_text);
  const int count = args.getInt("count");
  const bool sequence = args.getFlag("sequence");
  if (count < 1) throw sf::Error("--count must be at least 1");
  if (sequence && count < 2) throw sf::Error("--sequence needs --count >= 2 frames");
  const int first_id = args.getInt("first-id");
  if (first_id < 0) throw sf::Error("--first-id must be >= 0");
  const cv::Size size = parseSize(args.get("size"));
  const std::filesystem::path out(args.get("out"));

  sf::GeneratorOptions options;
  if (args.has("textures")) {
    options.photos = std::make_shared<sf::synthetic::PhotoTextureSet>(
        sf::synthetic::PhotoTextureSet::load(args.get("textures")));
    std::cout << "loaded " << options.photos->size() << " photo textures from "
              << args.get("textures") << "\n";
  }
  std::filesystem::create_directories(out);

  const auto t0 = std::chrono::steady_clock::now();
  int pairs = 0;
  auto progress = [&](int done, int total) {
    const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    std::cout << "\r" << done << "/" << total << " pairs, " << (s > 0 ? done / s : 0.0)
              << " pairs/s" << std::flush;
  };
  if (!sequence) {
    // PNG encoding is single-threaded: write pair k while pair k + 1 renders on all cores.
    std::future<void> writing;
    for (int k = 0; k < count; ++k) {
      const int id = first_id + k;
      auto p = std::make_shared<sf::SyntheticPair>(sf::generatePair(seed, id, size, options));
      if (writing.valid()) writing.get();  // rethrows a write error
      writing = std::async(std::launch::async,
                           [&out, id, p] { sf::writeSyntheticPair(out.string(), pairId(id), *p); });
      ++pairs;
      progress(pairs, count);
    }
    if (writing.valid()) writing.get();
  } else {
    const sf::DriveSequence drive(seed, count, size, options);
    const std::filesystem::path seq = out / "sequence";
    std::filesystem::create_directories(seq / "image_2");
    std::filesystem::create_directories(seq / "instance");
    std::ofstream poses(seq / "poses.txt");
    {
      std::ofstream calib(seq / "calib.txt");
      const Eigen::Matrix3d& K = drive.K();
      // KITTI odometry's layout at full double precision, so that the clip's K is the pairs'
      // (calib/<id>.txt) to the last bit and a streamed run gives the pairs' flow exactly.
      char buf[512];
      std::snprintf(buf, sizeof(buf),
                    "P0: %.17e %.17e %.17e 0 %.17e %.17e %.17e 0 %.17e %.17e %.17e 0", K(0, 0),
                    K(0, 1), K(0, 2), K(1, 0), K(1, 1), K(1, 2), K(2, 0), K(2, 1), K(2, 2));
      calib << buf << "\n";
      if (!calib) throw sf::Error("cannot write '" + (seq / "calib.txt").string() + "'");
    }
    // Poses relative to the first camera (KITTI odometry: frame 0 is the identity).
    const sf::RigidMotion world_to_first = drive.scene().camera_poses.front().inverse();
    auto write_frame = [&](int i, const cv::Mat& image, const cv::Mat& instance,
                           const sf::RigidMotion& cam) {
      writeImage(seq / "image_2" / (pairId(i) + ".png"), image);
      sf::writeInstanceMask((seq / "instance" / (pairId(i) + ".png")).string(), instance);
      poses << poseLine(world_to_first * cam) << "\n";
    };
    for (int i = 0; i + 1 < count; ++i) {
      const sf::SyntheticPair p = drive.pair(i);
      sf::writeSyntheticPair(out.string(), pairId(first_id + i), p);
      write_frame(i, p.image1, p.instance, p.camera1);
      if (i + 2 == count) write_frame(i + 1, p.image2, p.instance2, p.camera2);
      ++pairs;
      progress(pairs, count - 1);
    }
    if (!poses) throw sf::Error("cannot write '" + (seq / "poses.txt").string() + "'");
  }
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::cout << "\nwrote " << pairs << " pairs to " << out.string() << " in " << s << " s ("
            << pairs / s << " pairs/s)\n";
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return sf::runTool("sf_scenes", run, argc, argv);
}
