#include "semantic_flow/synthetic/scene_generator.h"

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>
#include <mutex>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/io/calib_io.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/mask_io.h"
#include "semantic_flow/synthetic/procedural.h"
#include "semantic_flow/synthetic/ray_caster.h"
#include "semantic_flow/synthetic/scene_sampler.h"

namespace semantic_flow {

using synthetic::FrameRenderer;
using synthetic::RayHit;
using synthetic::RenderedFrame;
using synthetic::Scene;

Eigen::Matrix3d kittiLikeIntrinsics(cv::Size size) {
  if (size.width < 8 || size.height < 8) throw Error("image size too small");
  const double sx = size.width / 1242.0, sy = size.height / 375.0;
  Eigen::Matrix3d K;
  K << 721.5377 * sx, 0.0, 609.5593 * sx, 0.0, 721.5377 * sx, 172.854 * sy, 0.0, 0.0, 1.0;
  return K;
}

namespace {

// ---------------------------------------------------------------- camera response
struct Exposure {
  float gain = 1.f;
  Eigen::Vector3f white{1.f, 1.f, 1.f};  // per-channel gain (white balance drift)
  float noise_sigma = 0.f;               // grey levels at mid-grey
  uint32_t noise_seed = 0;
  float vignetting = 0.f;  // relative fall-off at the image corners
};

// Gain that maps the frame's log-average luminance to a mid-grey, like a camera's auto exposure.
float autoExposure(const cv::Mat& radiance) {
  double sum = 0.0;
  int n = 0;
  for (int y = 0; y < radiance.rows; y += 3)
    for (int x = 0; x < radiance.cols; x += 3) {
      const cv::Vec3f c = radiance.at<cv::Vec3f>(y, x);
      const double l = 0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2];
      sum += std::log(std::max(l, 1e-4));
      ++n;
    }
  const double avg = std::exp(sum / std::max(n, 1));
  return static_cast<float>(std::clamp(0.3 / avg, 0.3, 4.0));
}

// The camera's response to exposed linear radiance, in grey levels: a film-like shoulder
// 1 - exp(-x), then gamma 1/2.2. Tabulated (it runs for every pixel and channel), linear in
// between: the table is fine enough for errors far below one grey level.
float toneCurve(float x) {
  constexpr int kSteps = 4096;
  constexpr float kMax = 12.f;  // 1 - exp(-12) is white
  static const std::vector<float> table = [] {
    std::vector<float> t(kSteps + 2);
    for (int i = 0; i <= kSteps + 1; ++i) {
      const double v = static_cast<double>(i) * kMax / kSteps;
      t[i] = static_cast<float>(255.0 * std::pow(1.0 - std::exp(-v), 1.0 / 2.2));
    }
    return t;
  }();
  if (x >= kMax) return table[kSteps];
  // Near black the gamma curve is steep: evaluate it exactly there.
  if (x < 0.02f) return 255.f * std::pow(1.f - std::exp(-x), 1.f / 2.2f);
  const float f = x * (kSteps / kMax);
  const int i = static_cast<int>(f);
  return table[i] + (table[i + 1] - table[i]) * (f - i);
}

// Linear radiance -> 8-bit BGR: exposure, vignetting, a film-like shoulder, gamma, sensor noise.
cv::Mat develop(const cv::Mat& radiance, const Exposure& e) {
  cv::Mat out(radiance.size(), CV_8UC3);
  const float cx = 0.5f * (radiance.cols - 1), cy = 0.5f * (radiance.rows - 1);
  const float r2max = cx * cx + cy * cy;
  cv::parallel_for_(cv::Range(0, radiance.rows), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y) {
      const auto* in = radiance.ptr<cv::Vec3f>(y);
      auto* o = out.ptr<cv::Vec3b>(y);
      for (int x = 0; x < radiance.cols; ++x) {
        const float r2 = ((x - cx) * (x - cx) + (y - cy) * (y - cy)) / r2max;
        const float v = e.gain * (1.f - e.vignetting * r2);
        for (int c = 0; c < 3; ++c) {  // c: R, G, B of the radiance; written as B, G, R
          const float lin = std::max(in[x][c], 0.f) * v * e.white[c];
          float level = toneCurve(lin);
          if (e.noise_sigma > 0.f) {
            // Shot + read noise, a pure function of (pixel, channel, seed).
            // Approximately standard normal: the sum of the hash's four bytes (Irwin-Hall).
            const uint32_t hb = synthetic::hash32(x, y, c, e.noise_seed);
            const float sum = static_cast<float>((hb & 255u) + ((hb >> 8) & 255u) +
                                                 ((hb >> 16) & 255u) + (hb >> 24));
            const float g = (sum - 510.f) * (1.f / 147.2f);
            level += g * e.noise_sigma * (0.5f + std::sqrt(level / 128.f));
          }
          o[x][2 - c] = cv::saturate_cast<uint8_t>(level);  // rounds to nearest
        }
      }
    }
  });
  return out;
}

