#include "semantic_flow/background/slanted_planes.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <map>

#include <Eigen/Dense>
#include <Eigen/Sparse>
#include <opencv2/imgproc.hpp>
#include <opencv2/ximgproc/slic.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/interpolation/row_envelope.h"

namespace semantic_flow {
namespace {

constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

// A pixel with an omega, in the form the plane fits read (no per-pixel map lookups).
struct DataPixel {
  double ux, uy;  // position about the superpixel's centre
  float omega, delta, weight;
};

struct Superpixel {
  std::vector<int> pixels;  // y * width + x
  Eigen::Vector2d centre = Eigen::Vector2d::Zero();
  Eigen::Vector3d lab = Eigen::Vector3d::Zero();
  Eigen::Vector3d plane = Eigen::Vector3d::Zero();  // (A, B, C) about the centre
  std::vector<DataPixel> data_pixels;               // the pixels with an omega
  // sum over the pixels of delta^2 u u^T, u = (x - cx, y - cy, 1): the coplanar couplings and
  // residuals are quadratic forms in it, so they need no pass over the pixels.
  Eigen::Matrix3d moments = Eigen::Matrix3d::Zero();
};

// Maps u about centre `from` to the same pixel's u about centre `to`.
Eigen::Matrix3d recentre(const Eigen::Vector2d& from, const Eigen::Vector2d& to) {
  Eigen::Matrix3d t = Eigen::Matrix3d::Identity();
  t(0, 2) = from.x() - to.x();
  t(1, 2) = from.y() - to.y();
  return t;
}

struct Pair {
  int i = 0, j = 0;
  std::vector<int> border;  // boundary pixels of both sides
  BoundaryType type = BoundaryType::kCoplanar;
  int occluder = -1;
};

class PlaneModel {
 public:
  PlaneModel(const cv::Mat& lab, const cv::Mat& omega, const cv::Mat& weight, const cv::Mat& delta,
             cv::Mat labels, double depth_sign, const SlantedPlaneOptions& o)
      : lab_(lab),
        omega_(omega),
        weight_(weight),
        delta_(delta),
        labels_(std::move(labels)),
        sign_(depth_sign),
        o_(o),
        W_(omega.cols) {}

  void run(SlantedPlaneStats& stats) {
    rebuild();
    initialisePlanes(stats);
    for (int round = 0; round < o_.rounds; ++round) {
      updateTypes();
      for (int s = 0; s < o_.plane_sweeps; ++s) updatePlanes();
      stats.moved_pixels += updateAssignments();
      rebuild();
      ++stats.rounds;
    }
    updateTypes();
    for (int s = 0; s < o_.plane_sweeps; ++s) updatePlanes();
    updateTypes();
  }

  void write(SlantedPlaneResult& out) const {
    out.labels = labels_;
    out.omega = cv::Mat(omega_.size(), CV_32F, cv::Scalar(kNaN));
    for (size_t k = 0; k < sp_.size(); ++k) {
      for (int idx : sp_[k].pixels)
        out.omega.at<float>(idx / W_, idx % W_) =
            static_cast<float>(eval(static_cast<int>(k), idx));
      out.planes.push_back(sp_[k].plane);
      out.centres.push_back(sp_[k].centre);
    }
    out.stats.superpixels = static_cast<int>(sp_.size());
    for (const Pair& p : pairs_) {
      SlantedPlaneBoundary b;
      b.i = p.i;
      b.j = p.j;
      b.type = p.type;
      b.occluder = p.occluder;
      b.length = static_cast<int>(p.border.size());
      out.boundaries.push_back(b);
      if (p.type == BoundaryType::kCoplanar) ++out.stats.coplanar;
      if (p.type == BoundaryType::kHinge) ++out.stats.hinge;
      if (p.type == BoundaryType::kOcclusion) ++out.stats.occlusion;
    }
  }

