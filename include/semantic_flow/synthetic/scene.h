#pragma once
// The analytic scene the synthetic generator ray-casts: a static background (road plane, curbs,
// sidewalks, buildings, poles, trees) and rigid vehicles, each a set of primitives in its own
// frame with a pose per frame.
//
// Coordinates. World: x right, y down, z forward along the main road, the road surface is the
// plane y = 0 (so heights above the road are negative y). Camera: x right, y down, z forward
// (OpenCV). An object's frame has the same axes for heading 0 (z = its forward direction), with
// its origin on the ground at its centre. Poses map local to world: X_world = pose.apply(X_local).
#include <cstdint>
#include <string>
#include <vector>

#include <Eigen/Core>

#include "semantic_flow/geometry/rigid_motion.h"

namespace semantic_flow {
namespace synthetic {

enum class Shape : uint8_t { kBox, kCylinder, kSphere };

// What a surface looks like; `Material` parameterises it. The ground plane always uses the
// scene's RoadLayout.
enum class MaterialKind : uint8_t {
  kPavement,   // sidewalk top: paving tiles inside [band0, band1] (world x), grass outside
  kCurb,       // curb stones with joints
  kGrass,      // verges, lawns
  kFacade,     // building / wall: `pattern` plus an optional window grid
  kRoof,       // flat roofs, gravel
  kMetal,      // poles, lamp arms
  kSign,       // a sign board: coloured face with a border
  kBark,       // tree trunks
  kFoliage,    // tree crowns, hedges
  kCarBody,    // paint, bumpers, lights, plate, seams
  kCarCabin,   // specular windows with pillars; roof in the paint colour
  kTyre,       // rubber with a rim on the caps
  kBillboard,  // a photo (or a procedural poster) on a board
};

enum class WallPattern : uint8_t { kPlain, kBrick, kPanels, kStone, kGlass, kPhoto };

struct Material {
  MaterialKind kind = MaterialKind::kFacade;
  WallPattern pattern = WallPattern::kPlain;
  Eigen::Vector3f color{0.5f, 0.5f, 0.5f};   // base albedo, linear RGB
  Eigen::Vector3f color2{0.2f, 0.2f, 0.2f};  // second colour: mortar, frames, glass tint, ...
  float scale = 1.f;   // pattern size in metres (brick length, tile size, photo tile width)
  float noise = 0.1f;  // relative albedo variation; ~0 gives a texture-less surface
  // Window grid (facades): horizontal and vertical spacing, window size, height of the first
  // sill; win_dx == 0 means no windows. For kPavement band0/band1 give the paved x range.
  float win_dx = 0.f, win_dy = 0.f, win_w = 0.f, win_h = 0.f, win_y0 = 0.f;
  float band0 = 0.f, band1 = 0.f;
  int photo = -1;  // index into the PhotoTextureSet, -1 for none
  uint32_t seed = 0;
};

struct Primitive {
  Shape shape = Shape::kBox;
  uint8_t axis = 1;  // cylinder axis in the object's frame (0 = x, 1 = y, 2 = z)
  int object = 0;    // index into Scene::objects (0 = static background)
  int material = 0;  // index into Scene::materials
  // The primitive's axis-aligned bounds in its object's frame. A cylinder fills the box along
  // its axis with radius half the box's extent across it; a sphere is inscribed in the box.
  Eigen::Vector3f lo = Eigen::Vector3f::Zero(), hi = Eigen::Vector3f::Zero();
};

enum class ObjectState : uint8_t { kStatic, kParked, kMoving };

struct SceneObject {
  int instance_id = 0;             // 0 for the background; vehicles: stable ids > 0
  std::string cls = "background";  // "background", "car", "van", "truck"
  ObjectState state = ObjectState::kStatic;
  std::vector<RigidMotion> poses;  // object-to-world, one per frame
  // Footprint for placement and collision tests: half length (z) and half width (x).
  float half_length = 0.f, half_width = 0.f;
};

// A street crossing the main road at z in [z0, z1] (the whole x range outside the main road).
struct CrossStreet {
  float z0 = 0.f, z1 = 0.f;
  bool crosswalk = true;
};

// The markings and extent of the main road on the ground plane y = 0.
struct RoadLayout {
  float left = -6.f, right = 6.f;   // curb lines (x)
  std::vector<float> dashed_lines;  // x of dashed lane separators
  std::vector<float> solid_lines;   // x of solid lines
  float line_width = 0.12f;
  float dash_length = 3.f, dash_period = 9.f;
  std::vector<CrossStreet> cross_streets;
  Eigen::Vector3f asphalt{0.09f, 0.09f, 0.095f};
  float wear = 0.5f;  // 0 = fresh, 1 = patched and worn
  uint32_t seed = 1;
};

struct Lighting {
  Eigen::Vector3f sun_dir{0.3f, -0.8f, 0.5f};  // world, unit, towards the sun (y < 0: above)
  Eigen::Vector3f sun{2.6f, 2.45f, 2.2f};      // irradiance of a surface facing the sun
  Eigen::Vector3f ambient{0.45f, 0.5f, 0.6f};  // sky light on an upward-facing surface
  Eigen::Vector3f sky_zenith{0.35f, 0.55f, 1.1f};
  Eigen::Vector3f sky_horizon{1.3f, 1.35f, 1.4f};
  float clouds = 0.3f;  // cloud cover 0..1
  uint32_t seed = 7;
};

struct Scene {
  uint64_t seed = 0;
  std::vector<Material> materials;
  std::vector<Primitive> primitives;
  std::vector<SceneObject> objects;       // [0] is the static background
  std::vector<RigidMotion> camera_poses;  // camera-to-world, one per frame
  RoadLayout road;
  Lighting light;

  int frameCount() const { return static_cast<int>(camera_poses.size()); }
  // The ego motion from frame a to frame b as X_cam_b = M * X_cam_a.
  RigidMotion cameraMotion(int a, int b) const;
  // An object's apparent rigid motion in camera coordinates from frame a to frame b
  // (X_cam_b = M * X_cam_a for points of the object); the ego motion for the background.
  RigidMotion apparentMotion(int object, int a, int b) const;
  // Throws semantic_flow::Error when indices or pose counts are inconsistent.
  void validate() const;
};

}  // namespace synthetic
}  // namespace semantic_flow
