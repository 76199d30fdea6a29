// sf_bag: writes a rosbag for semantic_flow's nodelet (and rviz) from a recorded drive, a folder
// of pairs, or a synthetic drive generated on the spot.
//
//   sf_bag --input DIR --out FILE.bag [--layout auto|drive|pairs] [--camera 0|2]
//   sf_bag --synthetic SEED --frames N [--size WxH] --out FILE.bag
//          [--rate HZ] [--start K] [--count N] [--start-time SEC] [--image-topic T]
//          [--camera-info-topic T] [--instances-topic T] [--tf-topic T] [--frame F]
//          [--fixed-frame F] [--no-masks] [--no-camera-info] [--no-tf]
//          [--compression none|lz4|bz2] [--force]
//
// DIR is a KITTI odometry folder (image_0/ or image_2/, calib.txt, optional poses.txt and
// instance/; also `sf_scenes --sequence`'s OUT or OUT/sequence) or a KITTI flow-layout folder of
// pairs. Messages and stamps: semantic_flow/ros/bag_writer.h (pairs restart their stamps, so a
// node resets between them).
#include <cstdio>
#include <iomanip>
#include <iostream>
#include <memory>
#include <string>

#include "semantic_flow/error.h"
#include "semantic_flow/io/cli_args.h"
#include "semantic_flow/ros/bag_sources.h"
#include "semantic_flow/ros/bag_writer.h"

namespace sf = semantic_flow;

