#pragma once
// Random driving scenes: a street (lanes, markings, curbs, sidewalks, junctions), buildings at
// varied setbacks and depths, poles, signs, trees, hedges, billboards, parked and moving
// vehicles, sun and sky, and the ego camera's drive through it.
//
// Motion is sampled like KITTI's: the ego camera (1.65 m above the road) moves forward 0 to 2 m
// per frame with yaw up to +-3 deg and small pitch and roll; vehicles drive ahead (same
// direction, similar speed), oncoming, crossing at junctions, turning, or are parked.
#include <cstdint>

#include "semantic_flow/synthetic/scene.h"

namespace semantic_flow {
namespace synthetic {

struct SceneSamplerOptions {
  // Frames of one drive the scene must cover: 2 for an independent pair, N for a sequence
  // (the street is then built along the whole path and traffic spawned along it).
  int frames = 2;
  // Photos available to materials (indices 0 .. photo_count-1 of a PhotoTextureSet).
  int photo_count = 0;
};

// Deterministic: the same seed and options give the same scene on every platform.
Scene sampleScene(uint64_t seed, const SceneSamplerOptions& options = SceneSamplerOptions());

}  // namespace synthetic
}  // namespace semantic_flow
