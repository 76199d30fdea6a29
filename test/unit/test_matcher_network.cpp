// The siamese network, its training and its inference path (paper Sec. 3).
#include <cmath>
#include <cstdio>
#include <fstream>
#include <iterator>
#include <limits>
#include <random>
#include <string>

#include <gtest/gtest.h>
#include <torch/torch.h>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/matcher/feature_extractor.h"
#include "semantic_flow/matcher/feature_network.h"
#include "semantic_flow/matcher/match_training.h"

namespace sf = semantic_flow;

namespace {

std::string tempPath(const std::string& name) {
  return ::testing::TempDir() + "sf_matcher_network_" + name;
}

// A textured image (blurred noise, so 19x19 patches are distinctive) and its copy shifted by
// an integer (dx, dy): the ground-truth flow is (dx, dy) wherever the source stays inside.
struct ShiftedPair {
  cv::Mat a, b;
  sf::FlowField gt;
};
ShiftedPair shiftedPair(int w, int h, int dx, int dy, unsigned seed) {
  cv::Mat noise(h + 40, w + 40, CV_8UC3);
  cv::theRNG().state = seed;
  cv::randu(noise, 0, 256);
  cv::GaussianBlur(noise, noise, cv::Size(0, 0), 1.2);
  ShiftedPair p;
  p.a = noise(cv::Rect(20, 20, w, h)).clone();
  p.b = noise(cv::Rect(20 - dx, 20 - dy, w, h)).clone();  // b(x + dx, y + dy) = a(x, y)
  p.gt = sf::FlowField(cv::Mat(h, w, CV_32FC2, cv::Scalar(dx, dy)), cv::Mat(h, w, CV_8U, 255));
  return p;
}

sf::TrainerOptions tinyOptions() {
  sf::TrainerOptions o;
  o.iterations = 40;
  o.batch = 16;
  o.sampling.range = 16;
  o.sampling.share = 4;
  o.sampling.span = 12;
  o.lr = 0.01;
  o.bf16 = false;
  o.seed = 3;
  return o;
}

std::string readAll(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}
void writeAll(const std::string& path, const std::string& data) {
  std::ofstream(path, std::ios::binary | std::ios::trunc) << data;
}

// A randomly initialised network whose batch-norm statistics are not the identity, so that
// folding them into the convolutions is actually exercised.
sf::FeatureNetwork randomNetwork(bool last_relu) {
  torch::manual_seed(11);
  sf::FeatureNetworkConfig c;
  c.last_relu = last_relu;
  sf::FeatureNetwork net(c);
  torch::NoGradGuard g;
  for (const auto& bn : net->norms()) {
    bn->running_mean.uniform_(-0.3, 0.3);
    bn->running_var.uniform_(0.5, 2.0);
    bn->weight.uniform_(0.5, 1.5);
    bn->bias.uniform_(-0.2, 0.2);
  }
  net->eval();
  return net;
}

void expectErrorContaining(const std::string& path, const std::string& needle) {
  try {
    sf::loadFeatureNetwork(path);
    FAIL() << "no error for " << path;
  } catch (const sf::Error& e) {
    EXPECT_NE(std::string(e.what()).find(needle), std::string::npos) << e.what();
  }
}

}  // namespace

TEST(MatcherNetwork, PaperArchitecture) {
  const sf::FeatureNetworkConfig c;
  EXPECT_EQ(c.weightCount(), 618336);
  EXPECT_EQ(c.receptiveField(), 19);
  EXPECT_EQ(c.featureDim(), 128);
  sf::FeatureNetwork net(c);
  net->eval();
  const torch::Tensor out = net->forward(torch::randn({2, 3, 19, 19 + 200}));
  EXPECT_EQ(out.sizes().vec(), (std::vector<int64_t>{2, 128, 1, 201}));
}