 private:
  double eval(int k, int idx) const {
    const Superpixel& s = sp_[static_cast<size_t>(k)];
    return s.plane(0) * (idx % W_ - s.centre.x()) + s.plane(1) * (idx / W_ - s.centre.y()) +
           s.plane(2);
  }
  float om(int idx) const { return omega_.at<float>(idx / W_, idx % W_); }
  float dl(int idx) const {
    const float d = delta_.at<float>(idx / W_, idx % W_);
    return std::isfinite(d) ? d : 0.f;
  }
  float wt(int idx) const { return weight_.at<float>(idx / W_, idx % W_); }
  Eigen::Vector3d coords(int k, int idx) const {
    const Superpixel& s = sp_[static_cast<size_t>(k)];
    return {idx % W_ - s.centre.x(), idx / W_ - s.centre.y(), 1.0};
  }
  double huber(double r) const {  // rho(r), px^2
    const double t = o_.data_huber_px, a = std::abs(r);
    return a <= t ? r * r : 2 * t * a - t * t;
  }

  // Pixel lists, centres, colour means and neighbour pairs from the labels; planes are
  // re-expressed about the new centres.
  void rebuild() {
    int n = 0;
    for (int y = 0; y < labels_.rows; ++y)
      for (int x = 0; x < labels_.cols; ++x) n = std::max(n, labels_.at<int>(y, x) + 1);
    std::vector<Superpixel> next(static_cast<size_t>(n));
    for (int y = 0; y < labels_.rows; ++y) {
      for (int x = 0; x < labels_.cols; ++x) {
        const int k = labels_.at<int>(y, x);
        if (k < 0) continue;
        Superpixel& s = next[static_cast<size_t>(k)];
        const int idx = y * W_ + x;
        s.pixels.push_back(idx);
        s.centre += Eigen::Vector2d(x, y);
        const cv::Vec3b c = lab_.at<cv::Vec3b>(y, x);
        s.lab += Eigen::Vector3d(c[0], c[1], c[2]);
      }
    }
    for (size_t k = 0; k < next.size(); ++k) {
      Superpixel& s = next[k];
      if (s.pixels.empty()) continue;
      s.centre /= static_cast<double>(s.pixels.size());
      s.lab /= static_cast<double>(s.pixels.size());
      for (int idx : s.pixels) {
        const Eigen::Vector3d u(idx % W_ - s.centre.x(), idx / W_ - s.centre.y(), 1.0);
        const double d = dl(idx);
        s.moments += d * d * u * u.transpose();
        if (std::isfinite(om(idx)))
          s.data_pixels.push_back({u.x(), u.y(), om(idx), dl(idx), wt(idx)});
      }
      if (k < sp_.size()) {
        const Superpixel& old = sp_[k];
        s.plane = old.plane;
        s.plane(2) += old.plane(0) * (s.centre.x() - old.centre.x()) +
                      old.plane(1) * (s.centre.y() - old.centre.y());
      }
    }
    sp_ = std::move(next);
    // Pairs and their borders (4-neighbourhood), keeping the previous types.
    std::map<std::pair<int, int>, Pair> old;
    for (Pair& p : pairs_) old[{p.i, p.j}] = std::move(p);
    std::map<std::pair<int, int>, Pair> now;
    auto touch = [&](int a, int b, int ia, int ib) {
      const int i = std::min(a, b), j = std::max(a, b);
      Pair& p = now[{i, j}];
      if (p.border.empty()) {
        p.i = i;
        p.j = j;
        const auto it = old.find({i, j});
        if (it != old.end()) {
          p.type = it->second.type;
          p.occluder = it->second.occluder;
        }
      }
      p.border.push_back(ia);
      p.border.push_back(ib);
    };
    for (int y = 0; y < labels_.rows; ++y) {
      for (int x = 0; x < labels_.cols; ++x) {
        const int a = labels_.at<int>(y, x);
        if (a < 0) continue;
        if (x + 1 < labels_.cols) {
          const int b = labels_.at<int>(y, x + 1);
          if (b >= 0 && b != a) touch(a, b, y * W_ + x, y * W_ + x + 1);
        }
        if (y + 1 < labels_.rows) {
          const int b = labels_.at<int>(y + 1, x);
          if (b >= 0 && b != a) touch(a, b, y * W_ + x, (y + 1) * W_ + x);
        }
      }
    }
    pairs_.clear();
    neighbours_.assign(sp_.size(), {});
    for (auto& kv : now) {
      std::sort(kv.second.border.begin(), kv.second.border.end());
      kv.second.border.erase(std::unique(kv.second.border.begin(), kv.second.border.end()),
                             kv.second.border.end());
      neighbours_[static_cast<size_t>(kv.second.i)].push_back(static_cast<int>(pairs_.size()));
      neighbours_[static_cast<size_t>(kv.second.j)].push_back(static_cast<int>(pairs_.size()));
      pairs_.push_back(std::move(kv.second));
    }
  }

