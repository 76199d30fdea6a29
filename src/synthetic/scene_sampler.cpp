#include "semantic_flow/synthetic/scene_sampler.h"

#include <algorithm>
#include <cmath>
#include <vector>

#include "semantic_flow/error.h"
#include "semantic_flow/synthetic/procedural.h"

namespace semantic_flow {
namespace synthetic {

namespace {

using Vec3 = Eigen::Vector3f;
constexpr double kDeg = 3.14159265358979323846 / 180.0;
constexpr double kPi = 3.14159265358979323846;

// ---------------------------------------------------------------- plan of the street
struct Street {
  std::vector<float> fwd_lanes;   // centre x of lanes in the ego's direction
  std::vector<float> back_lanes;  // centre x of oncoming lanes
  float lane_w = 3.3f;
  bool park_left = false, park_right = false;
  float park_left_x = 0.f, park_right_x = 0.f;  // centre x of the parking lanes
  float left = -6.f, right = 6.f;               // curb lines
  float curb_h = 0.14f, curb_w = 0.2f;
  float walk_left = 2.5f, walk_right = 2.5f;  // paved sidewalk widths
  float z_begin = -20.f, z_end = 200.f;       // the stretch to build
  std::vector<CrossStreet> cross;
  float cross_half_road = 4.f;  // half width of the crossing streets' roads
};

enum class SideStyle { kCity, kResidential, kOpen };

// A vehicle's footprint at every frame, for collision tests.
struct Footprint {
  std::vector<Eigen::Vector2d> centre;  // x, z
  std::vector<double> heading;
  double half_length = 0.0, half_width = 0.0;
};

class SceneBuilder {
 public:
  SceneBuilder(uint64_t seed, const SceneSamplerOptions& options)
      : rng_(seed), options_(options), frames_(std::max(options.frames, 2)) {
    scene_.seed = seed;
    SceneObject bg;
    bg.poses.assign(frames_, RigidMotion());
    scene_.objects.push_back(bg);
  }

  Scene build() {
    sampleLighting();
    sampleEgo();
    sampleStreet();
    buildRoadSurface();
    for (int side : {-1, 1}) buildSide(side);
    buildBackdrop();
    buildParkedCars();
    buildTraffic();
    scene_.validate();
    return std::move(scene_);
  }

 private:
  // ---------------------------------------------------------------- helpers
  uint32_t seed32() { return static_cast<uint32_t>(rng_.next() >> 32); }
  float uni(double a, double b) { return static_cast<float>(rng_.uniform(a, b)); }

  int addMaterial(Material m) {
    if (m.seed == 0) m.seed = seed32() | 1u;
    scene_.materials.push_back(m);
    return static_cast<int>(scene_.materials.size()) - 1;
  }
  void box(int object, int material, const Vec3& lo, const Vec3& hi) {
    Primitive p;
    p.shape = Shape::kBox;
    p.object = object;
    p.material = material;
    p.lo = lo.cwiseMin(hi);
    p.hi = lo.cwiseMax(hi);
    scene_.primitives.push_back(p);
  }
  void cylinder(int object, int material, int axis, const Vec3& centre, float radius,
                float half_length) {
    Primitive p;
    p.shape = Shape::kCylinder;
    p.axis = static_cast<uint8_t>(axis);
    p.object = object;
    p.material = material;
    p.lo = centre - Vec3::Constant(radius);
    p.hi = centre + Vec3::Constant(radius);
    p.lo[axis] = centre[axis] - half_length;
    p.hi[axis] = centre[axis] + half_length;
    scene_.primitives.push_back(p);
  }
  void sphere(int object, int material, const Vec3& centre, float radius) {
    Primitive p;
    p.shape = Shape::kSphere;
    p.object = object;
    p.material = material;
    p.lo = centre - Vec3::Constant(radius);
    p.hi = centre + Vec3::Constant(radius);
    scene_.primitives.push_back(p);
  }
  bool inCross(float z0, float z1, float margin) const {
    for (const CrossStreet& c : street_.cross)
      if (z1 > c.z0 - margin && z0 < c.z1 + margin) return true;
    return false;
  }
  // Splits [z0, z1] into the pieces outside the junctions (with a margin).
  std::vector<std::pair<float, float>> outsideCross(float z0, float z1, float margin) const {
    std::vector<std::pair<float, float>> pieces{{z0, z1}};
    for (const CrossStreet& c : street_.cross) {
      std::vector<std::pair<float, float>> next;
      for (const auto& p : pieces) {
        const float a = c.z0 - margin, b = c.z1 + margin;
        if (p.second <= a || p.first >= b) {
          next.push_back(p);
          continue;
        }
        if (p.first < a) next.emplace_back(p.first, a);
        if (p.second > b) next.emplace_back(b, p.second);
      }
      pieces = next;
    }
    return pieces;
  }

  Vec3 pick(const std::vector<Vec3>& palette) {
    return palette[rng_.integer(0, static_cast<int>(palette.size()) - 1)];
  }
  Vec3 jitter(const Vec3& c, float amount) {
    return Vec3(c.x() * (1.f + uni(-amount, amount)), c.y() * (1.f + uni(-amount, amount)),
                c.z() * (1.f + uni(-amount, amount)));
  }

