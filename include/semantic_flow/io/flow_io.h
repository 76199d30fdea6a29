#pragma once
// Flow file formats: KITTI's 16-bit flow PNG and Middlebury's .flo.
#include <string>

#include "semantic_flow/flow_field.h"

namespace semantic_flow {

// KITTI flow PNG: 16-bit, 3 channels (R = u*64 + 2^15, G = v*64 + 2^15, B = valid).
// Values are rounded to the nearest 1/64 px (the devkit's writer truncates; rounding halves the
// error and decodes the same way) and clamped to the encodable range [-512, 511.984375] px;
// NaN/inf or invalid pixels are written with B = 0 (and read back as invalid (0, 0)). A pixel
// reads as valid when B > 0, as in the devkit. Throws semantic_flow::Error on a missing, unreadable
// or malformed file.
FlowField readKittiFlow(const std::string& path);
void writeKittiFlow(const std::string& path, const FlowField& flow);

// Middlebury .flo (magic 202021.25, width, height, float32 u,v interleaved). Values with
// |u| or |v| >= 1e9 (Middlebury's "unknown") read as invalid; invalid pixels are written so.
FlowField readFlo(const std::string& path);
void writeFlo(const std::string& path, const FlowField& flow);

// Reads either format by extension (.png or .flo).
FlowField readFlow(const std::string& path);

}  // namespace semantic_flow
