#include "semantic_flow/ros/bag_sources.h"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <locale>
#include <sstream>

#include <Eigen/LU>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/io/calib_io.h"
#include "semantic_flow/io/kitti_layout.h"
#include "semantic_flow/io/mask_io.h"
#include "semantic_flow/synthetic/scene_generator.h"

namespace semantic_flow {
namespace fs = std::filesystem;

namespace {

std::string sizeText(const cv::Mat& m) {
  return std::to_string(m.cols) + "x" + std::to_string(m.rows);
}

// 8-bit grey stays grey (mono8), colour is BGR (bgr8); an alpha channel is dropped. Anything
// else (16-bit, float) is refused rather than silently rescaled.
cv::Mat loadImage(const std::string& path) {
  cv::Mat raw = cv::imread(path, cv::IMREAD_UNCHANGED);
  if (raw.empty()) throw Error("cannot read image " + path);
  if (raw.depth() != CV_8U) {
    throw Error("image " + path + " is not 8-bit (sf_bag writes mono8 or bgr8 images)");
  }
  if (raw.channels() == 4) {
    cv::Mat bgr;
    cv::cvtColor(raw, bgr, cv::COLOR_BGRA2BGR);
    return bgr;
  }
  if (raw.channels() != 1 && raw.channels() != 3) {
    throw Error("image " + path + " has " + std::to_string(raw.channels()) + " channels");
  }
  return raw;
}

cv::Mat loadMask(const std::string& path, const cv::Mat& image, const std::string& image_path) {
  cv::Mat ids = readInstanceMask(path);
  if (ids.size() != image.size()) {
    throw Error("instance mask " + path + " is " + sizeText(ids) + " but image " + image_path +
                " is " + sizeText(image));
  }
  return ids;
}

struct CalibLine {
  std::string label;  // empty when unlabelled
  std::vector<double> values;
};

std::vector<CalibLine> readCalibLines(const std::string& path) {
  std::ifstream in(path);
  if (!in) throw Error("cannot open calibration file " + path);
  std::vector<CalibLine> lines;
  for (std::string line; std::getline(in, line);) {
    if (!line.empty() && line.back() == '\r') line.pop_back();  // tolerate CRLF files
    if (line.find_first_not_of(" \t") == std::string::npos) continue;
    CalibLine c;
    std::string rest = line;
    const auto colon = line.find(':');
    if (colon != std::string::npos) {
      c.label = line.substr(0, colon);
      c.label.erase(0, c.label.find_first_not_of(" \t"));
      rest = line.substr(colon + 1);
    }
    std::istringstream is(rest);
    is.imbue(std::locale::classic());
    for (std::string token; is >> token;) {
      std::istringstream ts(token);
      ts.imbue(std::locale::classic());
      double v = 0;
      if (!(ts >> v) || ts.peek() != std::istringstream::traits_type::eof()) {
        throw Error("calibration file " + path + ": '" + token + "' is not a number");
      }
      c.values.push_back(v);
    }
    lines.push_back(std::move(c));
  }
  return lines;
}

bool isProjectionLine(const CalibLine& c) {
  const bool label_ok = c.label.empty() || (c.label.size() == 2 && c.label[0] == 'P' &&
                                            std::isdigit(static_cast<unsigned char>(c.label[1])));
  return label_ok && c.values.size() == 12;
}

Eigen::Matrix<double, 3, 4> toProjection(const CalibLine& c, const std::string& path) {
  Eigen::Matrix<double, 3, 4> P;
  for (int r = 0; r < 3; ++r)
    for (int k = 0; k < 4; ++k) P(r, k) = c.values[4 * r + k];
  const Eigen::Matrix3d K = P.leftCols<3>();
  const bool pinhole = P.allFinite() && K(0, 0) > 0 && K(1, 1) > 0 && std::abs(K(1, 0)) < 1e-9 &&
                       std::abs(K(2, 0)) < 1e-9 && std::abs(K(2, 1)) < 1e-9 &&
                       std::abs(K(2, 2) - 1.0) < 1e-9;
  if (!pinhole) {
    throw Error("calibration file " + path + ": the projection line " +
                (c.label.empty() ? std::string("(unlabelled)") : c.label) +
                " is not a pinhole camera (want fx 0 cx tx 0 fy cy ty 0 0 1 tz)");
  }
  return P;
}

RigidMotion poseFromMatrix(const Eigen::Matrix<double, 3, 4>& m, const std::string& path,
                           int line) {
  const Eigen::Matrix3d R = m.leftCols<3>();
  // A pose that is not a rotation would turn into an arbitrary quaternion: refuse it.
  if (!m.allFinite() || (R.transpose() * R - Eigen::Matrix3d::Identity()).norm() > 1e-3 ||
      R.determinant() < 0) {
    throw Error("poses file " + path + " line " + std::to_string(line) +
                ": the 3x3 part is not a rotation");
  }
  return RigidMotion(R, m.col(3));
}

// ---------------------------------------------------------------- drive folder
class DriveFolderSource : public FrameSource {
 public:
  DriveFolderSource(const std::string& dir, const SourceOptions& options) {
    std::error_code ec;
    const fs::path root(dir);
    if (!fs::is_directory(root, ec)) throw Error("drive folder not found: " + dir);
    int camera = options.camera;
    if (camera < 0) camera = fs::is_directory(root / "image_0", ec) ? 0 : 2;
    if (camera != 0 && camera != 2) throw Error("--camera must be 0 or 2");
    const fs::path images = root / ("image_" + std::to_string(camera));
    if (!fs::is_directory(images, ec)) {
      throw Error("drive folder " + dir + " has no " + images.filename().string() + "/");
    }
    listFrames(images);
    first_ = loadImage(entries_.front().image);

    const std::string calib = (root / "calib.txt").string();
    if (!fs::is_regular_file(calib, ec)) throw Error("drive folder " + dir + " has no calib.txt");
    const Eigen::Matrix<double, 3, 4> P = readDriveProjection(calib, camera);
    K_ = P.leftCols<3>();
    // KITTI's P<c> = K [I | t_c] projects camera-0 coordinates: this camera sits at -t_c in
    // camera 0's frame (all rectified cameras share camera 0's orientation). poses.txt holds
    // camera 0's poses, so this camera's pose is pose_0 * (I, -t_c); t_c = 0 for camera 0.
    const RigidMotion camera_to_camera0(Eigen::Matrix3d::Identity(), -(K_.inverse() * P.col(3)));

    const fs::path poses = root / "poses.txt";
    if (options.poses && fs::exists(poses, ec)) readPoses(poses.string(), camera_to_camera0);

    const fs::path masks = root / "instance";
    if (options.masks && fs::is_directory(masks, ec)) findMasks(masks);

    info_.kind = SourceKind::kDrive;
    info_.items = static_cast<int>(entries_.size());
    info_.calibration = options.calibration;
    info_.poses = !poses_.empty();
    info_.masks = !entries_.front().mask.empty();
    info_.description = "drive " + images.string() + ": " + std::to_string(info_.items) +
                        " frames " + sizeText(first_) +
                        (first_.channels() == 1 ? " grey" : " colour") +
                        (info_.poses ? ", poses" : ", no poses") +
                        (info_.masks ? ", instance masks" : ", no masks");
  }

