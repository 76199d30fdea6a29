// Cost aggregation on sparse top-K lists and confident-match selection: hand-computed cases, a
// naive 2D reference for the separable implementation, the confidence fraction, bad inputs.
#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <map>
#include <vector>

#include <opencv2/core.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/matcher/confidence.h"
#include "semantic_flow/matcher/cost_aggregation.h"

using semantic_flow::aggregateCosts;
using semantic_flow::AggregationMode;
using semantic_flow::AggregationOptions;
using semantic_flow::Error;
using semantic_flow::SearchWindow;
using semantic_flow::TopKMatches;

namespace {

void setList(TopKMatches& m, int x, int y, const std::vector<std::pair<int32_t, float>>& list) {
  for (size_t i = 0; i < list.size(); ++i) {
    m.labels(x, y)[i] = list[i].first;
    m.scores(x, y)[i] = list[i].second;
  }
  m.setCount(x, y, static_cast<int>(list.size()));
}

// The paper's formula evaluated directly (2D window, dense per-label sums over the union), as
// the reference for the separable sparse implementation.
TopKMatches naiveAggregate(const TopKMatches& in, int iterations, int window, bool softmax,
                           float temperature) {
  TopKMatches cur = softmax ? semantic_flow::softmaxNormalise(in, temperature) : in;
  const int r = window / 2, w = in.width(), h = in.height();
  const SearchWindow& win = in.window();
  for (int t = 0; t < iterations; ++t) {
    TopKMatches next(w, h, in.k(), win);
    for (int y = 0; y < h; ++y) {
      for (int x = 0; x < w; ++x) {
        std::map<int32_t, double> sum;
        int n = 0;
        for (int yn = std::max(0, y - r); yn <= std::min(h - 1, y + r); ++yn) {
          for (int xn = std::max(0, x - r); xn <= std::min(w - 1, x + r); ++xn) {
            if (cur.count(xn, yn) == 0) continue;
            for (int i = 0; i < cur.count(xn, yn); ++i) sum[cur.labels(xn, yn)[i]];
          }
        }
        // c_j(s) for every union label s: the stored score, or j's fill value.
        for (int yn = std::max(0, y - r); yn <= std::min(h - 1, y + r); ++yn) {
          for (int xn = std::max(0, x - r); xn <= std::min(w - 1, x + r); ++xn) {
            const int c = cur.count(xn, yn);
            if (c == 0) continue;
            ++n;
            const double fill = softmax ? 0.0 : cur.scores(xn, yn)[c - 1];
            for (auto& [label, s] : sum) {
              const int32_t* l = cur.labels(xn, yn);
              const int i = static_cast<int>(std::find(l, l + c, label) - l);
              s += i < c ? cur.scores(xn, yn)[i] : fill;
            }
          }
        }
        std::vector<std::pair<double, int32_t>> cand;
        for (auto& [label, s] : sum) {
          const int x2 = x + win.dx(label), y2 = y + win.dy(label);
          if (x2 < 0 || y2 < 0 || x2 >= w || y2 >= h) continue;
          cand.push_back({s / n, label});
        }
        std::sort(cand.begin(), cand.end(), [](auto& a, auto& b) {
          return a.first > b.first || (a.first == b.first && a.second < b.second);
        });
        const int keep = std::min<int>(in.k(), cand.size());
        for (int i = 0; i < keep; ++i) {
          next.labels(x, y)[i] = cand[i].second;
          next.scores(x, y)[i] = static_cast<float>(cand[i].first);
        }
        next.setCount(x, y, keep);
      }
    }
    cur = next;
  }
  return cur;
}

// The same counts and scores per pixel as the reference (naiveAggregate).
void expectEqualToReference(const TopKMatches& g, const TopKMatches& ref) {
  ASSERT_EQ(g.width(), ref.width());
  ASSERT_EQ(g.height(), ref.height());
  for (int y = 0; y < g.height(); ++y) {
    for (int x = 0; x < g.width(); ++x) {
      ASSERT_EQ(g.count(x, y), ref.count(x, y)) << x << "," << y;
      for (int i = 0; i < g.count(x, y); ++i) {
        EXPECT_NEAR(g.scores(x, y)[i], ref.scores(x, y)[i], 1e-5);
        // Labels may swap only where the reference scores tie within rounding.
        if (g.labels(x, y)[i] != ref.labels(x, y)[i]) {
          EXPECT_NEAR(ref.scores(x, y)[i], g.scores(x, y)[i], 1e-5);
        }
      }
    }
  }
}

// Lists of 1..k random labels (all k with `full`) with random scores, sorted best first.
TopKMatches randomMatches(int w, int h, int k, const SearchWindow& win, uint64_t seed,
                          bool full = false) {
  TopKMatches m(w, h, k, win);
  cv::RNG rng(seed);
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      std::vector<std::pair<int32_t, float>> list;
      const int n = full ? k : rng.uniform(1, k + 1);  // varying counts
      while (static_cast<int>(list.size()) < n) {
        const int32_t l = rng.uniform(0, win.numLabels());
        if (std::any_of(list.begin(), list.end(), [&](auto& p) { return p.first == l; })) continue;
        list.push_back({l, static_cast<float>(rng.uniform(0.0, 1.0))});
      }
      std::sort(list.begin(), list.end(), [](auto& a, auto& b) { return a.second > b.second; });
      setList(m, x, y, list);
    }
  }
  return m;
}

}  // namespace

