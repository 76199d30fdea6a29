#pragma once
// Full-image features for the rest of the pipeline, without torch in the interface: one
// forward pass per image (paper Sec. 3.3). The normalised image is zero-padded by the
// receptive field's half (9 px) on each side (zero = the image mean after normalisation, the
// same fill the training strips get beyond the image border), so the valid convolutions give
// exactly one 128-d feature per image pixel.
//
// Batch norm is folded into the convolutions at load time. Precisions: fp32; bf16 (weights and
// activations in bfloat16 on oneDNN's AVX-512 BF16 kernels, features returned as float; ~2x
// faster); int8 (post-training static quantisation on oneDNN's quantised engine: weights
// per output channel, activations per tensor with the ranges of the model file's
// int8_calibration, bias and the final dequantisation in float; VNNI kernels, another ~2x).
// Agreement with fp32 and the accuracy cost are measured in the README's model card.
#include <memory>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "semantic_flow/matcher/feature_map.h"

namespace semantic_flow {

// The output type, FeatureMap (pixel-major: the `dim` values of pixel (x, y) are contiguous,
// so matching reads one cache-line run per candidate), is shared with the matching stages and
// lives in feature_map.h so they need no torch headers.

enum class FeaturePrecision { kFloat32, kBFloat16, kInt8 };
// "fp32" / "bf16" / "int8"; throws semantic_flow::Error on anything else.
FeaturePrecision parseFeaturePrecision(const std::string& name);
const char* toString(FeaturePrecision p);

struct FeatureExtractorOptions {
  FeaturePrecision precision = FeaturePrecision::kFloat32;
  int threads = 0;  // intra-op threads for torch; 0 leaves torch's setting alone
};

class FeatureExtractor {
 public:
  // Loads a model file (see feature_network.h); throws semantic_flow::Error when it is
  // missing, corrupt or incompatible, and for int8 when it has no int8 calibration or this
  // libtorch lacks oneDNN's quantised engine.
  explicit FeatureExtractor(const std::string& model_path, FeatureExtractorOptions options = {});
  ~FeatureExtractor();
  FeatureExtractor(FeatureExtractor&&) noexcept;
  FeatureExtractor& operator=(FeatureExtractor&&) noexcept;

  // Features of an 8-bit (or 16-bit) grey/BGR/BGRA image; output size = image size.
  FeatureMap compute(const cv::Mat& image) const;
  int dim() const;
  int receptiveField() const;
  bool lastRelu() const;
  const FeatureExtractorOptions& options() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

// Keeps the previous frame's features, so each new frame of a sequence costs one forward
// pass: after push(frame_t), previous() holds frame t-1 and current() frame t.
class SequentialFeatures {
 public:
  explicit SequentialFeatures(const FeatureExtractor& extractor) : extractor_(extractor) {}
  void push(const cv::Mat& image);
  void reset();
  bool hasPair() const { return previous_ != nullptr; }
  // Throw semantic_flow::Error before the first (previous: second) push.
  const FeatureMap& previous() const;
  const FeatureMap& current() const;

 private:
  const FeatureExtractor& extractor_;
  std::shared_ptr<const FeatureMap> previous_, current_;
};

}  // namespace semantic_flow