  const SourceInfo& info() const override { return info_; }

  std::vector<SourceFrame> load(int item) const override {
    if (item < 0 || item >= info_.items) throw Error("drive frame index out of range");
    const Entry& e = entries_[item];
    SourceFrame f;
    f.name = e.image;
    f.image = item == 0 ? first_.clone() : loadImage(e.image);
    if (f.image.size() != first_.size() || f.image.channels() != first_.channels()) {
      throw Error("image " + e.image + " is " + sizeText(f.image) + " with " +
                  std::to_string(f.image.channels()) + " channel(s), the drive's first frame " +
                  sizeText(first_) + " with " + std::to_string(first_.channels()));
    }
    if (!e.mask.empty()) f.instances = loadMask(e.mask, f.image, e.image);
    f.has_calibration = info_.calibration;
    f.K = K_;
    if (!poses_.empty()) f.camera_to_world = poses_[item];
    return {f};
  }

 private:
  struct Entry {
    long long number = 0;
    std::string image;
    std::string mask;  // empty when none
  };

  void listFrames(const fs::path& images) {
    std::error_code ec;
    for (const auto& entry : fs::directory_iterator(images, ec)) {
      const fs::path p = entry.path();
      const std::string stem = p.stem().string();
      if (p.extension() != ".png" || stem.empty() || stem.size() > 12 ||
          stem.find_first_not_of("0123456789") != std::string::npos) {
        continue;
      }
      entries_.push_back({std::stoll(stem), p.string(), {}});
    }
    if (ec) throw Error("cannot list " + images.string() + ": " + ec.message());
    if (entries_.empty()) throw Error("no frame (NNNNNN.png) in " + images.string());
    std::sort(entries_.begin(), entries_.end(),
              [](const Entry& a, const Entry& b) { return a.number < b.number; });
  }