// 3x3 image, K = 2, one 3x3 aggregation step on raw scores. Labels A = (0,0), B = (1,0),
// C = (0,1). A neighbour without a label contributes its own lowest (K-th) score.
TEST(Aggregation, HandCaseRawScores) {
  const SearchWindow win(1, 1);
  const int32_t A = win.label(0, 0), B = win.label(1, 0), C = win.label(0, 1);
  TopKMatches m(3, 3, 2, win);
  setList(m, 0, 0, {{A, .9f}, {B, .5f}});
  setList(m, 1, 0, {{A, .8f}, {C, .4f}});
  setList(m, 2, 0, {{A, .7f}, {B, .6f}});
  setList(m, 0, 1, {{B, .9f}, {A, .3f}});
  setList(m, 1, 1, {{A, .6f}, {C, .5f}});
  setList(m, 2, 1, {{A, .8f}, {B, .2f}});
  setList(m, 0, 2, {{C, .8f}, {A, .1f}});
  setList(m, 1, 2, {{A, .5f}, {B, .4f}});
  setList(m, 2, 2, {{A, .9f}, {C, .3f}});
  AggregationOptions o;
  o.iterations = 1;
  o.window = 3;
  o.mode = AggregationMode::kRawScore;
  const TopKMatches g = aggregateCosts(m, o);

  // Centre, all 9 neighbours:
  //  A: held by all: .9+.8+.7+.3+.6+.8+.1+.5+.9 = 5.6          -> 5.6/9
  //  B: held .5+.6+.9+.2+.4 = 2.6; fills (1,0) .4, (1,1) .5, (0,2) .1, (2,2) .3 = 1.3 -> 3.9/9
  //  C: held .4+.5+.8+.3 = 2.0; fills (0,0) .5, (2,0) .6, (0,1) .3, (2,1) .2, (1,2) .4 = 2.0
  //     -> 4.0/9, so C stays and B is cut by the top-2.
  ASSERT_EQ(g.count(1, 1), 2);
  EXPECT_EQ(g.labels(1, 1)[0], A);
  EXPECT_NEAR(g.scores(1, 1)[0], 5.6 / 9, 1e-6);
  EXPECT_EQ(g.labels(1, 1)[1], C);
  EXPECT_NEAR(g.scores(1, 1)[1], 4.0 / 9, 1e-6);

  // Corner (0,0), neighbours (0,0) (1,0) (0,1) (1,1):
  //  A: .9+.8+.3+.6 = 2.6 -> .65;  B: .5+.9 held, fills .4+.5 -> 2.3/4 = .575;
  //  C: .4+.5 held, fills .5+.3 -> 1.7/4 = .425 (cut).
  ASSERT_EQ(g.count(0, 0), 2);
  EXPECT_EQ(g.labels(0, 0)[0], A);
  EXPECT_NEAR(g.scores(0, 0)[0], .65, 1e-6);
  EXPECT_EQ(g.labels(0, 0)[1], B);
  EXPECT_NEAR(g.scores(0, 0)[1], .575, 1e-6);

  // Corner (2,2): B and C would land outside the 3x3 second image, only A remains:
  //  (.6 + .8 + .5 + .9) / 4 = .7.
  ASSERT_EQ(g.count(2, 2), 1);
  EXPECT_EQ(g.labels(2, 2)[0], A);
  EXPECT_NEAR(g.scores(2, 2)[0], .7, 1e-6);
}