cv::Mat instanceMask(const Scene& scene, const cv::Mat& object) {
  cv::Mat ids(object.size(), CV_16U, cv::Scalar(0));
  for (int y = 0; y < object.rows; ++y)
    for (int x = 0; x < object.cols; ++x) {
      const int o = object.at<int16_t>(y, x);
      if (o > 0) ids.at<uint16_t>(y, x) = static_cast<uint16_t>(scene.objects[o].instance_id);
    }
  return ids;
}

cv::Mat objMapFromInstances(const cv::Mat& instance) {
  double max_id = 0.0;
  cv::minMaxLoc(instance, nullptr, &max_id);
  cv::Mat obj(instance.size(), CV_8U, cv::Scalar(0));
  std::map<uint16_t, uint8_t> rank;
  if (max_id > 255) {
    for (int y = 0; y < instance.rows; ++y)
      for (int x = 0; x < instance.cols; ++x)
        if (const uint16_t id = instance.at<uint16_t>(y, x)) rank[id] = 0;
    if (rank.size() > 255) throw Error("more than 255 vehicles in one image: no 8-bit obj_map");
    int r = 0;
    for (auto& kv : rank) kv.second = static_cast<uint8_t>(++r);
  }
  for (int y = 0; y < instance.rows; ++y)
    for (int x = 0; x < instance.cols; ++x)
      if (const uint16_t id = instance.at<uint16_t>(y, x))
        obj.at<uint8_t>(y, x) = max_id > 255 ? rank[id] : static_cast<uint8_t>(id);
  return obj;
}

// Flow ground truth of frame a (rendered) into frame b (see the header for the rules).
void computeGroundTruth(const Scene& scene, int a, int b, const Eigen::Matrix3d& K,
                        const RenderedFrame& ra, const FrameRenderer& rb, SyntheticPair* pair) {
  const cv::Size size = ra.depth.size();
  const int n_obj = static_cast<int>(scene.objects.size());
  std::vector<RigidMotion> motion(n_obj);
  for (int o = 0; o < n_obj; ++o) motion[o] = scene.apparentMotion(o, a, b);
  const Eigen::Matrix3d Kinv = K.inverse();
  cv::Mat flow(size, CV_32FC2, cv::Scalar(0, 0)), occ(size, CV_8U, cv::Scalar(0)),
      noc(size, CV_8U, cv::Scalar(0));
  const double w = size.width, h = size.height;
  cv::parallel_for_(cv::Range(0, size.height), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y)
      for (int x = 0; x < size.width; ++x) {
        const int o = ra.object.at<int16_t>(y, x);
        if (o < 0) continue;  // sky
        const double z = ra.depth.at<float>(y, x);
        const Eigen::Vector3d X1 = z * (Kinv * Eigen::Vector3d(x, y, 1.0));
        const Eigen::Vector3d X2 = motion[o].apply(X1);
        if (X2.z() < 0.1) continue;
        const Eigen::Vector3d p = K * X2;
        const double u = p.x() / p.z(), v = p.y() / p.z();
        if (!(u >= -0.5 && u < w - 0.5 && v >= -0.5 && v < h - 0.5)) continue;
        flow.at<cv::Vec2f>(y, x) = cv::Vec2f(static_cast<float>(u - x), static_cast<float>(v - y));
        occ.at<uint8_t>(y, x) = 255;
        const RayHit hit = rb.cast(u, v);
        if (hit.object == o && std::abs(hit.t - X2.z()) < 1e-3 * X2.z() + 0.02)
          noc.at<uint8_t>(y, x) = 255;
      }
  });
  cv::Mat flow_noc = flow.clone();
  flow_noc.setTo(cv::Scalar(0, 0), noc == 0);
  cv::Mat flow_occ = flow.clone();
  flow_occ.setTo(cv::Scalar(0, 0), occ == 0);
  pair->flow_occ = FlowField(flow_occ, occ);
  pair->flow_noc = FlowField(flow_noc, noc);

  pair->ego = motion[0];
  pair->F_background = fundamentalFromMotion(K, motion[0]);
  std::vector<int> pixels(n_obj, 0);
  for (int y = 0; y < size.height; ++y)
    for (int x = 0; x < size.width; ++x) {
      const int o = ra.object.at<int16_t>(y, x);
      if (o > 0) ++pixels[o];
    }
  for (int o = 1; o < n_obj; ++o) {
    if (pixels[o] == 0) continue;
    ObjectTruth t;
    t.instance_id = scene.objects[o].instance_id;
    t.cls = scene.objects[o].cls;
    t.state = scene.objects[o].state == synthetic::ObjectState::kMoving ? "moving" : "parked";
    t.motion = motion[o];
    t.F = fundamentalFromMotion(K, motion[o]);
    t.pixels = pixels[o];
    pair->objects.push_back(t);
  }
}

