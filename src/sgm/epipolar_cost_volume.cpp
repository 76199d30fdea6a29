#include "semantic_flow/sgm/epipolar_cost_volume.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/matcher/quantized_features.h"

namespace semantic_flow {
namespace {

float dot(const float* a, const float* b, int n) {
  float s = 0.f;
  for (int i = 0; i < n; ++i) s += a[i] * b[i];
  return s;
}

// Integer-pixel neighbours and weights of a bilinear sample at (x, y) of a w x h map (the last
// row / column interpolates towards the one before it); false outside the map.
struct Bilinear {
  int x0, y0, x1, y1;
  float w00, w10, w01, w11;
};
bool bilinearAt(float x, float y, int w, int h, Bilinear* b) {
  if (!(x >= 0.f && y >= 0.f && x <= w - 1 && y <= h - 1)) return false;
  b->x0 = std::min(static_cast<int>(x), std::max(0, w - 2));
  b->y0 = std::min(static_cast<int>(y), std::max(0, h - 2));
  b->x1 = std::min(b->x0 + 1, w - 1);
  b->y1 = std::min(b->y0 + 1, h - 1);
  const float ax = x - b->x0, ay = y - b->y0;
  b->w00 = (1 - ax) * (1 - ay);
  b->w10 = ax * (1 - ay);
  b->w01 = (1 - ax) * ay;
  b->w11 = ax * ay;
  return true;
}

// Bilinear score of feature `fa` at image-B position (x, y); NaN outside image B.
float bilinearScore(const float* fa, const FeatureMap& fb, float x, float y) {
  Bilinear b;
  if (!bilinearAt(x, y, fb.width, fb.height, &b)) return std::numeric_limits<float>::quiet_NaN();
  const int n = fb.dim;
  float s = 0.f;
  if (b.w00 > 0) s += b.w00 * dot(fa, fb.at(b.x0, b.y0), n);
  if (b.w10 > 0) s += b.w10 * dot(fa, fb.at(b.x1, b.y0), n);
  if (b.w01 > 0) s += b.w01 * dot(fa, fb.at(b.x0, b.y1), n);
  if (b.w11 > 0) s += b.w11 * dot(fa, fb.at(b.x1, b.y1), n);
  return s;
}

// The bilinear feature of `f` at (x, y) of its own pixel grid; false outside it.
bool sampleFeature(const FeatureMap& f, float x, float y, float* out) {
  Bilinear b;
  if (!bilinearAt(x, y, f.width, f.height, &b)) return false;
  const float *p00 = f.at(b.x0, b.y0), *p10 = f.at(b.x1, b.y0);
  const float *p01 = f.at(b.x0, b.y1), *p11 = f.at(b.x1, b.y1);
  for (int i = 0; i < f.dim; ++i)
    out[i] = b.w00 * p00[i] + b.w10 * p10[i] + b.w01 * p01[i] + b.w11 * p11[i];
  return true;
}

// Image A's query vector of the int8 scores: signed, with 128 * sum(q) (the u8 offset of B's
// vectors, removed once per dot product).
struct QueryInt8 {
  const uint8_t* q = nullptr;  // s8 bit patterns, stride bytes
  int32_t offset = 0;
  float scale = 0.f;
};

// The int8 form of bilinearScore: `a` is image A's query, `qb` image B's map (u8, covering every
// position the search reaches). B is the unsigned side so that the offset correction is A's
// single constant rather than a load per neighbour; the four integer dot products are exact,
// the result is in the same units as the fp32 score.
inline float bilinearScoreInt8(const QueryInt8& a, const detail::QuantizedMap& qb, float x, float y,
                               int w, int h) {
  Bilinear b;
  if (!bilinearAt(x, y, w, h, &b)) return std::numeric_limits<float>::quiet_NaN();
  if (!qb.invalid.empty() &&
      ((b.w00 > 0 && !qb.valid(b.x0, b.y0)) || (b.w10 > 0 && !qb.valid(b.x1, b.y0)) ||
       (b.w01 > 0 && !qb.valid(b.x0, b.y1)) || (b.w11 > 0 && !qb.valid(b.x1, b.y1)))) {
    return std::numeric_limits<float>::quiet_NaN();  // as the fp32 dot with a NaN feature
  }
  const uint8_t* bs[4] = {qb.at(b.x0, b.y0), qb.at(b.x1, b.y0), qb.at(b.x0, b.y1),
                          qb.at(b.x1, b.y1)};
  const uint8_t* as[4] = {a.q, a.q, a.q, a.q};
  int32_t d[4];
  detail::dotU8S8x4(bs, as, qb.stride, d);
  const float sum = b.w00 * d[0] + b.w10 * d[1] + b.w01 * d[2] + b.w11 * d[3];
  return a.scale * qb.scale * (sum - static_cast<float>(a.offset));  // the weights sum to 1
}

// Pulls the two rows of B's vectors around (x, y) towards the cache ahead of their use: the
// labels walk a line across B's rows, which the hardware prefetchers do not follow.
inline void prefetchInt8(const detail::QuantizedMap& qb, float x, float y, int w, int h) {
  Bilinear b;
  if (!bilinearAt(x, y, w, h, &b)) return;
  // x0 and x1 are adjacent: 2 * stride contiguous bytes on each of the two rows.
  const uint8_t* r0 = qb.at(b.x0, b.y0);
  const uint8_t* r1 = qb.at(b.x0, b.y1);
  for (int o = 0; o < 2 * qb.stride; o += 64) {
    __builtin_prefetch(r0 + o);
    __builtin_prefetch(r1 + o);
  }
}

// |(x, y) - o'| (o' = the search's epipole). Not hypot: 2x per label in the costs.
inline float distanceToEpipole(const EpipolarSearch& search, float x, float y) {
  const float dx = x - search.epipole.x, dy = y - search.epipole.y;
  return std::sqrt(dx * dx + dy * dy);
}

// EpipolarSearch::expansion of a label at image-B position `p` for a pixel whose origin lies
// `from` pixels from the epipole.
inline float expansionFrom(const EpipolarSearch& search, float from, cv::Point2f p) {
  if (!search.has_epipole || !(from > 1e-3f)) return 1.f;
  return distanceToEpipole(search, p.x, p.y) / from;
}

// search.position(x, y, k) of every integer label k, without its per-label clamping and map
// lookups (the same arithmetic: an integer label is its own step).
void labelPositions(const EpipolarSearch& search, int x, int y, cv::Point2f* pos) {
  const cv::Vec2f q = search.origin.at<cv::Vec2f>(y, x), dir = search.direction.at<cv::Vec2f>(y, x);
  const float s = search.scale.empty() ? 1.f : search.scale.at<float>(y, x);
  const int n = search.labels();
  const int second = search.twoFamilies() ? search.second_from : n;
  const float s2 = second < n ? search.second_scale.at<float>(y, x) : s;
  const float* steps = search.steps.data();
  for (int k = 0; k < n; ++k) {
    const float d = (k < second ? s : s2) * steps[k];
    pos[k] = cv::Point2f(q[0] + d * dir[0], q[1] + d * dir[1]);
  }
}

// The part of image B (w x h) that the labels of `search` can reach: a pixel's positions lie on
// a straight segment between its smallest and its largest step, so the box of those ends over
// all pixels (plus the bilinear neighbours) covers every label.
cv::Rect reachableRegion(const EpipolarSearch& search, int w, int h) {
  // Each family's extreme steps with its own scale.
  const int n = search.labels(), second = search.twoFamilies() ? search.second_from : n;
  const auto [smin, smax] =
      std::minmax_element(search.steps.begin(), search.steps.begin() + second);
  const std::pair<float, float> first_range{*smin, *smax};
  std::pair<float, float> second_range = first_range;
  if (second < n) {
    const auto [tmin, tmax] =
        std::minmax_element(search.steps.begin() + second, search.steps.end());
    second_range = {*tmin, *tmax};
  }
  float xmin = std::numeric_limits<float>::max(), ymin = xmin;
  float xmax = std::numeric_limits<float>::lowest(), ymax = xmax;
  for (int y = 0; y < search.roi.height; ++y) {
    const uchar* m = search.mask.ptr<uchar>(y);
    for (int x = 0; x < search.roi.width; ++x) {
      if (!m[x]) continue;
      const cv::Vec2f q = search.origin.at<cv::Vec2f>(y, x),
                      dir = search.direction.at<cv::Vec2f>(y, x);
      const float scale = search.scale.empty() ? 1.f : search.scale.at<float>(y, x);
      const float scale2 = second < n ? search.second_scale.at<float>(y, x) : scale;
      for (const float d : {scale * first_range.first, scale * first_range.second,
                            scale2 * second_range.first, scale2 * second_range.second}) {
        const float px = q[0] + d * dir[0], py = q[1] + d * dir[1];
        xmin = std::min(xmin, px);
        xmax = std::max(xmax, px);
        ymin = std::min(ymin, py);
        ymax = std::max(ymax, py);
      }
    }
  }
  if (!(xmin <= xmax && ymin <= ymax)) return cv::Rect();
  const auto clampTo = [](float v, int size) {
    return static_cast<int>(std::clamp(std::floor(v), 0.f, static_cast<float>(size)));
  };
  // One pixel of margin on each side: the neighbour clamping at the map's last row / column
  // can step back by one, and rounding can put a position a hair outside the box.
  const int x0 = clampTo(xmin - 1.f, w), y0 = clampTo(ymin - 1.f, h);
  const int x1 = clampTo(xmax + 2.f, w), y1 = clampTo(ymax + 2.f, h);
  return cv::Rect(x0, y0, x1 - x0, y1 - y0);
}

// The shrunk-copy features of one image (its full-size map is passed separately).
struct Pyramid {
  std::vector<ScaledFeatures> levels;
  std::vector<float> log_scales;              // per level
  std::vector<float> to_level_x, to_level_y;  // level size / full size, per axis