// 3x1 image, softmax mode: scores (0, -ln 3) give probabilities (.75, .25); missing labels 0.
TEST(Aggregation, HandCaseSoftmax) {
  const SearchWindow win(1, 0);
  const int32_t A = win.label(0, 0), B = win.label(1, 0), C = win.label(-1, 0);
  const float l3 = -std::log(3.f);
  TopKMatches m(3, 1, 2, win);
  setList(m, 0, 0, {{A, 0.f}, {B, l3}});
  setList(m, 1, 0, {{A, 0.f}, {C, l3}});
  setList(m, 2, 0, {{C, 0.f}, {A, l3}});
  AggregationOptions o;
  o.iterations = 1;
  o.window = 3;
  o.mode = AggregationMode::kSoftmax;
  o.temperature = 1.f;
  const TopKMatches g = aggregateCosts(m, o);
  // Centre: A (.75 + .75 + .25)/3, C (.25 + .75)/3, B .25/3 (cut).
  ASSERT_EQ(g.count(1, 0), 2);
  EXPECT_EQ(g.labels(1, 0)[0], A);
  EXPECT_NEAR(g.scores(1, 0)[0], 1.75 / 3, 1e-6);
  EXPECT_EQ(g.labels(1, 0)[1], C);
  EXPECT_NEAR(g.scores(1, 0)[1], 1.0 / 3, 1e-6);
  // Left pixel: C would land at x = -1, so only A (.75 + .75)/2 and B .25/2.
  ASSERT_EQ(g.count(0, 0), 2);
  EXPECT_EQ(g.labels(0, 0)[0], A);
  EXPECT_NEAR(g.scores(0, 0)[0], .75, 1e-6);
  EXPECT_EQ(g.labels(0, 0)[1], B);
  EXPECT_NEAR(g.scores(0, 0)[1], .125, 1e-6);
}

// The separable sparse implementation equals the direct 2D formula, both modes, several
// iterations, varying counts and borders.
TEST(Aggregation, SeparableEqualsDirect2D) {
  const SearchWindow win(3, 2);  // 35 labels: neighbours share some, not all
  const TopKMatches m = randomMatches(13, 9, 6, win, 21);
  for (bool softmax : {false, true}) {
    AggregationOptions o;
    o.iterations = 3;
    o.window = 5;
    o.mode = softmax ? AggregationMode::kSoftmax : AggregationMode::kRawScore;
    o.temperature = 0.2f;
    const TopKMatches g = aggregateCosts(m, o);
    const TopKMatches ref = naiveAggregate(m, 3, 5, softmax, 0.2f);
    expectEqualToReference(g, ref);
  }
}

// Unions larger than the accumulator's initial table (it doubles at 512 labels): 25 neighbours
// with 30 random labels each out of 1271 give ~570 distinct labels per interior pixel, and the
// result still equals the direct 2D evaluation.
TEST(Aggregation, LargeUnionsEqualDirect2D) {
  const SearchWindow win(20, 15);
  const TopKMatches m = randomMatches(24, 18, 30, win, 5, true);
  AggregationOptions o;
  o.iterations = 1;
  o.window = 5;
  o.union_top = 0;
  o.mode = AggregationMode::kRawScore;
  const TopKMatches g = aggregateCosts(m, o);
  const TopKMatches ref = naiveAggregate(m, 1, 5, false, 1.f);
  expectEqualToReference(g, ref);
}