  // Robust data-only fits; superpixels without data take their neighbours' planes.
  void initialisePlanes(SlantedPlaneStats& stats) {
    std::vector<uint8_t> known(sp_.size(), 0);
    for (size_t k = 0; k < sp_.size(); ++k) {
      Superpixel& s = sp_[k];
      s.plane.setZero();
      if (s.data_pixels.empty()) continue;
      known[k] = 1;
      double sum = 0;
      for (const DataPixel& px : s.data_pixels) sum += px.omega;
      s.plane(2) = sum / static_cast<double>(s.data_pixels.size());
      for (int it = 0; it < 4; ++it) solve(static_cast<int>(k), false);
    }
    int empty = 0;
    for (uint8_t v : known) empty += v ? 0 : 1;
    stats.empty_superpixels = empty;
    // Flood the known planes' values at the centres into the empty superpixels.
    for (int pass = 0; pass < 1000 && empty > 0; ++pass) {
      std::vector<uint8_t> next = known;
      for (size_t k = 0; k < sp_.size(); ++k) {
        if (known[k]) continue;
        double sum = 0;
        int m = 0;
        for (int pi : neighbours_[k]) {
          const Pair& p = pairs_[static_cast<size_t>(pi)];
          const int other = p.i == static_cast<int>(k) ? p.j : p.i;
          if (!known[static_cast<size_t>(other)]) continue;
          const Superpixel& so = sp_[static_cast<size_t>(other)];
          sum += so.plane(0) * (sp_[k].centre.x() - so.centre.x()) +
                 so.plane(1) * (sp_[k].centre.y() - so.centre.y()) + so.plane(2);
          ++m;
        }
        if (m > 0) {
          sp_[k].plane = Eigen::Vector3d(0, 0, sum / m);
          next[k] = 1;
          --empty;
        }
      }
      if (next == known) break;
      known = std::move(next);
    }
  }

  // One weighted least-squares update of superpixel k's plane: IRLS data term (weights from the
  // current plane) and, with `pairs`, the coplanar / hinge couplings to its neighbours, their
  // planes fixed.
  void solve(int k, bool pairs) {
    Superpixel& s = sp_[static_cast<size_t>(k)];
    Eigen::Matrix3d M = Eigen::Matrix3d::Zero();
    Eigen::Vector3d v = Eigen::Vector3d::Zero();
    dataTerm(k, M, v);
    if (pairs) {
      Eigen::Matrix3d Ai, Aj, C;
      for (int pi : neighbours_[static_cast<size_t>(k)]) {
        const Pair& p = pairs_[static_cast<size_t>(pi)];
        if (p.type == BoundaryType::kOcclusion) continue;
        pairTerm(p, Ai, Aj, C);
        if (p.i == k) {
          M += Ai;
          v += C * sp_[static_cast<size_t>(p.j)].plane;
        } else {
          M += Aj;
          v += C.transpose() * sp_[static_cast<size_t>(p.i)].plane;
        }
      }
    }
    addPull(M, v, s.plane);
    const Eigen::Vector3d next = M.ldlt().solve(v);
    if (next.allFinite()) s.plane = next;
  }

  // A weak pull towards the current plane keeps under-determined systems (a row of pixels, no
  // data and only occlusion neighbours) well posed.
  static void addPull(Eigen::Matrix3d& M, Eigen::Vector3d& v, const Eigen::Vector3d& plane) {
    const double eps = 1e-6 * std::max(M.trace(), 1e-9);
    const Eigen::Vector3d reg(eps * 1e4, eps * 1e4, eps);
    M.diagonal() += reg;
    v += reg.cwiseProduct(plane);
  }

  void updatePlanes() {
    if (o_.joint_planes && solveJointly()) return;
    for (size_t k = 0; k < sp_.size(); ++k) solve(static_cast<int>(k), true);
  }

  // Superpixel k's data term (IRLS weights from its current plane): M theta = v.
  void dataTerm(int k, Eigen::Matrix3d& M, Eigen::Vector3d& v) const {
    const Superpixel& s = sp_[static_cast<size_t>(k)];
    const double t = o_.data_huber_px;
    for (const DataPixel& px : s.data_pixels) {
      const Eigen::Vector3d a(px.ux, px.uy, 1.0);
      const double d = px.delta;
      const double r = d * (a.dot(s.plane) - px.omega);
      const double irls = std::abs(r) <= t ? 1.0 : t / std::abs(r);
      const double w = o_.lambda_data * px.weight * irls * d * d;
      M += w * a * a.transpose();
      v += w * px.omega * a;
    }
  }

