#include "semantic_flow/matcher/feature_network.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <limits>
#include <sstream>

#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace {

constexpr const char* kMagic = "SFNET 1";
constexpr const char* kArchitecture = "siamese-conv3x3-bn-relu-valid";
constexpr const char* kNormalisation = "per-image-standardise-bgr";

// The float tensors that make up a model, in a fixed order (parameters, then batch-norm
// statistics). num_batches_tracked is training bookkeeping and not stored.
std::vector<std::pair<std::string, torch::Tensor>> modelTensors(FeatureNetwork& net) {
  std::vector<std::pair<std::string, torch::Tensor>> out;
  for (const auto& p : net->named_parameters()) out.emplace_back(p.key(), p.value());
  for (const auto& b : net->named_buffers()) {
    if (b.value().scalar_type() == torch::kFloat) out.emplace_back(b.key(), b.value());
  }
  return out;
}

uint64_t fnv1a(const char* data, size_t n, uint64_t h = 1469598103934665603ull) {
  for (size_t i = 0; i < n; ++i) {
    h ^= static_cast<unsigned char>(data[i]);
    h *= 1099511628211ull;
  }
  return h;
}

std::string hex64(uint64_t v) {
  char buf[17];
  std::snprintf(buf, sizeof buf, "%016llx", static_cast<unsigned long long>(v));
  return buf;
}

}  // namespace

int64_t FeatureNetworkConfig::weightCount() const {
  int64_t n = 0;
  for (int i = 0; i < layers(); ++i) n += int64_t{9} * channels[i] * channels[i + 1];
  return n;
}

void FeatureNetworkConfig::validate() const {
  if (channels.size() < 2) throw Error("feature network: needs at least one convolution");
  for (int c : channels) {
    if (c <= 0 || c > 4096)
      throw Error("feature network: invalid channel count " + std::to_string(c));
  }
  if (channels.front() != 3) throw Error("feature network: the input must have 3 channels");
}

nlohmann::json FeatureNetworkConfig::toJson() const {
  return {
      {"architecture", kArchitecture},   {"channels", channels},
      {"last_relu", last_relu},          {"kernel", 3},
      {"normalisation", kNormalisation}, {"input_padding", "zero, receptive_field/2 px per side"}};
}

FeatureNetworkConfig FeatureNetworkConfig::fromJson(const nlohmann::json& j) {
  if (j.value("architecture", "") != kArchitecture) {
    throw Error("unsupported architecture '" + j.value("architecture", "") + "' (expected " +
                kArchitecture + ")");
  }
  if (j.value("normalisation", "") != kNormalisation) {
    throw Error("unsupported input normalisation '" + j.value("normalisation", "") + "'");
  }
  if (j.value("kernel", 0) != 3) throw Error("unsupported kernel size");
  FeatureNetworkConfig c;
  c.channels = j.at("channels").get<std::vector<int>>();
  c.last_relu = j.at("last_relu").get<bool>();
  c.validate();
  return c;
}

FeatureNetworkImpl::FeatureNetworkImpl(const FeatureNetworkConfig& config) : config_(config) {
  config_.validate();
  for (int i = 0; i < config_.layers(); ++i) {
    // No conv bias: the batch norm that follows has its own shift.
    convs_.push_back(register_module(
        "conv" + std::to_string(i),
        torch::nn::Conv2d(torch::nn::Conv2dOptions(config_.channels[i], config_.channels[i + 1], 3)
                              .bias(false))));
    norms_.push_back(
        register_module("bn" + std::to_string(i), torch::nn::BatchNorm2d(config_.channels[i + 1])));
  }
}

torch::Tensor FeatureNetworkImpl::forward(torch::Tensor x) {
  return forward(std::move(x), nullptr);
}

torch::Tensor FeatureNetworkImpl::forward(
    torch::Tensor x, const std::function<void(int, const torch::Tensor&)>& each_layer) {
  const int n = config_.layers();
  for (int i = 0; i < n; ++i) {
    x = norms_[i]->forward(convs_[i]->forward(x));
    if (i + 1 < n || config_.last_relu) x = torch::relu(x);
    if (each_layer) each_layer(i, x);
  }
  return x;
}

ImageNormalisation ImageNormalisation::of(const cv::Mat& bgr8) {
  cv::Scalar mean, stddev;
  cv::meanStdDev(bgr8.reshape(1), mean, stddev);
  ImageNormalisation n;
  n.mean = static_cast<float>(mean[0]);
  // A flat image would divide by zero; its features are meaningless anyway, keep them finite.
  n.inv_std = 1.f / std::max(static_cast<float>(stddev[0]), 1.f);
  return n;
}

