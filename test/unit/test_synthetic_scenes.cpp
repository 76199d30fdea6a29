// Ground-truth checks of the synthetic scene generator: the flow maps must be exactly what the
// scene's geometry and motions say, and consistent with the images.
#include <cmath>
#include <filesystem>
#include <map>
#include <set>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/geometry/epipolar.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/mask_io.h"
#include "semantic_flow/synthetic/ray_caster.h"
#include "semantic_flow/synthetic/scene_generator.h"
#include "semantic_flow/synthetic/scene_sampler.h"

namespace semantic_flow {
namespace {

const cv::Size kSize(414, 125);  // a third of KITTI's 1242x375

GeneratorOptions exactOptions() {
  GeneratorOptions o;
  o.photometric_changes = false;  // same exposure, no noise: photometric error = warping error
  return o;
}

// Mean absolute grey difference between image 1 and image 2 sampled at p + flow, over the
// pixels where `mask` is set (bilinear sampling).
double warpError(const SyntheticPair& p, const cv::Mat& flow, const cv::Mat& mask,
                 cv::Vec2f shift = cv::Vec2f(0.f, 0.f)) {
  cv::Mat g1, g2;
  cv::cvtColor(p.image1, g1, cv::COLOR_BGR2GRAY);
  cv::cvtColor(p.image2, g2, cv::COLOR_BGR2GRAY);
  cv::Mat map(flow.size(), CV_32FC2);
  for (int y = 0; y < flow.rows; ++y)
    for (int x = 0; x < flow.cols; ++x) {
      const cv::Vec2f f = flow.at<cv::Vec2f>(y, x) + shift;
      map.at<cv::Vec2f>(y, x) = cv::Vec2f(x + f[0], y + f[1]);
    }
  cv::Mat warped;
  cv::remap(g2, warped, map, cv::noArray(), cv::INTER_LINEAR, cv::BORDER_REPLICATE);
  double sum = 0.0;
  long n = 0;
  for (int y = 0; y < flow.rows; ++y)
    for (int x = 0; x < flow.cols; ++x)
      if (mask.at<uint8_t>(y, x)) {
        sum += std::abs(static_cast<double>(g1.at<uint8_t>(y, x)) - warped.at<uint8_t>(y, x));
        ++n;
      }
  return n ? sum / n : 0.0;
}

const Eigen::Matrix3d& fundamentalFor(const SyntheticPair& p, int instance_id) {
  if (instance_id == 0) return p.F_background;
  for (const ObjectTruth& o : p.objects)
    if (o.instance_id == instance_id) return o.F;
  throw Error("instance " + std::to_string(instance_id) + " missing from the objects");
}

TEST(SyntheticScenes, WarpingFrame2ByGroundTruthReproducesFrame1) {
  for (int index = 0; index < 4; ++index) {
    const SyntheticPair p = generatePair(11, index, kSize, exactOptions());
    const cv::Mat zero = cv::Mat::zeros(kSize, CV_32FC2);
    // Glass changes its look between the frames on purpose; the rest must match.
    const cv::Mat diffuse = p.flow_noc.valid & (p.specular1 == 0);
    const double gt_err = warpError(p, p.flow_noc.flow, diffuse);
    const double zero_err = warpError(p, zero, diffuse);
    SCOPED_TRACE("pair " + std::to_string(index));
    EXPECT_LT(gt_err, 5.0);  // grey levels; moving shadows and AA edges stay
    EXPECT_LT(gt_err, 0.3 * zero_err) << "gt " << gt_err << " zero flow " << zero_err;
    // Sub-pixel exactness: the flow moved by half a pixel in any direction warps worse.
    for (const cv::Vec2f& shift :
         {cv::Vec2f(0.5f, 0.f), cv::Vec2f(-0.5f, 0.f), cv::Vec2f(0.f, 0.5f), cv::Vec2f(0.f, -0.5f)})
      EXPECT_LT(gt_err, 0.85 * warpError(p, p.flow_noc.flow, diffuse, shift))
          << "shift " << shift[0] << "," << shift[1];
    // All noc pixels, glass included.
    EXPECT_LT(warpError(p, p.flow_noc.flow, p.flow_noc.valid),
              0.4 * warpError(p, zero, p.flow_noc.valid));
  }
  // With the camera changes (exposure, noise) the error grows but stays far below zero flow's.
  const SyntheticPair p = generatePair(11, 0, kSize);
  EXPECT_LT(warpError(p, p.flow_noc.flow, p.flow_noc.valid),
            0.5 * warpError(p, cv::Mat::zeros(kSize, CV_32FC2), p.flow_noc.valid));
}

TEST(SyntheticScenes, CorrespondencesSatisfyTheirObjectsFundamentalMatrix) {
  int objects_checked = 0;
  for (int index = 0; index < 8; ++index) {
    const SyntheticPair p = generatePair(23, index, kSize);
    double worst = 0.0;
    long checked = 0;
    for (int y = 0; y < kSize.height; ++y)
      for (int x = 0; x < kSize.width; ++x) {
        if (!p.flow_occ.valid.at<uint8_t>(y, x)) continue;
        const cv::Vec2f f = p.flow_occ.flow.at<cv::Vec2f>(y, x);
        const Eigen::Matrix3d& F = fundamentalFor(p, p.instance.at<uint16_t>(y, x));
        const double d =
            epipolarDistance(F, Eigen::Vector2d(x, y), Eigen::Vector2d(x + f[0], y + f[1]));
        if (F.norm() > 0 && !std::isinf(d)) worst = std::max(worst, d), ++checked;
      }
    EXPECT_GT(checked, kSize.area() / 3);
    EXPECT_LT(worst, 0.5) << "pair " << index;
    // A different object's F does not fit (the check can fail).
    for (const ObjectTruth& o : p.objects)
      if (o.state == "moving" && o.pixels > 100 && p.F_background.norm() > 0) {
        double sum = 0.0;
        long n = 0;
        for (int y = 0; y < kSize.height; ++y)
          for (int x = 0; x < kSize.width; ++x)
            if (p.flow_occ.valid.at<uint8_t>(y, x) &&
                p.instance.at<uint16_t>(y, x) == o.instance_id) {
              const cv::Vec2f f = p.flow_occ.flow.at<cv::Vec2f>(y, x);
              sum += epipolarDistance(p.F_background, Eigen::Vector2d(x, y),
                                      Eigen::Vector2d(x + f[0], y + f[1]));
              ++n;
            }
        if (n > 100 && sum / n > 1.0) ++objects_checked;
      }
  }
  EXPECT_GT(objects_checked, 0) << "no moving object whose motion differs from the ego motion";
}

TEST(SyntheticScenes, NocIsSubsetOfOccAndMasksAgree) {
  for (int index = 0; index < 4; ++index) {
    const SyntheticPair p = generatePair(5, index, kSize);
    long occ = 0, noc = 0;
    std::map<uint16_t, uint8_t> inst_to_obj;
    for (int y = 0; y < kSize.height; ++y)
      for (int x = 0; x < kSize.width; ++x) {
        const bool o = p.flow_occ.valid.at<uint8_t>(y, x), n = p.flow_noc.valid.at<uint8_t>(y, x);
        occ += o, noc += n;
        ASSERT_FALSE(n && !o) << "noc pixel not in occ at " << x << "," << y;
        if (n) {
          const cv::Vec2f a = p.flow_occ.flow.at<cv::Vec2f>(y, x),
                          b = p.flow_noc.flow.at<cv::Vec2f>(y, x);
          ASSERT_EQ(a, b);
        }
        const uint16_t id = p.instance.at<uint16_t>(y, x);
        const uint8_t ob = p.obj_map.at<uint8_t>(y, x);
        ASSERT_EQ(id == 0, ob == 0);
        if (id) {
          auto it = inst_to_obj.emplace(id, ob).first;
          ASSERT_EQ(it->second, ob) << "instance " << id << " maps to two obj_map ids";
        }
        // The sky (depth 0) has no ground truth.
        if (p.depth1.at<float>(y, x) == 0.f) {
          ASSERT_FALSE(o);
        }
      }
    std::set<uint8_t> obj_ids;
    for (const auto& kv : inst_to_obj) obj_ids.insert(kv.second);
    EXPECT_EQ(obj_ids.size(), inst_to_obj.size()) << "two instances share an obj_map id";
    EXPECT_GT(noc, occ / 2);
    EXPECT_LT(noc, occ) << "no occluded pixel at all is implausible with motion";
    // Every vehicle listed has its pixels in the instance mask.
    for (const ObjectTruth& o : p.objects)
      EXPECT_EQ(o.pixels, cv::countNonZero(p.instance == o.instance_id));
  }
}

TEST(SyntheticScenes, SkyIsInvalidAndPresent) {
  long sky = 0;
  for (int index = 0; index < 4; ++index) {
    const SyntheticPair p = generatePair(3, index, kSize);
    const cv::Mat s = p.depth1 == 0.f;
    sky += cv::countNonZero(s);
    EXPECT_EQ(cv::countNonZero(s & p.flow_occ.valid), 0);
    // Sky is only in the upper part of the image.
    EXPECT_EQ(cv::countNonZero(s.rowRange(kSize.height * 3 / 4, kSize.height)), 0);
  }
  EXPECT_GT(sky, 0);
}

TEST(SyntheticScenes, DeterministicForASeed) {
  const SyntheticPair a = generatePair(42, 3, kSize), b = generatePair(42, 3, kSize);
  EXPECT_EQ(cv::norm(a.image1, b.image1, cv::NORM_INF), 0.0);
  EXPECT_EQ(cv::norm(a.image2, b.image2, cv::NORM_INF), 0.0);
  EXPECT_EQ(cv::norm(a.flow_noc.flow, b.flow_noc.flow, cv::NORM_INF), 0.0);
  EXPECT_EQ(cv::norm(a.instance, b.instance, cv::NORM_INF), 0.0);
  EXPECT_EQ(motionJson(a), motionJson(b));
  const SyntheticPair c = generatePair(43, 3, kSize), d = generatePair(42, 4, kSize);
  EXPECT_GT(cv::norm(a.image1, c.image1, cv::NORM_L1) / kSize.area(), 5.0);
  EXPECT_GT(cv::norm(a.image1, d.image1, cv::NORM_L1) / kSize.area(), 5.0);
}

TEST(SyntheticScenes, MotionIsKittiLike) {
  double max_flow = 0.0;
  int moving = 0, parked = 0;
  for (int index = 0; index < 12; ++index) {
    const SyntheticPair p = generatePair(7, index, kSize);
    // Ego: forward 0..2 m (t_z = -forward in camera 2), yaw within 3 deg.
    const Eigen::Vector3d c2_in_1 = -(p.ego.R.transpose() * p.ego.t);
    EXPECT_LE(c2_in_1.norm(), 2.05);
    EXPECT_GE(c2_in_1.z(), -0.05);
    const double angle = Eigen::AngleAxisd(p.ego.R).angle();
    EXPECT_LT(angle, 3.6 * M_PI / 180.0);
    // The ego motion matches the camera poses.
    const RigidMotion e = p.camera2.inverse() * p.camera1;
    EXPECT_LT((e.R - p.ego.R).norm() + (e.t - p.ego.t).norm(), 1e-9);
    for (const ObjectTruth& o : p.objects) {
      if (o.state == "moving")
        ++moving;
      else
        ++parked;
    }
    for (int y = 0; y < kSize.height; ++y)
      for (int x = 0; x < kSize.width; ++x)
        if (p.flow_occ.valid.at<uint8_t>(y, x)) {
          const cv::Vec2f f = p.flow_occ.flow.at<cv::Vec2f>(y, x);
          max_flow = std::max(max_flow, std::hypot(f[0], f[1]) * 1242.0 / kSize.width);
        }
  }
  EXPECT_GT(moving, 0);
  EXPECT_GT(parked, 0);
  // At KITTI resolution flows reach ~250 px near the image edges.
  EXPECT_GT(max_flow, 150.0);
  EXPECT_LT(max_flow, 600.0);
}

TEST(SyntheticScenes, JsonCarriesTheMotions) {
  const SyntheticPair p = generatePair(9, 1, kSize);
  const nlohmann::json j = nlohmann::json::parse(motionJson(p));
  ASSERT_EQ(j["K"].size(), 9u);
  EXPECT_EQ(j["image_size"][0], kSize.width);
  EXPECT_EQ(j["objects"].size(), p.objects.size());
  for (int k = 0; k < 9; ++k) {
    EXPECT_DOUBLE_EQ(j["ego"]["R"][k].get<double>(), p.ego.R(k / 3, k % 3));
    EXPECT_DOUBLE_EQ(j["background"]["F"][k].get<double>(), p.F_background(k / 3, k % 3));
  }
  for (size_t i = 0; i < p.objects.size(); ++i) {
    EXPECT_EQ(j["objects"][i]["instance_id"], p.objects[i].instance_id);
    EXPECT_EQ(j["objects"][i]["pixels"], p.objects[i].pixels);
    const Eigen::Matrix3d F = fundamentalFromMotion(p.K, p.objects[i].motion);
    for (int k = 0; k < 9; ++k)
      EXPECT_NEAR(j["objects"][i]["F"][k].get<double>(), F(k / 3, k % 3), 1e-12);
  }
}

TEST(SyntheticScenes, WritesKittiLayout) {
  const std::string dir =
      (std::filesystem::temp_directory_path() / "sf_test_synthetic_layout").string();
  std::filesystem::remove_all(dir);
  const SyntheticPair p = generatePair(1, 0, kSize);
  writeSyntheticPair(dir, "000000", p);
  const FlowField f = readKittiFlow(dir + "/flow_noc/000000_10.png");
  EXPECT_EQ(cv::countNonZero(f.valid != p.flow_noc.valid), 0);
  cv::Mat d;
  cv::absdiff(f.flow, p.flow_noc.flow, d);
  d.setTo(0, f.valid == 0);
  EXPECT_LE(cv::norm(d, cv::NORM_INF), 1.0 / 64 + 1e-6);  // the PNG's 1/64 px quantisation
  EXPECT_EQ(cv::norm(readInstanceMask(dir + "/instance/000000_10.png"), p.instance, cv::NORM_INF),
            0);
  for (const char* f2 : {"image_2/000000_10.png", "image_2/000000_11.png", "obj_map/000000_10.png",
                         "flow_occ/000000_10.png", "calib/000000.txt", "motion/000000.json"})
    EXPECT_TRUE(std::filesystem::exists(dir + "/" + f2)) << f2;
  std::filesystem::remove_all(dir);
}

TEST(SyntheticScenes, DriveKeepsIdsAndFramesConsistent) {
  const DriveSequence drive(17, 5, kSize);
  ASSERT_EQ(drive.frames(), 5);
  const SyntheticPair p0 = drive.pair(0), p1 = drive.pair(1);
  // Frame 1 is the same image whether it is the second frame of pair 0 or the first of pair 1.
  EXPECT_EQ(cv::norm(p0.image2, p1.image1, cv::NORM_INF), 0.0);
  EXPECT_EQ(cv::norm(p0.instance2, p1.instance, cv::NORM_INF), 0.0);
  const SyntheticFrame f1 = drive.frame(1);
  EXPECT_EQ(cv::norm(f1.image, p1.image1, cv::NORM_INF), 0.0);
  // The same vehicles keep their ids: ids seen in frame 0 mostly reappear in frame 1.
  std::set<uint16_t> ids0, ids1;
  for (const ObjectTruth& o : p0.objects) ids0.insert(o.instance_id);
  for (const ObjectTruth& o : p1.objects) ids1.insert(o.instance_id);
  int common = 0;
  for (uint16_t id : ids0) common += ids1.count(id);
  EXPECT_GE(common, static_cast<int>(ids0.size()) - 2);
  // Poses chain: ego(0->1) then ego(1->2) equals camera 2 relative to camera 0.
  const RigidMotion chained = p1.ego * p0.ego;
  const RigidMotion direct = p1.camera2.inverse() * p0.camera1;
  EXPECT_LT((chained.R - direct.R).norm() + (chained.t - direct.t).norm(), 1e-9);
  // GT of a drive's pair holds as for independent pairs.
  double worst = 0.0;
  for (int y = 0; y < kSize.height; ++y)
    for (int x = 0; x < kSize.width; ++x)
      if (p1.flow_occ.valid.at<uint8_t>(y, x)) {
        const cv::Vec2f f = p1.flow_occ.flow.at<cv::Vec2f>(y, x);
        const double d =
            epipolarDistance(fundamentalFor(p1, p1.instance.at<uint16_t>(y, x)),
                             Eigen::Vector2d(x, y), Eigen::Vector2d(x + f[0], y + f[1]));
        if (!std::isinf(d)) worst = std::max(worst, d);
      }
  EXPECT_LT(worst, 0.5);
  EXPECT_THROW(drive.pair(4), Error);
}

TEST(RayCaster, HitsAKnownBoxAtItsDepth) {
  synthetic::Scene scene;
  synthetic::SceneObject bg;
  bg.poses.assign(1, RigidMotion());
  scene.objects.push_back(bg);
  scene.materials.emplace_back();
  synthetic::Primitive box;
  box.lo = Eigen::Vector3f(-1.f, -3.f, 10.f);
  box.hi = Eigen::Vector3f(1.f, 0.f, 12.f);
  scene.primitives.push_back(box);
  scene.camera_poses.emplace_back(Eigen::Matrix3d::Identity(), Eigen::Vector3d(0, -1.5, 0));
  scene.validate();
  const Eigen::Matrix3d K = kittiLikeIntrinsics(kSize);
  const synthetic::FrameRenderer r(scene, 0, K, kSize);
  // Straight ahead: the box's front face at z = 10.
  const synthetic::RayHit h = r.cast(K(0, 2), K(1, 2));
  EXPECT_EQ(h.primitive, 0);
  EXPECT_NEAR(h.t, 10.f, 1e-4);
  // Low in the image: the road plane (1.5 m below the camera) at depth f * 1.5 / dv.
  const double dv = 40.0;
  const synthetic::RayHit g = r.cast(5.0, K(1, 2) + dv);
  EXPECT_EQ(g.primitive, synthetic::RayHit::kGround);
  EXPECT_NEAR(g.t, K(1, 1) * 1.5 / dv, 1e-3);
  // High up: the sky.
  EXPECT_TRUE(r.cast(5.0, 2.0).sky());
}

}  // namespace
}  // namespace semantic_flow