TEST(MatcherNetwork, SoftTargetCrossEntropyHandCase) {
  // Uniform scores over 5 positions: log p = -ln 5 everywhere. GT in the middle collects the
  // whole target mass 0.5 + 2*0.2 + 2*0.05 = 1; GT at the edge only 0.5 + 0.2 + 0.05.
  const torch::Tensor zeros = torch::zeros({1, 5});
  EXPECT_NEAR(sf::softTargetCrossEntropy(zeros, torch::tensor({2}, torch::kLong)).item<double>(),
              std::log(5.0), 1e-6);
  EXPECT_NEAR(sf::softTargetCrossEntropy(zeros, torch::tensor({0}, torch::kLong)).item<double>(),
              0.75 * std::log(5.0), 1e-6);
  // Scores (0, ln 2, 0): p = (1/4, 1/2, 1/4); target around index 1 = (0.2, 0.5, 0.2):
  // loss = 0.4 ln 4 + 0.5 ln 2 = 1.3 ln 2. Batch mean with the first case.
  const torch::Tensor s = torch::tensor({0.0, std::log(2.0), 0.0}).view({1, 3});
  EXPECT_NEAR(sf::softTargetCrossEntropy(s, torch::tensor({1}, torch::kLong)).item<double>(),
              1.3 * std::log(2.0), 1e-6);
  const torch::Tensor both = torch::cat({torch::cat({s, torch::zeros({1, 2})}, 1), zeros});
  EXPECT_NEAR(sf::softTargetCrossEntropy(both, torch::tensor({1, 2}, torch::kLong)).item<double>(),
              0.5 * (-(0.2 * std::log(1 / (4.0 + 2)) + 0.5 * std::log(2 / 6.0) +
                       0.2 * std::log(1 / 6.0) + 0.05 * std::log(1 / 6.0)) +
                     std::log(5.0)),
              1e-6);
  // It is a proper loss: gradient pushes the GT score up.
  torch::Tensor x = torch::zeros({1, 5}, torch::requires_grad());
  sf::softTargetCrossEntropy(x, torch::tensor({2}, torch::kLong)).backward();
  EXPECT_LT(x.grad()[0][2].item<double>(), 0.0);
  EXPECT_GT(x.grad()[0][0].item<double>(), 0.0);
}

TEST(MatcherNetwork, SharedStripsCentreEachWindowOnItsMatch) {
  // With an exact integer shift, the centre of each left patch's window in its strip must show
  // the same pixels as the left patch itself, horizontally and vertically.
  const ShiftedPair p = shiftedPair(160, 120, 7, -4, 5);
  sf::MatchTrainingSet set;
  ASSERT_GT(set.addPair(p.a, p.b, p.gt), 1000u);
  std::mt19937_64 rng(1);
  sf::SamplingOptions opt;
  opt.range = 20;
  opt.share = 8;
  opt.span = 30;
  const sf::ExampleBatch b = set.sample(24, opt, rng);
  for (int dir = 0; dir < 2; ++dir) {
    const sf::StripBatch& sb = dir == 0 ? b.horizontal : b.vertical;
    ASSERT_EQ(sb.left.size(0), 24);
    EXPECT_LT(sb.strips.size(0), 24);  // sharing happened
    for (int i = 0; i < 24; ++i) {
      const int64_t s = sb.strip_of[i].item<int64_t>();
      const int64_t c = sb.offset[i].item<int64_t>() + opt.range / 2;
      const torch::Tensor window =
          dir == 0 ? sb.strips[s].narrow(2, c, 19) : sb.strips[s].narrow(1, c, 19);
      // Normalisation differs slightly between the two crops (image statistics).
      EXPECT_LT((window - sb.left[i]).abs().max().item<double>(), 0.05)
          << "dir " << dir << " " << i;
    }
  }
}