torch::Tensor imageToTensor(const cv::Mat& image) {
  const cv::Mat bgr = toBgr8(image);
  const ImageNormalisation norm = ImageNormalisation::of(bgr);
  const int h = bgr.rows, w = bgr.cols;
  torch::Tensor t = torch::empty({1, 3, h, w}, torch::kFloat);
  float* dst = t.data_ptr<float>();
  for (int y = 0; y < h; ++y) {
    const uint8_t* row = bgr.ptr<uint8_t>(y);
    for (int x = 0; x < w; ++x) {
      for (int c = 0; c < 3; ++c) {
        dst[(int64_t{c} * h + y) * w + x] = (row[3 * x + c] - norm.mean) * norm.inv_std;
      }
    }
  }
  return t;
}

nlohmann::json Int8Calibration::toJson() const {
  return {{"input_max", input_max},
          {"activation_max", activation_max},
          {"quantile", quantile},
          {"source", source}};
}

Int8Calibration Int8Calibration::fromJson(const nlohmann::json& j, int layers) {
  Int8Calibration c;
  try {
    c.input_max = j.at("input_max").get<float>();
    c.activation_max = j.at("activation_max").get<std::vector<float>>();
    c.quantile = j.value("quantile", 0.0);
    c.source = j.value("source", "");
  } catch (const std::exception& e) {
    throw Error(std::string("int8 calibration: ") + e.what());
  }
  if (static_cast<int>(c.activation_max.size()) != layers) {
    throw Error("int8 calibration: " + std::to_string(c.activation_max.size()) +
                " layer ranges for a network of " + std::to_string(layers) + " layers");
  }
  for (float v : c.activation_max) {
    if (!(v > 0) || !std::isfinite(v)) throw Error("int8 calibration: a range is not positive");
  }
  if (!(c.input_max > 0) || !std::isfinite(c.input_max)) {
    throw Error("int8 calibration: the input range is not positive");
  }
  return c;
}

namespace {

// The `quantile` of |t| over (at most ~4M evenly strided samples of) its entries.
float absQuantile(const torch::Tensor& t, double quantile) {
  torch::Tensor flat = t.abs().flatten();
  const int64_t stride = std::max<int64_t>(1, flat.numel() / (int64_t{1} << 22));
  flat = flat.slice(0, 0, flat.numel(), stride).contiguous();
  const int64_t k = std::clamp<int64_t>(
      static_cast<int64_t>(std::ceil(quantile * static_cast<double>(flat.numel()))), 1,
      flat.numel());
  return std::get<0>(flat.kthvalue(k)).item<float>();
}

}  // namespace

int64_t flushSubnormal(torch::Tensor& t) {
  if (!t.defined() || !t.is_floating_point()) return 0;
  torch::NoGradGuard no_grad;
  const torch::Tensor tiny = (t.abs() < std::numeric_limits<float>::min()) & (t != 0);
  const int64_t n = tiny.sum().item<int64_t>();
  t.masked_fill_(tiny, 0.0);
  return n;
}

int64_t flushSubnormalParameters(FeatureNetwork& net) {
  int64_t flushed = 0;
  for (torch::Tensor& p : net->parameters()) flushed += flushSubnormal(p);
  for (torch::Tensor& b : net->buffers()) flushed += flushSubnormal(b);
  return flushed;
}

Int8Calibration calibrateInt8(FeatureNetwork& net, const std::vector<cv::Mat>& images,
                              double quantile, const std::string& source) {
  if (images.empty()) throw Error("int8 calibration: no images");
  if (!(quantile > 0 && quantile <= 1)) throw Error("int8 calibration: quantile must be in (0, 1]");
  flushSubnormalParameters(net);
  torch::NoGradGuard no_grad;
  net->eval();
  const FeatureNetworkConfig& config = net->config();
  Int8Calibration c;
  c.quantile = quantile;
  c.source = source;
  c.activation_max.assign(config.layers(), 0.f);
  const int pad = config.halfWindow();
  for (const cv::Mat& image : images) {
    torch::Tensor x = torch::constant_pad_nd(imageToTensor(image), {pad, pad, pad, pad}, 0.0);
    // The whole input range (it is only 3 channels of a per-image standardised image).
    c.input_max = std::max(c.input_max, absQuantile(x, 1.0));
    net->forward(x, [&](int i, const torch::Tensor& y) {
      c.activation_max[i] = std::max(c.activation_max[i], absQuantile(y, quantile));
    });
  }
  // A layer that stayed all zero still needs a valid scale.
  for (float& v : c.activation_max) v = std::max(v, 1e-6f);
  c.input_max = std::max(c.input_max, 1e-6f);
  return c;
}