  void readPoses(const std::string& path, const RigidMotion& camera_to_camera0) {
    const auto matrices = readOdometryPoses(path);
    const long long needed = entries_.back().number + 1;
    if (static_cast<long long>(matrices.size()) < needed) {
      throw Error("poses file " + path + " has " + std::to_string(matrices.size()) +
                  " poses but the frames go up to number " + std::to_string(needed - 1));
    }
    // Line n of poses.txt belongs to frame number n (as in KITTI), not to the n-th file listed.
    for (const Entry& e : entries_) {
      poses_.push_back(poseFromMatrix(matrices[e.number], path, static_cast<int>(e.number) + 1) *
                       camera_to_camera0);
    }
  }

  void findMasks(const fs::path& masks) {
    std::error_code ec;
    int found = 0;
    std::string first_missing;
    for (Entry& e : entries_) {
      const fs::path m = masks / fs::path(e.image).filename();
      if (fs::is_regular_file(m, ec)) {
        e.mask = m.string();
        ++found;
      } else if (first_missing.empty()) {
        first_missing = m.string();
      }
    }
    // A drive with masks for only some frames would leave the node waiting for the missing ones.
    if (found != static_cast<int>(entries_.size())) {
      throw Error("instance/ holds masks for " + std::to_string(found) + " of " +
                  std::to_string(entries_.size()) + " frames (first missing: " + first_missing +
                  "); add them or leave masks out (--no-masks)");
    }
  }

  SourceInfo info_;
  std::vector<Entry> entries_;
  std::vector<RigidMotion> poses_;  // per entry, empty when none
  Eigen::Matrix3d K_ = Eigen::Matrix3d::Identity();
  cv::Mat first_;
};

// ---------------------------------------------------------------- pair folder
class PairFolderSource : public FrameSource {
 public:
  PairFolderSource(const std::string& dir, const SourceOptions& options)
      : pairs_(listKittiPairs(dir)) {
    int calibrated = 0, masked = 0;
    for (const KittiPair& p : pairs_) {
      if (!options.calibration || p.calib.empty()) {
        K_.emplace_back();
        continue;
      }
      K_.emplace_back(readIntrinsics(p.calib));
      ++calibrated;
    }
    if (calibrated > 0 && calibrated < static_cast<int>(pairs_.size())) {
      throw Error("calib/ covers " + std::to_string(calibrated) + " of " +
                  std::to_string(pairs_.size()) +
                  " pairs: a node would keep the last pair's K for the others; add the missing "
                  "calib files or write no camera_info (--no-camera-info)");
    }
    for (KittiPair& p : pairs_) {
      if (!options.masks) p.instance = p.obj_map = "";
      if (!p.instance.empty() || !p.obj_map.empty()) ++masked;
    }
    info_.kind = SourceKind::kPairs;
    info_.items = static_cast<int>(pairs_.size());
    info_.calibration = calibrated > 0;
    info_.masks = masked > 0;
    info_.description = "pairs " + dir + ": " + std::to_string(info_.items) + " pairs" +
                        (info_.calibration ? ", calibrated" : ", no calibration") + ", masks for " +
                        std::to_string(masked);
  }

  const SourceInfo& info() const override { return info_; }

  std::vector<SourceFrame> load(int item) const override {
    if (item < 0 || item >= info_.items) throw Error("pair index out of range");
    const KittiPair& p = pairs_[item];
    std::vector<SourceFrame> frames(2);
    frames[0].name = p.image1;
    frames[0].image = loadImage(p.image1);
    frames[1].name = p.image2;
    frames[1].image = loadImage(p.image2);
    if (frames[0].image.size() != frames[1].image.size() ||
        frames[0].image.channels() != frames[1].image.channels()) {
      throw Error("pair " + p.id + ": " + p.image1 + " is " + sizeText(frames[0].image) + " but " +
                  p.image2 + " is " + sizeText(frames[1].image) + " (or their channels differ)");
    }
    // KITTI layout has masks for the first frame only; the second frame goes without.
    const std::string& mask = !p.instance.empty() ? p.instance : p.obj_map;
    if (!mask.empty()) frames[0].instances = loadMask(mask, frames[0].image, p.image1);
    for (SourceFrame& f : frames) {
      f.has_calibration = K_[item].has_value();
      if (f.has_calibration) f.K = *K_[item];
    }
    return frames;
  }