  // Pair p's coupling of its two planes: the pair term is theta_i^T A_i theta_i + theta_j^T A_j
  // theta_j - 2 theta_i^T C theta_j (+ const). A coplanar pair sums over both superpixels'
  // pixels, from their moments; a hinge over the shared boundary. Occlusion boundaries couple
  // nothing.
  void pairTerm(const Pair& p, Eigen::Matrix3d& Ai, Eigen::Matrix3d& Aj, Eigen::Matrix3d& C) const {
    Ai.setZero();
    Aj.setZero();
    C.setZero();
    if (p.type == BoundaryType::kOcclusion) return;
    const Superpixel& si = sp_[static_cast<size_t>(p.i)];
    const Superpixel& sj = sp_[static_cast<size_t>(p.j)];
    if (p.type == BoundaryType::kCoplanar) {
      const double scale =
          o_.lambda_smooth / static_cast<double>(si.pixels.size() + sj.pixels.size());
      for (const Superpixel* s : {&si, &sj}) {
        const Eigen::Matrix3d to_i = recentre(s->centre, si.centre);
        const Eigen::Matrix3d to_j = recentre(s->centre, sj.centre);
        Ai += scale * to_i * s->moments * to_i.transpose();
        Aj += scale * to_j * s->moments * to_j.transpose();
        C += scale * to_i * s->moments * to_j.transpose();
      }
      return;
    }
    const double scale = o_.lambda_smooth / static_cast<double>(p.border.size());
    for (int idx : p.border) {
      const double d2 = static_cast<double>(dl(idx)) * dl(idx);
      const Eigen::Vector3d ai = coords(p.i, idx), aj = coords(p.j, idx);
      Ai += scale * d2 * ai * ai.transpose();
      Aj += scale * d2 * aj * aj.transpose();
      C += scale * d2 * ai * aj.transpose();
    }
  }

  // The plane block as Yamaguchi et al. solve it: every plane at once, one sparse 3N x 3N system
  // of the data terms (IRLS weights from the current planes) and the coplanar / hinge couplings,
  // with the weak pull towards each current plane that solve() adds too. Returns false (planes
  // unchanged) when the factorisation fails; updatePlanes() then sweeps.
  bool solveJointly() {
    const int n = static_cast<int>(sp_.size());
    if (n == 0) return true;
    std::vector<Eigen::Matrix3d> diag(static_cast<size_t>(n), Eigen::Matrix3d::Zero());
    std::vector<Eigen::Vector3d> rhs(static_cast<size_t>(n), Eigen::Vector3d::Zero());
    for (int k = 0; k < n; ++k)
      dataTerm(k, diag[static_cast<size_t>(k)], rhs[static_cast<size_t>(k)]);
    std::vector<Eigen::Triplet<double>> entries;
    entries.reserve(static_cast<size_t>(n) * 9 + pairs_.size() * 18);
    Eigen::Matrix3d Ai, Aj, C;
    for (const Pair& p : pairs_) {
      if (p.type == BoundaryType::kOcclusion) continue;
      pairTerm(p, Ai, Aj, C);
      diag[static_cast<size_t>(p.i)] += Ai;
      diag[static_cast<size_t>(p.j)] += Aj;
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) {
          entries.emplace_back(3 * p.i + r, 3 * p.j + c, -C(r, c));
          entries.emplace_back(3 * p.j + c, 3 * p.i + r, -C(r, c));
        }
    }
    for (int k = 0; k < n; ++k) {
      Eigen::Matrix3d& M = diag[static_cast<size_t>(k)];
      addPull(M, rhs[static_cast<size_t>(k)], sp_[static_cast<size_t>(k)].plane);
      for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) entries.emplace_back(3 * k + r, 3 * k + c, M(r, c));
    }
    Eigen::SparseMatrix<double> H(3 * n, 3 * n);
    H.setFromTriplets(entries.begin(), entries.end());
    Eigen::VectorXd b(3 * n);
    for (int k = 0; k < n; ++k) b.segment<3>(3 * k) = rhs[static_cast<size_t>(k)];
    Eigen::SimplicialLDLT<Eigen::SparseMatrix<double>> ldlt(H);
    if (ldlt.info() != Eigen::Success) return false;
    const Eigen::VectorXd theta = ldlt.solve(b);
    if (ldlt.info() != Eigen::Success || !theta.allFinite()) return false;
    for (int k = 0; k < n; ++k) sp_[static_cast<size_t>(k)].plane = theta.segment<3>(3 * k);
    return true;
  }

