#include "semantic_flow/matcher/feature_extractor.h"

#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <iterator>

#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/torch.h>

#include "semantic_flow/error.h"
#include "semantic_flow/matcher/feature_network.h"

namespace semantic_flow {

FeaturePrecision parseFeaturePrecision(const std::string& name) {
  if (name == "fp32") return FeaturePrecision::kFloat32;
  if (name == "bf16") return FeaturePrecision::kBFloat16;
  if (name == "int8") return FeaturePrecision::kInt8;
  throw Error("unknown feature precision '" + name + "' (fp32, bf16 or int8)");
}

const char* toString(FeaturePrecision p) {
  switch (p) {
    case FeaturePrecision::kBFloat16:
      return "bf16";
    case FeaturePrecision::kInt8:
      return "int8";
    case FeaturePrecision::kFloat32:
      break;
  }
  return "fp32";
}

namespace {

// Reads quint8 bytes as dequantised floats, (byte - zero_point) * scale, so that a std::vector
// can be filled from them in one pass (see FeatureExtractor::compute).
class DequantizingIterator {
 public:
  using iterator_category = std::forward_iterator_tag;
  using value_type = float;
  using difference_type = std::ptrdiff_t;
  using pointer = const float*;
  using reference = float;

  DequantizingIterator(const uint8_t* p, int zero_point, float scale)
      : p_(p), zero_point_(zero_point), scale_(scale) {}
  float operator*() const { return (*p_ - zero_point_) * scale_; }
  DequantizingIterator& operator++() {
    ++p_;
    return *this;
  }
  DequantizingIterator operator++(int) {
    DequantizingIterator old = *this;
    ++p_;
    return old;
  }
  bool operator==(const DequantizingIterator& o) const { return p_ == o.p_; }
  bool operator!=(const DequantizingIterator& o) const { return p_ != o.p_; }

 private:
  const uint8_t* p_;
  int zero_point_;
  float scale_;
};

// The int8 path calls libtorch's quantised operators through the dispatcher (boxed calls on
// IValues): their C++ wrappers and the packed-weight class are not in libtorch's public headers.
c10::OperatorHandle quantizedOp(const char* name, const char* overload) {
  return c10::Dispatcher::singleton().findSchemaOrThrow(name, overload);
}

// One int8 convolution: packed per-channel int8 weights with the float bias, and the scale and
// zero point of its 8-bit output (quint8; zero point 0 after a ReLU, 128 without).
struct Int8Layer {
  c10::IValue packed;
  double out_scale = 1;
  int64_t out_zero_point = 0;
  bool relu = true;
};

std::vector<Int8Layer> packInt8(const std::vector<torch::Tensor>& weights,
                                const std::vector<torch::Tensor>& biases,
                                const Int8Calibration& calib, bool last_relu) {
  const auto& engines = at::globalContext().supportedQEngines();
  if (std::find(engines.begin(), engines.end(), at::QEngine::ONEDNN) == engines.end()) {
    throw Error("feature extractor: int8 needs libtorch's oneDNN quantised engine, not built in");
  }
  at::globalContext().setQEngine(at::QEngine::ONEDNN);
  const c10::OperatorHandle prepack = quantizedOp("quantized::conv2d_prepack", "");
  std::vector<Int8Layer> layers;
  for (size_t i = 0; i < weights.size(); ++i) {
    const torch::Tensor w = weights[i].contiguous();
    const torch::Tensor scales =
        (w.abs().amax({1, 2, 3}).clamp_min(1e-12) / 127.0).to(torch::kDouble);
    const torch::Tensor qw = at::quantize_per_channel(
        w, scales, torch::zeros({w.size(0)}, torch::kLong), 0, torch::kQInt8);
    std::vector<c10::IValue> stack{qw,
                                   c10::optional<torch::Tensor>(biases[i].contiguous()),
                                   c10::List<int64_t>({1, 1}),
                                   c10::List<int64_t>({0, 0}),
                                   c10::List<int64_t>({1, 1}),
                                   int64_t{1}};
    prepack.callBoxed(&stack);
    Int8Layer l;
    l.packed = std::move(stack.at(0));
    l.relu = i + 1 < weights.size() || last_relu;
    // After a ReLU the output is >= 0: all 256 levels go to [0, max]; otherwise it is signed.
    l.out_scale = calib.activation_max[i] / (l.relu ? 255.0 : 127.0);
    l.out_zero_point = l.relu ? 0 : 128;
    layers.push_back(std::move(l));
  }
  return layers;
}

}  // namespace

struct FeatureExtractor::Impl {
  FeatureExtractorOptions options;
  FeatureNetworkConfig config;
  // Per layer: batch norm folded into the convolution (weights NHWC, in the chosen dtype).
  std::vector<torch::Tensor> weights, biases;
  torch::ScalarType dtype = torch::kFloat;
  // int8 only: the quantised layers and the input's quantisation scale (zero point 128).
  std::vector<Int8Layer> int8;
  double input_scale = 1;

