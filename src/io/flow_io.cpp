#include "semantic_flow/io/flow_io.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <vector>

#include <opencv2/imgcodecs.hpp>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace {

#if defined(__BYTE_ORDER__) && __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
#error ".flo is little-endian; this reader/writer assumes a little-endian host"
#endif

constexpr float kFloMagic = 202021.25f;
// Middlebury's "unknown flow": |u| or |v| at or above this reads as invalid; written as 1e10.
constexpr float kFloUnknownThresh = 1e9f;
constexpr float kFloUnknownValue = 1e10f;
// A sanity bound on .flo dimensions so a corrupt header cannot request gigabytes.
constexpr int32_t kFloMaxSide = 1 << 15;

void checkField(const FlowField& flow, const std::string& path) {
  if (flow.empty()) throw Error("cannot write an empty flow field to " + path);
  if (flow.flow.type() != CV_32FC2) throw Error("flow must be CV_32FC2 to write " + path);
  if (flow.valid.empty() || flow.valid.type() != CV_8U || flow.valid.size() != flow.size()) {
    throw Error("flow validity mask must be CV_8U of the flow's size to write " + path);
  }
}

void requireFile(const std::string& path) {
  std::error_code ec;
  if (!std::filesystem::is_regular_file(path, ec)) throw Error("flow file not found: " + path);
}

// Encodes one component as the KITTI devkit does (value*64 + 2^15, clamped to 16 bit). The
// devkit truncates after clamping; we round to nearest, which halves the quantisation error
// (<= 1/128 px) and reads back through the devkit's own decoder unchanged.
uint16_t encodeKitti(float value) {
  const double raw = static_cast<double>(value) * 64.0 + 32768.0;
  return static_cast<uint16_t>(std::lround(std::clamp(raw, 0.0, 65535.0)));
}

}  // namespace

FlowField readKittiFlow(const std::string& path) {
  requireFile(path);
  cv::Mat png;
  try {
    png = cv::imread(path, cv::IMREAD_UNCHANGED);
  } catch (const cv::Exception& e) {
    throw Error("cannot decode KITTI flow PNG " + path + ": " + e.what());
  }
  if (png.empty()) throw Error("cannot decode KITTI flow PNG (unreadable or truncated): " + path);
  if (png.type() != CV_16UC3) {
    throw Error("KITTI flow PNG must be 16-bit with 3 channels: " + path + " has " +
                std::to_string(png.channels()) + " channel(s) of " +
                (png.depth() == CV_8U    ? "8"
                 : png.depth() == CV_16U ? "16"
                                         : "other") +
                " bit");
  }
  FlowField out(cv::Mat(png.size(), CV_32FC2), cv::Mat(png.size(), CV_8U));
  for (int y = 0; y < png.rows; ++y) {
    const auto* src = png.ptr<cv::Vec3w>(y);  // BGR: [0] = valid, [1] = v, [2] = u
    auto* f = out.flow.ptr<cv::Vec2f>(y);
    auto* m = out.valid.ptr<uint8_t>(y);
    for (int x = 0; x < png.cols; ++x) {
      // As the devkit: valid when B > 0; invalid pixels carry (0, 0).
      if (src[x][0] > 0) {
        f[x] = cv::Vec2f((static_cast<float>(src[x][2]) - 32768.f) / 64.f,
                         (static_cast<float>(src[x][1]) - 32768.f) / 64.f);
        m[x] = 255;
      } else {
        f[x] = cv::Vec2f(0.f, 0.f);
        m[x] = 0;
      }
    }
  }
  return out;
}

void writeKittiFlow(const std::string& path, const FlowField& flow) {
  checkField(flow, path);
  cv::Mat png(flow.size(), CV_16UC3);
  for (int y = 0; y < png.rows; ++y) {
    const auto* f = flow.flow.ptr<cv::Vec2f>(y);
    const auto* m = flow.valid.ptr<uint8_t>(y);
    auto* dst = png.ptr<cv::Vec3w>(y);
    for (int x = 0; x < png.cols; ++x) {
      const bool ok = m[x] != 0 && std::isfinite(f[x][0]) && std::isfinite(f[x][1]);
      dst[x] = ok ? cv::Vec3w(1, encodeKitti(f[x][1]), encodeKitti(f[x][0])) : cv::Vec3w(0, 0, 0);
    }
  }
  bool written = false;
  try {
    written = cv::imwrite(path, png);
  } catch (const cv::Exception& e) {
    throw Error("cannot write KITTI flow PNG " + path + ": " + e.what());
  }
  if (!written) throw Error("cannot write KITTI flow PNG " + path);
}

