// sf_train: trains the siamese matching network (paper Sec. 3.2) on KITTI-layout folders with
// ground-truth flow, with a progress bar, periodic validation, resumable checkpoints and a
// model file (usable by FeatureExtractor) rewritten at every checkpoint.
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <numeric>
#include <sstream>

#include <torch/torch.h>
#include <opencv2/imgcodecs.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/io/cli_args.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/kitti_layout.h"
#include "semantic_flow/matcher/feature_extractor.h"
#include "semantic_flow/matcher/match_training.h"

namespace sf = semantic_flow;
namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

namespace {

std::vector<std::string> splitList(const std::string& s) {
  std::vector<std::string> out;
  std::stringstream ss(s);
  std::string item;
  while (std::getline(ss, item, ',')) {
    if (!item.empty()) out.push_back(item);
  }
  return out;
}

std::string formatDuration(double seconds) {
  const long s = std::lround(std::max(seconds, 0.0));
  char buf[32];
  std::snprintf(buf, sizeof buf, "%ld:%02ld:%02ld", s / 3600, (s / 60) % 60, s % 60);
  return buf;
}

// CliArgs keeps one value per option; "--data A --data B" is folded into "--data A,B" first.
std::vector<std::string> foldRepeated(int argc, char** argv, const std::string& name) {
  std::vector<std::string> out{argv[0]};
  std::string joined;
  int at = -1;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "--" + name && i + 1 < argc) {
      joined += (joined.empty() ? "" : ",") + std::string(argv[++i]);
      if (at < 0) {
        at = static_cast<int>(out.size());
        out.push_back("--" + name);
        out.push_back("");
      }
    } else {
      out.push_back(a);
    }
  }
  if (at >= 0) out[at + 1] = joined;
  return out;
}

struct Progress {
  bool tty = isatty(STDERR_FILENO) != 0;
  int log_every = 50;
  std::string val_text = "val -";

  void show(int it, int total, double loss, double lr, double s_per_it, bool force) const {
    if (!tty && !force && it % log_every != 0) return;
    const int width = 24;
    const int done = static_cast<int>(static_cast<double>(it) / total * width);
    std::string bar(done, '#');
    bar.resize(width, '-');
    char line[256];
    std::snprintf(line, sizeof line, "[%s] %d/%d loss %.4f lr %.2g %.3f s/it ETA %s | %s",
                  bar.c_str(), it, total, loss, lr, s_per_it,
                  formatDuration(s_per_it * (total - it)).c_str(), val_text.c_str());
    std::cerr << (tty ? "\r" : "") << line << (tty ? "\033[K" : "\n") << std::flush;
  }
};

