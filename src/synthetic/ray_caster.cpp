#include "semantic_flow/synthetic/ray_caster.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <utility>

#include "semantic_flow/error.h"
#include "semantic_flow/synthetic/shading.h"

namespace semantic_flow {
namespace synthetic {

namespace {

using Vec3 = Eigen::Vector3f;
constexpr float kInf = std::numeric_limits<float>::infinity();
constexpr float kNear = 0.05f;  // metres; nothing of the scene is closer to the camera

// 3x3 * 3 product written out: the hot loops call it per ray and primitive, and GCC at -O2 does
// not inline Eigen's generic product there.
inline Vec3 mul(const Eigen::Matrix3f& m, const Vec3& v) {
  return Vec3(m(0, 0) * v.x() + m(0, 1) * v.y() + m(0, 2) * v.z(),
              m(1, 0) * v.x() + m(1, 1) * v.y() + m(1, 2) * v.z(),
              m(2, 0) * v.x() + m(2, 1) * v.y() + m(2, 2) * v.z());
}

// Nearest t in (tmin, tmax) where the ray o + t d meets the primitive (local frame); kInf if
// none. For a ray starting inside a primitive the exit point counts.
float intersectBox(const Vec3& lo, const Vec3& hi, const Vec3& o, const Vec3& d, float tmin,
                   float tmax) {
  float tn = -kInf, tf = kInf;
  for (int a = 0; a < 3; ++a) {
    if (std::abs(d[a]) < 1e-12f) {
      if (o[a] < lo[a] || o[a] > hi[a]) return kInf;
      continue;
    }
    const float inv = 1.f / d[a];
    float t0 = (lo[a] - o[a]) * inv, t1 = (hi[a] - o[a]) * inv;
    if (t0 > t1) std::swap(t0, t1);
    tn = std::max(tn, t0);
    tf = std::min(tf, t1);
    if (tn > tf) return kInf;
  }
  const float t = tn > tmin ? tn : tf;
  return (t > tmin && t < tmax) ? t : kInf;
}

float intersectCylinder(const Primitive& p, const Vec3& o, const Vec3& d, float tmin, float tmax) {
  const int a = p.axis, b = (a + 1) % 3, c = (a + 2) % 3;
  const float cb = 0.5f * (p.lo[b] + p.hi[b]), cc = 0.5f * (p.lo[c] + p.hi[c]);
  const float r = 0.5f * (p.hi[b] - p.lo[b]);
  float best = kInf;
  // Lateral surface.
  const float ob = o[b] - cb, oc = o[c] - cc;
  const float A = d[b] * d[b] + d[c] * d[c];
  if (A > 1e-12f) {
    const float B = ob * d[b] + oc * d[c];
    const float C = ob * ob + oc * oc - r * r;
    const float disc = B * B - A * C;
    if (disc >= 0.f) {
      const float sq = std::sqrt(disc);
      for (float t : {(-B - sq) / A, (-B + sq) / A}) {
        if (t <= tmin || t >= tmax || t >= best) continue;
        const float h = o[a] + t * d[a];
        if (h >= p.lo[a] && h <= p.hi[a]) best = t;
      }
    }
  }
  // Caps.
  if (std::abs(d[a]) > 1e-12f) {
    for (float plane : {p.lo[a], p.hi[a]}) {
      const float t = (plane - o[a]) / d[a];
      if (t <= tmin || t >= tmax || t >= best) continue;
      const float u = ob + t * d[b], v = oc + t * d[c];
      if (u * u + v * v <= r * r) best = t;
    }
  }
  return best;
}

float intersectSphere(const Primitive& p, const Vec3& o, const Vec3& d, float tmin, float tmax) {
  const Vec3 c = 0.5f * (p.lo + p.hi);
  const float r = 0.5f * (p.hi.x() - p.lo.x());
  const Vec3 oc = o - c;
  const float A = d.squaredNorm(), B = oc.dot(d), C = oc.squaredNorm() - r * r;
  const float disc = B * B - A * C;
  if (disc < 0.f) return kInf;
  const float sq = std::sqrt(disc);
  float t = (-B - sq) / A;
  if (t <= tmin) t = (-B + sq) / A;
  return (t > tmin && t < tmax) ? t : kInf;
}

float intersect(const Primitive& p, const Vec3& o, const Vec3& d, float tmin, float tmax) {
  switch (p.shape) {
    case Shape::kBox:
      return intersectBox(p.lo, p.hi, o, d, tmin, tmax);
    case Shape::kCylinder:
      return intersectCylinder(p, o, d, tmin, tmax);
    case Shape::kSphere:
      return intersectSphere(p, o, d, tmin, tmax);
  }
  return kInf;
}

// Outward unit normal of the primitive at a surface point (local frame).
Vec3 normalAt(const Primitive& p, const Vec3& x) {
  switch (p.shape) {
    case Shape::kBox: {
      int best_axis = 0;
      float best = kInf, sign = 1.f;
      for (int a = 0; a < 3; ++a) {
        const float dl = std::abs(x[a] - p.lo[a]), dh = std::abs(x[a] - p.hi[a]);
        if (dl < best) best = dl, best_axis = a, sign = -1.f;
        if (dh < best) best = dh, best_axis = a, sign = 1.f;
      }
      Vec3 n = Vec3::Zero();
      n[best_axis] = sign;
      return n;
    }
    case Shape::kCylinder: {
      const int a = p.axis, b = (a + 1) % 3, c = (a + 2) % 3;
      const float cb = 0.5f * (p.lo[b] + p.hi[b]), cc = 0.5f * (p.lo[c] + p.hi[c]);
      const float r = 0.5f * (p.hi[b] - p.lo[b]);
      const float u = x[b] - cb, v = x[c] - cc;
      const float radial = std::sqrt(u * u + v * v);
      const float dcap = std::min(std::abs(x[a] - p.lo[a]), std::abs(x[a] - p.hi[a]));
      Vec3 n = Vec3::Zero();
      if (dcap < std::abs(radial - r)) {
        n[a] = std::abs(x[a] - p.lo[a]) < std::abs(x[a] - p.hi[a]) ? -1.f : 1.f;
      } else if (radial > 0.f) {
        n[b] = u / radial;
        n[c] = v / radial;
      } else {
        n[b] = 1.f;
      }
      return n;
    }
    case Shape::kSphere:
      return (x - 0.5f * (p.lo + p.hi)).normalized();
  }
  return Vec3::UnitY();
}

}  // namespace

FrameRenderer::FrameRenderer(const Scene& scene, int frame, const Eigen::Matrix3d& K, cv::Size size,
                             const PhotoTextureSet* photos)
    : scene_(scene), photos_(photos), frame_(frame), size_(size) {
  if (frame < 0 || frame >= scene.frameCount())
    throw Error("FrameRenderer: frame " + std::to_string(frame) + " outside the scene's " +
                std::to_string(scene.frameCount()) + " frames");
  if (size.width < 8 || size.height < 8) throw Error("FrameRenderer: image size too small");
  if (std::abs(K(0, 1)) > 1e-12 || K(2, 0) != 0.0 || K(2, 1) != 0.0 || K(2, 2) != 1.0)
    throw Error("FrameRenderer: K must have zero skew and last row (0, 0, 1)");
  Kinv_ = K.inverse().cast<float>();
  focal_ = static_cast<float>(0.5 * (K(0, 0) + K(1, 1)));
  const RigidMotion& cam = scene.camera_poses[frame];
  R_wc_ = cam.R.cast<float>();
  t_wc_ = cam.t.cast<float>();
  if (t_wc_.y() >= 0.f) throw Error("FrameRenderer: the camera must be above the road (y < 0)");
  const RigidMotion world_to_cam = cam.inverse();
  for (const SceneObject& o : scene.objects) {
    const RigidMotion& P = o.poses.at(frame);
    const RigidMotion cam_from_local = world_to_cam * P;
    ObjectXf x;
    x.R_lc = cam_from_local.R.transpose().cast<float>();
    x.o_l = (-(cam_from_local.R.transpose() * cam_from_local.t)).cast<float>();
    x.R_wl = P.R.cast<float>();
    x.R_lw = P.R.transpose().cast<float>();
    x.t_lw = (-(P.R.transpose() * P.t)).cast<float>();
    objects_.push_back(x);
  }
  buildTiles();
  buildShadowGrid();
}

void FrameRenderer::buildTiles() {
  tiles_x_ = (size_.width + kTile - 1) / kTile;
  tiles_y_ = (size_.height + kTile - 1) / kTile;
  const Eigen::Matrix3f K = Kinv_.inverse();
  std::vector<std::vector<TileEntry>> lists(static_cast<size_t>(tiles_x_ * tiles_y_));
  for (int i = 0; i < static_cast<int>(scene_.primitives.size()); ++i) {
    const Primitive& p = scene_.primitives[i];
    const ObjectXf& ox = objects_[p.object];
    const Eigen::Matrix3f R_cl = ox.R_lc.transpose();
    const Vec3 t_cl = -(R_cl * ox.o_l);
    Vec3 c[8];
    for (int k = 0; k < 8; ++k) {
      const Vec3 local((k & 1) ? p.hi.x() : p.lo.x(), (k & 2) ? p.hi.y() : p.lo.y(),
                       (k & 4) ? p.hi.z() : p.lo.z());
      c[k] = R_cl * local + t_cl;
    }
    // Clip the box (a convex polytope) against z = kNear: its visible part's vertices are the
    // corners in front plus the edge crossings of the plane.
    float u0 = kInf, v0 = kInf, u1 = -kInf, v1 = -kInf, zmin = kInf;
    auto add = [&](const Vec3& X) {
      const float u = K(0, 0) * X.x() / X.z() + K(0, 2), v = K(1, 1) * X.y() / X.z() + K(1, 2);
      u0 = std::min(u0, u), u1 = std::max(u1, u), v0 = std::min(v0, v), v1 = std::max(v1, v);
      zmin = std::min(zmin, X.z());
    };
    for (int k = 0; k < 8; ++k)
      if (c[k].z() >= kNear) add(c[k]);
    for (int k = 0; k < 8; ++k)
      for (int bit : {1, 2, 4}) {
        const int j = k | bit;
        if (j == k) continue;
        const float za = c[k].z(), zb = c[j].z();
        if ((za < kNear) != (zb < kNear)) {
          const float s = (kNear - za) / (zb - za);
          add(c[k] + s * (c[j] - c[k]));
        }
      }
    if (zmin == kInf) continue;  // entirely behind the camera
    // One pixel of margin: rays go anywhere inside a pixel (antialiasing, ground-truth checks).
    const float m = 1.5f;
    if (u1 < -m || v1 < -m || u0 > size_.width + m || v0 > size_.height + m) continue;
    const int tx0 = std::max(0, static_cast<int>(std::floor((u0 - m + 0.5f) / kTile)));
    const int ty0 = std::max(0, static_cast<int>(std::floor((v0 - m + 0.5f) / kTile)));
    const int tx1 = std::min(tiles_x_ - 1, static_cast<int>(std::floor((u1 + m + 0.5f) / kTile)));
    const int ty1 = std::min(tiles_y_ - 1, static_cast<int>(std::floor((v1 + m + 0.5f) / kTile)));
    for (int ty = ty0; ty <= ty1; ++ty)
      for (int tx = tx0; tx <= tx1; ++tx)
        lists[ty * tiles_x_ + tx].push_back(TileEntry{zmin, u0 - m, v0 - m, u1 + m, v1 + m, i});
  }
  tile_start_.assign(lists.size() + 1, 0);
  for (size_t k = 0; k < lists.size(); ++k)
    tile_start_[k + 1] = tile_start_[k] + static_cast<int>(lists[k].size());
  tile_entries_.resize(tile_start_.back());
  for (size_t k = 0; k < lists.size(); ++k) {
    std::sort(lists[k].begin(), lists[k].end(),
              [](const TileEntry& a, const TileEntry& b) { return a.zmin < b.zmin; });
    std::copy(lists[k].begin(), lists[k].end(), tile_entries_.begin() + tile_start_[k]);
  }
}

void FrameRenderer::buildShadowGrid() {
  // World bounds of every primitive at this frame, limited to the region the camera can see.
  struct Bounds {
    float x0, x1, z0, z1, top;
  };
  std::vector<Bounds> bounds(scene_.primitives.size());
  float gx0 = kInf, gx1 = -kInf, gz0 = kInf, gz1 = -kInf;
  scene_top_ = 0.f;
  for (size_t i = 0; i < scene_.primitives.size(); ++i) {
    const Primitive& p = scene_.primitives[i];
    const ObjectXf& ox = objects_[p.object];
    const Vec3 t_wl = -(ox.R_wl * ox.t_lw);
    Bounds b{kInf, -kInf, kInf, -kInf, kInf};
    for (int k = 0; k < 8; ++k) {
      const Vec3 local((k & 1) ? p.hi.x() : p.lo.x(), (k & 2) ? p.hi.y() : p.lo.y(),
                       (k & 4) ? p.hi.z() : p.lo.z());
      const Vec3 w = ox.R_wl * local + t_wl;
      b.x0 = std::min(b.x0, w.x()), b.x1 = std::max(b.x1, w.x());
      b.z0 = std::min(b.z0, w.z()), b.z1 = std::max(b.z1, w.z());
      b.top = std::min(b.top, w.y());
    }
    scene_top_ = std::min(scene_top_, b.top);
    bounds[i] = b;
    gx0 = std::min(gx0, b.x0), gx1 = std::max(gx1, b.x1);
    gz0 = std::min(gz0, b.z0), gz1 = std::max(gz1, b.z1);
  }
  const float reach = 300.f;
  gx0 = std::max(gx0, t_wc_.x() - reach), gx1 = std::min(gx1, t_wc_.x() + reach);
  gz0 = std::max(gz0, t_wc_.z() - reach), gz1 = std::min(gz1, t_wc_.z() + reach);
  if (!(gx0 < gx1 && gz0 < gz1)) {
    grid_nx_ = grid_nz_ = 0;
    return;
  }
  grid_x0_ = gx0, grid_z0_ = gz0;
  grid_nx_ = std::max(1, static_cast<int>(std::ceil((gx1 - gx0) / grid_cell_)));
  grid_nz_ = std::max(1, static_cast<int>(std::ceil((gz1 - gz0) / grid_cell_)));
  std::vector<int> counts(static_cast<size_t>(grid_nx_ * grid_nz_) + 1, 0);
  auto range = [&](const Bounds& b, int* ix0, int* ix1, int* iz0, int* iz1) {
    *ix0 = std::max(0, static_cast<int>(std::floor((b.x0 - grid_x0_) / grid_cell_)));
    *ix1 = std::min(grid_nx_ - 1, static_cast<int>(std::floor((b.x1 - grid_x0_) / grid_cell_)));
    *iz0 = std::max(0, static_cast<int>(std::floor((b.z0 - grid_z0_) / grid_cell_)));
    *iz1 = std::min(grid_nz_ - 1, static_cast<int>(std::floor((b.z1 - grid_z0_) / grid_cell_)));
  };
  for (int pass = 0; pass < 2; ++pass) {
    if (pass == 1) {
      grid_start_.assign(counts.size(), 0);
      for (size_t k = 0; k + 1 < counts.size(); ++k)
        grid_start_[k + 1] = grid_start_[k] + counts[k];
      grid_entries_.resize(grid_start_.back());
      std::fill(counts.begin(), counts.end(), 0);
    }
    for (size_t i = 0; i < bounds.size(); ++i) {
      int ix0, ix1, iz0, iz1;
      range(bounds[i], &ix0, &ix1, &iz0, &iz1);
      for (int iz = iz0; iz <= iz1; ++iz)
        for (int ix = ix0; ix <= ix1; ++ix) {
          const int cell = iz * grid_nx_ + ix;
          if (pass == 1)
            grid_entries_[grid_start_[cell] + counts[cell]] =
                GridEntry{static_cast<int>(i), bounds[i].top};
          ++counts[cell];
        }
    }
  }
}

float FrameRenderer::visibility(const Vec3& p, const Vec3& L, float max_t) const {
  if (L.y() >= 0.f || grid_nx_ == 0) return 1.f;
  // 2D DDA (Amanatides & Woo) over the grid cells the ray's ground trace crosses, until the ray
  // is above the tallest primitive.
  const float fx = (p.x() - grid_x0_) / grid_cell_, fz = (p.z() - grid_z0_) / grid_cell_;
  int ix = static_cast<int>(std::floor(fx)), iz = static_cast<int>(std::floor(fz));
  if (ix < 0 || iz < 0 || ix >= grid_nx_ || iz >= grid_nz_) return 1.f;
  const int step_x = L.x() > 0.f ? 1 : -1, step_z = L.z() > 0.f ? 1 : -1;
  const float dx = std::abs(L.x()) / grid_cell_, dz = std::abs(L.z()) / grid_cell_;
  const float delta_x = dx > 1e-9f ? 1.f / dx : kInf, delta_z = dz > 1e-9f ? 1.f / dz : kInf;
  float next_x = dx > 1e-9f ? ((step_x > 0 ? (ix + 1 - fx) : (fx - ix)) * delta_x) : kInf;
  float next_z = dz > 1e-9f ? ((step_z > 0 ? (iz + 1 - fz) : (fz - iz)) * delta_z) : kInf;
  // Up to where the ray passes the highest point (or max_t).
  const float t_end = std::min((scene_top_ - p.y()) / L.y(), max_t);
  float t_cell = 0.f;
  while (t_cell <= t_end) {
    const int cell = iz * grid_nx_ + ix;
    // Lowest point of the ray inside this cell (it rises): primitives whose top is below it
    // cannot be hit here.
    const float ray_low = p.y() + L.y() * t_cell;
    for (int k = grid_start_[cell]; k < grid_start_[cell + 1]; ++k) {
      if (grid_entries_[k].top > ray_low) continue;
      const Primitive& pr = scene_.primitives[grid_entries_[k].primitive];
      const ObjectXf& ox = objects_[pr.object];
      const Vec3 o = mul(ox.R_lw, p) + ox.t_lw, d = mul(ox.R_lw, L);
      if (intersect(pr, o, d, 1e-3f, max_t) < kInf) return 0.f;
    }
    if (next_x < next_z) {
      t_cell = next_x;
      next_x += delta_x;
      ix += step_x;
      if (ix < 0 || ix >= grid_nx_) break;
    } else {
      t_cell = next_z;
      next_z += delta_z;
      iz += step_z;
      if (iz < 0 || iz >= grid_nz_) break;
    }
  }
  return 1.f;
}

Vec3 FrameRenderer::rayDirection(double u, double v) const {
  const Vec3 x(static_cast<float>(u), static_cast<float>(v), 1.f);
  return mul(Kinv_, x);  // z == 1 for an upper-triangular K
}

RayHit FrameRenderer::castDir(const Vec3& d, float u, float v) const {
  RayHit best;
  float best_t = kInf;
  const float denom = R_wc_.row(1).dot(d);  // world y per unit of t
  if (denom > 1e-7f) {
    const float t = -t_wc_.y() / denom;
    if (t > kNear) {
      best_t = t;
      best.primitive = RayHit::kGround;
      best.object = 0;
    }
  }
  const int tx = std::clamp(static_cast<int>(std::floor((u + 0.5f) / kTile)), 0, tiles_x_ - 1);
  const int ty = std::clamp(static_cast<int>(std::floor((v + 0.5f) / kTile)), 0, tiles_y_ - 1);
  const int tile = ty * tiles_x_ + tx;
  // The local ray direction of the last object tested (tiles are dominated by the background).
  int cached_object = -1;
  Vec3 dl = Vec3::Zero();
  for (int k = tile_start_[tile]; k < tile_start_[tile + 1]; ++k) {
    const TileEntry& e = tile_entries_[k];
    if (e.zmin >= best_t) break;  // sorted: no later primitive can be nearer
    if (u < e.u0 || u > e.u1 || v < e.v0 || v > e.v1) continue;
    const Primitive& p = scene_.primitives[e.primitive];
    if (p.object != cached_object) {
      cached_object = p.object;
      dl = mul(objects_[p.object].R_lc, d);
    }
    const float t = intersect(p, objects_[p.object].o_l, dl, kNear, best_t);
    if (t < best_t) {
      best_t = t;
      best.primitive = e.primitive;
      best.object = p.object;
    }
  }
  if (!best.sky()) best.t = best_t;
  return best;
}

RayHit FrameRenderer::cast(double u, double v) const {
  return castDir(rayDirection(u, v), static_cast<float>(u), static_cast<float>(v));
}

FrameRenderer::Sample FrameRenderer::shadeRay(double u, double v, float footprint_scale,
                                              bool shadows) const {
  const Vec3 d = rayDirection(u, v);
  Sample out;
  out.hit = castDir(d, static_cast<float>(u), static_cast<float>(v));
  const Vec3 dw = mul(R_wc_, d);
  const float len = dw.norm();
  SurfaceSample s;
  s.view = dw / len;
  const Lighting& light = scene_.light;
  if (out.hit.sky()) {
    out.radiance = skyRadiance(light, s.view);
    return out;
  }
  const float t = out.hit.t;
  const Vec3 p_world = t_wc_ + t * dw;
  if (out.hit.primitive == RayHit::kGround) {
    s.p = p_world;
    s.n = Vec3(0.f, -1.f, 0.f);
    s.n_world = s.n;
  } else {
    const Primitive& p = scene_.primitives[out.hit.primitive];
    const ObjectXf& ox = objects_[p.object];
    const Vec3 dl = mul(ox.R_lc, d);
    s.primitive = &p;
    s.material = &scene_.materials[p.material];
    s.p = ox.o_l + t * dl;
    s.n = normalAt(p, s.p);
    if (s.n.dot(dl) > 0.f) s.n = -s.n;  // seen from inside (should not happen): face the ray
    s.n_world = mul(ox.R_wl, s.n);
  }
  // Pixel footprint on the surface: distance / focal, stretched at grazing angles (the geometric
  // mean of the two axes of the footprint ellipse, a compromise between blur and aliasing).
  const float cosv = std::max(std::abs(s.n_world.dot(s.view)), 0.02f);
  s.footprint = footprint_scale * t * len / focal_ / std::sqrt(cosv);
  const SurfaceLook look = surfaceLook(s, scene_, photos_);
  float vis = 1.f;
  if (s.n_world.dot(light.sun_dir) <= 0.f) {
    vis = 0.f;
  } else if (shadows) {
    vis = visibility(p_world + 0.01f * s.n_world, light.sun_dir, kInf);
  }
  out.lit = vis > 0.5f;
  // Ambient occlusion under cars, signs and canopies: whatever is less than 3 m straight above
  // an upward-facing surface blocks most of its sky light (grounds the vehicles).
  float sky = 1.f;
  if (shadows && s.n_world.y() < -0.7f) {
    sky = visibility(p_world + 0.01f * s.n_world, Vec3(0.f, -1.f, 0.f), 3.f) > 0.5f ? 1.f : 0.35f;
    if (sky < 1.f) out.lit = false;  // an edge for the antialiasing pass as well
  }
  const float m1 = 1.f - std::min(cosv, 1.f), m2 = m1 * m1;
  out.mirror = look.reflectance + look.fresnel * m2 * m2 * m1;
  out.radiance = shadeSurface(look, s, light, vis, sky);
  return out;
}

RenderedFrame FrameRenderer::render(const RenderSettings& settings) const {
  const int w = size_.width, h = size_.height;
  RenderedFrame out;
  out.radiance.create(size_, CV_32FC3);
  out.object.create(size_, CV_16S);
  out.depth.create(size_, CV_32F);
  out.specular.create(size_, CV_8U);
  cv::Mat prim(size_, CV_32S), lit(size_, CV_8U);
  cv::parallel_for_(cv::Range(0, h), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y) {
      auto* rad = out.radiance.ptr<cv::Vec3f>(y);
      auto* obj = out.object.ptr<int16_t>(y);
      auto* dep = out.depth.ptr<float>(y);
      auto* spec = out.specular.ptr<uint8_t>(y);
      auto* pr = prim.ptr<int32_t>(y);
      auto* li = lit.ptr<uint8_t>(y);
      for (int x = 0; x < w; ++x) {
        const Sample s = shadeRay(x, y, 1.f, settings.shadows);
        rad[x] = cv::Vec3f(s.radiance.x(), s.radiance.y(), s.radiance.z());
        obj[x] = static_cast<int16_t>(s.hit.object);
        dep[x] = s.hit.t;
        spec[x] = s.mirror > 0.08f ? 255 : 0;
        pr[x] = s.hit.primitive;
        li[x] = s.lit ? 1 : 0;
      }
    }
  });
  if (!settings.antialias) return out;
  // Pixels where the surface or the shadow changes: average four rotated-grid samples. Texture
  // detail inside a surface is already band-limited by the footprint.
  static const float kOffsets[4][2] = {
      {-0.125f, -0.375f}, {0.375f, -0.125f}, {0.125f, 0.375f}, {-0.375f, 0.125f}};
  cv::parallel_for_(cv::Range(0, h), [&](const cv::Range& rows) {
    for (int y = rows.start; y < rows.end; ++y) {
      auto* rad = out.radiance.ptr<cv::Vec3f>(y);
      for (int x = 0; x < w; ++x) {
        const int p0 = prim.at<int32_t>(y, x);
        const uint8_t l0 = lit.at<uint8_t>(y, x);
        bool edge = false;
        for (const auto& o : {std::pair<int, int>{-1, 0}, {1, 0}, {0, -1}, {0, 1}}) {
          const int xx = x + o.first, yy = y + o.second;
          if (xx < 0 || yy < 0 || xx >= w || yy >= h) continue;
          if (prim.at<int32_t>(yy, xx) != p0 || lit.at<uint8_t>(yy, xx) != l0) edge = true;
        }
        if (!edge) continue;
        Vec3 sum = Vec3::Zero();
        for (const auto& o : kOffsets)
          sum += shadeRay(x + o[0], y + o[1], 0.5f, settings.shadows).radiance;
        sum *= 0.25f;
        rad[x] = cv::Vec3f(sum.x(), sum.y(), sum.z());
      }
    }
  });
  return out;
}

}  // namespace synthetic
}  // namespace semantic_flow
