#include "semantic_flow/interpolation/epic_interpolation.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <queue>
#include <string>
#include <utility>
#include <vector>

#include <Eigen/Dense>
#include <opencv2/imgproc.hpp>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace {

constexpr float kInf = std::numeric_limits<float>::infinity();

struct Seed {
  float x, y;  // position in image 1
  float u, v;  // its flow
};

// Per-pixel cost of the geodesic distance: a small euclidean term plus the edge strength.
// The gradient magnitude of the lightly smoothed colour image, normalised so that a step of
// 255 in every channel gives ~1, stands in for EpicFlow's SED edge probability.
cv::Mat costMap(const cv::Mat& bgr, const EpicOptions& o) {
  cv::Mat f;
  bgr.convertTo(f, CV_32F, 1.0 / 255.0);
  cv::GaussianBlur(f, f, cv::Size(0, 0), 1.0);
  cv::Mat dx, dy;
  cv::Sobel(f, dx, CV_32F, 1, 0, 3, 1.0 / 4.0);
  cv::Sobel(f, dy, CV_32F, 0, 1, 3, 1.0 / 4.0);
  cv::Mat mag2 = dx.mul(dx) + dy.mul(dy);
  cv::Mat sum = mag2.reshape(1, static_cast<int>(mag2.total()));
  cv::reduce(sum, sum, 1, cv::REDUCE_SUM);
  cv::Mat mag;
  cv::sqrt(sum.reshape(1, bgr.rows), mag);
  mag *= o.edge_scale / std::sqrt(static_cast<float>(bgr.channels()));
  return mag + o.euclidean_cost;
}

// Multi-source Dijkstra on the 8-connected grid: geodesic distance to, and label of, the
// nearest seed for every pixel. Step cost = mean of the two pixels' costs times the step length.
void geodesicTransform(const cv::Mat& cost, const std::vector<Seed>& seeds, cv::Mat& dist,
                       cv::Mat& label) {
  const int w = cost.cols, h = cost.rows;
  dist = cv::Mat(cost.size(), CV_32F, cv::Scalar(kInf));
  label = cv::Mat(cost.size(), CV_32S, cv::Scalar(-1));
  using Item = std::pair<float, int>;
  std::priority_queue<Item, std::vector<Item>, std::greater<Item>> queue;
  float* d = dist.ptr<float>();
  int* l = label.ptr<int>();
  const float* c = cost.ptr<float>();
  for (size_t i = 0; i < seeds.size(); ++i) {
    const int idx = static_cast<int>(seeds[i].y) * w + static_cast<int>(seeds[i].x);
    d[idx] = 0.f;
    l[idx] = static_cast<int>(i);
    queue.emplace(0.f, idx);
  }
  static const int kDx[8] = {1, -1, 0, 0, 1, 1, -1, -1};
  static const int kDy[8] = {0, 0, 1, -1, 1, -1, 1, -1};
  static const float kLen[8] = {1, 1, 1, 1, 1.41421356f, 1.41421356f, 1.41421356f, 1.41421356f};
  while (!queue.empty()) {
    const auto [dq, idx] = queue.top();
    queue.pop();
    if (dq > d[idx]) continue;
    const int x = idx % w, y = idx / w;
    for (int n = 0; n < 8; ++n) {
      const int nx = x + kDx[n], ny = y + kDy[n];
      if (nx < 0 || ny < 0 || nx >= w || ny >= h) continue;
      const int nidx = ny * w + nx;
      const float nd = dq + 0.5f * (c[idx] + c[nidx]) * kLen[n];
      if (nd < d[nidx]) {
        d[nidx] = nd;
        l[nidx] = l[idx];
        queue.emplace(nd, nidx);
      }
    }
  }
}

using Graph = std::vector<std::vector<std::pair<int, float>>>;

void addEdge(Graph& g, int a, int b, float w) {
  for (auto& e : g[a]) {
    if (e.first == b) {
      e.second = std::min(e.second, w);
      return;
    }
  }
  g[a].emplace_back(b, w);
}

// Seeds whose geodesic cells touch are neighbours; the edge weight is the shortest geodesic
// path between them through the touching pixels.
Graph seedGraph(const cv::Mat& cost, const cv::Mat& dist, const cv::Mat& label, int n_seeds) {
  Graph g(n_seeds);
  const int w = cost.cols, h = cost.rows;
  const float* c = cost.ptr<float>();
  const float* d = dist.ptr<float>();
  const int* l = label.ptr<int>();
  static const int kDx[4] = {1, 0, 1, -1};
  static const int kDy[4] = {0, 1, 1, 1};
  static const float kLen[4] = {1, 1, 1.41421356f, 1.41421356f};
  for (int y = 0; y < h; ++y) {
    for (int x = 0; x < w; ++x) {
      const int idx = y * w + x;
      for (int n = 0; n < 4; ++n) {
        const int nx = x + kDx[n], ny = y + kDy[n];
        if (nx < 0 || ny >= h || nx >= w) continue;
        const int nidx = ny * w + nx;
        const int a = l[idx], b = l[nidx];
        if (a == b || a < 0 || b < 0) continue;
        const float wgt = d[idx] + d[nidx] + 0.5f * (c[idx] + c[nidx]) * kLen[n];
        addEdge(g, a, b, wgt);
        addEdge(g, b, a, wgt);
      }
    }
  }
  return g;
}

struct Affine {
  // flow(x, y) = [a0 a1 a2; b0 b1 b2] * [x - cx, y - cy, 1]
  float cx = 0, cy = 0;
  float a[3] = {0, 0, 0}, b[3] = {0, 0, 0};
  cv::Vec2f at(float x, float y) const {
    const float dx = x - cx, dy = y - cy;
    return {a[0] * dx + a[1] * dy + a[2], b[0] * dx + b[1] * dy + b[2]};
  }
};