// --evaluate: the inference path on held-out pairs. Full-image features (one padded forward
// pass per image) in fp32 and bf16: time per image, bf16-vs-fp32 agreement, and the same
// "argmax within 3 px" accuracy as the training validation, but searched on the full-image
// features (R+1 positions along the GT match's row and column, inside the image).
int evaluate(const sf::CliArgs& args) {
  const std::string model = args.get("evaluate");
  const int range = args.getInt("range");
  const int max_pairs = args.getInt("eval-pairs");
  std::vector<sf::KittiPair> pairs;
  for (const auto& d : splitList(args.get("val"))) {
    for (const auto& p : sf::listKittiPairs(d)) {
      if (!p.flow_noc.empty() || !p.flow_occ.empty()) pairs.push_back(p);
    }
  }
  if (pairs.size() > static_cast<size_t>(max_pairs)) pairs.resize(max_pairs);
  if (pairs.empty()) throw sf::Error("--evaluate: no validation pair with ground truth");
  struct Stat {
    std::vector<double> seconds;
    long ok_h = 0, ok_v = 0, n = 0;
  };
  std::vector<sf::FeaturePrecision> precisions{sf::FeaturePrecision::kFloat32,
                                               sf::FeaturePrecision::kBFloat16};
  {
    sf::Int8Calibration calibration;
    sf::loadFeatureNetwork(model, nullptr, &calibration);
    if (!calibration.empty()) precisions.push_back(sf::FeaturePrecision::kInt8);
  }
  std::vector<Stat> stats(precisions.size());
  // Per reduced precision: squared feature error and norm against fp32, same-argmax counts.
  std::vector<double> err2(precisions.size()), norm2(precisions.size());
  std::vector<long> agree(precisions.size());
  long agree_n = 0;
  std::vector<sf::FeatureExtractor> extractors;
  for (auto p : precisions) {
    sf::FeatureExtractorOptions o;
    o.precision = p;
    o.threads = args.getInt("threads");
    extractors.emplace_back(model, o);
  }
  for (const auto& kp : pairs) {
    const cv::Mat a = cv::imread(kp.image1, cv::IMREAD_COLOR);
    const cv::Mat b = cv::imread(kp.image2, cv::IMREAD_COLOR);
    const sf::FlowField gt = sf::readKittiFlow(!kp.flow_noc.empty() ? kp.flow_noc : kp.flow_occ);
    std::vector<std::vector<int>> best(precisions.size());
    std::vector<sf::FeatureMap> fa(precisions.size());
    for (size_t k = 0; k < precisions.size(); ++k) {
      const auto t0 = Clock::now();
      fa[k] = extractors[k].compute(a);
      stats[k].seconds.push_back(std::chrono::duration<double>(Clock::now() - t0).count());
      const sf::FeatureMap fb = extractors[k].compute(b);
      // Every 7th pixel with GT whose match is inside the image.
      long idx = 0;
      for (int y = 0; y < a.rows; ++y) {
        for (int x = 0; x < a.cols; ++x) {
          if (!gt.valid.at<uint8_t>(y, x) || (idx++ % 7) != 0) continue;
          const cv::Vec2f f = gt.flow.at<cv::Vec2f>(y, x);
          const int tx = static_cast<int>(std::lround(x + f[0]));
          const int ty = static_cast<int>(std::lround(y + f[1]));
          if (tx < 0 || ty < 0 || tx >= b.cols || ty >= b.rows) continue;
          const float* q = fa[k].at(x, y);
          for (int dir = 0; dir < 2; ++dir) {
            int arg = 0;
            float top = -INFINITY;
            for (int d = -range / 2; d <= range / 2; ++d) {
              const int cx = dir == 0 ? tx + d : tx, cy = dir == 0 ? ty : ty + d;
              if (cx < 0 || cy < 0 || cx >= b.cols || cy >= b.rows) continue;
              const float s = std::inner_product(q, q + fb.dim, fb.at(cx, cy), 0.f);
              if (s > top) top = s, arg = d;
            }
            const bool ok = std::abs(arg) <= 3;
            (dir == 0 ? stats[k].ok_h : stats[k].ok_v) += ok;
            best[k].push_back(arg);
          }
          ++stats[k].n;
        }
      }
    }
    for (size_t k = 1; k < precisions.size(); ++k) {
      for (size_t i = 0; i < fa[0].data.size(); ++i) {
        const double e = fa[k].data[i] - fa[0].data[i];
        err2[k] += e * e;
        norm2[k] += double(fa[0].data[i]) * fa[0].data[i];
      }
      for (size_t i = 0; i < best[0].size(); ++i) agree[k] += best[0][i] == best[k][i];
    }
    agree_n += static_cast<long>(best[0].size());
  }
  std::printf("model %s, %zu pairs (%dx%d), range %d, %d threads\n", model.c_str(), pairs.size(),
              extractors[0].compute(cv::imread(pairs[0].image1)).width,
              cv::imread(pairs[0].image1).rows, range, args.getInt("threads"));
  for (size_t k = 0; k < precisions.size(); ++k) {
    std::vector<double> s = stats[k].seconds;
    std::sort(s.begin(), s.end());
    std::printf(
        "%s: forward %.3f s/image (median of %zu, min %.3f), within 3 px: h %.2f %% v %.2f %% "
        "(%ld pixels)\n",
        sf::toString(precisions[k]), s[s.size() / 2], s.size(), s.front(),
        100.0 * stats[k].ok_h / stats[k].n, 100.0 * stats[k].ok_v / stats[k].n, stats[k].n);
  }
  for (size_t k = 1; k < precisions.size(); ++k) {
    std::printf("%s vs fp32: relative L2 feature error %.2e, same argmax %.2f %%\n",
                sf::toString(precisions[k]), std::sqrt(err2[k] / norm2[k]),
                100.0 * agree[k] / agree_n);
  }
  if (precisions.size() < 3) std::printf("int8: the model has no int8 calibration\n");
  return 0;
}