void saveFeatureNetwork(const std::string& path, FeatureNetwork& net, const nlohmann::json& info,
                        const Int8Calibration& calibration) {
  torch::NoGradGuard no_grad;
  nlohmann::json header = net->config().toJson();
  header["info"] = info;
  if (!calibration.empty()) header["int8_calibration"] = calibration.toJson();
  std::string data;
  nlohmann::json list = nlohmann::json::array();
  for (auto& [name, t] : modelTensors(net)) {
    const torch::Tensor c = t.detach().to(torch::kFloat).contiguous();
    list.push_back({{"name", name}, {"shape", c.sizes().vec()}});
    data.append(reinterpret_cast<const char*>(c.data_ptr<float>()), c.numel() * sizeof(float));
  }
  header["tensors"] = list;
  header["data_bytes"] = data.size();
  header["checksum_fnv1a64"] = hex64(fnv1a(data.data(), data.size()));

  const std::string tmp = path + ".tmp";
  {
    std::ofstream out(tmp, std::ios::binary | std::ios::trunc);
    if (!out) throw Error("cannot write model file " + tmp);
    out << kMagic << '\n' << header.dump() << '\n';
    out.write(data.data(), static_cast<std::streamsize>(data.size()));
    if (!out.flush()) throw Error("failed writing model file " + tmp);
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0) {
    throw Error("cannot rename " + tmp + " to " + path + ": " + std::strerror(errno));
  }
}

FeatureNetwork loadFeatureNetwork(const std::string& path, nlohmann::json* info,
                                  Int8Calibration* calibration) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw Error("model file " + path + " does not exist or cannot be read");
  const auto fail = [&](const std::string& why) {
    return Error("model file " + path + ": " + why);
  };
  std::string magic;
  if (!std::getline(in, magic) || magic != kMagic) {
    throw fail("not a semantic_flow feature network (bad magic; expected '" + std::string(kMagic) +
               "')");
  }
  std::string header_line;
  if (!std::getline(in, header_line)) throw fail("truncated header");
  nlohmann::json header;
  try {
    header = nlohmann::json::parse(header_line);
  } catch (const std::exception& e) {
    throw fail(std::string("corrupt header: ") + e.what());
  }
  FeatureNetworkConfig config;
  try {
    config = FeatureNetworkConfig::fromJson(header);
  } catch (const Error& e) {
    throw fail(std::string("incompatible network: ") + e.what());
  } catch (const std::exception& e) {
    throw fail(std::string("incomplete header: ") + e.what());
  }
  std::string data((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  const size_t expected = header.value("data_bytes", size_t{0});
  if (data.size() != expected) {
    throw fail("truncated or padded: " + std::to_string(data.size()) + " data bytes, header says " +
               std::to_string(expected));
  }
  if (header.value("checksum_fnv1a64", "") != hex64(fnv1a(data.data(), data.size()))) {
    throw fail("checksum mismatch (corrupt data)");
  }

  FeatureNetwork net(config);
  auto tensors = modelTensors(net);
  const auto& list = header.at("tensors");
  if (list.size() != tensors.size()) {
    throw fail("incompatible: " + std::to_string(list.size()) + " tensors, the network has " +
               std::to_string(tensors.size()));
  }
  torch::NoGradGuard no_grad;
  size_t offset = 0;
  for (size_t i = 0; i < tensors.size(); ++i) {
    auto& [name, t] = tensors[i];
    if (list[i].value("name", "") != name ||
        list[i].at("shape").get<std::vector<int64_t>>() != t.sizes().vec()) {
      throw fail("incompatible: tensor " + std::to_string(i) + " is '" + list[i].value("name", "") +
                 "', expected '" + name + "' of the right shape");
    }
    const size_t bytes = t.numel() * sizeof(float);
    std::memcpy(t.data_ptr<float>(), data.data() + offset, bytes);
    offset += bytes;
    if (!torch::isfinite(t).all().item<bool>()) throw fail("non-finite values in " + name);
  }
  if (info) *info = header.value("info", nlohmann::json::object());
  if (calibration) {
    *calibration = Int8Calibration{};
    if (header.contains("int8_calibration")) {
      try {
        *calibration = Int8Calibration::fromJson(header["int8_calibration"], config.layers());
      } catch (const Error& e) {
        throw fail(e.what());
      }
    }
  }
  net->eval();
  return net;
}

}  // namespace semantic_flow