synthetic::RenderSettings renderSettings(const GeneratorOptions& o) {
  synthetic::RenderSettings s;
  s.antialias = o.antialias;
  s.shadows = o.shadows;
  return s;
}

}  // namespace

// ---------------------------------------------------------------- independent pairs
SyntheticPair generatePair(uint64_t seed, int index, cv::Size size,
                           const GeneratorOptions& options) {
  if (index < 0) throw Error("generatePair: negative index");
  const uint64_t scene_seed = synthetic::hashCombine(seed, static_cast<uint64_t>(index) + 1);
  synthetic::SceneSamplerOptions so;
  so.frames = 2;
  so.photo_count = options.photos ? options.photos->size() : 0;
  const Scene scene = synthetic::sampleScene(scene_seed, so);
  const Eigen::Matrix3d K = kittiLikeIntrinsics(size);
  const synthetic::PhotoTextureSet* photos = options.photos.get();
  const FrameRenderer r1(scene, 0, K, size, photos), r2(scene, 1, K, size, photos);
  const RenderedFrame f1 = r1.render(renderSettings(options));
  const RenderedFrame f2 = r2.render(renderSettings(options));

  SyntheticPair pair;
  pair.seed = seed;
  pair.index = index;
  pair.K = K;
  pair.camera1 = scene.camera_poses[0];
  pair.camera2 = scene.camera_poses[1];
  computeGroundTruth(scene, 0, 1, K, f1, r2, &pair);
  pair.instance = instanceMask(scene, f1.object);
  pair.depth1 = f1.depth;
  pair.specular1 = f1.specular;
  pair.instance2 = instanceMask(scene, f2.object);
  pair.obj_map = objMapFromInstances(pair.instance);

  synthetic::Rng rng(synthetic::hashCombine(scene_seed, 0xE4905));
  Exposure e1, e2;
  e1.gain = autoExposure(f1.radiance) * static_cast<float>(rng.uniform(0.8, 1.2));
  e2 = e1;
  if (options.photometric_changes) {
    e2.gain = e1.gain * static_cast<float>(rng.uniform(0.88, 1.14));
    for (int c = 0; c < 3; ++c) e2.white[c] = static_cast<float>(1.0 + 0.015 * rng.normal());
    const float sigma = static_cast<float>(options.noise_sigma * rng.uniform(0.6, 1.5));
    e1.noise_sigma = e2.noise_sigma = sigma;
    e1.noise_seed = static_cast<uint32_t>(rng.next());
    e2.noise_seed = static_cast<uint32_t>(rng.next());
    e1.vignetting = e2.vignetting = static_cast<float>(rng.uniform(0.05, 0.2));
  }
  pair.image1 = develop(f1.radiance, e1);
  pair.image2 = develop(f2.radiance, e2);
  return pair;
}