  // ---------------------------------------------------------------- lighting
  void sampleLighting() {
    Lighting& L = scene_.light;
    L.seed = seed32();
    const double el = rng_.uniform(15.0, 65.0) * kDeg, az = rng_.uniform(0.0, 2.0 * kPi);
    L.sun_dir =
        Vec3(static_cast<float>(std::cos(el) * std::sin(az)), static_cast<float>(-std::sin(el)),
             static_cast<float>(std::cos(el) * std::cos(az)));
    if (rng_.chance(0.25)) {  // overcast: soft light, grey sky
      const float k = uni(0.8, 1.2);
      L.sun = Vec3(0.5f, 0.5f, 0.5f) * uni(0.2, 0.6);
      L.ambient = Vec3(1.0f, 1.0f, 1.05f) * k;
      L.sky_zenith = Vec3(0.9f, 0.95f, 1.05f) * k;
      L.sky_horizon = Vec3(1.3f, 1.32f, 1.35f) * k;
      L.clouds = uni(0.6, 0.9);
    } else {
      const float s = uni(2.0, 2.9);
      L.sun = Vec3(1.0f, 0.95f, uni(0.8, 0.9)) * s;
      L.ambient = Vec3(0.42f, 0.48f, 0.6f) * uni(0.8, 1.15);
      L.sky_zenith = Vec3(0.3f, 0.5f, 1.1f) * uni(0.8, 1.2);
      L.sky_horizon = Vec3(1.2f, 1.3f, 1.4f) * uni(0.9, 1.1);
      L.clouds = uni(0.0, 0.5);
    }
  }

  // ---------------------------------------------------------------- ego drive
  // Camera pose from position, heading (yaw), pitch and roll; world y down.
  static RigidMotion cameraPose(double x, double y, double z, double heading, double pitch,
                                double roll) {
    return RigidMotion(rotationY(heading) * rotationX(pitch) * rotationZ(roll),
                       Eigen::Vector3d(x, y, z));
  }

  void sampleEgo() {
    height_ = 1.65 + 0.03 * rng_.normal();
    if (frames_ == 2) {
      // One pair: KITTI-like speed and turn-rate distributions.
      speeds_.push_back(rng_.chance(0.1) ? rng_.uniform(0.0, 0.15) : rng_.uniform(0.3, 2.0));
      const double yaw =
          rng_.chance(0.65) ? std::clamp(0.4 * rng_.normal(), -3.0, 3.0) : rng_.uniform(-3.0, 3.0);
      yaw_rates_.push_back(yaw * kDeg);
      // Turning cars head off the lane direction a little.
      heading0_ = (std::abs(yaw) > 1.0 ? rng_.uniform(0.0, 6.0) * (yaw > 0 ? 1 : -1)
                                       : 1.2 * rng_.normal()) *
                  kDeg;
    } else {
      const double v0 = rng_.uniform(0.5, 1.5), amp = rng_.uniform(0.0, 0.45);
      const double period = rng_.uniform(40.0, 120.0), phase = rng_.uniform(0.0, 2 * kPi);
      for (int i = 0; i + 1 < frames_; ++i)
        speeds_.push_back(std::clamp(v0 + amp * std::sin(2 * kPi * i / period + phase), 0.0, 2.0));
      heading0_ = 0.8 * rng_.normal() * kDeg;
    }
    double total = 0.0;
    for (double v : speeds_) total += v;
    drive_length_ = total;
  }

  // Integrates the ego drive once the ego lane is known (lane keeping for sequences).
  void integrateEgo(double lane_x) {
    const double pitch0 = 0.8 * rng_.normal() * kDeg, roll0 = 0.4 * rng_.normal() * kDeg;
    const double p_amp = rng_.uniform(0.05, 0.3) * kDeg, r_amp = rng_.uniform(0.05, 0.2) * kDeg;
    const double p_per = rng_.uniform(6.0, 20.0), r_per = rng_.uniform(8.0, 25.0);
    const double p_ph = rng_.uniform(0.0, 2 * kPi), r_ph = rng_.uniform(0.0, 2 * kPi);
    double x = lane_x + 0.25 * rng_.normal(), z = 0.0, heading = heading0_;
    for (int i = 0; i < frames_; ++i) {
      double pitch, roll, bounce;
      if (frames_ == 2) {
        pitch = pitch0 + (i == 1 ? std::clamp(0.15 * rng_.normal(), -0.5, 0.5) * kDeg : 0.0);
        roll = roll0 + (i == 1 ? std::clamp(0.1 * rng_.normal(), -0.3, 0.3) * kDeg : 0.0);
        bounce = i == 1 ? 0.01 * rng_.normal() : 0.0;
      } else {
        pitch = pitch0 + p_amp * std::sin(2 * kPi * i / p_per + p_ph);
        roll = roll0 + r_amp * std::sin(2 * kPi * i / r_per + r_ph);
        bounce = 0.01 * std::sin(2 * kPi * i / 7.0 + p_ph);
      }
      scene_.camera_poses.push_back(cameraPose(x, -(height_ + bounce), z, heading, pitch, roll));
      if (i + 1 == frames_) break;
      double yaw;
      if (frames_ == 2) {
        yaw = yaw_rates_[0];
      } else {
        // Lane keeping: steer back to the lane centre, at most 3 deg per frame.
        const double v = std::max(speeds_[i], 0.05);
        const double want = std::atan2(lane_x - x, 12.0 * std::max(v, 0.3));
        yaw = std::clamp(0.25 * (want - heading) + 0.1 * rng_.normal() * kDeg, -3 * kDeg, 3 * kDeg);
      }
      const double mid = heading + 0.5 * yaw;
      x += speeds_[i] * std::sin(mid);
      z += speeds_[i] * std::cos(mid);
      heading += yaw;
    }
  }