TEST(MatcherNetwork, TinyTrainingRunLowersTheLossAndResumesExactly) {
  torch::set_num_threads(1);
  sf::MatchTrainingSet set;
  for (int i = 0; i < 3; ++i) {
    const ShiftedPair p = shiftedPair(120, 80, 3 + i, 2 - i, 20 + i);
    set.addPair(p.a, p.b, p.gt);
  }
  const sf::TrainerOptions o = tinyOptions();
  sf::MatchTrainer trainer(sf::FeatureNetworkConfig{}, o, set);
  std::vector<double> losses;
  for (int i = 0; i < o.iterations; ++i) losses.push_back(trainer.step());
  const double first = (losses[0] + losses[1] + losses[2] + losses[3] + losses[4]) / 5;
  const double last = (losses[35] + losses[36] + losses[37] + losses[38] + losses[39]) / 5;
  EXPECT_LT(last, 0.8 * first) << "first " << first << " last " << last;
  const sf::MatchValidationSet val(set, 64, o.sampling.range, 9);
  const sf::ValidationResult v = trainer.validate(val);
  EXPECT_EQ(v.examples, 64);
  EXPECT_GT(v.accuracy_h + v.accuracy_v, 2 * 100.0 * 7 / 17);  // better than chance (7 of 17)

  // Resume: 3 steps, checkpoint, a fresh trainer continues: identical to 6 straight steps.
  sf::TrainerOptions r = o;
  r.iterations = 6;
  sf::MatchTrainer straight(sf::FeatureNetworkConfig{}, r, set);
  std::vector<double> ref;
  for (int i = 0; i < 6; ++i) ref.push_back(straight.step());
  sf::MatchTrainer first_half(sf::FeatureNetworkConfig{}, r, set);
  for (int i = 0; i < 3; ++i) EXPECT_DOUBLE_EQ(first_half.step(), ref[i]);
  const std::string ckpt = tempPath("resume.ckpt");
  first_half.saveCheckpoint(ckpt, {{"note", "x"}});
  sf::MatchTrainer second_half(sf::FeatureNetworkConfig{}, r, set);
  EXPECT_EQ(second_half.loadCheckpoint(ckpt).value("note", ""), "x");
  EXPECT_EQ(second_half.iteration(), 3);
  for (int i = 3; i < 6; ++i) EXPECT_NEAR(second_half.step(), ref[i], 1e-9 * std::abs(ref[i]));
  // A checkpoint of another network is refused.
  sf::FeatureNetworkConfig other;
  other.last_relu = false;
  sf::MatchTrainer wrong(other, r, set);
  EXPECT_THROW(wrong.loadCheckpoint(ckpt), sf::Error);
  std::remove(ckpt.c_str());
}

TEST(MatcherNetwork, ExtractorPadsToImageSizeAndMatchesPatchForward) {
  torch::set_num_threads(1);
  sf::FeatureNetwork net = randomNetwork(false);
  const std::string path = tempPath("pad.sfnet");
  sf::saveFeatureNetwork(path, net, {{"purpose", "test"}});
  const ShiftedPair p = shiftedPair(41, 27, 0, 0, 8);
  const sf::FeatureExtractor fx(path);
  const sf::FeatureMap f = fx.compute(p.a);
  EXPECT_EQ(f.width, 41);
  EXPECT_EQ(f.height, 27);
  EXPECT_EQ(f.dim, 128);
  ASSERT_EQ(f.data.size(), size_t{41} * 27 * 128);

  // Reference: the training-time module on the zero-padded normalised image, per pixel.
  torch::NoGradGuard g;
  const torch::Tensor padded = torch::constant_pad_nd(sf::imageToTensor(p.a), {9, 9, 9, 9}, 0.0);
  for (const auto& [x, y] : std::vector<std::pair<int, int>>{{20, 13}, {0, 0}, {40, 26}, {3, 25}}) {
    const torch::Tensor ref =
        net->forward(padded.narrow(2, y, 19).narrow(3, x, 19)).flatten();  // 19x19 around (x, y)
    const torch::Tensor got = torch::from_blob(const_cast<float*>(f.at(x, y)), {128}).clone();
    EXPECT_LT((got - ref).abs().max().item<double>(), 1e-3 * (1 + ref.abs().max().item<double>()))
        << x << "," << y;
  }
  // bf16 agrees to bf16 precision.
  sf::FeatureExtractorOptions o;
  o.precision = sf::FeaturePrecision::kBFloat16;
  const sf::FeatureMap fb = sf::FeatureExtractor(path, o).compute(p.a);
  ASSERT_EQ(fb.data.size(), f.data.size());
  double err = 0, norm = 0;
  for (size_t i = 0; i < f.data.size(); ++i) {
    err += (fb.data[i] - f.data[i]) * (fb.data[i] - f.data[i]);
    norm += f.data[i] * f.data[i];
  }
  EXPECT_LT(std::sqrt(err / norm), 0.05);

  // The previous frame is kept.
  sf::SequentialFeatures seq(fx);
  EXPECT_THROW(seq.current(), sf::Error);
  seq.push(p.a);
  EXPECT_FALSE(seq.hasPair());
  seq.push(p.b);
  ASSERT_TRUE(seq.hasPair());
  EXPECT_EQ(seq.previous().data, f.data);
  std::remove(path.c_str());
}

