#include "semantic_flow/matcher/feature_extractor.h"

#include <cstring>

#include <torch/torch.h>

#include "semantic_flow/error.h"
#include "semantic_flow/matcher/feature_network.h"

namespace semantic_flow {

FeaturePrecision parseFeaturePrecision(const std::string& name) {
  if (name == "fp32") return FeaturePrecision::kFloat32;
  if (name == "bf16") return FeaturePrecision::kBFloat16;
  throw Error("unknown feature precision '" + name + "' (fp32 or bf16)");
}

const char* toString(FeaturePrecision p) {
  return p == FeaturePrecision::kBFloat16 ? "bf16" : "fp32";
}

struct FeatureExtractor::Impl {
  FeatureExtractorOptions options;
  FeatureNetworkConfig config;
  // Per layer: batch norm folded into the convolution (weights NHWC, in the chosen dtype).
  std::vector<torch::Tensor> weights, biases;
  torch::ScalarType dtype = torch::kFloat;
};

FeatureExtractor::FeatureExtractor(const std::string& model_path, FeatureExtractorOptions options)
    : impl_(std::make_unique<Impl>()) {
  impl_->options = options;
  if (options.threads > 0) torch::set_num_threads(options.threads);
  FeatureNetwork net = loadFeatureNetwork(model_path);
  impl_->config = net->config();
  impl_->dtype =
      options.precision == FeaturePrecision::kBFloat16 ? torch::kBFloat16 : torch::kFloat;
  torch::NoGradGuard no_grad;
  for (int i = 0; i < impl_->config.layers(); ++i) {
    const auto& bn = net->norms()[i];
    const torch::Tensor scale = bn->weight / torch::sqrt(bn->running_var + bn->options.eps());
    const torch::Tensor w = net->convs()[i]->weight * scale.view({-1, 1, 1, 1});
    const torch::Tensor b = bn->bias - bn->running_mean * scale;
    impl_->weights.push_back(w.to(impl_->dtype).contiguous(at::MemoryFormat::ChannelsLast));
    impl_->biases.push_back(b.to(impl_->dtype).contiguous());
  }
}

FeatureExtractor::~FeatureExtractor() = default;
FeatureExtractor::FeatureExtractor(FeatureExtractor&&) noexcept = default;
FeatureExtractor& FeatureExtractor::operator=(FeatureExtractor&&) noexcept = default;

int FeatureExtractor::dim() const {
  return impl_->config.featureDim();
}
int FeatureExtractor::receptiveField() const {
  return impl_->config.receptiveField();
}
bool FeatureExtractor::lastRelu() const {
  return impl_->config.last_relu;
}
const FeatureExtractorOptions& FeatureExtractor::options() const {
  return impl_->options;
}

FeatureMap FeatureExtractor::compute(const cv::Mat& image) const {
  torch::NoGradGuard no_grad;
  const int pad = impl_->config.halfWindow();
  torch::Tensor x = torch::constant_pad_nd(imageToTensor(image), {pad, pad, pad, pad}, 0.0);
  // NHWC is oneDNN's native activation layout; the final permute to pixel-major is then free.
  x = x.to(impl_->dtype).contiguous(at::MemoryFormat::ChannelsLast);
  const int n = impl_->config.layers();
  for (int i = 0; i < n; ++i) {
    x = torch::conv2d(x, impl_->weights[i], impl_->biases[i]);
    if (i + 1 < n || impl_->config.last_relu) x = torch::relu_(x);
  }
  const torch::Tensor hwc = x.to(torch::kFloat).squeeze(0).permute({1, 2, 0}).contiguous();
  FeatureMap f;
  f.height = static_cast<int>(hwc.size(0));
  f.width = static_cast<int>(hwc.size(1));
  f.dim = static_cast<int>(hwc.size(2));
  if (f.width != image.cols || f.height != image.rows) {
    throw Error("feature extractor: output size differs from the image's (internal error)");
  }
  f.data.resize(static_cast<size_t>(hwc.numel()));
  std::memcpy(f.data.data(), hwc.data_ptr<float>(), f.data.size() * sizeof(float));
  return f;
}

void SequentialFeatures::push(const cv::Mat& image) {
  auto next = std::make_shared<const FeatureMap>(extractor_.compute(image));
  previous_ = std::move(current_);
  current_ = std::move(next);
}

void SequentialFeatures::reset() {
  previous_.reset();
  current_.reset();
}

const FeatureMap& SequentialFeatures::previous() const {
  if (!previous_) throw Error("SequentialFeatures: no previous frame yet");
  return *previous_;
}

const FeatureMap& SequentialFeatures::current() const {
  if (!current_) throw Error("SequentialFeatures: no frame yet");
  return *current_;
}

}  // namespace semantic_flow