  // ---------------------------------------------------------------- street layout
  void sampleStreet() {
    Street& s = street_;
    s.lane_w = uni(3.0, 3.6);
    const double r = rng_.uniform();
    int fwd = 1, back = 1;
    if (r < 0.15)
      fwd = 1, back = 0;  // one-way residential
    else if (r < 0.3)
      fwd = 2, back = 0;  // one-way
    else if (r < 0.75)
      fwd = 1, back = 1;  // the common two-way street
    else
      fwd = 2, back = rng_.chance(0.7) ? 2 : 1;
    for (int i = 0; i < fwd; ++i) s.fwd_lanes.push_back((i + 0.5f) * s.lane_w);
    for (int i = 0; i < back; ++i) s.back_lanes.push_back(-(i + 0.5f) * s.lane_w);
    s.park_right = rng_.chance(0.65);
    s.park_left = rng_.chance(back > 0 ? 0.55 : 0.4);
    const float park_w = uni(2.0, 2.4);
    float right = fwd * s.lane_w, left = -back * s.lane_w;
    if (s.park_right) s.park_right_x = right + 0.5f * park_w, right += park_w;
    if (s.park_left) s.park_left_x = left - 0.5f * park_w, left -= park_w;
    right += uni(0.0, 0.4);
    left -= uni(0.0, 0.4);
    s.left = left, s.right = right;
    s.curb_h = uni(0.1, 0.18);
    s.curb_w = uni(0.15, 0.3);
    s.walk_left = uni(1.5, 4.5);
    s.walk_right = uni(1.5, 4.5);
    s.z_begin = -25.f;
    s.z_end = static_cast<float>(drive_length_) + uni(110.0, 230.0);
    // Junctions ahead: for a pair one at most, for a drive every 60-160 m.
    s.cross_half_road = uni(3.5, 6.5);
    float z = frames_ == 2 ? uni(10.0, 70.0) : uni(25.0, 90.0);
    const double p_cross = frames_ == 2 ? 0.5 : 1.0;
    while (z + 2 * s.cross_half_road < s.z_end - 40.f && rng_.chance(p_cross)) {
      CrossStreet c;
      c.z0 = z;
      c.z1 = z + 2.f * s.cross_half_road;
      c.crosswalk = rng_.chance(0.6);
      s.cross.push_back(c);
      if (frames_ == 2) break;
      z = c.z1 + uni(60.0, 160.0);
    }
    // Ego lane: usually the rightmost, sometimes the left one of two.
    const int lane = (fwd == 2 && rng_.chance(0.35)) ? 1 : 0;
    ego_lane_x_ = s.fwd_lanes[fwd - 1 - lane];
    integrateEgo(ego_lane_x_);
  }

  void buildRoadSurface() {
    RoadLayout& road = scene_.road;
    const Street& s = street_;
    road.left = s.left;
    road.right = s.right;
    road.seed = seed32();
    road.wear = uni(0.1, 1.0);
    road.asphalt = Vec3(0.085f, 0.085f, 0.09f) * uni(0.75, 1.35);
    road.line_width = uni(0.1, 0.16);
    road.dash_length = uni(2.5, 4.0);
    road.dash_period = road.dash_length * uni(2.0, 4.0);
    for (size_t i = 1; i < s.fwd_lanes.size(); ++i) road.dashed_lines.push_back(i * s.lane_w);
    for (size_t i = 1; i < s.back_lanes.size(); ++i) road.dashed_lines.push_back(-(i * s.lane_w));
    if (!s.back_lanes.empty()) {
      const double r = rng_.uniform();
      if (r < 0.4)
        road.dashed_lines.push_back(0.f);
      else if (r < 0.7)
        road.solid_lines.push_back(0.f);
      // else: no centre line (residential streets)
    }
    if (rng_.chance(0.35)) {  // edge lines next to the parking lanes / curbs
      road.solid_lines.push_back(s.fwd_lanes.back() + 0.5f * s.lane_w - 0.1f);
      road.solid_lines.push_back(
          (s.back_lanes.empty() ? 0.f : s.back_lanes.back() - 0.5f * s.lane_w) + 0.1f);
    }
    road.cross_streets = s.cross;
    // Curbs and sidewalks, cut at the junctions (with curbs turning the corners).
    Material curb;
    curb.kind = MaterialKind::kCurb;
    curb.color = Vec3(0.32f, 0.32f, 0.31f) * uni(0.8, 1.2);
    curb.scale = uni(0.8, 1.2);
    const int curb_m = addMaterial(curb);
    for (int side : {-1, 1}) {
      const float edge = side > 0 ? s.right : s.left;
      const float walk = side > 0 ? s.walk_right : s.walk_left;
      Material pave;
      pave.kind = MaterialKind::kPavement;
      pave.color = pick({Vec3(0.3f, 0.3f, 0.29f), Vec3(0.34f, 0.29f, 0.25f),
                         Vec3(0.25f, 0.25f, 0.26f), Vec3(0.38f, 0.36f, 0.33f)}) *
                   uni(0.8, 1.15);
      pave.color2 = Vec3(0.3f, 0.3f, 0.3f);
      pave.scale = uni(0.25, 0.6);
      const float inner = edge + side * s.curb_w, outer = inner + side * walk;
      pave.band0 = std::min(inner, outer);
      pave.band1 = std::max(inner, outer);
      const int pave_m = addMaterial(pave);
      const float far = edge + side * 120.f;
      for (const auto& piece : outsideCross(s.z_begin, s.z_end + 200.f, 0.f)) {
        box(0, curb_m, Vec3(edge, -s.curb_h, piece.first),
            Vec3(edge + side * s.curb_w, 0.f, piece.second));
        box(0, pave_m, Vec3(edge + side * s.curb_w, -s.curb_h, piece.first),
            Vec3(far, 0.f, piece.second));
      }
      for (const CrossStreet& c : s.cross) {
        box(0, curb_m, Vec3(edge + side * s.curb_w, -s.curb_h, c.z0 - s.curb_w),
            Vec3(far, 0.f, c.z0));
        box(0, curb_m, Vec3(edge + side * s.curb_w, -s.curb_h, c.z1),
            Vec3(far, 0.f, c.z1 + s.curb_w));
      }
    }
    // Far verges of the crossing streets (their sidewalks) are part of the boxes above; the
    // ground between is asphalt (RoadLayout::cross_streets).
  }