  double pairResidual(const Pair& p, const std::vector<int>& pixels) const {
    double sum = 0;
    for (int idx : pixels) {
      const double r = dl(idx) * (eval(p.i, idx) - eval(p.j, idx));
      sum += r * r;
    }
    return pixels.empty() ? 0 : sum / static_cast<double>(pixels.size());
  }

  // pairResidual over the pixels of both superpixels, from their moments: the plane
  // difference is linear in u, so its weighted squares sum to a quadratic form.
  double coplanarResidual(const Pair& p) const {
    const Superpixel& si = sp_[static_cast<size_t>(p.i)];
    const Superpixel& sj = sp_[static_cast<size_t>(p.j)];
    double sum = 0;
    for (const Superpixel* s : {&si, &sj}) {
      const Eigen::Vector3d w = recentre(s->centre, si.centre).transpose() * si.plane -
                                recentre(s->centre, sj.centre).transpose() * sj.plane;
      sum += w.dot(s->moments * w);
    }
    const size_t n = si.pixels.size() + sj.pixels.size();
    return n == 0 ? 0 : std::max(0.0, sum) / static_cast<double>(n);
  }

  void updateTypes() {
    for (Pair& p : pairs_) {
      const double e_cop = coplanarResidual(p);
      const double e_hin = o_.lambda_hinge + pairResidual(p, p.border);
      int i_front = 0;
      for (int idx : p.border) i_front += sign_ * (eval(p.i, idx) - eval(p.j, idx)) > 0 ? 1 : 0;
      const double frac_i = static_cast<double>(i_front) / std::max<size_t>(1, p.border.size());
      const bool feasible = frac_i >= 0.9 || frac_i <= 0.1;
      const double e_occ = o_.lambda_occlusion + (feasible ? 0.0 : o_.lambda_violation);
      if (e_cop <= e_hin && e_cop <= e_occ) {
        p.type = BoundaryType::kCoplanar;
        p.occluder = -1;
      } else if (e_hin <= e_occ) {
        p.type = BoundaryType::kHinge;
        p.occluder = -1;
      } else {
        p.type = BoundaryType::kOcclusion;
        p.occluder = frac_i >= 0.5 ? p.i : p.j;
      }
    }
  }

  double pixelEnergy(int k, int idx, int x, int y) const {
    const Superpixel& s = sp_[static_cast<size_t>(k)];
    const cv::Vec3b c = lab_.at<cv::Vec3b>(y, x);
    const Eigen::Vector3d dc = Eigen::Vector3d(c[0], c[1], c[2]) - s.lab;
    const double S = o_.superpixel_size;
    double e = o_.lambda_colour * dc.squaredNorm() / (o_.colour_scale * o_.colour_scale) +
               o_.lambda_position * (Eigen::Vector2d(x, y) - s.centre).squaredNorm() / (S * S);
    const float w0 = om(idx);
    if (std::isfinite(w0)) {
      const double t = o_.data_huber_px;
      e += o_.lambda_data * wt(idx) * huber(dl(idx) * (eval(k, idx) - w0)) / (t * t);
    }
    int other = 0;
    const int nx[4] = {x - 1, x + 1, x, x}, ny[4] = {y, y, y - 1, y + 1};
    for (int q = 0; q < 4; ++q) {
      if (nx[q] < 0 || ny[q] < 0 || nx[q] >= labels_.cols || ny[q] >= labels_.rows) continue;
      const int l = labels_.at<int>(ny[q], nx[q]);
      other += (l >= 0 && l != k) ? 1 : 0;
    }
    return e + o_.lambda_boundary * other;
  }

