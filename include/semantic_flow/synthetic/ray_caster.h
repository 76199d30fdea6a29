#pragma once
// Ray casting of a synthetic Scene at one frame: exact hits for ground truth and an antialiased
// radiance image.
//
// Rays go through continuous pixel coordinates (OpenCV convention: pixel (x, y) covers
// [x - 0.5, x + 0.5] x [y - 0.5, y + 0.5], its centre is (x, y)); a ray's parameter is the camera
// z of the point it reaches, so `RayHit::t` is directly the depth. Primitives are culled per
// 16x16-pixel tile by their conservative screen bounds and tested in order of their nearest
// depth, stopping as soon as no later one can be closer. Sun shadows are traced through a
// ground-plane grid.
#include <vector>

#include <Eigen/Core>
#include <opencv2/core.hpp>

#include "semantic_flow/synthetic/photo_textures.h"
#include "semantic_flow/synthetic/scene.h"

namespace semantic_flow {
namespace synthetic {

struct RayHit {
  static constexpr int kSky = -1;
  static constexpr int kGround = -2;
  int primitive = kSky;  // index into Scene::primitives, kGround, or kSky
  int object = -1;       // index into Scene::objects (0 = background), -1 for the sky
  float t = 0.f;         // camera z of the hit (0 for the sky)
  bool sky() const { return primitive == kSky; }
};

struct RenderSettings {
  bool antialias = true;  // 4 extra rotated-grid samples on pixels at geometric/shadow edges
  bool shadows = true;    // sun shadows
};

struct RenderedFrame {
  cv::Mat radiance;  // CV_32FC3, linear RGB (not yet exposed / tone-mapped)
  cv::Mat object;    // CV_16S, object index of the pixel-centre ray, -1 for the sky
  cv::Mat depth;     // CV_32F, camera z of the pixel-centre hit, 0 for the sky
  cv::Mat specular;  // CV_8U, 255 where the surface is mirror-like (glass, view-dependent)
};

class FrameRenderer {
 public:
  // The scene must outlive the renderer (it keeps references). K: zero skew, K(2,:) = (0,0,1).
  FrameRenderer(const Scene& scene, int frame, const Eigen::Matrix3d& K, cv::Size size,
                const PhotoTextureSet* photos = nullptr);

  // Nearest hit along the ray through pixel coordinates (u, v).
  RayHit cast(double u, double v) const;
  RenderedFrame render(const RenderSettings& settings = RenderSettings()) const;

  int frame() const { return frame_; }
  cv::Size size() const { return size_; }

 private:
  struct ObjectXf {
    Eigen::Matrix3f R_lc;  // camera -> local rotation
    Eigen::Vector3f o_l;   // camera centre in local coordinates
    Eigen::Matrix3f R_wl;  // local -> world rotation (normals)
    Eigen::Matrix3f R_lw;  // world -> local
    Eigen::Vector3f t_lw;
  };
  struct Sample {
    Eigen::Vector3f radiance;
    RayHit hit;
    bool lit = false;
    float mirror = 0.f;  // weight of the view-dependent reflection
  };

  Eigen::Vector3f rayDirection(double u, double v) const;  // camera frame, z = 1
  RayHit castDir(const Eigen::Vector3f& d, float u, float v) const;
  Sample shadeRay(double u, double v, float footprint_scale, bool shadows) const;
  // 1 when the ray from p_world in direction dir (unit, rising: dir.y < 0) reaches max_t (or
  // clears the scene) without a hit, else 0.
  float visibility(const Eigen::Vector3f& p_world, const Eigen::Vector3f& dir, float max_t) const;
  void buildTiles();
  void buildShadowGrid();

  const Scene& scene_;
  const PhotoTextureSet* photos_;
  int frame_;
  cv::Size size_;
  Eigen::Matrix3f Kinv_;
  float focal_;
  Eigen::Matrix3f R_wc_;  // camera -> world
  Eigen::Vector3f t_wc_;
  std::vector<ObjectXf> objects_;

  // Tiles: CSR lists of primitives sorted by their nearest camera z, with their screen bounds
  // (a ray outside them cannot hit the primitive: a cheap test before the exact one).
  static constexpr int kTile = 16;
  struct TileEntry {
    float zmin;
    float u0, v0, u1, v1;
    int primitive;
  };
  int tiles_x_ = 0, tiles_y_ = 0;
  std::vector<int> tile_start_;
  std::vector<TileEntry> tile_entries_;

  // Shadow grid over world x/z: CSR lists of primitives whose world bounds touch a cell.
  float grid_x0_ = 0.f, grid_z0_ = 0.f, grid_cell_ = 4.f, scene_top_ = 0.f;
  int grid_nx_ = 0, grid_nz_ = 0;
  struct GridEntry {
    int primitive;
    float top;  // world y of the primitive's highest point (y is down)
  };
  std::vector<int> grid_start_;
  std::vector<GridEntry> grid_entries_;
};

}  // namespace synthetic
}  // namespace semantic_flow