  // ---------------------------------------------------------------- materials
  Material facadeMaterial(SideStyle style, bool windows) {
    Material m;
    m.kind = MaterialKind::kFacade;
    const double r = rng_.uniform();
    const bool photos = options_.photo_count > 0;
    if (photos && r < 0.15) {
      m.pattern = WallPattern::kPhoto;
      m.photo = rng_.integer(0, options_.photo_count - 1);
      m.scale = uni(3.0, 12.0);
      m.noise = 0.1f;
    } else if (r < 0.45) {
      m.pattern = WallPattern::kPlain;  // plaster: nearly texture-less on purpose
      m.color = pick({Vec3(0.55f, 0.52f, 0.45f), Vec3(0.6f, 0.58f, 0.55f), Vec3(0.5f, 0.42f, 0.3f),
                      Vec3(0.55f, 0.45f, 0.4f), Vec3(0.4f, 0.4f, 0.4f), Vec3(0.45f, 0.5f, 0.45f),
                      Vec3(0.62f, 0.55f, 0.35f)});
      m.noise = rng_.chance(0.5) ? uni(0.01, 0.04) : uni(0.05, 0.15);
    } else if (r < 0.65) {
      m.pattern = WallPattern::kBrick;
      m.color = pick({Vec3(0.35f, 0.12f, 0.07f), Vec3(0.42f, 0.2f, 0.12f), Vec3(0.3f, 0.18f, 0.13f),
                      Vec3(0.5f, 0.4f, 0.3f)});
      m.color2 = Vec3(0.45f, 0.43f, 0.4f);
      m.scale = uni(0.22, 0.3);
      m.noise = uni(0.05, 0.2);
    } else if (r < 0.82) {
      m.pattern = WallPattern::kPanels;
      m.color = Vec3(0.4f, 0.4f, 0.38f) * uni(0.6, 1.3);
      m.color2 = m.color * 0.5f;
      m.scale = uni(1.2, 3.5);
      m.noise = uni(0.05, 0.25);
    } else if (r < 0.93 || style != SideStyle::kCity) {
      m.pattern = WallPattern::kStone;
      m.color =
          pick({Vec3(0.45f, 0.42f, 0.36f), Vec3(0.35f, 0.34f, 0.33f), Vec3(0.5f, 0.45f, 0.4f)});
      m.color2 = m.color * 0.6f;
      m.scale = uni(0.5, 1.2);
      m.noise = uni(0.05, 0.15);
    } else {
      m.pattern = WallPattern::kGlass;
      m.color = pick({Vec3(0.3f, 0.4f, 0.45f), Vec3(0.25f, 0.3f, 0.25f), Vec3(0.3f, 0.3f, 0.32f)});
      m.color2 = Vec3(0.2f, 0.2f, 0.22f);
      m.scale = uni(1.2, 2.0);
      windows = false;
    }
    m.color = jitter(m.color, 0.08f);
    if (windows && rng_.chance(0.85)) {
      m.win_dx = uni(2.2, 4.0);
      m.win_dy = uni(2.8, 3.4);
      m.win_w = std::min(uni(0.8, 1.7), m.win_dx - 0.5f);
      m.win_h = std::min(uni(1.1, 1.7), m.win_dy - 0.6f);
      m.win_y0 = uni(0.6, 1.3);
      if (m.pattern != WallPattern::kPhoto)
        m.color2 = rng_.chance(0.6) ? Vec3(0.6f, 0.6f, 0.58f) : Vec3(0.08f, 0.08f, 0.08f);
    }
    return m;
  }

  int foliageMaterial() {
    Material m;
    m.kind = MaterialKind::kFoliage;
    m.color = pick({Vec3(0.12f, 0.2f, 0.05f), Vec3(0.1f, 0.16f, 0.04f), Vec3(0.16f, 0.2f, 0.06f),
                    Vec3(0.2f, 0.18f, 0.05f)}) *
              uni(0.8, 1.2);
    m.color2 = m.color * 0.45f;
    return addMaterial(m);
  }

  // ---------------------------------------------------------------- one side of the street
  void buildSide(int side) {
    const Street& s = street_;
    const double r = rng_.uniform();
    const SideStyle style =
        r < 0.4 ? SideStyle::kCity : (r < 0.85 ? SideStyle::kResidential : SideStyle::kOpen);
    const float edge = side > 0 ? s.right : s.left;
    const float walk = side > 0 ? s.walk_right : s.walk_left;
    const float walk_outer = edge + side * (s.curb_w + walk);
    const float setback = style == SideStyle::kCity          ? uni(0.0, 1.0)
                          : style == SideStyle::kResidential ? uni(2.0, 8.0)
                                                             : uni(12.0, 40.0);
    buildFacades(side, style, walk_outer + side * setback);
    // A second row of taller buildings further back fills the gaps and the skyline.
    if (style != SideStyle::kOpen || rng_.chance(0.5))
      buildFacades(side, SideStyle::kCity, walk_outer + side * (setback + uni(20.0, 40.0)), true);
    if (style == SideStyle::kResidential && rng_.chance(0.6))
      buildHedges(side, walk_outer, setback);
    buildPoles(side, edge);
    if (style != SideStyle::kCity ? rng_.chance(0.7) : rng_.chance(0.35))
      buildTrees(side, edge + side * (s.curb_w + uni(0.7, std::max(0.9f, walk - 0.6f))));
    if (style != SideStyle::kCity) buildTrees(side, walk_outer + side * 0.5f * setback, 0.5);
  }