  torch::Tensor forwardFloat(torch::Tensor x) const;
  torch::Tensor forwardInt8(const torch::Tensor& x) const;  // quint8, NHWC
};

torch::Tensor FeatureExtractor::Impl::forwardFloat(torch::Tensor x) const {
  // NHWC is oneDNN's native activation layout; the final permute to pixel-major is then free.
  x = x.to(dtype).contiguous(at::MemoryFormat::ChannelsLast);
  const int n = config.layers();
  for (int i = 0; i < n; ++i) {
    x = torch::conv2d(x, weights[i], biases[i]);
    if (i + 1 < n || config.last_relu) x = torch::relu_(x);
  }
  return x.to(torch::kFloat);
}

torch::Tensor FeatureExtractor::Impl::forwardInt8(const torch::Tensor& x) const {
  // Inputs beyond the calibrated range saturate (quantize_per_tensor clamps).
  torch::Tensor q = at::quantize_per_tensor(x.contiguous(at::MemoryFormat::ChannelsLast),
                                            input_scale, 128, torch::kQUInt8);
  static const c10::OperatorHandle conv = quantizedOp("quantized::conv2d", "new");
  static const c10::OperatorHandle conv_relu = quantizedOp("quantized::conv2d_relu", "new");
  for (const Int8Layer& l : int8) {
    std::vector<c10::IValue> stack{q, l.packed, l.out_scale, l.out_zero_point};
    (l.relu ? conv_relu : conv).callBoxed(&stack);
    q = stack.at(0).toTensor();
  }
  return q;
}

FeatureExtractor::FeatureExtractor(const std::string& model_path, FeatureExtractorOptions options)
    : impl_(std::make_unique<Impl>()) {
  impl_->options = options;
  if (options.threads > 0) torch::set_num_threads(options.threads);
  Int8Calibration calibration;
  FeatureNetwork net = loadFeatureNetwork(model_path, nullptr, &calibration);
  impl_->config = net->config();
  impl_->dtype =
      options.precision == FeaturePrecision::kBFloat16 ? torch::kBFloat16 : torch::kFloat;
  if (options.precision == FeaturePrecision::kInt8 && calibration.empty()) {
    throw Error("model file " + model_path +
                " has no int8 calibration (add one with sf_train --calibrate " + model_path +
                " --data DIR, or use fp32/bf16)");
  }
  torch::NoGradGuard no_grad;
  for (int i = 0; i < impl_->config.layers(); ++i) {
    const auto& bn = net->norms()[i];
    const torch::Tensor scale = bn->weight / torch::sqrt(bn->running_var + bn->options.eps());
    // Subnormal weights are flushed to zero: weight decay drives the weights of dead filters
    // towards zero, and after ~12k iterations they are subnormal floats, on which the fp32
    // convolutions ran 30x slower (127 s instead of ~4 s per 1242x375 image; bf16 and int8
    // kernels flush them by themselves). Zero is what they contribute anyway.
    torch::Tensor w = net->convs()[i]->weight * scale.view({-1, 1, 1, 1});
    torch::Tensor b = bn->bias - bn->running_mean * scale;
    flushSubnormal(w);
    flushSubnormal(b);
    impl_->weights.push_back(w.to(impl_->dtype).contiguous(at::MemoryFormat::ChannelsLast));
    impl_->biases.push_back(b.to(impl_->dtype).contiguous());
  }
  if (options.precision == FeaturePrecision::kInt8) {
    impl_->int8 = packInt8(impl_->weights, impl_->biases, calibration, impl_->config.last_relu);
    impl_->input_scale = calibration.input_max / 127.0;
    impl_->weights.clear();
    impl_->biases.clear();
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
  const torch::Tensor x = torch::constant_pad_nd(imageToTensor(image), {pad, pad, pad, pad}, 0.0);
  const bool int8 = !impl_->int8.empty();
  const torch::Tensor y = int8 ? impl_->forwardInt8(x) : impl_->forwardFloat(x);
  // Pixel-major; free for the NHWC outputs. The int8 path's quint8 output is dequantised here:
  // torch's dequantize() is a scalar loop, ~10x slower than this one over the raw bytes.
  const torch::Tensor hwc = (int8 ? y.int_repr() : y).squeeze(0).permute({1, 2, 0}).contiguous();
  FeatureMap f;
  f.height = static_cast<int>(hwc.size(0));
  f.width = static_cast<int>(hwc.size(1));
  f.dim = static_cast<int>(hwc.size(2));
  if (f.width != image.cols || f.height != image.rows) {
    throw Error("feature extractor: output size differs from the image's (internal error)");
  }
  // assign() from a range fills fresh storage directly; resize() would first zero it (60 MB
  // per half-scale map, four maps per frame: ~3 % of a frame's CPU).
  const auto n = static_cast<std::ptrdiff_t>(hwc.numel());
  if (int8) {
    const float scale = static_cast<float>(y.q_scale());
    const int zero_point = static_cast<int>(y.q_zero_point());
    const uint8_t* src = hwc.data_ptr<uint8_t>();
    f.data.assign(DequantizingIterator(src, zero_point, scale),
                  DequantizingIterator(src + n, zero_point, scale));
  } else {
    const float* src = hwc.data_ptr<float>();
    f.data.assign(src, src + n);
  }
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