// Both images of `count` pairs spread evenly over the folders' pairs: the int8 calibration set.
std::vector<cv::Mat> calibrationImages(const std::vector<std::string>& dirs, int count) {
  std::vector<sf::KittiPair> pairs;
  for (const auto& d : dirs) {
    const auto more = sf::listKittiPairs(d);
    pairs.insert(pairs.end(), more.begin(), more.end());
  }
  if (pairs.empty() || count < 1) throw sf::Error("int8 calibration: no image pairs in --data");
  std::vector<cv::Mat> images;
  const size_t n = std::min(pairs.size(), static_cast<size_t>(count));
  for (size_t i = 0; i < n; ++i) {
    const sf::KittiPair& p = pairs[i * pairs.size() / n];
    for (const std::string& f : {p.image1, p.image2}) {
      cv::Mat m = cv::imread(f, cv::IMREAD_COLOR);
      if (m.empty()) throw sf::Error("int8 calibration: cannot read " + f);
      images.push_back(std::move(m));
    }
  }
  return images;
}

// The int8 ranges of `net` measured on calibrationImages(dirs, --calibration-pairs).
sf::Int8Calibration calibrateOn(sf::FeatureNetwork& net, const std::vector<std::string>& dirs,
                                const sf::CliArgs& args) {
  const std::vector<cv::Mat> images = calibrationImages(dirs, args.getInt("calibration-pairs"));
  std::string source = std::to_string(images.size()) + " images of";
  for (const auto& d : dirs) source += " " + d;
  return sf::calibrateInt8(net, images, args.getDouble("calibration-quantile"), source);
}

// --calibrate: measures the int8 ranges of an existing model and rewrites its header.
int calibrate(const sf::CliArgs& args, const std::vector<std::string>& data_dirs) {
  const std::string model = args.get("calibrate");
  nlohmann::json info;
  sf::FeatureNetwork net = sf::loadFeatureNetwork(model, &info);
  const auto t0 = Clock::now();
  const sf::Int8Calibration c = calibrateOn(net, data_dirs, args);
  sf::saveFeatureNetwork(model, net, info, c);
  std::printf("sf_train: int8 calibration of %s from %s (quantile %g) in %.1f s: input %.3f,",
              model.c_str(), c.source.c_str(), c.quantile,
              std::chrono::duration<double>(Clock::now() - t0).count(), c.input_max);
  for (float v : c.activation_max) std::printf(" %.3f", v);
  std::printf("\n");
  return 0;
}