namespace {

unsigned long long parseSeed(const std::string& text) {
  // std::stoull would accept "-3" (wrapping around) and "12abc" (stopping early).
  if (text.empty() || text.size() > 19 || text.find_first_not_of("0123456789") != std::string::npos)
    throw sf::Error("--synthetic must be a non-negative integer seed, got '" + text + "'");
  return std::stoull(text);
}

std::unique_ptr<sf::FrameSource> openSource(const sf::CliArgs& args,
                                            const sf::SourceOptions& source_options) {
  const bool synthetic = args.has("synthetic");
  if (synthetic == args.has("input"))
    throw sf::Error("give exactly one of --input and --synthetic");
  if (synthetic) {
    if (!args.has("frames")) throw sf::Error("--synthetic needs --frames N");
    if (args.has("layout") || args.has("camera")) {
      throw sf::Error("--layout and --camera are for --input folders");
    }
    return sf::makeSyntheticDrive(parseSeed(args.get("synthetic")), args.getInt("frames"),
                                  sf::parseImageSize(args.get("size")), source_options);
  }
  if (args.has("frames") || args.has("size")) {
    throw sf::Error("--frames and --size are for --synthetic (use --start / --count to cut)");
  }
  const std::string layout = args.get("layout");
  const std::string dir = args.get("input");
  if (layout == "auto") return sf::openFolder(dir, source_options);
  if (layout == "drive") return sf::openDriveFolder(dir, source_options);
  if (layout == "pairs") return sf::openPairFolder(dir, source_options);
  throw sf::Error("--layout must be auto, drive or pairs, got '" + layout + "'");
}

void printSummary(const sf::BagSummary& s, const sf::SourceInfo& info, const std::string& path) {
  const double duration = (s.last_stamp - s.first_stamp).toSec();
  std::cout << "\nwrote " << path << ": " << s.frames << " frames";
  if (info.kind == sf::SourceKind::kPairs) std::cout << " (" << s.items << " pairs)";
  std::cout << std::fixed << std::setprecision(2) << ", " << duration << " s of bag time ("
            << s.first_stamp.toSec() << " .. " << s.last_stamp.toSec() << "), "
            << s.bytes / 1048576.0 << " MiB in " << s.write_seconds << " s\n";
  for (const auto& [topic, n] : s.messages)
    std::cout << "  " << topic << ": " << n << " messages\n";
}

int run(int argc, char** argv) {
  sf::CliArgs args("sf_bag",
                   "Writes a rosbag (image, camera_info, instance masks, ground-truth poses as "
                   "tf) from a KITTI odometry folder, a KITTI-layout folder of pairs or a "
                   "synthetic drive.");
  args.option("input", "DIR", "drive folder (image_0|image_2 + calib.txt) or folder of pairs");
  args.option("synthetic", "SEED", "generate a synthetic drive from this seed instead");
  args.option("frames", "N", "frames of the synthetic drive");
  args.option("size", "WxH", "image size of the synthetic drive", false, "1242x375");
  args.option("out", "FILE", "bag to write", true);
  args.option("layout", "L", "auto, drive or pairs", false, "auto");
  args.option("camera", "C", "drive folders: 0 (image_0) or 2 (image_2); default image_0 if any");
  args.option("rate", "HZ", "frames per second", false, "10");
  args.option("start", "K", "first frame (drive) or pair (pairs) written", false, "0");
  args.option("count", "N", "frames or pairs written (default: to the end)");
  args.option("start-time", "SEC", "stamp of the first frame", false, "1000000000");
  args.option("image-topic", "T", "image topic", false, "/camera/image_raw");
  args.option("camera-info-topic", "T", "camera_info topic", false, "/camera/camera_info");
  args.option("instances-topic", "T", "instance mask topic", false, "/camera/instances");
  args.option("tf-topic", "T", "tf topic of the poses", false, "/tf");
  args.option("frame", "F", "camera frame id", false, "camera");
  args.option("fixed-frame", "F", "tf parent frame of the poses", false, "world");
  args.flag("no-masks", "write no instance masks");
  args.flag("no-camera-info", "write no camera_info");
  args.flag("no-tf", "write no poses");
  args.option("compression", "C", "none, lz4 or bz2", false, "none");
  args.flag("force", "replace an existing output file");
  if (!args.parse(argc, argv)) return 0;

  sf::SourceOptions source_options;
  if (args.has("camera")) source_options.camera = args.getInt("camera");
  source_options.masks = !args.getFlag("no-masks");
  source_options.calibration = !args.getFlag("no-camera-info");
  source_options.poses = !args.getFlag("no-tf");

  sf::BagOptions options;
  options.image_topic = args.get("image-topic");
  options.camera_info_topic = args.get("camera-info-topic");
  options.instances_topic = args.get("instances-topic");
  options.tf_topic = args.get("tf-topic");
  options.frame_id = args.get("frame");
  options.fixed_frame = args.get("fixed-frame");
  options.rate = args.getDouble("rate");
  options.start = args.getInt("start");
  options.count = args.has("count") ? args.getInt("count") : -1;
  if (args.has("count") && options.count < 1) throw sf::Error("--count must be at least 1");
  const double start_time = args.getDouble("start-time");
  if (!(start_time > 0 && start_time < 4e9)) throw sf::Error("--start-time must be in (0, 4e9)");
  options.start_time = ros::Time(start_time);
  options.masks = source_options.masks;
  options.camera_info = source_options.calibration;
  options.tf = source_options.poses;
  options.compression = sf::parseBagCompression(args.get("compression"));
  options.overwrite = args.getFlag("force");

  const auto source = openSource(args, source_options);
  const sf::SourceInfo& info = source->info();
  std::cout << "source: " << info.description << "\n";
  const std::string out = args.get("out");
  const char* unit = info.kind == sf::SourceKind::kPairs ? "pairs" : "frames";
  sf::BagSummary summary;
  try {
    summary = sf::writeBag(*source, out, options, [unit](int done, int total) {
      std::cout << "\r" << done << "/" << total << " " << unit << std::flush;
    });
  } catch (...) {
    std::cout << std::endl;  // end the progress line before runTool prints the error
    throw;
  }
  printSummary(summary, info, out);
  if (info.kind == sf::SourceKind::kPairs) {
    std::cout << "pairs: every pair's header stamps restart at the start time, so a node resets "
                 "between pairs\n";
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return sf::runTool("sf_bag", run, argc, argv);
}
