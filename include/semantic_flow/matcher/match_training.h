#pragma once
// Training of the feature network (paper Sec. 3.2). For a left pixel with ground truth, the
// 19x19 patch around it in frame 1 is matched against a horizontal 19x(19+R) and a vertical
// (19+R)x19 strip of frame 2 centred on the ground-truth match; a softmax over the R+1
// positions is trained with cross entropy against the soft target 0.5 / 0.2 / 0.05 at distance
// 0 / 1 / 2 px.
//
// Strip sharing (../shared/notes/cpu-budget.md): the right strips cost ~30x more than the left
// patches. Left pixels whose rounded GT matches lie on the same target row (horizontal
// examples) or column (vertical) within `span` px of each other share one longer strip that
// covers all their search windows; each still gets its own window of R+1 positions centred on
// its own match, so the loss is the paper's, only the sampling of pixels is grouped. share=1
// (span 0) is the plain, ungrouped scheme.
#include <cstdint>
#include <random>
#include <string>
#include <vector>

#include <torch/torch.h>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>

#include "semantic_flow/flow_field.h"
#include "semantic_flow/matcher/feature_network.h"

namespace semantic_flow {

struct SoftTargetWeights {
  double d0 = 0.5, d1 = 0.2, d2 = 0.05;
};
// scores: N x K logits, gt: N (int64) ground-truth positions in [0, K). Returns the mean over
// N of -sum_s p_gt(s) log softmax(scores)(s); target mass that would fall outside [0, K) is
// dropped. Computed in float32 whatever the input's precision.
torch::Tensor softTargetCrossEntropy(const torch::Tensor& scores, const torch::Tensor& gt,
                                     const SoftTargetWeights& w = {});

struct SamplingOptions {
  int range = 200;  // R: R+1 candidate positions per example, GT in the middle (R even)
  int share = 16;   // left patches per right strip (1 = plain)
  int span = 200;   // spread of the GT matches that share a strip, in px (0 when share == 1)
  void validate() const;
};

// One direction's examples: left patches, the strips they are scored against, and for each
// left patch its strip and the first of its R+1 positions in that strip's output.
struct StripBatch {
  torch::Tensor left;      // P x 3 x L x L  (L = receptive field)
  torch::Tensor strips;    // S x 3 x L x (W+L-1) horizontal, S x 3 x (W+L-1) x L vertical
  torch::Tensor strip_of;  // P, int64
  torch::Tensor offset;    // P, int64
};
struct ExampleBatch {
  StripBatch horizontal, vertical;
};

// Left pixels with usable ground truth from KITTI-layout folders or in-memory pairs.
class MatchTrainingSet {
 public:
  explicit MatchTrainingSet(int half_window = 9) : half_(half_window) {}
  // Adds every pair of a KITTI-layout folder that has ground truth (flow_noc preferred: an
  // occluded pixel's match is not visible, so it teaches nothing; else flow_occ). Returns the
  // number of pairs added; throws semantic_flow::Error when the folder has none with GT.
  int addFolder(const std::string& dir);
  // Adds one pair; pixels whose 19x19 patch or whose rounded match's 19x19 patch leaves the
  // image are not used. Returns the number of usable pixels.
  size_t addPair(const cv::Mat& image1, const cv::Mat& image2, const FlowField& gt);

  size_t pairs() const { return pairs_.size(); }
  size_t pixels() const;
  // Draws `count` horizontal and `count` vertical examples.
  ExampleBatch sample(int count, const SamplingOptions& opt, std::mt19937_64& rng) const;

 private:
  struct Match {
    int16_t x, y, tx, ty;  // left pixel and its rounded GT match
  };
  struct Pair {
    cv::Mat image1, image2;  // 8-bit BGR
    ImageNormalisation norm1, norm2;
    std::vector<Match> by_row;  // sorted by (ty, tx): matches on one target row are contiguous
    std::vector<Match> by_col;  // sorted by (tx, ty)
  };
  StripBatch sampleDirection(int count, bool horizontal, const SamplingOptions& opt,
                             std::mt19937_64& rng) const;

  int half_;
  std::vector<Pair> pairs_;
};

// Scores of each left feature against its R+1 strip positions. left: P x D, strips: S x D x W.
torch::Tensor stripScores(const torch::Tensor& left, const torch::Tensor& strips,
                          const torch::Tensor& strip_of, const torch::Tensor& offset, int range);

struct TrainerOptions {
  int iterations = 20000;
  int batch = 128;  // horizontal examples per iteration (and as many vertical ones)
  SamplingOptions sampling;
  double lr = 0.01;  // halved at 40, 60 and 80 % of `iterations`
  double weight_decay = 5e-4;
  bool bf16 = true;           // CPU autocast to bfloat16 (oneDNN AVX-512 BF16 kernels)
  bool channels_last = true;  // NHWC activations: oneDNN's native layout
  uint64_t seed = 1;
  nlohmann::json toJson() const;
};

struct ValidationResult {
  double accuracy_h = 0, accuracy_v = 0;  // % of examples with argmax within 3 px of GT
  double loss = 0;
  int examples = 0;  // per direction
};

// A fixed set of plain (unshared) validation examples drawn once from a held-out set.
class MatchValidationSet {
 public:
  MatchValidationSet(const MatchTrainingSet& source, int patches, int range, uint64_t seed,
                     int chunk = 64);
  const std::vector<ExampleBatch>& chunks() const { return chunks_; }
  int range() const { return range_; }
  int patches() const { return patches_; }

 private:
  std::vector<ExampleBatch> chunks_;
  int range_, patches_;
};

// The training loop with resumable state: network, Adam, iteration and the sampler's RNG.
// Deterministic for a seed at a fixed thread count.
class MatchTrainer {
 public:
  MatchTrainer(const FeatureNetworkConfig& config, const TrainerOptions& options,
               const MatchTrainingSet& train);
  // One iteration; returns the loss (mean of the horizontal and vertical cross entropies).
  double step();
  ValidationResult validate(const MatchValidationSet& val);

  int iteration() const { return iteration_; }
  double learningRate() const { return learningRateAt(iteration_); }
  double learningRateAt(int iteration) const;
  FeatureNetwork& network() { return net_; }
  const TrainerOptions& options() const { return options_; }

  // Full state (model, optimizer, iteration, RNG, `extra`), written atomically. Loading checks
  // that architecture and options match (the iteration count may differ) and returns `extra`.
  void saveCheckpoint(const std::string& path, const nlohmann::json& extra = {}) const;
  nlohmann::json loadCheckpoint(const std::string& path);

 private:
  torch::Tensor batchLoss(const ExampleBatch& batch, ValidationResult* stats);

  FeatureNetworkConfig config_;
  TrainerOptions options_;
  const MatchTrainingSet& train_;
  FeatureNetwork net_;
  std::unique_ptr<torch::optim::Adam> optimizer_;
  std::mt19937_64 rng_;
  int iteration_ = 0;
};

// RAII CPU autocast to bfloat16 (clears the cast-weight cache on exit, as torch.autocast
// does, so the next iteration sees the updated weights).
class Bf16Autocast {
 public:
  explicit Bf16Autocast(bool enabled);
  ~Bf16Autocast();
  Bf16Autocast(const Bf16Autocast&) = delete;
  Bf16Autocast& operator=(const Bf16Autocast&) = delete;

 private:
  bool enabled_, previous_;
  at::ScalarType previous_dtype_;
};

}  // namespace semantic_flow