  void buildFacades(int side, SideStyle style, float front, bool back_row = false) {
    const Street& s = street_;
    float z = s.z_begin - uni(0.0, 10.0);
    const int cornice_m = addMaterial([&] {
      Material m;
      m.kind = MaterialKind::kFacade;
      m.color = Vec3(0.25f, 0.25f, 0.25f) * uni(0.5, 1.5);
      m.noise = 0.05f;
      return m;
    }());
    while (z < s.z_end + 30.f) {
      const float width = back_row                    ? uni(15.0, 45.0)
                          : style == SideStyle::kCity ? uni(8.0, 28.0)
                                                      : uni(6.0, 16.0);
      const float gap = back_row                                               ? uni(0.0, 10.0)
                        : rng_.chance(style == SideStyle::kCity ? 0.15 : 0.45) ? uni(1.5, 10.0)
                                                                               : 0.f;
      const float z0 = z, z1 = z + width;
      z = z1 + gap;
      if (inCross(z0, z1, 3.f)) continue;
      const float height = back_row                    ? uni(10.0, 30.0)
                           : style == SideStyle::kCity ? uni(8.0, 22.0)
                           : style == SideStyle::kOpen ? uni(3.5, 9.0)
                                                       : uni(4.0, 10.0);
      const float depth = uni(8.0, 18.0);
      const float jitter = style == SideStyle::kCity ? uni(0.0, 0.6) : uni(0.0, 3.0);
      const float x_front = front + side * jitter;
      const int mat = addMaterial(facadeMaterial(style, true));
      box(0, mat, Vec3(x_front, -height, z0), Vec3(x_front + side * depth, 0.f, z1));
      if (!back_row && rng_.chance(0.4)) {  // cornice
        box(0, cornice_m, Vec3(x_front - side * 0.3f, -height - 0.35f, z0 - 0.3f),
            Vec3(x_front + side * depth, -height + 0.1f, z1 + 0.3f));
      }
      if (!back_row && height > 5.f && rng_.chance(0.12)) {  // a billboard on the wall
        Material b;
        b.kind = MaterialKind::kBillboard;
        b.photo = options_.photo_count > 0 ? rng_.integer(0, options_.photo_count - 1) : -1;
        b.color = Vec3(0.5f, 0.5f, 0.5f);
        b.color2 = Vec3(0.05f, 0.05f, 0.05f);
        b.scale = uni(0.5, 1.5);
        const int bm = addMaterial(b);
        const float bw = std::min(width - 1.f, uni(3.0, 6.0)), bh = bw * uni(0.5, 0.75);
        const float bz = uni(z0 + 0.5, z1 - bw - 0.5),
                    by = uni(2.5, std::max(2.6f, height - bh - 1.f));
        box(0, bm, Vec3(x_front - side * 0.12f, -(by + bh), bz), Vec3(x_front, -by, bz + bw));
      }
    }
  }

  void buildHedges(int side, float walk_outer, float setback) {
    const Street& s = street_;
    const int m = foliageMaterial();
    Material wall = facadeMaterial(SideStyle::kResidential, false);
    const int wm = addMaterial(wall);
    const bool hedge = rng_.chance(0.6);
    const float h = hedge ? uni(0.8, 1.8) : uni(0.5, 1.3);
    const float thick = hedge ? uni(0.6, 1.0) : uni(0.2, 0.35);
    const float x0 = walk_outer + side * uni(0.0, std::max(0.1f, setback * 0.5f));
    for (const auto& piece : outsideCross(s.z_begin, s.z_end, 2.f)) {
      float z = piece.first;
      while (z < piece.second) {
        const float len = std::min(uni(5.0, 25.0), piece.second - z);
        if (len > 1.f && rng_.chance(0.75))
          box(0, hedge ? m : wm, Vec3(x0, -h, z), Vec3(x0 + side * thick, 0.f, z + len));
        z += len + uni(1.0, 4.0);
      }
    }
  }

  void buildPoles(int side, float edge) {
    const Street& s = street_;
    Material metal;
    metal.kind = MaterialKind::kMetal;
    metal.color = Vec3(0.25f, 0.26f, 0.27f) * uni(0.6, 1.5);
    metal.noise = 0.1f;
    const int mm = addMaterial(metal);
    const float x = edge + side * (s.curb_w + uni(0.35, 0.7));
    const float spacing = uni(18.0, 38.0);
    const float height = uni(5.5, 8.5);
    for (float z = s.z_begin + uni(0.0, spacing); z < s.z_end; z += spacing * uni(0.85, 1.15)) {
      if (inCross(z, z, 1.f)) continue;
      const float r = uni(0.07, 0.12);
      cylinder(0, mm, 1, Vec3(x, -0.5f * height, z), r, 0.5f * height);
      // The arm over the road and the lamp head.
      const float arm = uni(0.8, 2.0);
      box(0, mm, Vec3(x, -height - 0.06f, z - 0.05f),
          Vec3(x - side * arm, -height + 0.04f, z + 0.05f));
      box(0, mm, Vec3(x - side * (arm - 0.1f), -height + 0.02f, z - 0.2f),
          Vec3(x - side * (arm + 0.45f), -height + 0.18f, z + 0.2f));
    }
    // Traffic signs on thin posts.
    const int n_signs = rng_.integer(0, 3 + static_cast<int>(drive_length_ / 40.0));
    for (int i = 0; i < n_signs; ++i) {
      const float z =
          uni(s.z_begin + 10.0, std::min(s.z_end, 120.f + static_cast<float>(drive_length_)));
      if (inCross(z, z, 1.f)) continue;
      Material sign;
      sign.kind = MaterialKind::kSign;
      sign.color = pick({Vec3(0.02f, 0.1f, 0.45f), Vec3(0.5f, 0.03f, 0.03f),
                         Vec3(0.6f, 0.45f, 0.02f), Vec3(0.6f, 0.6f, 0.6f)});
      sign.color2 = rng_.chance(0.5) ? Vec3(0.6f, 0.6f, 0.6f) : Vec3(0.03f, 0.03f, 0.03f);
      const int sm = addMaterial(sign);
      const float px = edge + side * (s.curb_w + uni(0.3, 0.6));
      const float ph = uni(2.0, 2.8), size = uni(0.5, 0.8);
      cylinder(0, mm, 1, Vec3(px, -0.5f * ph, z), 0.035f, 0.5f * ph);
      box(0, sm, Vec3(px - 0.5f * size, -ph - size, z - 0.06f),
          Vec3(px + 0.5f * size, -ph, z - 0.03f));
    }
  }