 private:
  SourceInfo info_;
  std::vector<KittiPair> pairs_;
  std::vector<std::optional<Eigen::Matrix3d>> K_;
};

// ---------------------------------------------------------------- synthetic drive
class SyntheticDriveSource : public FrameSource {
 public:
  SyntheticDriveSource(uint64_t seed, int frames, cv::Size size, const SourceOptions& options)
      : drive_(seed, frames, size), options_(options) {
    world_to_first_ = drive_.scene().camera_poses.front().inverse();
    info_.kind = SourceKind::kDrive;
    info_.items = drive_.frames();
    info_.calibration = options.calibration;
    info_.poses = options.poses;
    info_.masks = options.masks;
    info_.description = "synthetic drive, seed " + std::to_string(seed) + ": " +
                        std::to_string(info_.items) + " frames " + std::to_string(size.width) +
                        "x" + std::to_string(size.height) + " colour" +
                        (info_.poses ? ", poses" : "") + (info_.masks ? ", instance masks" : "");
  }

  const SourceInfo& info() const override { return info_; }

  std::vector<SourceFrame> load(int item) const override {
    if (item < 0 || item >= info_.items) throw Error("synthetic frame index out of range");
    SyntheticFrame s = drive_.frame(item);
    SourceFrame f;
    f.name = "synthetic frame " + std::to_string(item);
    f.image = s.image;
    if (options_.masks) f.instances = s.instance;
    f.has_calibration = options_.calibration;
    f.K = drive_.K();
    // Relative to the first camera, as sf_scenes --sequence writes poses.txt (KITTI: frame 0 is
    // the identity).
    if (options_.poses) f.camera_to_world = world_to_first_ * s.camera_to_world;
    return {f};
  }

 private:
  DriveSequence drive_;
  SourceOptions options_;
  RigidMotion world_to_first_;
  SourceInfo info_;
};

bool hasDriveLayout(const fs::path& dir) {
  std::error_code ec;
  return fs::is_regular_file(dir / "calib.txt", ec) &&
         (fs::is_directory(dir / "image_0", ec) || fs::is_directory(dir / "image_2", ec));
}

}  // namespace

Eigen::Matrix<double, 3, 4> readDriveProjection(const std::string& calib_path, int camera) {
  const std::vector<CalibLine> lines = readCalibLines(calib_path);
  const std::string want = "P" + std::to_string(camera);
  std::vector<const CalibLine*> projections;
  for (const CalibLine& c : lines) {
    if (c.label == want) {
      if (c.values.size() != 12) {
        throw Error("calibration file " + calib_path + ": " + want + " needs 12 numbers, has " +
                    std::to_string(c.values.size()));
      }
      return toProjection(c, calib_path);
    }
    if (isProjectionLine(c)) projections.push_back(&c);
  }
  if (projections.empty()) {
    throw Error("calibration file " + calib_path +
                " holds no projection line (12 numbers, unlabelled or 'P<c>:')");
  }
  // One camera only (sf_scenes' calib.txt for its image_2/): it is that camera's. Several
  // unlabelled lines (KITTI odometry P0 P1 P2 P3): the first is camera 0's; for another camera
  // we cannot tell which line is its own.
  if (projections.size() == 1 || camera == 0) return toProjection(*projections.front(), calib_path);
  throw Error("calibration file " + calib_path + " has " + std::to_string(projections.size()) +
              " projection lines and none labelled " + want + ": cannot tell which is image_" +
              std::to_string(camera) + "'s");
}

std::unique_ptr<FrameSource> openDriveFolder(const std::string& dir, const SourceOptions& options) {
  return std::make_unique<DriveFolderSource>(dir, options);
}

std::unique_ptr<FrameSource> openPairFolder(const std::string& dir, const SourceOptions& options) {
  return std::make_unique<PairFolderSource>(dir, options);
}

std::unique_ptr<FrameSource> openFolder(const std::string& dir, const SourceOptions& options) {
  std::error_code ec;
  const fs::path root(dir);
  if (!fs::is_directory(root, ec)) throw Error("input folder not found: " + dir);
  if (hasDriveLayout(root)) return openDriveFolder(dir, options);
  if (hasDriveLayout(root / "sequence"))
    return openDriveFolder((root / "sequence").string(), options);
  return openPairFolder(dir, options);
}

std::unique_ptr<FrameSource> makeSyntheticDrive(uint64_t seed, int frames, cv::Size size,
                                                const SourceOptions& options) {
  if (frames < 2) throw Error("a synthetic drive needs at least 2 frames");
  if (size.width < 32 || size.height < 16 || size.width > 8192 || size.height > 8192) {
    throw Error("synthetic image size must be within 32x16 .. 8192x8192");
  }
  return std::make_unique<SyntheticDriveSource>(seed, frames, size, options);
}

}  // namespace semantic_flow