// Weight decay leaves the weights of dead filters subnormal after long runs; fp32 convolutions
// on them ran 30x slower. They are flushed to zero (counted), normal values are untouched, and
// the extractor's features equal those of the flushed network.
TEST(MatcherNetwork, SubnormalWeightsAreFlushedToZero) {
  torch::set_num_threads(1);
  sf::FeatureNetwork net = randomNetwork(true);
  const float tiny = std::numeric_limits<float>::min() / 8;  // subnormal
  {
    torch::NoGradGuard g;
    torch::Tensor w = net->convs()[3]->weight;
    w.narrow(0, 5, 2).fill_(tiny);            // two dead filters
    w.narrow(0, 9, 1).fill_(-tiny);           // negative subnormals too
    net->norms()[4]->running_mean[7] = tiny;  // a buffer
  }
  const torch::Tensor before = net->convs()[3]->weight.clone();
  const std::string path = tempPath("subnormal.sfnet");
  sf::saveFeatureNetwork(path, net);
  const ShiftedPair p = shiftedPair(33, 21, 0, 0, 4);
  const sf::FeatureMap with_subnormals = sf::FeatureExtractor(path).compute(p.a);

  const int64_t per_filter = before[0].numel();
  EXPECT_EQ(sf::flushSubnormalParameters(net), 3 * per_filter + 1);
  const torch::Tensor after = net->convs()[3]->weight;
  EXPECT_EQ(after.narrow(0, 5, 2).abs().max().item<float>(), 0.f);
  EXPECT_EQ(after.narrow(0, 9, 1).abs().max().item<float>(), 0.f);
  EXPECT_EQ(net->norms()[4]->running_mean[7].item<float>(), 0.f);
  EXPECT_TRUE(torch::equal(after.narrow(0, 0, 5), before.narrow(0, 0, 5)));
  EXPECT_EQ(sf::flushSubnormalParameters(net), 0);  // nothing left

  sf::saveFeatureNetwork(path, net);
  const sf::FeatureMap flushed = sf::FeatureExtractor(path).compute(p.a);
  ASSERT_EQ(flushed.data.size(), with_subnormals.data.size());
  double diff = 0;
  for (size_t i = 0; i < flushed.data.size(); ++i) {
    diff = std::max(diff, double(std::fabs(flushed.data[i] - with_subnormals.data[i])));
  }
  EXPECT_LT(diff, 1e-5);
  std::remove(path.c_str());
}

TEST(MatcherNetwork, ModelFileRoundTripAndBadFiles) {
  sf::FeatureNetwork net = randomNetwork(true);
  const std::string path = tempPath("model.sfnet");
  sf::saveFeatureNetwork(path, net, {{"iterations_done", 7}});
  nlohmann::json info;
  sf::FeatureNetwork back = sf::loadFeatureNetwork(path, &info);
  EXPECT_EQ(info.value("iterations_done", 0), 7);
  EXPECT_TRUE(back->config().last_relu);
  const torch::Tensor x = torch::randn({1, 3, 25, 30});
  EXPECT_TRUE(torch::equal(net->forward(x), back->forward(x)));

  expectErrorContaining(tempPath("does_not_exist.sfnet"), "does not exist");
  const std::string good = readAll(path);
  const std::string bad = tempPath("bad.sfnet");
  writeAll(bad, "PK\x03\x04 this is some other file");
  expectErrorContaining(bad, "bad magic");
  writeAll(bad, good.substr(0, good.size() - 100));
  expectErrorContaining(bad, "truncated");
  std::string flipped = good;
  flipped[flipped.size() - 5] ^= 0x40;
  writeAll(bad, flipped);
  expectErrorContaining(bad, "checksum");
  std::string other = good;
  const size_t at = other.find("\"channels\":[3,32,");
  ASSERT_NE(at, std::string::npos);
  other.replace(at, 17, "\"channels\":[3,16,");
  writeAll(bad, other);
  expectErrorContaining(bad, "incompatible");
  std::string cut_header = good.substr(0, good.find('\n') + 20);
  writeAll(bad, cut_header);
  expectErrorContaining(bad, "header");
  // The extractor reports the same errors.
  EXPECT_THROW(sf::FeatureExtractor(tempPath("does_not_exist.sfnet")), sf::Error);
  std::remove(bad.c_str());
  std::remove(path.c_str());
}