  void buildTrees(int side, float x, double density = 1.0) {
    const Street& s = street_;
    Material bark;
    bark.kind = MaterialKind::kBark;
    bark.color = Vec3(0.12f, 0.09f, 0.06f) * uni(0.7, 1.4);
    const int bm = addMaterial(bark);
    const int fm = foliageMaterial();
    const float spacing = uni(6.0, 15.0) / static_cast<float>(density);
    for (float z = s.z_begin + uni(0.0, spacing); z < s.z_end; z += spacing * uni(0.7, 1.3)) {
      if (inCross(z - 2.f, z + 2.f, 1.f) || !rng_.chance(0.85)) continue;
      const float tx = x + uni(-0.3, 0.3) * side;
      const float trunk_h = uni(1.8, 3.5), tr = uni(0.1, 0.25);
      const float crown = uni(1.2, 3.0);
      cylinder(0, bm, 1, Vec3(tx, -0.5f * (trunk_h + crown), z), tr, 0.5f * (trunk_h + crown));
      const Vec3 c(tx, -(trunk_h + 0.7f * crown), z);
      sphere(0, fm, c, crown);
      const int extra = rng_.integer(0, 2);
      for (int k = 0; k < extra; ++k) {
        const float r2 = crown * uni(0.55, 0.8);
        sphere(0, fm,
               c + Vec3(uni(-0.7, 0.7) * crown, uni(-0.6, 0.1) * crown, uni(-0.7, 0.7) * crown),
               r2);
      }
    }
  }

  void buildBackdrop() {
    // Buildings across the far end of the street (a T-junction), so the view down the road ends
    // in a skyline rather than an empty plane.
    const Street& s = street_;
    const float z = s.z_end + uni(10.0, 40.0);
    for (float x = -140.f; x < 140.f;) {
      const float w = uni(10.0, 35.0);
      const int m = addMaterial(facadeMaterial(SideStyle::kCity, true));
      box(0, m, Vec3(x, -uni(8.0, 35.0), z + uni(0.0, 8.0)), Vec3(x + w, 0.f, z + 30.f));
      x += w;
    }
  }

  // ---------------------------------------------------------------- vehicles
  Vec3 paintColour() {
    const double r = rng_.uniform();
    Vec3 c;
    if (r < 0.22)
      c = Vec3(0.7f, 0.7f, 0.7f);  // white
    else if (r < 0.42)
      c = Vec3(0.4f, 0.41f, 0.43f);  // silver
    else if (r < 0.6)
      c = Vec3(0.03f, 0.03f, 0.035f);  // black
    else if (r < 0.72)
      c = Vec3(0.13f, 0.13f, 0.14f);  // grey
    else if (r < 0.8)
      c = Vec3(0.03f, 0.05f, 0.18f);  // dark blue
    else if (r < 0.87)
      c = Vec3(0.45f, 0.03f, 0.03f);  // red
    else if (r < 0.92)
      c = Vec3(0.05f, 0.14f, 0.4f);  // blue
    else if (r < 0.96)
      c = Vec3(0.04f, 0.12f, 0.06f);  // green
    else
      c = Vec3(0.6f, 0.45f, 0.06f);  // yellow
    return jitter(c, 0.1f);
  }

  // Adds a vehicle's primitives (in its own frame) and returns its object index.
  int addVehicle(const std::string& cls_hint = "") {
    SceneObject obj;
    obj.instance_id = static_cast<int>(scene_.objects.size());
    const double r = rng_.uniform();
    obj.cls = !cls_hint.empty() ? cls_hint : (r < 0.8 ? "car" : (r < 0.95 ? "van" : "truck"));
    const int oi = static_cast<int>(scene_.objects.size());
    Material body;
    body.kind = MaterialKind::kCarBody;
    body.color = paintColour();
    body.noise = uni(0.0, 0.05);
    const int bm = addMaterial(body);
    Material cabin = body;
    cabin.kind = MaterialKind::kCarCabin;
    cabin.seed = 0;
    cabin.color2 =
        pick({Vec3(0.6f, 0.65f, 0.7f), Vec3(0.5f, 0.6f, 0.55f), Vec3(0.4f, 0.42f, 0.45f)});
    const int cm = addMaterial(cabin);
    Material tyre;
    tyre.kind = MaterialKind::kTyre;
    const int tm = addMaterial(tyre);
    float L, W, clearance, body_h, cabin_h, cabin_l, cabin_off;
    if (obj.cls == "car") {
      L = uni(3.7, 4.9), W = uni(1.65, 1.88), clearance = uni(0.16, 0.28), body_h = uni(0.52, 0.7);
      cabin_h = uni(0.42, 0.58), cabin_l = L * uni(0.45, 0.6), cabin_off = -L * uni(0.02, 0.12);
    } else if (obj.cls == "van") {
      L = uni(4.6, 5.8), W = uni(1.85, 2.05), clearance = uni(0.2, 0.3), body_h = uni(0.7, 0.9);
      cabin_h = uni(0.9, 1.3), cabin_l = L * uni(0.72, 0.82), cabin_off = -L * uni(0.06, 0.1);
    } else {
      L = uni(6.5, 9.0), W = uni(2.3, 2.5), clearance = uni(0.35, 0.5), body_h = uni(0.9, 1.1);
      cabin_h = uni(0.8, 1.0), cabin_l = uni(1.7, 2.1), cabin_off = 0.5f * L - 0.5f * cabin_l;
    }
    const float body_top = clearance + body_h;
    box(oi, bm, Vec3(-0.5f * W, -body_top, -0.5f * L), Vec3(0.5f * W, -clearance, 0.5f * L));
    box(oi, cm, Vec3(-0.45f * W, -(body_top + cabin_h), cabin_off - 0.5f * cabin_l),
        Vec3(0.45f * W, -body_top, cabin_off + 0.5f * cabin_l));
    if (obj.cls == "truck") {  // cargo box behind the cab
      Material cargo = facadeMaterial(SideStyle::kCity, false);
      cargo.pattern = rng_.chance(0.5) ? WallPattern::kPlain : WallPattern::kPanels;
      if (cargo.pattern == WallPattern::kPanels) cargo.color2 = cargo.color * 0.7f;
      const int gm = addMaterial(cargo);
      const float cargo_top = body_top + uni(1.6, 2.4);
      box(oi, gm, Vec3(-0.5f * W, -cargo_top, -0.5f * L),
          Vec3(0.5f * W, -body_top + 0.05f, 0.5f * L - cabin_l - 0.2f));
    }
    const float wr = clearance + uni(0.1, 0.15);
    const float wz = 0.5f * L - std::min(uni(0.7, 0.95), 0.22f * L);
    for (float sx : {-1.f, 1.f})
      for (float sz : {-1.f, 1.f})
        cylinder(oi, tm, 0, Vec3(sx * (0.5f * W - 0.09f), -wr, sz * wz), wr, 0.11f);
    obj.half_length = 0.5f * L;
    obj.half_width = 0.5f * W;
    scene_.objects.push_back(obj);
    return oi;
  }

