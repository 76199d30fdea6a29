#pragma once
// Where a pixel's flow came from: the pipeline's `source` image (PipelineResult::source, CV_8U)
// and sf_run's <id>_10_source.png. A plain type of its own so that readers of those maps
// (sf_eval --by-source) need not link the pipeline.
#include <cstdint>

namespace semantic_flow {

enum class FlowSource : uint8_t {
  kNone = 0,
  kBackgroundMatched = 1,   // SGM over vz-ratios, passed the left-right check
  kBackgroundGeometry = 2,  // extrapolation / slanted planes
  kObjectMatched = 3,       // SGM along the object's epipolar lines, passed the LR check
  kObjectFallback = 4,      // the network's confident match (the object's F failed)
  kInterpolated = 5,        // edge-aware interpolation
};

inline const char* toString(FlowSource s) {
  switch (s) {
    case FlowSource::kNone:
      return "none";
    case FlowSource::kBackgroundMatched:
      return "background_matched";
    case FlowSource::kBackgroundGeometry:
      return "background_geometry";
    case FlowSource::kObjectMatched:
      return "object_matched";
    case FlowSource::kObjectFallback:
      return "object_fallback";
    case FlowSource::kInterpolated:
      return "interpolated";
  }
  return "?";
}

}  // namespace semantic_flow