// Strided aggregation on a stride grid equals the dense aggregation of the grid packed into a
// small image (labels scaled by the stride so that the same displacements are compared), and
// pixels without candidates stay without.
TEST(Aggregation, StridedGridEqualsPackedDenseAggregation) {
  const int s = 3, gw = 7, gh = 5;
  const SearchWindow win(2, 2);
  const TopKMatches packed = randomMatches(gw, gh, 4, win, 31);
  // Same lists on the grid of a (gw * s) x (gh * s) image with labels at s times the shift.
  const SearchWindow big(2 * s, 2 * s);
  TopKMatches sparse(gw * s, gh * s, 4, big);
  for (int y = 0; y < gh; ++y) {
    for (int x = 0; x < gw; ++x) {
      std::vector<std::pair<int32_t, float>> list;
      for (int i = 0; i < packed.count(x, y); ++i) {
        const int32_t l = packed.labels(x, y)[i];
        list.push_back({big.label(s * win.dx(l), s * win.dy(l)), packed.scores(x, y)[i]});
      }
      setList(sparse, x * s, y * s, list);
    }
  }
  AggregationOptions o;
  o.iterations = 2;
  o.window = 3;
  o.mode = AggregationMode::kRawScore;
  const TopKMatches ref = aggregateCosts(packed, o);
  o.stride = s;
  const TopKMatches g = aggregateCosts(sparse, o);
  for (int y = 0; y < gh * s; ++y) {
    for (int x = 0; x < gw * s; ++x) {
      if (x % s || y % s) {
        EXPECT_EQ(g.count(x, y), 0);
        continue;
      }
      // A packed label landing outside the packed image may land inside the big one: compare
      // where the packed result is complete.
      const int px = x / s, py = y / s;
      ASSERT_GE(g.count(x, y), ref.count(px, py));
      for (int i = 0; i < ref.count(px, py); ++i) {
        const int32_t l = ref.labels(px, py)[i];
        const float* gs = g.scores(x, y);
        const int32_t* gl = g.labels(x, y);
        const int32_t want = big.label(s * win.dx(l), s * win.dy(l));
        const int j = static_cast<int>(std::find(gl, gl + g.count(x, y), want) - gl);
        if (j < g.count(x, y)) {
          EXPECT_NEAR(gs[j], ref.scores(px, py)[i], 1e-5);
        }
      }
    }
  }
  o.stride = 0;
  EXPECT_THROW(aggregateCosts(sparse, o), Error);
}

// union_top = K is the exact union; a smaller one keeps the result close on peaked lists.
TEST(Aggregation, UnionTopKIsExactAndSmallerIsClose) {
  const SearchWindow win(3, 2);
  const TopKMatches m = randomMatches(13, 9, 6, win, 23);
  AggregationOptions o;
  o.iterations = 3;
  o.temperature = 0.05f;  // peaked probabilities
  const TopKMatches exact = aggregateCosts(m, o);
  o.union_top = 6;
  const TopKMatches same = aggregateCosts(m, o);
  o.union_top = 3;
  const TopKMatches approx = aggregateCosts(m, o);
  int equal_best = 0;
  for (int y = 0; y < 9; ++y) {
    for (int x = 0; x < 13; ++x) {
      ASSERT_EQ(same.count(x, y), exact.count(x, y));
      for (int i = 0; i < exact.count(x, y); ++i) {
        EXPECT_EQ(same.labels(x, y)[i], exact.labels(x, y)[i]);
        EXPECT_EQ(same.scores(x, y)[i], exact.scores(x, y)[i]);
      }
      equal_best += approx.labels(x, y)[0] == exact.labels(x, y)[0];
    }
  }
  EXPECT_GE(equal_best, 0.8 * 13 * 9);
}

// What makes the aggregated score a confidence: a pixel whose best label its neighbours do not
// share loses it to the label they agree on, and its aggregated best score drops below the
// consistent pixels'.
TEST(Aggregation, UnsharedLabelsLoseScore) {
  const SearchWindow win(4, 4);
  const int32_t common = win.label(2, 1), other = win.label(2, 2), odd = win.label(-3, 3);
  TopKMatches m(9, 9, 2, win);
  for (int y = 0; y < 9; ++y) {
    for (int x = 0; x < 9; ++x) setList(m, x, y, {{common, 1.f}, {other, .2f}});
  }
  setList(m, 4, 4, {{odd, 1.5f}, {common, .9f}});
  AggregationOptions o;
  o.mode = AggregationMode::kRawScore;
  const TopKMatches g = aggregateCosts(m, o);
  EXPECT_EQ(g.labels(4, 4)[0], common);
  AggregationOptions s;
  s.temperature = 0.5f;
  const TopKMatches gs = aggregateCosts(m, s);
  EXPECT_EQ(gs.labels(4, 4)[0], common);
  // Softmax mode: a pixel with a textureless-like flat, unshared list ends less confident.
  TopKMatches flat(9, 9, 2, win);
  for (int y = 0; y < 9; ++y) {
    for (int x = 0; x < 9; ++x) {
      if (x < 5) {
        setList(flat, x, y, {{common, 1.f}, {other, 0.f}});
      } else {  // each pixel its own labels
        setList(flat, x, y,
                {{win.label(x - 8, y - 4), 1.f}, {win.label(x - 8, (y + 1) % 9 - 4), 1.f}});
      }
    }
  }
  const TopKMatches gf = aggregateCosts(flat, s);
  EXPECT_GT(gf.scores(1, 4)[0], 2 * gf.scores(7, 4)[0]);
}