  // Poses of a vehicle driving with constant speed (m/frame) and yaw rate (rad/frame).
  // With turn_frames >= 0 the yaw rate applies only from frame turn_start for turn_frames frames.
  std::vector<RigidMotion> drive(double x, double z, double heading, double speed, double yaw_rate,
                                 double turn_start = 0.0, int turn_frames = -1) const {
    std::vector<RigidMotion> poses;
    for (int i = 0; i < frames_; ++i) {
      poses.emplace_back(rotationY(heading), Eigen::Vector3d(x, 0.0, z));
      const bool turning = turn_frames < 0 || (i >= turn_start && i < turn_start + turn_frames);
      const double yaw = turning ? yaw_rate : 0.0;
      const double mid = heading + 0.5 * yaw;
      x += speed * std::sin(mid);
      z += speed * std::cos(mid);
      heading += yaw;
    }
    return poses;
  }

  static bool rectanglesOverlap(const Eigen::Vector2d& ca, double ha, double la, double wa,
                                const Eigen::Vector2d& cb, double hb, double lb, double wb) {
    // Separating axis test for two rectangles in the x/z plane (heading = angle from +z).
    const Eigen::Vector2d axes[4] = {{std::sin(ha), std::cos(ha)},
                                     {std::cos(ha), -std::sin(ha)},
                                     {std::sin(hb), std::cos(hb)},
                                     {std::cos(hb), -std::sin(hb)}};
    const Eigen::Vector2d d = cb - ca;
    for (const auto& ax : axes) {
      auto extent = [&](double h, double l, double w) {
        const Eigen::Vector2d f(std::sin(h), std::cos(h)), s(std::cos(h), -std::sin(h));
        return l * std::abs(f.dot(ax)) + w * std::abs(s.dot(ax));
      };
      if (std::abs(d.dot(ax)) > extent(ha, la, wa) + extent(hb, lb, wb)) return false;
    }
    return true;
  }

  bool collides(const Footprint& f) const {
    const double margin = 0.4;
    for (const Footprint& o : footprints_)
      for (int i = 0; i < frames_; ++i)
        if (rectanglesOverlap(f.centre[i], f.heading[i], f.half_length + margin,
                              f.half_width + margin, o.centre[i], o.heading[i], o.half_length,
                              o.half_width))
          return true;
    return false;
  }

  // Places a vehicle with the given poses unless it collides with one placed before (or the ego
  // car); returns whether it was placed.
  bool place(std::vector<RigidMotion> poses, ObjectState state, const std::string& cls = "") {
    const size_t prims_before = scene_.primitives.size();
    const size_t mats_before = scene_.materials.size();
    const int oi = addVehicle(cls);
    SceneObject& obj = scene_.objects[oi];
    Footprint f;
    f.half_length = obj.half_length;
    f.half_width = obj.half_width;
    for (const RigidMotion& p : poses) {
      f.centre.emplace_back(p.t.x(), p.t.z());
      const Eigen::Vector3d fwd = p.R * Eigen::Vector3d::UnitZ();
      f.heading.push_back(std::atan2(fwd.x(), fwd.z()));
    }
    if (collides(f)) {
      scene_.objects.pop_back();
      scene_.primitives.resize(prims_before);
      scene_.materials.resize(mats_before);
      return false;
    }
    obj.poses = std::move(poses);
    obj.state = state;
    footprints_.push_back(f);
    return true;
  }

  void addEgoFootprint() {
    // The ego car around the camera (mounted on the roof, ~1 m behind the front).
    Footprint f;
    f.half_length = 2.4;
    f.half_width = 1.0;
    for (const RigidMotion& cam : scene_.camera_poses) {
      const Eigen::Vector3d fwd = cam.R * Eigen::Vector3d::UnitZ();
      const double h = std::atan2(fwd.x(), fwd.z());
      f.centre.emplace_back(cam.t.x() - 1.4 * std::sin(h), cam.t.z() - 1.4 * std::cos(h));
      f.heading.push_back(h);
    }
    footprints_.push_back(f);
  }