// ---------------------------------------------------------------- drives
struct DriveSequence::Impl {
  uint64_t seed;
  cv::Size size;
  GeneratorOptions options;
  Scene scene;
  Eigen::Matrix3d K;
  float base_gain = 1.f;
  float noise_sigma = 0.f;
  float vignetting = 0.f;

  struct Rendered {
    int index = -1;
    std::unique_ptr<FrameRenderer> renderer;
    RenderedFrame frame;
  };
  mutable std::mutex mutex;
  mutable std::shared_ptr<Rendered> cache;

  std::shared_ptr<Rendered> render(int i) const {
    {
      std::lock_guard<std::mutex> lock(mutex);
      if (cache && cache->index == i) return cache;
    }
    auto r = std::make_shared<Rendered>();
    r->index = i;
    r->renderer = std::make_unique<FrameRenderer>(scene, i, K, size, options.photos.get());
    r->frame = r->renderer->render(renderSettings(options));
    std::lock_guard<std::mutex> lock(mutex);
    cache = r;
    return r;
  }

  // Exposure of frame i: the drive's auto exposure with a slow drift and a small per-frame
  // flicker, noise with a per-frame seed (a pure function of the frame index).
  Exposure exposure(int i) const {
    Exposure e;
    e.gain = base_gain;
    if (!options.photometric_changes) return e;
    const uint32_t s = static_cast<uint32_t>(seed ^ (seed >> 32));
    const float drift = 0.08f * synthetic::valueNoise2(i / 15.f, 0.5f, s + 1u) +
                        0.03f * (2.f * synthetic::hashUnit(i, 0, 0, s + 2u) - 1.f);
    e.gain = base_gain * std::exp(drift);
    for (int c = 0; c < 3; ++c)
      e.white[c] = 1.f + 0.015f * synthetic::valueNoise2(i / 20.f, 3.f * c, s + 3u);
    e.noise_sigma = noise_sigma;
    e.noise_seed = synthetic::hash32(i, 1, 2, s + 4u);
    e.vignetting = vignetting;
    return e;
  }
};

DriveSequence::DriveSequence(uint64_t seed, int frames, cv::Size size,
                             const GeneratorOptions& options)
    : impl_(std::make_unique<Impl>()) {
  if (frames < 2) throw Error("DriveSequence: a drive needs at least 2 frames");
  impl_->seed = seed;
  impl_->size = size;
  impl_->options = options;
  synthetic::SceneSamplerOptions so;
  so.frames = frames;
  so.photo_count = options.photos ? options.photos->size() : 0;
  impl_->scene = synthetic::sampleScene(synthetic::hashCombine(seed, 0xD21E), so);
  impl_->K = kittiLikeIntrinsics(size);
  synthetic::Rng rng(synthetic::hashCombine(seed, 0xE4905));
  impl_->base_gain =
      autoExposure(impl_->render(0)->frame.radiance) * static_cast<float>(rng.uniform(0.85, 1.15));
  impl_->noise_sigma = static_cast<float>(options.noise_sigma * rng.uniform(0.6, 1.5));
  impl_->vignetting = static_cast<float>(rng.uniform(0.05, 0.2));
}

DriveSequence::~DriveSequence() = default;

int DriveSequence::frames() const {
  return impl_->scene.frameCount();
}
const Eigen::Matrix3d& DriveSequence::K() const {
  return impl_->K;
}
const synthetic::Scene& DriveSequence::scene() const {
  return impl_->scene;
}

SyntheticFrame DriveSequence::frame(int i) const {
  if (i < 0 || i >= frames()) throw Error("DriveSequence::frame: index out of range");
  const auto r = impl_->render(i);
  SyntheticFrame f;
  f.index = i;
  f.image = develop(r->frame.radiance, impl_->exposure(i));
  f.instance = instanceMask(impl_->scene, r->frame.object);
  f.camera_to_world = impl_->scene.camera_poses[i];
  return f;
}

