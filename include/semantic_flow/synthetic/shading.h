#pragma once
// Surface appearance of the synthetic scenes: world-anchored procedural materials (and photos),
// a sun + sky lighting model and a sky / environment for reflections.
//
// Every material is a function of the hit point in its primitive's own frame, so a point keeps
// its albedo when the object or the camera moves. Only two things are view-dependent on purpose:
// glass (car and building windows reflect the environment in the mirror direction, so their
// appearance changes between frames, as the paper's "specular" failure case) and a weak
// clear-coat reflection on car paint.
#include <Eigen/Core>

#include "semantic_flow/synthetic/photo_textures.h"
#include "semantic_flow/synthetic/scene.h"

namespace semantic_flow {
namespace synthetic {

// A ray hit, in the hit primitive's frame and in the world.
struct SurfaceSample {
  const Material* material = nullptr;  // nullptr for the ground plane (uses RoadLayout)
  const Primitive* primitive = nullptr;
  Eigen::Vector3f p = Eigen::Vector3f::Zero();        // local point
  Eigen::Vector3f n = Eigen::Vector3f::Zero();        // local unit normal, facing the ray
  Eigen::Vector3f n_world = Eigen::Vector3f::Zero();  // the same normal in the world
  Eigen::Vector3f view = Eigen::Vector3f::Zero();     // unit ray direction in the world
  float footprint = 0.01f;                            // pixel size on the surface, metres
};

// What the lighting model needs to know about a surface point.
struct SurfaceLook {
  Eigen::Vector3f albedo = Eigen::Vector3f::Constant(0.5f);  // diffuse, linear RGB
  float reflectance = 0.f;  // mirror reflection weight (before the Fresnel term)
  float fresnel = 0.f;      // extra reflection at grazing angles
  float shininess = 0.f;    // > 0: a sun highlight of that Phong exponent
  // Tilts the shading normal upwards by this much (normal + tilt * up, normalised): inclined
  // glass (windscreens) on the vertical faces of box-shaped cabins, so they mirror the sky.
  float tilt_up = 0.f;
};

SurfaceLook surfaceLook(const SurfaceSample& s, const Scene& scene, const PhotoTextureSet* photos);

// Radiance of the sky in world direction `dir` (unit): a gradient, clouds and the sun's glow.
Eigen::Vector3f skyRadiance(const Lighting& light, const Eigen::Vector3f& dir);
// What a mirror-like surface sees in direction `dir`: the sky above a procedural skyline,
// buildings and road below it (a direction-only function, like an environment map).
Eigen::Vector3f environmentRadiance(const Lighting& light, const Eigen::Vector3f& dir);

// Outgoing radiance of a surface point; `sun_visibility` in [0, 1] (0 = in shadow),
// `sky_visibility` scales the ambient sky light (ambient occlusion).
Eigen::Vector3f shadeSurface(const SurfaceLook& look, const SurfaceSample& s, const Lighting& light,
                             float sun_visibility, float sky_visibility = 1.f);

}  // namespace synthetic
}  // namespace semantic_flow