  int updateAssignments() {
    std::vector<int> count(sp_.size());
    for (size_t k = 0; k < sp_.size(); ++k) count[k] = static_cast<int>(sp_[k].pixels.size());
    int moved = 0;
    for (int y = 0; y < labels_.rows; ++y) {
      for (int x = 0; x < labels_.cols; ++x) {
        const int own = labels_.at<int>(y, x);
        if (own < 0 || count[static_cast<size_t>(own)] <= 1) continue;
        int cand[4], nc = 0;
        const int nx[4] = {x - 1, x + 1, x, x}, ny[4] = {y, y, y - 1, y + 1};
        for (int q = 0; q < 4; ++q) {
          if (nx[q] < 0 || ny[q] < 0 || nx[q] >= labels_.cols || ny[q] >= labels_.rows) continue;
          const int l = labels_.at<int>(ny[q], nx[q]);
          if (l >= 0 && l != own && std::find(cand, cand + nc, l) == cand + nc) cand[nc++] = l;
        }
        if (nc == 0) continue;
        const int idx = y * W_ + x;
        double best = pixelEnergy(own, idx, x, y);
        int best_k = own;
        for (int c = 0; c < nc; ++c) {
          const double e = pixelEnergy(cand[c], idx, x, y);
          if (e < best) best = e, best_k = cand[c];
        }
        if (best_k != own) {
          labels_.at<int>(y, x) = best_k;
          --count[static_cast<size_t>(own)];
          ++count[static_cast<size_t>(best_k)];
          ++moved;
        }
      }
    }
    return moved;
  }

  cv::Mat lab_, omega_, weight_, delta_, labels_;
  double sign_;
  SlantedPlaneOptions o_;
  int W_;
  std::vector<Superpixel> sp_;
  std::vector<Pair> pairs_;
  std::vector<std::vector<int>> neighbours_;  // pair indices per superpixel
};

// SLIC on the whole Lab image (renumber() then restricts it to the region).
cv::Mat initialSuperpixels(const cv::Mat& lab, const SlantedPlaneOptions& o) {
  const int size = std::max(4, o.superpixel_size);
  if (std::min(lab.cols, lab.rows) < 2 * size) {
    // OpenCV 4.6's SLIC crashes on images not much larger than one region (a small object's
    // box): a grid of size x size blocks instead.
    cv::Mat labels(lab.size(), CV_32S);
    const int per_row = (lab.cols + size - 1) / size;
    for (int y = 0; y < lab.rows; ++y) {
      for (int x = 0; x < lab.cols; ++x) labels.at<int>(y, x) = (y / size) * per_row + x / size;
    }
    return labels;
  }
  cv::Ptr<cv::ximgproc::SuperpixelSLIC> slic =
      cv::ximgproc::createSuperpixelSLIC(lab, cv::ximgproc::SLIC, size, o.slic_ruler);
  slic->iterate(std::max(1, o.slic_iterations));
  slic->enforceLabelConnectivity(25);
  cv::Mat labels;
  slic->getLabels(labels);
  return labels;
}

cv::Mat renumber(const cv::Mat& labels, const cv::Mat& region) {
  cv::Mat out(labels.size(), CV_32S, cv::Scalar(-1));
  std::map<int, int> ids;
  for (int y = 0; y < labels.rows; ++y) {
    for (int x = 0; x < labels.cols; ++x) {
      if (!region.at<uchar>(y, x)) continue;
      const int l = labels.at<int>(y, x);
      if (l < 0) continue;
      const auto it = ids.emplace(l, static_cast<int>(ids.size())).first;
      out.at<int>(y, x) = it->second;
    }
  }
  return out;
}

}  // namespace