SyntheticPair DriveSequence::pair(int i) const {
  if (i < 0 || i + 1 >= frames()) throw Error("DriveSequence::pair: index out of range");
  const auto a = impl_->render(i);
  const auto b = impl_->render(i + 1);
  const Scene& scene = impl_->scene;
  SyntheticPair pair;
  pair.seed = impl_->seed;
  pair.index = i;
  pair.K = impl_->K;
  pair.camera1 = scene.camera_poses[i];
  pair.camera2 = scene.camera_poses[i + 1];
  computeGroundTruth(scene, i, i + 1, impl_->K, a->frame, *b->renderer, &pair);
  pair.instance = instanceMask(scene, a->frame.object);
  pair.depth1 = a->frame.depth.clone();
  pair.specular1 = a->frame.specular.clone();
  pair.instance2 = instanceMask(scene, b->frame.object);
  pair.obj_map = objMapFromInstances(pair.instance);
  pair.image1 = develop(a->frame.radiance, impl_->exposure(i));
  pair.image2 = develop(b->frame.radiance, impl_->exposure(i + 1));
  return pair;
}

// ---------------------------------------------------------------- writing
namespace {

nlohmann::json rowMajor(const Eigen::Matrix3d& m) {
  nlohmann::json a = nlohmann::json::array();
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) a.push_back(m(r, c));
  return a;
}
nlohmann::json vec(const Eigen::Vector3d& v) {
  return {v.x(), v.y(), v.z()};
}

}  // namespace

std::string motionJson(const SyntheticPair& pair) {
  nlohmann::json j;
  j["convention"] =
      "X_cam2 = R * X_cam1 + t (camera 1 to camera 2; objects: apparent motion in camera "
      "coordinates); x2^T F x1 = 0 with F = K^-T [t]x R K^-1 (unit Frobenius norm, zero when t = "
      "0); matrices row-major; pixel centres at integer coordinates";
  j["K"] = rowMajor(pair.K);
  j["image_size"] = {pair.image1.cols, pair.image1.rows};
  j["ego"] = {{"R", rowMajor(pair.ego.R)}, {"t", vec(pair.ego.t)}};
  j["background"] = {{"F", rowMajor(pair.F_background)}};
  j["camera1_to_world"] = {{"R", rowMajor(pair.camera1.R)}, {"t", vec(pair.camera1.t)}};
  j["camera2_to_world"] = {{"R", rowMajor(pair.camera2.R)}, {"t", vec(pair.camera2.t)}};
  nlohmann::json objects = nlohmann::json::array();
  for (const ObjectTruth& o : pair.objects)
    objects.push_back({{"instance_id", o.instance_id},
                       {"class", o.cls},
                       {"state", o.state},
                       {"R", rowMajor(o.motion.R)},
                       {"t", vec(o.motion.t)},
                       {"F", rowMajor(o.F)},
                       {"pixels", o.pixels}});
  j["objects"] = objects;
  j["seed"] = pair.seed;
  j["index"] = pair.index;
  return j.dump(1);
}

void writeSyntheticPair(const std::string& dir, const std::string& id, const SyntheticPair& pair) {
  namespace fs = std::filesystem;
  for (const char* sub :
       {"image_2", "flow_occ", "flow_noc", "obj_map", "instance", "calib", "motion"}) {
    std::error_code ec;
    fs::create_directories(fs::path(dir) / sub, ec);
    if (ec) throw Error("cannot create '" + (fs::path(dir) / sub).string() + "': " + ec.message());
  }
  const fs::path d(dir);
  auto write_image = [](const fs::path& p, const cv::Mat& img) {
    if (!cv::imwrite(p.string(), img)) throw Error("cannot write '" + p.string() + "'");
  };
  write_image(d / "image_2" / (id + "_10.png"), pair.image1);
  write_image(d / "image_2" / (id + "_11.png"), pair.image2);
  writeKittiFlow((d / "flow_occ" / (id + "_10.png")).string(), pair.flow_occ);
  writeKittiFlow((d / "flow_noc" / (id + "_10.png")).string(), pair.flow_noc);
  writeObjMap((d / "obj_map" / (id + "_10.png")).string(), pair.obj_map);
  writeInstanceMask((d / "instance" / (id + "_10.png")).string(), pair.instance);
  writeIntrinsics((d / "calib" / (id + ".txt")).string(), pair.K);
  const fs::path mp = d / "motion" / (id + ".json");
  std::ofstream f(mp);
  f << motionJson(pair) << "\n";
  if (!f) throw Error("cannot write '" + mp.string() + "'");
}

}  // namespace semantic_flow