  void buildParkedCars() {
    addEgoFootprint();
    const Street& s = street_;
    const float z_max = std::min(s.z_end, static_cast<float>(drive_length_) + 110.f);
    for (int side : {-1, 1}) {
      const bool lane = side > 0 ? s.park_right : s.park_left;
      // Without a parking lane, cars park half on the sidewalk now and then.
      if (!lane && !rng_.chance(0.3)) continue;
      const float x = lane ? (side > 0 ? s.park_right_x : s.park_left_x)
                           : (side > 0 ? s.right : s.left) + side * 0.1f;
      const float occupancy = uni(0.5, 0.95);
      float z = s.z_begin + uni(0.0, 6.0);
      while (z < z_max) {
        const float len = uni(3.8, 5.2);
        if (!inCross(z - 3.f, z + len + 3.f, 2.f) && rng_.chance(occupancy)) {
          const double heading =
              (side < 0 && rng_.chance(0.3) ? kPi : 0.0) + rng_.uniform(-2.5, 2.5) * kDeg;
          place(drive(x + uni(-0.25, 0.25), z + 0.5f * len, heading, 0.0, 0.0),
                ObjectState::kParked);
        }
        z += len + (rng_.chance(0.2) ? uni(5.0, 15.0) : uni(0.6, 2.5));
      }
    }
  }

  void buildTraffic() {
    const Street& s = street_;
    const double ego_v = speeds_.empty() ? 1.0 : drive_length_ / speeds_.size();
    const float reach = static_cast<float>(drive_length_) + 90.f;
    // Ahead, same direction (KITTI's most common moving car): often one close in the ego lane.
    for (float lx : s.fwd_lanes) {
      const bool ego_lane = std::abs(lx - ego_lane_x_) < 0.5f * s.lane_w;
      int n = rng_.integer(0, 1 + static_cast<int>(drive_length_ / 60.0));
      if (ego_lane && rng_.chance(0.6)) ++n;
      for (int i = 0; i < n; ++i) {
        const double v = std::max(0.0, ego_v + 0.25 * rng_.normal());
        const double z = i == 0 ? uni(5.0, 35.0) : uni(6.0, 70.0 + drive_length_);
        place(drive(lx + 0.2 * rng_.normal(), z, 0.02 * rng_.normal(), v, 0.0),
              ObjectState::kMoving);
      }
    }
    // Oncoming: close ones pass at the left image edge with large flows.
    for (float lx : s.back_lanes) {
      const int n = rng_.integer(1, 3 + static_cast<int>(drive_length_ / 30.0));
      for (int i = 0; i < n; ++i) {
        const double v = rng_.uniform(0.4, 2.0);
        const double z = i == 0 ? uni(4.0, 30.0) : uni(3.0, reach + frames_ * v);
        place(drive(lx + 0.2 * rng_.normal(), z, kPi + 0.02 * rng_.normal(), v, 0.0),
              ObjectState::kMoving);
      }
    }
    // Crossing and turning at the junctions.
    for (const CrossStreet& c : s.cross) {
      const float lane_off = 0.5f * (c.z1 - c.z0) * 0.5f;
      const float mid = 0.5f * (c.z0 + c.z1);
      const int n = rng_.integer(0, 2 + frames_ / 40);
      for (int i = 0; i < n; ++i) {
        const int dir = rng_.chance(0.5) ? 1 : -1;  // +1: moving towards +x
        const double v = rng_.uniform(0.3, 1.5);
        const double t_cross = rng_.uniform(-3.0, frames_ + 3.0);  // frame it reaches x = 0
        const double x0 = -dir * v * t_cross + rng_.uniform(-8.0, 8.0);
        place(drive(x0, mid - dir * lane_off, dir * 0.5 * kPi, v, 0.0), ObjectState::kMoving);
      }
      if (rng_.chance(frames_ == 2 ? 0.5 : 0.8)) {
        // Turning: from the crossing street into the main road (or out of it).
        const int dir = rng_.chance(0.5) ? 1 : -1;
        const double yaw = dir * rng_.uniform(3.0, 9.0) * kDeg;
        const double v = rng_.uniform(0.3, 1.1);
        if (frames_ == 2) {
          const double heading = rng_.uniform(0.0, 2 * kPi);
          place(drive(rng_.uniform(s.left, s.right), rng_.uniform(c.z0, c.z1), heading, v, yaw),
                ObjectState::kMoving);
        } else {
          // Enters from the crossing street and turns a quarter circle into the main road.
          const int from = rng_.chance(0.5) ? 1 : -1;  // coming from +x or -x
          const double heading = -from * 0.5 * kPi;
          const int turn = static_cast<int>(std::ceil(0.5 * kPi / std::abs(yaw)));
          // It is 30 m out at frame `start` and begins the turn ~5 m from the main road's axis.
          const double start = rng_.uniform(0.0, std::max(1.0, frames_ - 10.0));
          place(drive(from * (30.0 + v * start), mid - from * lane_off, heading, v, yaw,
                      start + 25.0 / v, turn),
                ObjectState::kMoving);
        }
      }
    }
  }

  Rng rng_;
  SceneSamplerOptions options_;
  int frames_;
  Scene scene_;
  Street street_;
  double height_ = 1.65, heading0_ = 0.0, drive_length_ = 0.0, ego_lane_x_ = 0.0;
  std::vector<double> speeds_, yaw_rates_;
  std::vector<Footprint> footprints_;
};

}  // namespace

Scene sampleScene(uint64_t seed, const SceneSamplerOptions& options) {
  if (options.frames < 2) throw Error("sampleScene: a scene needs at least 2 frames");
  if (options.photo_count < 0) throw Error("sampleScene: negative photo count");
  return SceneBuilder(seed, options).build();
}

}  // namespace synthetic
}  // namespace semantic_flow