SlantedPlaneResult fitSlantedPlanes(const cv::Mat& image, const cv::Mat& omega,
                                    const cv::Mat& measured, const cv::Mat& delta,
                                    const cv::Mat& region, double depth_sign,
                                    const SlantedPlaneOptions& o, const cv::Mat& initial_labels) {
  const cv::Size size = omega.size();
  if (omega.type() != CV_32FC1 || delta.type() != CV_32FC1 || delta.size() != size ||
      region.type() != CV_8UC1 || region.size() != size || image.size() != size ||
      (image.type() != CV_8UC1 && image.type() != CV_8UC3) ||
      (!measured.empty() && (measured.size() != size || measured.type() != CV_8UC1)) ||
      (!initial_labels.empty() &&
       (initial_labels.size() != size || initial_labels.type() != CV_32SC1))) {
    throw Error(
        "fitSlantedPlanes: inputs must share one size (omega, delta CV_32F; region, "
        "measured CV_8U; image 8-bit grey or BGR; labels CV_32S)");
  }
  if (o.superpixel_size < 2 || o.data_huber_px <= 0 || o.rounds < 0 || o.plane_sweeps < 1) {
    throw Error("fitSlantedPlanes: bad options");
  }
  cv::Mat bgr, lab;
  if (image.channels() == 1) {
    cv::cvtColor(image, bgr, cv::COLOR_GRAY2BGR);
  } else {
    bgr = image;
  }
  cv::cvtColor(bgr, lab, cv::COLOR_BGR2Lab);
  cv::Mat weight(size, CV_32F, cv::Scalar(1.f));
  if (!measured.empty()) weight.setTo(static_cast<float>(o.extrapolated_weight), measured == 0);
  const cv::Mat labels =
      renumber(initial_labels.empty() ? initialSuperpixels(lab, o) : initial_labels, region);
  SlantedPlaneResult out;
  if (cv::countNonZero(region) == 0) {
    out.omega = cv::Mat(size, CV_32F, cv::Scalar(kNaN));
    out.labels = labels;
    return out;
  }
  PlaneModel model(lab, omega, weight, delta, labels, depth_sign >= 0 ? 1.0 : -1.0, o);
  SlantedPlaneStats stats;
  model.run(stats);
  model.write(out);
  const int cop = out.stats.coplanar, hin = out.stats.hinge, occ = out.stats.occlusion,
            sps = out.stats.superpixels;
  out.stats = stats;
  out.stats.coplanar = cop;
  out.stats.hinge = hin;
  out.stats.occlusion = occ;
  out.stats.superpixels = sps;
  return out;
}

FlowField slantedPlaneFlow(const cv::Mat& image1, const EpipolarSearch& search, const cv::Mat& kept,
                           double depth_sign, const SlantedPlaneOptions& options,
                           const cv::Mat& delta_roi, bool row_envelope) {
  const cv::Rect& roi = search.roi;
  if (search.scale.empty() || kept.size() != roi.size() || kept.type() != CV_32F ||
      (roi & cv::Rect(0, 0, image1.cols, image1.rows)) != roi ||
      (!delta_roi.empty() && (delta_roi.size() != roi.size() || delta_roi.type() != CV_32F))) {
    throw Error(
        "slantedPlaneFlow: needs a delta-scaled search inside the image and roi-sized labels");
  }
  const cv::Mat& delta = delta_roi.empty() ? search.scale : delta_roi;
  cv::Mat omega(roi.size(), CV_32F, cv::Scalar(std::nanf("")));
  for (int y = 0; y < roi.height; ++y) {
    for (int x = 0; x < roi.width; ++x) {
      const float l = kept.at<float>(y, x);
      if (!(l >= 0) || !search.mask.at<uchar>(y, x)) continue;
      const double w = omegaFromDisparity(delta.at<float>(y, x), search.disparity(x, y, l));
      if (std::isfinite(w)) omega.at<float>(y, x) = static_cast<float>(w);
    }
  }
  SlantedPlaneResult planes =
      fitSlantedPlanes(image1(roi), omega, cv::Mat(), delta, search.mask, depth_sign, options);
  if (row_envelope) raiseRowsToEnvelope(planes.omega, search.mask, depth_sign);
  FlowField out(cv::Mat(image1.size(), CV_32FC2, cv::Scalar(0, 0)),
                cv::Mat::zeros(image1.size(), CV_8U));
  for (int y = 0; y < roi.height; ++y) {
    for (int x = 0; x < roi.width; ++x) {
      const float w = planes.omega.at<float>(y, x);
      if (!search.mask.at<uchar>(y, x) || !std::isfinite(w) || w >= 1.f) continue;
      const float d = static_cast<float>(disparityFromOmega(delta.at<float>(y, x), w));
      const cv::Vec2f q = search.origin.at<cv::Vec2f>(y, x),
                      dir = search.direction.at<cv::Vec2f>(y, x);
      out.flow.at<cv::Vec2f>(y + roi.y, x + roi.x) =
          cv::Vec2f(q[0] + d * dir[0] - (x + roi.x), q[1] + d * dir[1] - (y + roi.y));
      out.valid.at<uchar>(y + roi.y, x + roi.x) = 255;
    }
  }
  return out;
}

}  // namespace semantic_flow