// int8 inference: per-channel weights and calibrated per-tensor activations give features close
// to fp32's; the calibration round-trips through the model file, and a model without one (or
// with a broken one) is refused with a message that says what to do.
TEST(MatcherNetwork, Int8InferenceAgreesWithFp32AndNeedsACalibration) {
  torch::set_num_threads(1);
  for (bool last_relu : {true, false}) {
    SCOPED_TRACE(last_relu ? "last ReLU" : "no last ReLU");
    sf::FeatureNetwork net = randomNetwork(last_relu);
    {
      // He-initialised weights keep the image's signal through the 9 layers (torch's default
      // init shrinks it ~2.5x per layer, leaving features that are mostly the BN offsets).
      torch::NoGradGuard g;
      for (const auto& conv : net->convs()) {
        const double fan_in = static_cast<double>(conv->weight[0].numel());
        conv->weight.normal_(0, std::sqrt(2.0 / fan_in));
      }
    }
    const ShiftedPair p = shiftedPair(64, 40, 3, 1, 21);
    const sf::Int8Calibration calib = sf::calibrateInt8(net, {p.a, p.b}, 0.9999, "test images");
    ASSERT_EQ(calib.activation_max.size(), 9u);
    const std::string path = tempPath("int8.sfnet");
    sf::saveFeatureNetwork(path, net, {{"purpose", "test"}}, calib);
    sf::Int8Calibration back;
    sf::loadFeatureNetwork(path, nullptr, &back);
    EXPECT_EQ(back.activation_max, calib.activation_max);
    EXPECT_EQ(back.input_max, calib.input_max);
    EXPECT_EQ(back.source, "test images");

    sf::FeatureExtractorOptions o;
    o.precision = sf::FeaturePrecision::kInt8;
    const sf::FeatureMap q = sf::FeatureExtractor(path, o).compute(p.b);
    const sf::FeatureMap f = sf::FeatureExtractor(path).compute(p.b);
    ASSERT_EQ(q.width, 64);
    ASSERT_EQ(q.height, 40);
    ASSERT_EQ(q.data.size(), f.data.size());
    // The error relative to the features' variation over the image (their per-channel mean
    // removed): a random network's features carry a large image-independent offset.
    std::vector<double> mean(f.dim, 0.0);
    for (size_t i = 0; i < f.data.size(); ++i) mean[i % f.dim] += f.data[i];
    for (double& m : mean) m /= static_cast<double>(f.width) * f.height;
    double err = 0, norm = 0;
    float min_value = 0;
    for (size_t i = 0; i < f.data.size(); ++i) {
      err += (q.data[i] - f.data[i]) * (q.data[i] - f.data[i]);
      norm += (f.data[i] - mean[i % f.dim]) * (f.data[i] - mean[i % f.dim]);
      min_value = std::min(min_value, q.data[i]);
    }
    // 8-bit activations through 9 layers of a random network: ~13 % of the variation (a planted
    // bug, the input's zero point at 0 instead of 128, gives ~100 %).
    EXPECT_LT(std::sqrt(err / norm), 0.25);
    EXPECT_GT(std::sqrt(err / norm), 1e-4);  // it really is a different path
    // Without the last ReLU the int8 output keeps its negative values.
    if (last_relu) {
      EXPECT_EQ(min_value, 0.f);
    } else {
      EXPECT_LT(min_value, 0.f);
    }

    // No calibration: int8 is refused, fp32 still works.
    const std::string plain = tempPath("no_calibration.sfnet");
    sf::saveFeatureNetwork(plain, net);
    try {
      sf::FeatureExtractor unused(plain, o);
      FAIL() << "int8 without a calibration";
    } catch (const sf::Error& e) {
      EXPECT_NE(std::string(e.what()).find("no int8 calibration"), std::string::npos) << e.what();
      EXPECT_NE(std::string(e.what()).find("sf_train --calibrate"), std::string::npos);
    }
    EXPECT_NO_THROW(sf::FeatureExtractor(plain).compute(p.a));
    // A calibration with the wrong number of layers or a non-positive range.
    std::string text = readAll(path);
    const size_t at = text.find("\"activation_max\":[");
    ASSERT_NE(at, std::string::npos);
    const size_t comma = text.find(',', at);
    std::string short_list = text;
    short_list.erase(at + 18, comma - (at + 18) + 1);  // drop the first range
    writeAll(plain, short_list);
    try {
      sf::Int8Calibration c;
      sf::loadFeatureNetwork(plain, nullptr, &c);
      FAIL() << "calibration of 8 layers accepted";
    } catch (const sf::Error& e) {
      EXPECT_NE(std::string(e.what()).find("8 layer ranges"), std::string::npos) << e.what();
    }
    std::string negative = text;
    negative.insert(at + 18, "-");
    writeAll(plain, negative);
    EXPECT_THROW(sf::FeatureExtractor(plain, o), sf::Error);
    std::remove(plain.c_str());
    std::remove(path.c_str());
  }
}
