// sf_train: trains the siamese matching network (paper Sec. 3.2) on KITTI-layout folders with
// ground-truth flow, with a progress bar, periodic validation, resumable checkpoints and a
// model file (usable by FeatureExtractor) rewritten at every checkpoint.
#include <unistd.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <iostream>
#include <sstream>

#include <torch/torch.h>

#include "semantic_flow/error.h"
#include "semantic_flow/io/cli_args.h"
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

int run(int argc, char** argv) {
  const std::vector<std::string> folded = foldRepeated(argc, argv, "data");
  std::vector<const char*> cargv;
  for (const auto& s : folded) cargv.push_back(s.c_str());

  sf::CliArgs args("sf_train", "Trains the siamese matching network on KITTI-layout folders.");
  args.option("data", "DIR", "training folder with GT flow (repeat or comma-separate)", true)
      .option("val", "DIR", "held-out validation folder(s), comma-separated", true)
      .option("out", "FILE", "model file, rewritten at every checkpoint", true)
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
    sf::saveFeatureNetwork(out, trainer.network(), info);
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
