#include "semantic_flow/matcher/match_training.h"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <numeric>
#include <sstream>

#include <ATen/autocast_mode.h>
#include <opencv2/imgcodecs.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/kitti_layout.h"

namespace semantic_flow {

// ---------------------------------------------------------------- loss

torch::Tensor softTargetCrossEntropy(const torch::Tensor& scores, const torch::Tensor& gt,
                                     const SoftTargetWeights& w) {
  if (scores.dim() != 2 || gt.dim() != 1 || gt.size(0) != scores.size(0)) {
    throw Error("softTargetCrossEntropy: need N x K scores and N ground-truth indices");
  }
  const int64_t k = scores.size(1);
  const torch::Tensor logp = torch::log_softmax(scores.to(torch::kFloat), 1);
  const torch::Tensor pos = torch::arange(k, torch::kLong).unsqueeze(0);
  const torch::Tensor dist = (pos - gt.to(torch::kLong).unsqueeze(1)).abs();
  const torch::Tensor target =
      torch::where(dist == 0, torch::full({}, w.d0),
                   torch::where(dist == 1, torch::full({}, w.d1),
                                torch::where(dist == 2, torch::full({}, w.d2), torch::zeros({}))));
  return -(target.to(torch::kFloat) * logp).sum(1).mean();
}

// ---------------------------------------------------------------- sampling

void SamplingOptions::validate() const {
  if (range < 2 || range % 2 != 0) throw Error("range must be even and >= 2");
  if (share < 1) throw Error("share must be >= 1");
  if (span < 0) throw Error("span must be >= 0");
}

size_t MatchTrainingSet::pixels() const {
  size_t n = 0;
  for (const Pair& p : pairs_) n += p.by_row.size();
  return n;
}

int MatchTrainingSet::addFolder(const std::string& dir) {
  int added = 0;
  for (const KittiPair& kp : listKittiPairs(dir)) {
    const std::string& gt_path = !kp.flow_noc.empty() ? kp.flow_noc : kp.flow_occ;
    if (gt_path.empty()) continue;
    const cv::Mat a = cv::imread(kp.image1, cv::IMREAD_COLOR);
    const cv::Mat b = cv::imread(kp.image2, cv::IMREAD_COLOR);
    if (a.empty() || b.empty())
      throw Error("cannot read the images of pair " + kp.id + " in " + dir);
    addPair(a, b, readKittiFlow(gt_path));
    ++added;
  }
  if (added == 0) throw Error("no pair with ground-truth flow in " + dir);
  return added;
}

size_t MatchTrainingSet::addPair(const cv::Mat& image1, const cv::Mat& image2,
                                 const FlowField& gt) {
  if (gt.size() != image1.size()) throw Error("ground truth and image sizes differ");
  if (image1.cols > 32000 || image1.rows > 32000 || image2.cols > 32000 || image2.rows > 32000) {
    throw Error("image too large for training");
  }
  Pair p;
  p.image1 = toBgr8(image1);
  p.image2 = toBgr8(image2);
  p.norm1 = ImageNormalisation::of(p.image1);
  p.norm2 = ImageNormalisation::of(p.image2);
  const int h = half_;
  const int w1 = image1.cols, h1 = image1.rows, w2 = image2.cols, h2 = image2.rows;
  for (int y = h; y < h1 - h; ++y) {
    const cv::Vec2f* f = gt.flow.ptr<cv::Vec2f>(y);
    const uint8_t* v = gt.valid.ptr<uint8_t>(y);
    for (int x = h; x < w1 - h; ++x) {
      if (!v[x] || !std::isfinite(f[x][0]) || !std::isfinite(f[x][1])) continue;
      const long tx = std::lround(x + f[x][0]), ty = std::lround(y + f[x][1]);
      if (tx < h || ty < h || tx >= w2 - h || ty >= h2 - h) continue;
      p.by_row.push_back({static_cast<int16_t>(x), static_cast<int16_t>(y),
                          static_cast<int16_t>(tx), static_cast<int16_t>(ty)});
    }
  }
  const size_t n = p.by_row.size();
  if (n == 0) return 0;
  p.by_col = p.by_row;
  std::sort(p.by_row.begin(), p.by_row.end(), [](const Match& a, const Match& b) {
    return a.ty != b.ty ? a.ty < b.ty : a.tx < b.tx;
  });
  std::sort(p.by_col.begin(), p.by_col.end(), [](const Match& a, const Match& b) {
    return a.tx != b.tx ? a.tx < b.tx : a.ty < b.ty;
  });
  pairs_.push_back(std::move(p));
  return n;
}

namespace {

// Copies the normalised window [x0, x0+w) x [y0, y0+h) of `img` into a 3 x h x w float block;
// pixels outside the image are 0 (the normalised mean), as in FeatureExtractor's padding.
void copyWindow(const cv::Mat& img, const ImageNormalisation& n, int x0, int y0, int w, int h,
                float* dst) {
  const int64_t plane = int64_t{w} * h;
  std::fill(dst, dst + 3 * plane, 0.f);
  const int xa = std::max(x0, 0), xb = std::min(x0 + w, img.cols);
  for (int yy = std::max(y0, 0); yy < std::min(y0 + h, img.rows); ++yy) {
    const uint8_t* row = img.ptr<uint8_t>(yy);
    for (int xx = xa; xx < xb; ++xx) {
      const int64_t o = int64_t{yy - y0} * w + (xx - x0);
      for (int c = 0; c < 3; ++c) dst[c * plane + o] = (row[3 * xx + c] - n.mean) * n.inv_std;
    }
  }
}

}  // namespace

StripBatch MatchTrainingSet::sampleDirection(int count, bool horizontal, const SamplingOptions& opt,
                                             std::mt19937_64& rng) const {
  if (pairs_.empty()) throw Error("training set is empty (no pixel with usable ground truth)");
  const int share = opt.share;
  const int span = share == 1 ? 0 : opt.span;
  const int R = opt.range, L = 2 * half_ + 1;
  const int out_len = span + R + 1;        // strip output positions
  const int in_len = out_len + 2 * half_;  // strip input length along the search direction

  StripBatch b;
  b.left = torch::empty({count, 3, L, L});
  b.strips = horizontal ? torch::empty({count, 3, L, in_len}) : torch::empty({count, 3, in_len, L});
  b.strip_of = torch::empty({count}, torch::kLong);
  b.offset = torch::empty({count}, torch::kLong);
  float* left = b.left.data_ptr<float>();
  float* strips = b.strips.data_ptr<float>();
  int64_t* strip_of = b.strip_of.data_ptr<int64_t>();
  int64_t* offset = b.offset.data_ptr<int64_t>();

  // Pairs weighted by their number of usable pixels, so every pixel is equally likely.
  std::vector<double> weights;
  for (const Pair& p : pairs_) weights.push_back(static_cast<double>(p.by_row.size()));
  std::discrete_distribution<size_t> pick_pair(weights.begin(), weights.end());

  int filled = 0, strips_used = 0;
  std::vector<size_t> members;
  while (filled < count) {
    const Pair& p = pairs_[pick_pair(rng)];
    const std::vector<Match>& sorted = horizontal ? p.by_row : p.by_col;
    const Match& anchor = sorted[std::uniform_int_distribution<size_t>(0, sorted.size() - 1)(rng)];
    // Along the search direction: a = position (tx or ty), c = the fixed row or column.
    const int a_anchor = horizontal ? anchor.tx : anchor.ty;
    const int c = horizontal ? anchor.ty : anchor.tx;
    const int shift = span > 0 ? std::uniform_int_distribution<int>(0, span)(rng) : 0;
    const int a_lo = a_anchor - shift;   // members' matches lie in [a_lo, a_lo + span]
    const int first_pos = a_lo - R / 2;  // target coordinate of strip output position 0

    const auto key_less = [horizontal](const Match& m, std::pair<int, int> k) {
      const int mc = horizontal ? m.ty : m.tx, ma = horizontal ? m.tx : m.ty;
      return mc != k.first ? mc < k.first : ma < k.second;
    };
    const auto lo =
        std::lower_bound(sorted.begin(), sorted.end(), std::make_pair(c, a_lo), key_less);
    const auto hi =
        std::lower_bound(lo, sorted.end(), std::make_pair(c, a_lo + span + 1), key_less);
    const size_t n = static_cast<size_t>(hi - lo);  // >= 1: the anchor is in range
    const size_t take =
        std::min<size_t>({static_cast<size_t>(share), n, static_cast<size_t>(count - filled)});
    members.resize(n);
    std::iota(members.begin(), members.end(), size_t{0});
    for (size_t i = 0; i < take; ++i) {
      std::swap(members[i], members[std::uniform_int_distribution<size_t>(i, n - 1)(rng)]);
    }

    const int s = strips_used++;
    if (horizontal) {
      copyWindow(p.image2, p.norm2, first_pos - half_, c - half_, in_len, L,
                 strips + int64_t{s} * 3 * L * in_len);
    } else {
      copyWindow(p.image2, p.norm2, c - half_, first_pos - half_, L, in_len,
                 strips + int64_t{s} * 3 * L * in_len);
    }
    for (size_t i = 0; i < take; ++i) {
      const Match& m = *(lo + static_cast<std::ptrdiff_t>(members[i]));
      copyWindow(p.image1, p.norm1, m.x - half_, m.y - half_, L, L,
                 left + int64_t{filled} * 3 * L * L);
      strip_of[filled] = s;
      offset[filled] = (horizontal ? m.tx : m.ty) - R / 2 - first_pos;
      ++filled;
    }
  }
  b.strips = b.strips.narrow(0, 0, strips_used);
  return b;
}

ExampleBatch MatchTrainingSet::sample(int count, const SamplingOptions& opt,
                                      std::mt19937_64& rng) const {
  opt.validate();
  if (count < 1) throw Error("sample count must be positive");
  ExampleBatch b;
  b.horizontal = sampleDirection(count, true, opt, rng);
  b.vertical = sampleDirection(count, false, opt, rng);
  return b;
}

torch::Tensor stripScores(const torch::Tensor& left, const torch::Tensor& strips,
                          const torch::Tensor& strip_of, const torch::Tensor& offset, int range) {
  const torch::Tensor sel = strips.index_select(0, strip_of);               // P x D x W
  const torch::Tensor all = torch::bmm(left.unsqueeze(1), sel).squeeze(1);  // P x W
  const torch::Tensor idx = offset.unsqueeze(1) + torch::arange(range + 1, torch::kLong);
  return all.gather(1, idx);
}

// ---------------------------------------------------------------- trainer

Bf16Autocast::Bf16Autocast(bool enabled)
    : enabled_(enabled),
      previous_(at::autocast::is_cpu_enabled()),
      previous_dtype_(at::autocast::get_autocast_cpu_dtype()) {
  if (!enabled_) return;
  at::autocast::set_cpu_enabled(true);
  at::autocast::set_autocast_cpu_dtype(at::kBFloat16);
  at::autocast::increment_nesting();
}

Bf16Autocast::~Bf16Autocast() {
  if (!enabled_) return;
  if (at::autocast::decrement_nesting() == 0) at::autocast::clear_cache();
  at::autocast::set_cpu_enabled(previous_);
  at::autocast::set_autocast_cpu_dtype(previous_dtype_);
}

nlohmann::json TrainerOptions::toJson() const {
  return {{"iterations", iterations},
          {"batch", batch},
          {"range", sampling.range},
          {"share", sampling.share},
          {"span", sampling.share == 1 ? 0 : sampling.span},
          {"lr", lr},
          {"lr_schedule", "halved at 40/60/80 %"},
          {"weight_decay", weight_decay},
          {"optimizer", "adam"},
          {"bf16", bf16},
          {"channels_last", channels_last},
          {"seed", seed},
          {"soft_target", {0.5, 0.2, 0.05}}};
}

namespace {
torch::Tensor layout(const torch::Tensor& t, bool channels_last) {
  return channels_last ? t.contiguous(at::MemoryFormat::ChannelsLast) : t.contiguous();
}
}  // namespace

MatchValidationSet::MatchValidationSet(const MatchTrainingSet& source, int patches, int range,
                                       uint64_t seed, int chunk)
    : range_(range), patches_(patches) {
  std::mt19937_64 rng(seed);
  SamplingOptions opt;
  opt.range = range;
  opt.share = 1;
  opt.span = 0;
  for (int done = 0; done < patches; done += chunk) {
    chunks_.push_back(source.sample(std::min(chunk, patches - done), opt, rng));
  }
}

MatchTrainer::MatchTrainer(const FeatureNetworkConfig& config, const TrainerOptions& options,
                           const MatchTrainingSet& train)
    : config_(config), options_(options), train_(train), net_(nullptr), rng_(options.seed) {
  options_.sampling.validate();
  if (options_.iterations < 1 || options_.batch < 1)
    throw Error("iterations and batch must be > 0");
  torch::manual_seed(options_.seed);
  net_ = FeatureNetwork(config_);
  if (options_.channels_last) {
    torch::NoGradGuard no_grad;
    for (auto& p : net_->parameters()) {
      if (p.dim() == 4) p.set_data(p.contiguous(at::MemoryFormat::ChannelsLast));
    }
  }
  optimizer_ = std::make_unique<torch::optim::Adam>(
      net_->parameters(),
      torch::optim::AdamOptions(options_.lr).weight_decay(options_.weight_decay));
}

double MatchTrainer::learningRateAt(int iteration) const {
  const double f = static_cast<double>(iteration) / options_.iterations;
  double lr = options_.lr;
  for (double m : {0.4, 0.6, 0.8}) {
    if (f >= m) lr *= 0.5;
  }
  return lr;
}

torch::Tensor MatchTrainer::batchLoss(const ExampleBatch& batch, ValidationResult* stats) {
  const int R = options_.sampling.range;
  const bool cl = options_.channels_last;
  Bf16Autocast autocast(options_.bf16);
  const int64_t ph = batch.horizontal.left.size(0);
  // Both directions' left patches in one pass: one set of batch-norm statistics.
  const torch::Tensor left_in =
      layout(torch::cat({batch.horizontal.left, batch.vertical.left}), cl);
  const torch::Tensor left = net_->forward(left_in).flatten(1);  // P x D
  const torch::Tensor sh = net_->forward(layout(batch.horizontal.strips, cl)).squeeze(2);
  const torch::Tensor sv = net_->forward(layout(batch.vertical.strips, cl)).squeeze(3);
  const torch::Tensor score_h =
      stripScores(left.narrow(0, 0, ph), sh, batch.horizontal.strip_of, batch.horizontal.offset, R);
  const torch::Tensor score_v = stripScores(left.narrow(0, ph, left.size(0) - ph), sv,
                                            batch.vertical.strip_of, batch.vertical.offset, R);
  const torch::Tensor gt_h = torch::full({score_h.size(0)}, R / 2, torch::kLong);
  const torch::Tensor gt_v = torch::full({score_v.size(0)}, R / 2, torch::kLong);
  const torch::Tensor loss =
      0.5 * (softTargetCrossEntropy(score_h, gt_h) + softTargetCrossEntropy(score_v, gt_v));
  if (stats) {
    const auto within = [R](const torch::Tensor& s) {
      return ((s.argmax(1) - R / 2).abs() <= 3).sum().item<int64_t>();
    };
    stats->accuracy_h += static_cast<double>(within(score_h));
    stats->accuracy_v += static_cast<double>(within(score_v));
    stats->examples += static_cast<int>(score_h.size(0));
  }
  return loss;
}

double MatchTrainer::step() {
  const double lr = learningRateAt(iteration_);
  for (auto& group : optimizer_->param_groups()) {
    static_cast<torch::optim::AdamOptions&>(group.options()).lr(lr);
  }
  net_->train();
  const ExampleBatch batch = train_.sample(options_.batch, options_.sampling, rng_);
  optimizer_->zero_grad();
  torch::Tensor loss = batchLoss(batch, nullptr);
  loss.backward();
  optimizer_->step();
  ++iteration_;
  const double value = loss.item<double>();
  if (!std::isfinite(value)) {
    throw Error("training diverged (non-finite loss) at iteration " + std::to_string(iteration_));
  }
  return value;
}

ValidationResult MatchTrainer::validate(const MatchValidationSet& val) {
  if (val.range() != options_.sampling.range) throw Error("validation set has another range");
  torch::NoGradGuard no_grad;
  net_->eval();
  ValidationResult r;
  double loss_sum = 0;
  for (const ExampleBatch& b : val.chunks()) {
    const int before = r.examples;
    loss_sum += batchLoss(b, &r).item<double>() * (r.examples - before);
  }
  net_->train();
  if (r.examples > 0) {
    r.loss = loss_sum / r.examples;
    r.accuracy_h *= 100.0 / r.examples;
    r.accuracy_v *= 100.0 / r.examples;
  }
  return r;
}

void MatchTrainer::saveCheckpoint(const std::string& path, const nlohmann::json& extra) const {
  torch::serialize::OutputArchive archive;
  torch::serialize::OutputArchive model, optim;
  net_->save(model);
  optimizer_->save(optim);
  archive.write("model", model);
  archive.write("optimizer", optim);
  archive.write("iteration", c10::IValue(static_cast<int64_t>(iteration_)));
  std::ostringstream rng;
  rng << rng_;
  archive.write("rng", c10::IValue(rng.str()));
  archive.write("config", c10::IValue(config_.toJson().dump()));
  archive.write("options", c10::IValue(options_.toJson().dump()));
  archive.write("extra", c10::IValue(extra.dump()));
  const std::string tmp = path + ".tmp";
  try {
    archive.save_to(tmp);
  } catch (const c10::Error& e) {
    throw Error("cannot write checkpoint " + tmp + ": " + e.what_without_backtrace());
  }
  if (std::rename(tmp.c_str(), path.c_str()) != 0)
    throw Error("cannot rename checkpoint to " + path);
}

nlohmann::json MatchTrainer::loadCheckpoint(const std::string& path) {
  torch::serialize::InputArchive archive;
  try {
    archive.load_from(path);
  } catch (const c10::Error& e) {
    throw Error("cannot read checkpoint " + path + ": " + e.what_without_backtrace());
  }
  const auto read_string = [&](const char* key) {
    c10::IValue v;
    if (!archive.try_read(key, v) || !v.isString())
      throw Error("checkpoint " + path + " lacks " + key);
    return v.toStringRef();
  };
  if (read_string("config") != config_.toJson().dump()) {
    throw Error("checkpoint " + path +
                " was written for another network: " + read_string("config"));
  }
  nlohmann::json saved = nlohmann::json::parse(read_string("options"));
  nlohmann::json mine = options_.toJson();
  saved.erase("iterations");
  mine.erase("iterations");
  if (saved != mine) {
    throw Error("checkpoint " + path + " was written with other training options: " + saved.dump());
  }
  try {
    torch::serialize::InputArchive model, optim;
    archive.read("model", model);
    archive.read("optimizer", optim);
    net_->load(model);
    optimizer_->load(optim);
    c10::IValue it;
    archive.read("iteration", it);
    iteration_ = static_cast<int>(it.toInt());
  } catch (const c10::Error& e) {
    throw Error("corrupt checkpoint " + path + ": " + e.what_without_backtrace());
  }
  std::istringstream rng(read_string("rng"));
  rng >> rng_;
  if (!rng) throw Error("corrupt RNG state in checkpoint " + path);
  if (options_.channels_last) {
    torch::NoGradGuard no_grad;
    for (auto& p : net_->parameters()) {
      if (p.dim() == 4) p.set_data(p.contiguous(at::MemoryFormat::ChannelsLast));
    }
  }
  return nlohmann::json::parse(read_string("extra"));
}

}  // namespace semantic_flow