FlowField readFlo(const std::string& path) {
  requireFile(path);
  std::ifstream in(path, std::ios::binary);
  if (!in) throw Error("cannot open .flo file " + path);
  float magic = 0.f;
  int32_t width = 0, height = 0;
  in.read(reinterpret_cast<char*>(&magic), sizeof magic);
  in.read(reinterpret_cast<char*>(&width), sizeof width);
  in.read(reinterpret_cast<char*>(&height), sizeof height);
  if (!in) throw Error(".flo file too short for its header: " + path);
  if (magic != kFloMagic) throw Error("not a .flo file (bad magic number): " + path);
  if (width <= 0 || height <= 0 || width > kFloMaxSide || height > kFloMaxSide) {
    throw Error(".flo file has an implausible size " + std::to_string(width) + "x" +
                std::to_string(height) + ": " + path);
  }
  const size_t count = static_cast<size_t>(width) * static_cast<size_t>(height) * 2;
  std::vector<float> data(count);
  in.read(reinterpret_cast<char*>(data.data()), static_cast<std::streamsize>(count * 4));
  if (static_cast<size_t>(in.gcount()) != count * 4) {
    throw Error(".flo file is truncated (expected " + std::to_string(width) + "x" +
                std::to_string(height) + " flow vectors): " + path);
  }
  if (in.peek() != std::ifstream::traits_type::eof()) {
    throw Error(".flo file is longer than its header says: " + path);
  }
  FlowField out(cv::Mat(height, width, CV_32FC2), cv::Mat(height, width, CV_8U));
  for (int y = 0; y < height; ++y) {
    auto* f = out.flow.ptr<cv::Vec2f>(y);
    auto* m = out.valid.ptr<uint8_t>(y);
    for (int x = 0; x < width; ++x) {
      const float u = data[2 * (static_cast<size_t>(y) * width + x)];
      const float v = data[2 * (static_cast<size_t>(y) * width + x) + 1];
      // NaN fails both comparisons, so it is invalid too.
      const bool ok = std::abs(u) < kFloUnknownThresh && std::abs(v) < kFloUnknownThresh;
      f[x] = ok ? cv::Vec2f(u, v) : cv::Vec2f(0.f, 0.f);
      m[x] = ok ? 255 : 0;
    }
  }
  return out;
}

void writeFlo(const std::string& path, const FlowField& flow) {
  checkField(flow, path);
  const int32_t width = flow.size().width, height = flow.size().height;
  std::vector<float> data(static_cast<size_t>(width) * height * 2);
  for (int y = 0; y < height; ++y) {
    const auto* f = flow.flow.ptr<cv::Vec2f>(y);
    const auto* m = flow.valid.ptr<uint8_t>(y);
    for (int x = 0; x < width; ++x) {
      const bool ok = m[x] != 0 && std::abs(f[x][0]) < kFloUnknownThresh &&
                      std::abs(f[x][1]) < kFloUnknownThresh;
      const size_t i = 2 * (static_cast<size_t>(y) * width + x);
      data[i] = ok ? f[x][0] : kFloUnknownValue;
      data[i + 1] = ok ? f[x][1] : kFloUnknownValue;
    }
  }
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  if (!out) throw Error("cannot create .flo file " + path);
  out.write(reinterpret_cast<const char*>(&kFloMagic), sizeof kFloMagic);
  out.write(reinterpret_cast<const char*>(&width), sizeof width);
  out.write(reinterpret_cast<const char*>(&height), sizeof height);
  out.write(reinterpret_cast<const char*>(data.data()),
            static_cast<std::streamsize>(data.size() * sizeof(float)));
  out.close();
  if (!out) throw Error("error while writing .flo file " + path);
}

FlowField readFlow(const std::string& path) {
  std::string ext = std::filesystem::path(path).extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  if (ext == ".png") return readKittiFlow(path);
  if (ext == ".flo") return readFlo(path);
  throw Error("unknown flow file extension (want .png or .flo): " + path);
}

}  // namespace semantic_flow