// Weighted least-squares affine flow model around seed `s` from its geodesic neighbours;
// a weighted mean (Nadaraya-Watson) when fewer than 3 neighbours or the fit is ill-conditioned
// (collinear neighbours), as EpicFlow does.
Affine fitModel(const std::vector<Seed>& seeds, int s, const std::vector<std::pair<int, float>>& nn,
                const EpicOptions& o) {
  Affine m;
  m.cx = seeds[s].x;
  m.cy = seeds[s].y;
  Eigen::Matrix3d A = Eigen::Matrix3d::Zero();
  Eigen::Vector3d bu = Eigen::Vector3d::Zero(), bv = Eigen::Vector3d::Zero();
  double wsum = 0, usum = 0, vsum = 0;
  for (const auto& [j, dj] : nn) {
    const double wgt = std::exp(-o.kernel_a * dj);
    const Eigen::Vector3d p(seeds[j].x - m.cx, seeds[j].y - m.cy, 1.0);
    A += wgt * p * p.transpose();
    bu += wgt * seeds[j].u * p;
    bv += wgt * seeds[j].v * p;
    wsum += wgt;
    usum += wgt * seeds[j].u;
    vsum += wgt * seeds[j].v;
  }
  if (wsum <= 0) {
    m.a[2] = seeds[s].u;
    m.b[2] = seeds[s].v;
    return m;
  }
  m.a[2] = static_cast<float>(usum / wsum);
  m.b[2] = static_cast<float>(vsum / wsum);
  if (!o.affine || nn.size() < 3) return m;
  Eigen::LDLT<Eigen::Matrix3d> ldlt(A);
  const Eigen::Vector3d ev = Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d>(A).eigenvalues();
  if (ldlt.info() != Eigen::Success || ev(0) <= 1e-6 * ev(2)) return m;
  const Eigen::Vector3d cu = ldlt.solve(bu), cv_ = ldlt.solve(bv);
  for (int i = 0; i < 3; ++i) {
    m.a[i] = static_cast<float>(cu(i));
    m.b[i] = static_cast<float>(cv_(i));
  }
  return m;
}

// Dijkstra on the seed graph from seed `s`, stopping after k settled seeds.
void nearestSeeds(const Graph& g, int s, int k, std::vector<float>& best, std::vector<int>& touched,
                  std::vector<std::pair<int, float>>& out) {
  using Item = std::pair<float, int>;
  std::priority_queue<Item, std::vector<Item>, std::greater<Item>> queue;
  out.clear();
  touched.clear();
  best[s] = 0.f;
  touched.push_back(s);
  queue.emplace(0.f, s);
  while (!queue.empty() && static_cast<int>(out.size()) < k) {
    const auto [d, i] = queue.top();
    queue.pop();
    if (d > best[i]) continue;
    best[i] = -1.f;  // settled
    out.emplace_back(i, d);
    for (const auto& [j, wgt] : g[i]) {
      const float nd = d + wgt;
      if (best[j] < 0.f) continue;  // settled already
      if (nd < best[j]) {
        if (best[j] == kInf) touched.push_back(j);
        best[j] = nd;
        queue.emplace(nd, j);
      }
    }
  }
  for (int t : touched) best[t] = kInf;
}

}  // namespace

FlowField epicInterpolate(const cv::Mat& image_bgr, const FlowField& sparse,
                          const EpicOptions& options) {
  if (image_bgr.type() != CV_8UC3 || image_bgr.size() != sparse.flow.size() ||
      sparse.flow.type() != CV_32FC2 || sparse.valid.type() != CV_8UC1) {
    throw Error("epicInterpolate: needs a CV_8UC3 image and a CV_32FC2 flow of the same size");
  }
  if (options.k < 1) throw Error("epicInterpolate: k must be >= 1");
  std::vector<Seed> seeds;
  for (int y = 0; y < sparse.flow.rows; ++y) {
    const uchar* v = sparse.valid.ptr<uchar>(y);
    const cv::Vec2f* f = sparse.flow.ptr<cv::Vec2f>(y);
    for (int x = 0; x < sparse.flow.cols; ++x) {
      if (v[x] && std::isfinite(f[x][0]) && std::isfinite(f[x][1]))
        seeds.push_back({static_cast<float>(x), static_cast<float>(y), f[x][0], f[x][1]});
    }
  }
  if (seeds.size() < 3) {
    throw Error("epicInterpolate: " + std::to_string(seeds.size()) + " matches, at least 3 needed");
  }
  const cv::Mat cost = costMap(image_bgr, options);
  cv::Mat dist, label;
  geodesicTransform(cost, seeds, dist, label);
  const int n = static_cast<int>(seeds.size());
  const Graph graph = seedGraph(cost, dist, label, n);

  std::vector<Affine> models(n);
  const int k = std::min(options.k, n);
  cv::parallel_for_(
      cv::Range(0, n),
      [&](const cv::Range& r) {
        std::vector<float> best(n, kInf);
        std::vector<int> touched;
        std::vector<std::pair<int, float>> nn;
        for (int s = r.start; s < r.end; ++s) {
          nearestSeeds(graph, s, k, best, touched, nn);
          models[s] = fitModel(seeds, s, nn, options);
        }
      },
      8);

  cv::Mat dense(sparse.flow.size(), CV_32FC2);
  for (int y = 0; y < dense.rows; ++y) {
    const int* l = label.ptr<int>(y);
    cv::Vec2f* out = dense.ptr<cv::Vec2f>(y);
    for (int x = 0; x < dense.cols; ++x) {
      out[x] = models[l[x]].at(static_cast<float>(x), static_cast<float>(y));
    }
  }
  return FlowField::dense(dense);
}

}  // namespace semantic_flow
