#pragma once
// The paper's siamese feature network (Bai et al. 2016, Sec. 3.1): 9 convolutions 3x3, stride 1,
// no pooling, each followed by batch norm and ReLU; channels 3->32->32->64->64->64->128->128->
// 128->128 (618,336 weights), a 19x19 receptive field and a 128-d feature per pixel. Both
// branches share this module; the product layer on top is a plain dot product.
//
// The module uses *valid* convolutions: a 19x19 input gives one feature vector, a 19x(19+R)
// strip gives 1x(R+1). Full images are padded by 9 px on each side before the forward pass
// (see FeatureExtractor), so the output has the image's size.
//
// Model files ("SFNET 1"): a magic line, one JSON header line (architecture, channels, the
// last-ReLU flag, the input normalisation, the tensor list, a checksum and free-form training
// information), then the tensors as little-endian float32. Loading checks all of it and throws
// semantic_flow::Error naming the file and the problem, so a missing, truncated, corrupt or
// incompatible file never gives silently wrong features.
#include <functional>
#include <string>
#include <vector>

#include <torch/torch.h>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "semantic_flow/image_conversion.h"

namespace semantic_flow {

struct FeatureNetworkConfig {
  // Channel counts, input first: 9 convolutions for the paper's 10 entries.
  std::vector<int> channels{3, 32, 32, 64, 64, 64, 128, 128, 128, 128};
  // Luo et al. (2016) drop the last ReLU so features can take negative values; the paper keeps
  // "BN + ReLU after each convolution". Measured in the README's model card.
  bool last_relu = true;

  int layers() const { return static_cast<int>(channels.size()) - 1; }
  int featureDim() const { return channels.back(); }
  // Each valid 3x3 convolution trims one pixel per side.
  int receptiveField() const { return 2 * layers() + 1; }
  int halfWindow() const { return layers(); }
  // Number of convolution weights (the networks's size as the paper counts it).
  int64_t weightCount() const;
  void validate() const;  // throws Error when the configuration is unusable
  nlohmann::json toJson() const;
  static FeatureNetworkConfig fromJson(const nlohmann::json& j);
};

class FeatureNetworkImpl : public torch::nn::Module {
 public:
  explicit FeatureNetworkImpl(const FeatureNetworkConfig& config);
  // x: N x 3 x H x W (normalised, see normaliseImage); returns N x D x (H-2L) x (W-2L).
  torch::Tensor forward(torch::Tensor x);
  // The same, calling each_layer(i, output of layer i) after every layer (the int8 calibration).
  torch::Tensor forward(torch::Tensor x,
                        const std::function<void(int, const torch::Tensor&)>& each_layer);
  const FeatureNetworkConfig& config() const { return config_; }
  const std::vector<torch::nn::Conv2d>& convs() const { return convs_; }
  const std::vector<torch::nn::BatchNorm2d>& norms() const { return norms_; }

 private:
  FeatureNetworkConfig config_;
  std::vector<torch::nn::Conv2d> convs_;
  std::vector<torch::nn::BatchNorm2d> norms_;
};
TORCH_MODULE(FeatureNetwork);

// Input normalisation, stored in the model file as "per-image-standardise-bgr": the 8-bit BGR
// image (grey images are replicated to 3 channels) minus its mean over all pixels and channels,
// divided by its standard deviation. Per image, so exposure changes between frames and datasets
// do not shift the features.
struct ImageNormalisation {
  float mean = 0.f;
  float inv_std = 1.f;
  static ImageNormalisation of(const cv::Mat& bgr8);
};
// 1 x 3 x H x W float tensor of the normalised image (unpadded).
torch::Tensor imageToTensor(const cv::Mat& image);

// Post-training static int8 quantisation (the int8 inference path) needs the range of every
// layer's input before the network runs: oneDNN's int8 convolutions write 8-bit outputs with a
// scale fixed in advance. The ranges are measured once on calibration images and kept in the
// model file's header ("int8_calibration"), as PyTorch's static quantisation keeps them in the
// quantised model.
struct Int8Calibration {
  float input_max = 0.f;              // range of the normalised input image, |x|
  std::vector<float> activation_max;  // per layer: range of its output (after BN and ReLU)
  double quantile = 0;                // the quantile of |activation| taken as the range
  std::string source;                 // what the ranges were measured on
  bool empty() const { return activation_max.empty(); }
  nlohmann::json toJson() const;
  // Throws semantic_flow::Error unless it has `layers` finite positive ranges.
  static Int8Calibration fromJson(const nlohmann::json& j, int layers);
};

// Sets the parameters and batch-norm statistics of `net` whose magnitude is below the smallest
// normal float to zero, in place; returns how many. Weight decay drives the weights of dead
// filters towards zero, and after ~12k iterations they are subnormal: fp32 convolutions on
// them ran ~30x slower (127 s instead of ~5 s per 1242x375 image). At that size they
// contribute nothing. (bf16 and int8 kernels flush them by themselves.)
int64_t flushSubnormalParameters(FeatureNetwork& net);
// The same for one floating-point tensor (in place); returns how many values it zeroed.
int64_t flushSubnormal(torch::Tensor& t);

// Measures the ranges with fp32 forward passes over the images, padded as FeatureExtractor
// pads them. A quantile below 1 ignores the rare extreme activations that would otherwise
// stretch the 8-bit grid (measured in the README's model card). Flushes the subnormal
// parameters first (flushSubnormalParameters), so the passes run at full speed.
Int8Calibration calibrateInt8(FeatureNetwork& net, const std::vector<cv::Mat>& images,
                              double quantile, const std::string& source);

// Saves weights, batch-norm statistics and the header; `info` is free-form training metadata
// (data, iterations, validation figures) kept in the header, `calibration` the int8 ranges (not
// written when empty). Writes atomically (temp + rename).
void saveFeatureNetwork(const std::string& path, FeatureNetwork& net,
                        const nlohmann::json& info = nlohmann::json::object(),
                        const Int8Calibration& calibration = {});
// Loads a model file; throws semantic_flow::Error on a missing, corrupt or incompatible file.
// `info`, when given, receives the header's training metadata, `calibration` the int8 ranges
// (left empty when the file has none).
FeatureNetwork loadFeatureNetwork(const std::string& path, nlohmann::json* info = nullptr,
                                  Int8Calibration* calibration = nullptr);

}  // namespace semantic_flow