TEST(Aggregation, ZeroIterationsKeepsRawScores) {
  const TopKMatches m = randomMatches(5, 4, 3, SearchWindow(2, 2), 5);
  AggregationOptions o;
  o.iterations = 0;
  o.mode = AggregationMode::kRawScore;
  const TopKMatches g = aggregateCosts(m, o);
  for (int i = 0; i < m.count(2, 2); ++i) EXPECT_EQ(g.scores(2, 2)[i], m.scores(2, 2)[i]);
}

TEST(Aggregation, BadInputsThrow) {
  const TopKMatches m = randomMatches(5, 4, 3, SearchWindow(2, 2), 5);
  AggregationOptions o;
  o.window = 4;
  EXPECT_THROW(aggregateCosts(m, o), Error);
  o.window = 5;
  o.iterations = -1;
  EXPECT_THROW(aggregateCosts(m, o), Error);
  o.iterations = 1;
  o.temperature = 0.f;
  EXPECT_THROW(aggregateCosts(m, o), Error);
  EXPECT_THROW(aggregateCosts(TopKMatches(), AggregationOptions()), Error);
  EXPECT_THROW(semantic_flow::softmaxNormalise(m, -1.f), Error);
}

// ---------------------------------------------------------------- confidence

TEST(Confidence, FractionOfRandomScoresIsHit) {
  const SearchWindow win(2, 2);
  TopKMatches m(40, 25, 1, win);
  cv::RNG rng(17);
  for (int y = 0; y < 25; ++y) {
    for (int x = 0; x < 40; ++x) setList(m, x, y, {{win.label(0, 0), float(rng.uniform(0., 1.))}});
  }
  for (double f : {0.6, 0.25, 1.0}) {
    const auto c =
        semantic_flow::selectConfidentFraction(m, semantic_flow::bestScoreConfidence(m), f);
    EXPECT_EQ(cv::countNonZero(c.matches.valid), static_cast<int>(std::lround(f * 1000)));
    EXPECT_EQ(c.matches.flow.at<cv::Vec2f>(3, 3), cv::Vec2f(0.f, 0.f));
  }
  // Pixels without candidates are never confident and do not count.
  m.setCount(0, 0, 0);
  const auto c =
      semantic_flow::selectConfidentFraction(m, semantic_flow::bestScoreConfidence(m), 1.0);
  EXPECT_EQ(cv::countNonZero(c.matches.valid), 999);
  EXPECT_EQ(c.matches.valid.at<uint8_t>(0, 0), 0);
}

TEST(Confidence, EntropyPrefersPeakedLists) {
  const SearchWindow win(2, 2);
  TopKMatches m(2, 1, 3, win);
  setList(m, 0, 0, {{0, 5.f}, {1, 0.f}, {2, 0.f}});  // peaked
  setList(m, 1, 0, {{0, 1.f}, {1, 1.f}, {2, 1.f}});  // flat: entropy ln 3
  const cv::Mat e = semantic_flow::negativeEntropyConfidence(m, 1.f);
  EXPECT_NEAR(e.at<float>(0, 1), -std::log(3.0), 1e-5);
  EXPECT_GT(e.at<float>(0, 0), e.at<float>(0, 1));
  const auto c = semantic_flow::selectConfidentFraction(m, e, 0.5);
  EXPECT_EQ(c.matches.valid.at<uint8_t>(0, 0), 255);
  EXPECT_EQ(c.matches.valid.at<uint8_t>(0, 1), 0);
}

TEST(Confidence, BadInputsThrow) {
  EXPECT_THROW(semantic_flow::thresholdForFraction({1.f, 2.f}, 0.0), Error);
  EXPECT_THROW(semantic_flow::thresholdForFraction({1.f, 2.f}, 1.5), Error);
  EXPECT_THROW(semantic_flow::thresholdForFraction({std::nanf("")}, 0.5), Error);
  const TopKMatches m(3, 2, 1, SearchWindow(1, 1));
  EXPECT_THROW(semantic_flow::selectConfident(m, cv::Mat(2, 2, CV_32F), 0.f), Error);
  EXPECT_THROW(semantic_flow::negativeEntropyConfidence(m, 0.f), Error);
  EXPECT_FLOAT_EQ(semantic_flow::thresholdForFraction({4.f, 1.f, 3.f, 2.f}, 0.5), 3.f);
}