  Pyramid(const FeatureMap& f, const std::vector<ScaledFeatures>& l) : levels(l) {
    for (const ScaledFeatures& s : levels) {
      if (!s.features || s.features->empty() || s.features->dim != f.dim || !(s.scale > 1.0)) {
        throw Error("buildEpipolarCostVolume: scaled features need scale > 1 and the same dim");
      }
      log_scales.push_back(static_cast<float>(std::log(s.scale)));
      to_level_x.push_back(static_cast<float>(s.features->width) / f.width);
      to_level_y.push_back(static_cast<float>(s.features->height) / f.height);
    }
  }
  // The level (-1 = full size) whose scale is nearest to exp(log_e), log_e >= 0.
  int nearest(float log_e) const {
    int best = -1;
    float dist = log_e;
    for (size_t i = 0; i < levels.size(); ++i) {
      const float d = std::abs(log_scales[i] - log_e);
      if (d < dist) {
        dist = d;
        best = static_cast<int>(i);
      }
    }
    return best;
  }
  // A full-size position on a level's grid (pixel centres at (x + 0.5) * level / full - 0.5, as
  // cv::resize places them).
  cv::Point2f toLevel(int level, cv::Point2f p) const {
    return {(p.x + 0.5f) * to_level_x[level] - 0.5f, (p.y + 0.5f) * to_level_y[level] - 0.5f};
  }
};

// The copies a label of roi pixel (x, y) compares (scale-adaptive costs): B's level `b` when
// the label magnifies (A's full-size feature against it), A's level `a` when it shrinks (against
// B's full-size feature), -1 = the full-size map. Without levels both are -1.
struct LevelChoice {
  int a = -1, b = -1;
};
// log(e) as the level choice reads it (e clamped to 1e-3: a label that shrinks the image
// a thousandfold takes the smallest copy anyway).
constexpr float kMinExpansion = 1e-3f;
inline float logExpansion(float expansion) {
  return std::log(std::max(expansion, kMinExpansion));
}
const float kLogMinExpansion = std::log(kMinExpansion);
inline LevelChoice chooseLevelsLog(const Pyramid& pa, const Pyramid& pb, float log_e) {
  LevelChoice c;
  if (log_e > 0) c.b = pb.nearest(log_e);
  if (log_e < 0) c.a = pa.nearest(-log_e);
  return c;
}

// The better of two scores where either may be NaN (a level the label's position leaves).
inline float betterScore(float s1, float s2) {
  return std::isfinite(s2) && !(s2 <= s1) ? s2 : s1;
}

inline bool sameLevels(const LevelChoice& x, const LevelChoice& y) {
  return x.a == y.a && x.b == y.b;
}

// The copies scored for one label under several rules, each distinct pair once (the rules
// share the copies nearest to e, and two exponents often pick the same copies for e^a).
struct RuleScratch {
  std::vector<LevelChoice> seen;
  std::vector<float> seen_score;
  explicit RuleScratch(size_t rules) : seen(rules), seen_score(rules) {}
};

// A label's score under each rule (EpipolarCostOptions::alternative_level_exponent) alts[r]
// into out[r]: `score(c)` on the copies `c` nearest to the expansion e and, when alts[r] > 0
// picks other copies, on those nearest to e^alts[r], the better of the two. `log_e` =
// logExpansion(e); the copies of e^a are chosen from a * log_e rather than from log(pow(e, a))
// (pow and log per label and rule were an eighth of a pair's CPU time with three rules).
template <class ScoreOn>
void ruleScores(const Pyramid& pa, const Pyramid& pb, float log_e, const LevelChoice& c,
                const std::vector<float>& alts, const ScoreOn& score, RuleScratch& scratch,
                float* out) {
  const float s = score(c);
  int n_seen = 0;
  for (size_t r = 0; r < alts.size(); ++r) {
    out[r] = s;
    if (!(alts[r] > 0.f)) continue;
    const LevelChoice c2 = chooseLevelsLog(pa, pb, std::max(alts[r] * log_e, kLogMinExpansion));
    if (sameLevels(c2, c)) continue;
    int i = 0;
    while (i < n_seen && !sameLevels(scratch.seen[i], c2)) ++i;
    if (i == n_seen) {
      scratch.seen[i] = c2;
      scratch.seen_score[i] = score(c2);
      ++n_seen;
    }
    out[r] = betterScore(s, scratch.seen_score[i]);
  }
}

// search.expansion(x, y, k) of every integer label k from its position `pos[k]`, the pixel's
// distance to the epipole computed once.
void labelExpansions(const EpipolarSearch& search, int x, int y, const cv::Point2f* pos,
                     float* expansion) {
  const int n = search.labels();
  const cv::Vec2f q = search.origin.at<cv::Vec2f>(y, x);
  const float from = search.has_epipole ? distanceToEpipole(search, q[0], q[1]) : 0.f;
  for (int k = 0; k < n; ++k) expansion[k] = expansionFrom(search, from, pos[k]);
}

// Each label's score slices, one set per rule: slices[r][k] (roi-sized CV_32F).
using RuleSlices = std::vector<std::vector<cv::Mat>>;

// fp32 scores of every label into `slices` (NaN where a label leaves image B), with the
// scale-adaptive levels when there are any, for each rule of `alts`.
void scoreFloat(const FeatureMap& fa, const FeatureMap& fb, const EpipolarSearch& search,
                const Pyramid& pa, const Pyramid& pb, const std::vector<float>& alts,
                RuleSlices& slices) {
  const cv::Rect& roi = search.roi;
  const int n = search.labels();
  cv::parallel_for_(cv::Range(0, roi.height), [&](const cv::Range& r) {
    // Per pixel: image A's feature at each of its levels, sampled when first needed.
    std::vector<float> a_level(pa.levels.size() * fa.dim);
    std::vector<int8_t> a_state(pa.levels.size());  // 0 unknown, 1 sampled, -1 outside
    std::vector<cv::Point2f> positions(n);
    std::vector<float> expansions(n);
    RuleScratch rule_scratch(alts.size());
    std::vector<float> scores(alts.size());
    for (int y = r.start; y < r.end; ++y) {
      const uchar* m = search.mask.ptr<uchar>(y);
      for (int x = 0; x < roi.width; ++x) {
        if (!m[x]) continue;
        const float* f = fa.at(x + roi.x, y + roi.y);
        std::fill(a_state.begin(), a_state.end(), 0);
        labelPositions(search, x, y, positions.data());
        labelExpansions(search, x, y, positions.data(), expansions.data());
        for (int k = 0; k < n; ++k) {
          const cv::Point2f pos = positions[k];
          const auto score_on = [&](const LevelChoice& c) {
            float score = std::nanf("");
            const int lb = c.b, la = c.a;
            if (lb >= 0) {
              const cv::Point2f q = pb.toLevel(lb, pos);
              score = bilinearScore(f, *pb.levels[lb].features, q.x, q.y);
            } else if (la >= 0) {
              float* fl = a_level.data() + static_cast<size_t>(la) * fa.dim;
              if (a_state[la] == 0) {
                const cv::Point2f q = pa.toLevel(
                    la, cv::Point2f(static_cast<float>(x + roi.x), static_cast<float>(y + roi.y)));
                a_state[la] = sampleFeature(*pa.levels[la].features, q.x, q.y, fl) ? 1 : -1;
              }
              // A's patch shrunk to B's size against B's full-size feature.
              if (a_state[la] > 0) score = bilinearScore(fl, fb, pos.x, pos.y);
            } else {
              score = bilinearScore(f, fb, pos.x, pos.y);
            }
            // An infinite feature would otherwise spread through the aggregation window.
            return std::isfinite(score) ? score : std::nanf("");
          };
          const float log_e = logExpansion(expansions[k]);
          ruleScores(pa, pb, log_e, chooseLevelsLog(pa, pb, log_e), alts, score_on, rule_scratch,
                     scores.data());
          for (size_t v = 0; v < alts.size(); ++v) slices[v][k].at<float>(y, x) = scores[v];
        }
      }
    }
  });
}

// A full-size box on a level's grid, one pixel of margin, clipped to the level map.
cv::Rect boxOnLevel(const Pyramid& p, int level, const cv::Rect& box) {
  const FeatureMap& f = *p.levels[level].features;
  const cv::Point2f lo =
      p.toLevel(level, cv::Point2f(static_cast<float>(box.x), static_cast<float>(box.y)));
  const cv::Point2f hi =
      p.toLevel(level, cv::Point2f(static_cast<float>(box.br().x), static_cast<float>(box.br().y)));
  const int x0 = std::max(0, static_cast<int>(std::floor(lo.x)) - 1);
  const int y0 = std::max(0, static_cast<int>(std::floor(lo.y)) - 1);
  const int x1 = std::min(f.width, static_cast<int>(std::ceil(hi.x)) + 2);
  const int y1 = std::min(f.height, static_cast<int>(std::ceil(hi.y)) + 2);
  return x1 > x0 && y1 > y0 ? cv::Rect(x0, y0, x1 - x0, y1 - y0) : cv::Rect();
}

// One fp32 vector as an int8 query (its own scale), padded to `stride`; false for a vector with
// a non-finite value.
bool quantizeVector(const float* f, int dim, int stride, uint8_t* out, QueryInt8* q) {
  float m = 0.f;
  for (int c = 0; c < dim; ++c) {
    if (!std::isfinite(f[c])) return false;
    m = std::max(m, std::fabs(f[c]));
  }
  const float scale = m > 0.f ? m / 127.f : 1.f, inv = 1.f / scale;
  int32_t sum = 0;
  for (int c = 0; c < dim; ++c) {
    const int v = cvRound(f[c] * inv);
    sum += v;
    out[c] = static_cast<uint8_t>(static_cast<int8_t>(v));
  }
  std::fill(out + dim, out + stride, uint8_t{0});
  q->q = out;
  q->offset = 128 * sum;
  q->scale = scale;
  return true;
}

// The same scores as scoreFloat from int8 copies (quantized_features.h): A's roi and the parts
// of B (and of B's levels) the labels reach, quantised once per call; A's level features,
// sampled per pixel, are quantised per vector. 3-4x faster than scoreFloat; costs differ by
// about one SGM unit (test_sgm_cost_volume).
void scoreInt8(const FeatureMap& fa, const FeatureMap& fb, const EpipolarSearch& search,
               const Pyramid& pa, const Pyramid& pb, const std::vector<float>& alts,
               RuleSlices& slices) {
  const cv::Rect& roi = search.roi;
  const int n = search.labels();
  const bool adaptive = !pa.levels.empty() || !pb.levels.empty();
  const cv::Rect reach = reachableRegion(search, fb.width, fb.height);
  if (reach.empty()) return;  // every label of every pixel leaves image B: all NaN
  constexpr auto kMark = detail::NonFinite::kMarkInvalid;
  const detail::QuantizedMap qa = detail::quantize(fa, false, roi, kMark);
  const detail::QuantizedMap qb = detail::quantize(fb, true, reach, kMark);
  std::vector<detail::QuantizedMap> qb_levels;
  for (size_t i = 0; i < pb.levels.size(); ++i) {
    const int l = static_cast<int>(i);
    qb_levels.push_back(
        detail::quantize(*pb.levels[i].features, true, boxOnLevel(pb, l, reach), kMark));
  }
  cv::parallel_for_(cv::Range(0, roi.height), [&](const cv::Range& r) {
    // Per pixel: image A's quantised feature at each of its levels, sampled when first needed.
    std::vector<float> a_float(fa.dim);
    std::vector<uint8_t> a_level(pa.levels.size() * qa.stride);
    std::vector<QueryInt8> a_query(pa.levels.size());
    std::vector<int8_t> a_state(pa.levels.size());  // 0 unknown, 1 sampled, -1 outside
    std::vector<cv::Point2f> pos(n);
    std::vector<float> expansions(n);
    std::vector<float> log_e(n);
    std::vector<LevelChoice> nearest(n);
    RuleScratch rule_scratch(alts.size());
    std::vector<float> scores(alts.size());
    for (int y = r.start; y < r.end; ++y) {
      const uchar* m = search.mask.ptr<uchar>(y);
      for (int x = 0; x < roi.width; ++x) {
        const int xa = x + roi.x, ya = y + roi.y;
        if (!m[x] || !qa.valid(xa, ya)) continue;  // NaN scores, as in fp32
        const QueryInt8 a{qa.at(xa, ya), qa.offsetSum(xa, ya), qa.scale};
        labelPositions(search, x, y, pos.data());
        if (!adaptive) {
          constexpr int kAhead = 6;  // labels: ~memory latency / time per label
          for (int k = 0; k < std::min(kAhead, n); ++k)
            prefetchInt8(qb, pos[k].x, pos[k].y, fb.width, fb.height);
          for (int k = 0; k < n; ++k) {
            if (k + kAhead < n)
              prefetchInt8(qb, pos[k + kAhead].x, pos[k + kAhead].y, fb.width, fb.height);
            slices[0][k].at<float>(y, x) =
                bilinearScoreInt8(a, qb, pos[k].x, pos[k].y, fb.width, fb.height);
          }
          continue;
        }
        std::fill(a_state.begin(), a_state.end(), 0);
        labelExpansions(search, x, y, pos.data(), expansions.data());
        // The copies nearest to each label's expansion, chosen before any label is scored so
        // that the vectors a few labels ahead can be prefetched on the map they will be read
        // from (as above). The rules' other copies are not prefetched: most labels have none.
        for (int k = 0; k < n; ++k) {
          log_e[k] = logExpansion(expansions[k]);
          nearest[k] = chooseLevelsLog(pa, pb, log_e[k]);
        }
        const auto prefetch = [&](int k) {
          const LevelChoice& c = nearest[k];
          if (c.b < 0) {
            prefetchInt8(qb, pos[k].x, pos[k].y, fb.width, fb.height);
          } else if (!qb_levels[c.b].data.empty()) {
            const cv::Point2f q = pb.toLevel(c.b, pos[k]);
            const FeatureMap& level = *pb.levels[c.b].features;
            prefetchInt8(qb_levels[c.b], q.x, q.y, level.width, level.height);
          }
        };
        constexpr int kAhead = 4;
        for (int k = 0; k < std::min(kAhead, n); ++k) prefetch(k);
        for (int k = 0; k < n; ++k) {
          if (k + kAhead < n) prefetch(k + kAhead);
          const auto score_on = [&](const LevelChoice& c) {
            float score = std::nanf("");
            const int lb = c.b, la = c.a;
            if (lb >= 0) {
              const cv::Point2f q = pb.toLevel(lb, pos[k]);
              const FeatureMap& level = *pb.levels[lb].features;
              const detail::QuantizedMap& ql = qb_levels[lb];
              if (!ql.data.empty())
                score = bilinearScoreInt8(a, ql, q.x, q.y, level.width, level.height);
            } else if (la >= 0) {
              if (a_state[la] == 0) {
                const cv::Point2f q =
                    pa.toLevel(la, cv::Point2f(static_cast<float>(xa), static_cast<float>(ya)));
                uint8_t* al = a_level.data() + static_cast<size_t>(la) * qa.stride;
                a_state[la] =
                    sampleFeature(*pa.levels[la].features, q.x, q.y, a_float.data()) &&
                            quantizeVector(a_float.data(), fa.dim, qa.stride, al, &a_query[la])
                        ? 1
                        : -1;
              }
              // A's patch shrunk to B's size against B's full-size feature.
              if (a_state[la] > 0)
                score = bilinearScoreInt8(a_query[la], qb, pos[k].x, pos[k].y, fb.width, fb.height);
            } else {
              score = bilinearScoreInt8(a, qb, pos[k].x, pos[k].y, fb.width, fb.height);
            }
            return score;
          };
          ruleScores(pa, pb, log_e[k], nearest[k], alts, score_on, rule_scratch, scores.data());
          for (size_t v = 0; v < alts.size(); ++v) slices[v][k].at<float>(y, x) = scores[v];
        }
      }
    }
  });
}

}  // namespace

float EpipolarSearch::disparity(int x, int y, float label) const {
  // The label's family [lo, hi]: a sub-pixel label never interpolates across families.
  int lo = 0, hi = labels() - 1;
  if (inSecondFamily(label)) {
    lo = second_from;
  } else if (twoFamilies()) {
    hi = second_from - 1;
  }
  const float l = std::clamp(label, static_cast<float>(lo), static_cast<float>(hi));
  const int k = std::min(static_cast<int>(l), hi - 1 < lo ? lo : hi - 1);
  const float a = l - k;
  const float step = hi == lo ? steps[lo] : (1 - a) * steps[k] + a * steps[k + 1];
  return scaleOf(x, y, k) * step;
}

cv::Point2f EpipolarSearch::position(int x, int y, float label) const {
  const cv::Vec2f q = origin.at<cv::Vec2f>(y, x), dir = direction.at<cv::Vec2f>(y, x);
  const float d = disparity(x, y, label);
  return {q[0] + d * dir[0], q[1] + d * dir[1]};
}

float EpipolarSearch::expansion(int x, int y, float label) const {
  if (!has_epipole) return 1.f;
  const cv::Vec2f q = origin.at<cv::Vec2f>(y, x);
  return expansionFrom(*this, distanceToEpipole(*this, q[0], q[1]), position(x, y, label));
}

EpipolarSearch makeEpipolarSearch(const EpipolarLineField& field, const cv::Rect& roi,
                                  const cv::Mat& mask_roi, std::vector<float> steps,
                                  bool scale_by_delta) {
  if (mask_roi.size() != roi.size() || mask_roi.type() != CV_8UC1) {
    throw Error("makeEpipolarSearch: mask must be CV_8U of the roi's size");
  }
  if (steps.empty()) throw Error("makeEpipolarSearch: no labels");
  if (scale_by_delta && field.epipoleAtInfinity()) {
    throw Error("makeEpipolarSearch: vz-ratio search needs a finite epipole");
  }
  EpipolarSearch s;
  s.roi = roi;
  s.has_epipole = !field.epipoleAtInfinity();
  if (s.has_epipole) {
    s.epipole = cv::Point2f(static_cast<float>(field.epipole().x()),
                            static_cast<float>(field.epipole().y()));
  }
  s.mask = mask_roi.clone();
  s.steps = std::move(steps);
  s.origin.create(roi.size(), CV_32FC2);
  s.direction.create(roi.size(), CV_32FC2);
  if (scale_by_delta) s.scale.create(roi.size(), CV_32F);
  cv::parallel_for_(cv::Range(0, roi.height), [&](const cv::Range& r) {
    for (int y = r.start; y < r.end; ++y) {
      for (int x = 0; x < roi.width; ++x) {
        const Eigen::Vector2d p(x + roi.x, y + roi.y);
        const Eigen::Vector2d q = field.rotated(p), dir = field.direction(p);
        s.origin.at<cv::Vec2f>(y, x) =
            cv::Vec2f(static_cast<float>(q.x()), static_cast<float>(q.y()));
        s.direction.at<cv::Vec2f>(y, x) =
            cv::Vec2f(static_cast<float>(dir.x()), static_cast<float>(dir.y()));
        if (scale_by_delta) s.scale.at<float>(y, x) = static_cast<float>(field.delta(p));
      }
    }
  });
  return s;
}

namespace {

// Box sums of a zero-padded plane: `padded` is (rows + 2 * pad) x (cols + 2 * pad) with zeros
// around the data, `row_sums` a scratch plane of the same size; out(y, x) = the sum of the
// window whose anchor is (left, left) (cv::boxFilter's centre), cols x rows.
// The sums of one row's `cols` windows of `window` taps starting at in[x]. The paper's window of
// 5 has its own loop: its five taps are added in one pass, in the same order as the general
// loop adds them (so the same floats), instead of five read-modify-write passes over `out`.
void windowSums(const float* in, int window, int cols, float* out) {
  if (window == 5) {
    for (int x = 0; x < cols; ++x) out[x] = in[x] + in[x + 1] + in[x + 2] + in[x + 3] + in[x + 4];
    return;
  }
  for (int x = 0; x < cols; ++x) out[x] = in[x];
  for (int t = 1; t < window; ++t)
    for (int x = 0; x < cols; ++x) out[x] += in[x + t];
}

// The vertical form: out[x] = the sum over t of rows[t][x], t = 0 .. window - 1.
void columnSums(const float* const* rows, int window, int cols, float* out) {
  if (window == 5) {
    const float *r0 = rows[0], *r1 = rows[1], *r2 = rows[2], *r3 = rows[3], *r4 = rows[4];
    for (int x = 0; x < cols; ++x) out[x] = r0[x] + r1[x] + r2[x] + r3[x] + r4[x];
    return;
  }
  for (int x = 0; x < cols; ++x) out[x] = rows[0][x];
  for (int t = 1; t < window; ++t)
    for (int x = 0; x < cols; ++x) out[x] += rows[t][x];
}

void paddedBoxSum(const cv::Mat& padded, int window, int pad, cv::Mat& row_sums, cv::Mat& out) {
  const int rows = padded.rows - 2 * pad, cols = padded.cols - 2 * pad;
  const int left = window / 2;  // taps x - left .. x - left + window - 1
  // Horizontal: the padded rows the vertical pass reads (the pad rows are zero and stay zero).
  for (int y = pad - left; y < pad - left + rows + window - 1; ++y) {
    windowSums(padded.ptr<float>(y) + pad - left, window, cols, row_sums.ptr<float>(y));
  }
  std::vector<const float*> taps(window);
  for (int y = 0; y < rows; ++y) {
    for (int t = 0; t < window; ++t) taps[t] = row_sums.ptr<float>(y + pad - left + t);
    columnSums(taps.data(), window, cols, out.ptr<float>(y));
  }
}

}  // namespace

void aggregateScores(cv::Mat& slice, const cv::Mat& mask, int iterations, int window,
                     ScoreAggregationScratch& scratch) {
  if (iterations <= 0 || window <= 1) return;
  if (slice.type() != CV_32F || mask.type() != CV_8U || mask.size() != slice.size()) {
    throw Error("aggregateScores: needs a CV_32F slice and a CV_8U mask of its size");
  }
  const int rows = slice.rows, cols = slice.cols, pad = window;  // pad >= max(left, right)
  const cv::Size padded_size(cols + 2 * pad, rows + 2 * pad);
  scratch.values.create(padded_size, CV_32F);
  scratch.row_sums.create(padded_size, CV_32F);
  scratch.sums.create(slice.size(), CV_32F);
  scratch.inv_count.create(slice.size(), CV_32F);
  scratch.values.setTo(0.f);
  cv::Mat inner = scratch.values(cv::Rect(pad, pad, cols, rows));
  // The valid pixels (a score, inside the mask) as 1s, for their count per window.
  for (int y = 0; y < rows; ++y) {
    const float* s = slice.ptr<float>(y);
    const uchar* m = mask.ptr<uchar>(y);
    float* v = inner.ptr<float>(y);
    for (int x = 0; x < cols; ++x) v[x] = (m[x] && s[x] == s[x]) ? 1.f : 0.f;  // NaN != NaN
  }
  paddedBoxSum(scratch.values, window, pad, scratch.row_sums, scratch.sums);
  for (int y = 0; y < rows; ++y) {
    const float* s = slice.ptr<float>(y);
    const float* c = scratch.sums.ptr<float>(y);
    float* v = inner.ptr<float>(y);
    float* inv = scratch.inv_count.ptr<float>(y);
    for (int x = 0; x < cols; ++x) {
      const bool valid = v[x] > 0.f;
      inv[x] = valid ? 1.f / c[x] : 0.f;  // a valid pixel counts itself: c >= 1
      v[x] = valid ? s[x] : 0.f;
    }
  }
  for (int it = 0; it < iterations; ++it) {
    paddedBoxSum(scratch.values, window, pad, scratch.row_sums, scratch.sums);
    for (int y = 0; y < rows; ++y) {
      const float* sum = scratch.sums.ptr<float>(y);
      const float* inv = scratch.inv_count.ptr<float>(y);
      float* v = inner.ptr<float>(y);
      for (int x = 0; x < cols; ++x) v[x] = sum[x] * inv[x];  // 0 where invalid
    }
  }
  for (int y = 0; y < rows; ++y) {
    const float* v = inner.ptr<float>(y);
    const float* inv = scratch.inv_count.ptr<float>(y);
    float* s = slice.ptr<float>(y);
    for (int x = 0; x < cols; ++x)
      if (inv[x] > 0.f) s[x] = v[x];
  }
}

namespace {

// std::round for x >= 0 (half away from zero), inline: GCC calls libm's roundf for std::round,
// ~1.4 % of a drive's frame from this loop alone, but turns nearbyint into one instruction.
// nearbyint rounds a tie to even, so a tie it rounded down goes up; x - r is exact (the two are
// within 0.5 of each other), so the result is std::round's for every x >= 0.
inline float roundNonNegative(float x) {
  const float r = std::nearbyint(x);
  return x - r == 0.5f ? r + 1.f : r;
}

// Costs from one rule's aggregated score slices over the pixels of `mask` (roi-sized).
CostVolume costsFromScores(const std::vector<cv::Mat>& slices, const EpipolarSearch& search,
                           const cv::Mat& mask, const EpipolarCostOptions& o) {
  const cv::Rect& roi = search.roi;
  const int n = search.labels();
  CostVolume costs(roi.height, roi.width, n);
  costs.fill(static_cast<int16_t>(std::min(o.out_of_view_cost, o.max_cost)));
  // Row by row, label-major inside a row: the slices are read as rows rather than one value of
  // each of n slices per pixel.
  cv::parallel_for_(cv::Range(0, roi.height), [&](const cv::Range& r) {
    std::vector<const float*> rows(n);
    std::vector<float> best(roi.width);
    const float max_cost = static_cast<float>(o.max_cost);
    for (int y = r.start; y < r.end; ++y) {
      const uchar* m = mask.ptr<uchar>(y);
      for (int k = 0; k < n; ++k) rows[k] = slices[k].ptr<float>(y);
      std::fill(best.begin(), best.end(), -std::numeric_limits<float>::infinity());
      for (int k = 0; k < n; ++k) {
        const float* s = rows[k];
        for (int x = 0; x < roi.width; ++x) best[x] = s[x] > best[x] ? s[x] : best[x];  // not NaN
      }
      for (int x = 0; x < roi.width; ++x) {
        // Outside the mask, or every label out of view: the neutral cost stays.
        if (!m[x] || !std::isfinite(best[x])) continue;
        int16_t* c = costs.at(y, x);
        for (int k = 0; k < n; ++k) {
          const float s = rows[k][x];
          if (s != s) continue;  // out of view: keep the neutral cost
          c[k] = static_cast<int16_t>(
              std::min(roundNonNegative(o.cost_per_score * (best[x] - s)), max_cost));
        }
      }
    }
  });
  return costs;
}

}  // namespace

CostVolume buildEpipolarCostVolume(const FeatureMap& fa, const FeatureMap& fb,
                                   const EpipolarSearch& search, const EpipolarCostOptions& o,
                                   const std::vector<ScaledFeatures>& levels_a,
                                   const std::vector<ScaledFeatures>& levels_b) {
  return std::move(buildEpipolarCostVolumes(fa, fb, search, o, {o.alternative_level_exponent},
                                            levels_a, levels_b)
                       .front());
}

std::vector<CostVolume> buildEpipolarCostVolumes(const FeatureMap& fa, const FeatureMap& fb,
                                                 const EpipolarSearch& search,
                                                 const EpipolarCostOptions& o,
                                                 const std::vector<float>& rules,
                                                 const std::vector<ScaledFeatures>& levels_a,
                                                 const std::vector<ScaledFeatures>& levels_b,
                                                 const std::vector<cv::Mat>& rule_masks) {
  const cv::Rect& roi = search.roi;
  if (fa.dim != fb.dim || fa.empty() || fb.empty()) {
    throw Error("buildEpipolarCostVolume: feature maps are empty or of different dimension");
  }
  if (roi.x < 0 || roi.y < 0 || roi.br().x > fa.width || roi.br().y > fa.height || roi.width <= 0 ||
      roi.height <= 0) {
    throw Error("buildEpipolarCostVolume: roi outside image A's features");
  }
  const int n = search.labels();
  if (n <= 0) throw Error("buildEpipolarCostVolume: no labels");
  if (rules.empty()) throw Error("buildEpipolarCostVolumes: no rules");
  if (!rule_masks.empty() && rule_masks.size() != rules.size()) {
    throw Error("buildEpipolarCostVolumes: one mask per rule, or none");
  }
  for (const cv::Mat& m : rule_masks) {
    if (m.size() != roi.size() || m.type() != CV_8UC1 || cv::countNonZero(m & ~search.mask) > 0) {
      throw Error(
          "buildEpipolarCostVolumes: a rule's mask must be CV_8U of the roi's size and "
          "within the search's mask");
    }
  }
  const auto mask_of = [&](size_t r) -> const cv::Mat& {
    return rule_masks.empty() ? search.mask : rule_masks[r];
  };
  for (const float a : rules) {
    if (!(a >= 0.f))
      throw Error("buildEpipolarCostVolume: alternative_level_exponent must be >= 0");
  }
  const Pyramid pa(fa, levels_a), pb(fb, levels_b);
  // Without shrunk copies every rule scores the same copies: they are scored once.
  const bool adaptive = !pa.levels.empty() || !pb.levels.empty();
  const std::vector<float> alts = adaptive ? rules : std::vector<float>{0.f};
  // Planar scores (one roi-sized slice per label and rule) for the window aggregation.
  RuleSlices slices(alts.size(), std::vector<cv::Mat>(n));
  for (auto& rule : slices)
    for (auto& s : rule) s = cv::Mat(roi.size(), CV_32F, cv::Scalar(std::nanf("")));
  if (o.int8) {
    scoreInt8(fa, fb, search, pa, pb, alts, slices);
  } else {
    scoreFloat(fa, fb, search, pa, pb, alts, slices);
  }
  // (Rules without copies to choose from all have the first one's scores: the product does not
  // ask for several then, so they are simply duplicated.)
  for (size_t v = slices.size(); v < rules.size(); ++v) {
    std::vector<cv::Mat> copy(n);
    for (int k = 0; k < n; ++k) copy[k] = slices[0][k].clone();
    slices.push_back(std::move(copy));
  }
  std::vector<CostVolume> volumes;
  for (size_t v = 0; v < slices.size(); ++v) {
    std::vector<cv::Mat>& rule = slices[v];
    const cv::Mat& mask = mask_of(v);
    cv::parallel_for_(cv::Range(0, n), [&](const cv::Range& r) {
      ScoreAggregationScratch scratch;
      for (int k = r.start; k < r.end; ++k)
        aggregateScores(rule[k], mask, o.aggregation_iterations, o.aggregation_window, scratch);
    });
    volumes.push_back(costsFromScores(rule, search, mask, o));
    rule = std::vector<cv::Mat>();  // this rule's scores are no longer needed
  }
  return volumes;
}

}  // namespace semantic_flow