int run(int argc, char** argv) {
  const std::vector<std::string> folded = foldRepeated(argc, argv, "data");
  std::vector<const char*> cargv;
  for (const auto& s : folded) cargv.push_back(s.c_str());

  sf::CliArgs args("sf_train", "Trains the siamese matching network on KITTI-layout folders.");
  args.option("data", "DIR", "training folder with GT flow (repeat or comma-separate)")
      .option("val", "DIR", "held-out validation folder(s), comma-separated (training, --evaluate)")
      .option("out", "FILE", "model file, rewritten at every checkpoint")
      .option("evaluate", "MODEL", "instead of training: full-image inference check on --val")
      .option("calibrate", "MODEL",
              "instead of training: measure the int8 ranges on --data and write them into MODEL")
      .option("calibration-pairs", "N", "pairs (both images) of the int8 calibration", false, "4")
      .option("calibration-quantile", "Q", "quantile of |activation| kept by int8", false, "0.9999")
      .option("eval-pairs", "N", "pairs used by --evaluate", false, "5")
      .option("iterations", "N", "iterations (the LR schedule spans them)", false, "20000")
      .option("seed", "S", "seed of initialisation and sampling", false, "1")
      .option("resume", "CKPT", "continue from this checkpoint")
      .option("checkpoint", "FILE", "checkpoint path (default: <out>.ckpt)")
      .option("checkpoint-every", "N", "iterations between checkpoints", false, "1000")
      .option("val-every", "N", "iterations between validations", false, "500")
      .option("val-patches", "N", "validation patches (each: one h and one v example)", false,
              "512")
      .option("val-seed", "S", "seed of the validation sample", false, "7")
      .option("batch", "N", "horizontal (= vertical) examples per iteration", false, "128")
      .option("range", "R", "search range: R+1 positions per example", false, "200")
      .option("share", "K", "left patches per right strip (1 = plain)", false, "16")
      .option("span", "PX", "spread of matches sharing a strip", false, "200")
      .option("lr", "X", "initial Adam learning rate", false, "0.01")
      .option("weight-decay", "X", "Adam weight decay", false, "5e-4")
      .option("threads", "N", "torch intra-op threads", false, "2")
      .option("log-every", "N", "iterations per log line when stderr is not a terminal", false,
              "50")
      .flag("no-last-relu", "no ReLU after the last convolution (Luo et al. 2016)")
      .flag("no-bf16", "train in float32 instead of bf16 autocast")
      .flag("no-channels-last", "NCHW instead of NHWC activations");
  if (!args.parse(static_cast<int>(cargv.size()), cargv.data())) return 0;
  if (args.has("evaluate")) {
    if (!args.has("val")) throw sf::Error("--evaluate needs --val");
    torch::set_num_threads(args.getInt("threads"));
    return evaluate(args);
  }
  if (args.has("calibrate")) {
    if (!args.has("data")) throw sf::Error("--calibrate needs --data (the calibration images)");
    torch::set_num_threads(args.getInt("threads"));
    return calibrate(args, splitList(args.get("data")));
  }
  if (!args.has("data") || !args.has("out") || !args.has("val")) {
    throw sf::Error("--data, --val and --out are required");
  }

  std::string command;
  for (int i = 0; i < argc; ++i) command += (i ? " " : "") + std::string(argv[i]);

  torch::set_num_threads(args.getInt("threads"));
  sf::FeatureNetworkConfig config;
  config.last_relu = !args.getFlag("no-last-relu");
  sf::TrainerOptions opt;
  opt.iterations = args.getInt("iterations");
  opt.batch = args.getInt("batch");
  opt.sampling.range = args.getInt("range");
  opt.sampling.share = args.getInt("share");
  opt.sampling.span = opt.sampling.share == 1 ? 0 : args.getInt("span");
  opt.lr = args.getDouble("lr");
  opt.weight_decay = args.getDouble("weight-decay");
  opt.bf16 = !args.getFlag("no-bf16");
  opt.channels_last = !args.getFlag("no-channels-last");
  opt.seed = static_cast<uint64_t>(std::stoull(args.get("seed")));
  const std::string out = args.get("out");
  const std::string ckpt = args.has("checkpoint") ? args.get("checkpoint") : out + ".ckpt";
  const int ckpt_every = args.getInt("checkpoint-every");
  const int val_every = args.getInt("val-every");

  const auto t_load = Clock::now();
  sf::MatchTrainingSet train(config.halfWindow()), val(config.halfWindow());
  const std::vector<std::string> data_dirs = splitList(args.get("data"));
  const std::vector<std::string> val_dirs = splitList(args.get("val"));
  int train_pairs = 0, val_pairs = 0;
  for (const auto& d : data_dirs) train_pairs += train.addFolder(d);
  for (const auto& d : val_dirs) val_pairs += val.addFolder(d);
  const sf::MatchValidationSet val_set(val, args.getInt("val-patches"), opt.sampling.range,
                                       std::stoull(args.get("val-seed")));
  std::cerr << "sf_train: " << train_pairs << " training pairs (" << train.pixels()
            << " usable pixels), " << val_pairs << " validation pairs, " << val_set.patches()
            << " validation patches; loaded in "
            << std::chrono::duration<double>(Clock::now() - t_load).count() << " s\n";

  sf::MatchTrainer trainer(config, opt, train);
  nlohmann::json history = nlohmann::json::array();
  double elapsed_before = 0;  // training time of earlier runs (resume)
  if (args.has("resume")) {
    const nlohmann::json extra = trainer.loadCheckpoint(args.get("resume"));
    history = extra.value("history", nlohmann::json::array());
    elapsed_before = extra.value("train_seconds", 0.0);
    std::cerr << "sf_train: resumed " << args.get("resume") << " at iteration "
              << trainer.iteration() << "\n";
  }

  Progress progress;
  progress.log_every = std::max(1, args.getInt("log-every"));
  if (!history.empty()) {
    const auto& h = history.back();
    char buf[96];
    std::snprintf(buf, sizeof buf, "val@%d h %.1f%% v %.1f%%", h.value("iteration", 0),
                  h.value("accuracy_h", 0.0), h.value("accuracy_v", 0.0));
    progress.val_text = buf;
  }

  const auto t0 = Clock::now();
  const int start_iteration = trainer.iteration();
  const auto seconds = [&] { return std::chrono::duration<double>(Clock::now() - t0).count(); };
  const auto save = [&](bool final_save) {
    nlohmann::json info = {{"iterations_done", trainer.iteration()},
                           {"iterations_planned", opt.iterations},
                           {"train_seconds", elapsed_before + seconds()},
                           {"train_data", data_dirs},
                           {"train_pairs", train_pairs},
                           {"val_data", val_dirs},
                           {"val_patches", val_set.patches()},
                           {"options", opt.toJson()},
                           {"threads", args.getInt("threads")},
                           {"history", history},
                           {"command", command},
                           {"final", final_save}};
    // The final model gets its int8 ranges (fp32 passes over a few full training images:
    // seconds, too slow for every checkpoint).
    sf::Int8Calibration calibration;
    if (final_save) {
      calibration = calibrateOn(trainer.network(), data_dirs, args);
      trainer.network()->train();
    }
    sf::saveFeatureNetwork(out, trainer.network(), info, calibration);
    trainer.saveCheckpoint(ckpt, info);
  };
  double loss_avg = 0;
  int loss_n = 0;
  double shown_loss = NAN;
  while (trainer.iteration() < opt.iterations) {
    const double lr = trainer.learningRate();
    const double loss = trainer.step();
    loss_avg += loss;
    ++loss_n;
    const int it = trainer.iteration();
    if (it % progress.log_every == 0 || progress.tty) {
      shown_loss = loss_avg / loss_n;
      if (it % progress.log_every == 0) loss_avg = 0, loss_n = 0;
    }
    const double s_per_it = seconds() / (it - start_iteration);
    bool force = false;
    if (it % val_every == 0 || it == opt.iterations) {
      const auto tv = Clock::now();
      const sf::ValidationResult v = trainer.validate(val_set);
      history.push_back({{"iteration", it},
                         {"accuracy_h", v.accuracy_h},
                         {"accuracy_v", v.accuracy_v},
                         {"loss", v.loss},
                         {"train_loss", shown_loss},
                         {"seconds", elapsed_before + seconds()}});
      char buf[96];
      std::snprintf(buf, sizeof buf, "val@%d h %.1f%% v %.1f%% (loss %.3f, %.1f s)", it,
                    v.accuracy_h, v.accuracy_v, v.loss,
                    std::chrono::duration<double>(Clock::now() - tv).count());
      progress.val_text = buf;
      force = true;
    }
    if (it % ckpt_every == 0 || it == opt.iterations) save(it == opt.iterations);
    progress.show(it, opt.iterations, shown_loss, lr, s_per_it, force);
  }
  if (progress.tty) std::cerr << "\n";
  std::cerr << "sf_train: done, " << trainer.iteration() << " iterations in "
            << formatDuration(elapsed_before + seconds()) << "; model " << out << ", checkpoint "
            << ckpt << "\n";
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const sf::Error& e) {
    std::cerr << "sf_train: " << e.what() << "\n";
  } catch (const c10::Error& e) {
    std::cerr << "sf_train: torch error: " << e.what_without_backtrace() << "\n";
  } catch (const std::exception& e) {
    std::cerr << "sf_train: " << e.what() << "\n";
  }
  return 1;
}
