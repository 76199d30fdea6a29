#include "semantic_flow/io/calib_io.h"

#include <cmath>
#include <fstream>
#include <iomanip>
#include <limits>
#include <locale>
#include <sstream>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace {

std::vector<std::string> readLines(const std::string& path) {
  std::ifstream in(path);
  if (!in) throw Error("cannot open calibration file " + path);
  std::vector<std::string> lines;
  for (std::string line; std::getline(in, line);) {
    if (!line.empty() && line.back() == '\r') line.pop_back();  // tolerate CRLF files
    lines.push_back(line);
  }
  return lines;
}

bool isBlank(const std::string& line) {
  return line.find_first_not_of(" \t") == std::string::npos;
}

// Splits "label: numbers..." into the label (empty when the line has none) and the numbers.
// Throws when a token is not a number, so a corrupt file is never half-read.
std::vector<double> parseNumbers(const std::string& line, std::string* label,
                                 const std::string& path) {
  std::string rest = line;
  label->clear();
  const auto colon = line.find(':');
  if (colon != std::string::npos) {
    *label = line.substr(0, colon);
    label->erase(0, label->find_first_not_of(" \t"));
    rest = line.substr(colon + 1);
  }
  std::istringstream is(rest);
  is.imbue(std::locale::classic());
  std::vector<double> values;
  for (std::string token; is >> token;) {
    std::istringstream ts(token);
    ts.imbue(std::locale::classic());
    double v = 0;
    if (!(ts >> v) || ts.peek() != std::istringstream::traits_type::eof()) {
      throw Error("calibration file " + path + ": '" + token + "' is not a number");
    }
    values.push_back(v);
  }
  return values;
}

Eigen::Matrix<double, 3, 4> toP(const std::vector<double>& v) {
  Eigen::Matrix<double, 3, 4> P;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 4; ++c) P(r, c) = v[4 * r + c];
  return P;
}

// A pinhole K has positive focal lengths and a last row (0 0 1); anything else means we read
// the wrong line or a corrupt file, which would silently poison every later geometry step.
Eigen::Matrix3d checkK(const Eigen::Matrix3d& K, const std::string& path) {
  const bool finite = K.allFinite();
  const bool last_row =
      std::abs(K(2, 0)) < 1e-9 && std::abs(K(2, 1)) < 1e-9 && std::abs(K(2, 2) - 1.0) < 1e-9;
  if (!finite || !last_row || K(0, 0) <= 0 || K(1, 1) <= 0 || std::abs(K(1, 0)) > 1e-9) {
    throw Error("calibration file " + path + " does not hold a valid intrinsic matrix K");
  }
  return K;
}

// The first non-blank line as a 3x4 matrix; an optional label must be "P0".
bool firstLineP(const std::vector<std::string>& lines, const std::string& path,
                Eigen::Matrix<double, 3, 4>* P) {
  for (const auto& line : lines) {
    if (isBlank(line)) continue;
    std::string label;
    const auto v = parseNumbers(line, &label, path);
    if (!label.empty() && label != "P0") return false;
    if (v.size() != 12) return false;
    *P = toP(v);
    return true;
  }
  return false;
}

}  // namespace

Eigen::Matrix3d readKittiCamToCam(const std::string& path, int camera) {
  if (camera < 0 || camera > 3) throw Error("KITTI camera index must be 0..3");
  const std::string want = "P_rect_0" + std::to_string(camera);
  for (const auto& line : readLines(path)) {
    std::string label;
    if (line.compare(0, want.size() + 1, want + ":") != 0) continue;
    const auto v = parseNumbers(line, &label, path);
    if (v.size() != 12) {
      throw Error("calibration file " + path + ": " + want + " needs 12 numbers, has " +
                  std::to_string(v.size()));
    }
    return checkK(toP(v).leftCols<3>(), path);
  }
  throw Error("calibration file " + path + " has no " + want + " line");
}

Eigen::Matrix<double, 3, 4> readOdometryP0(const std::string& path) {
  Eigen::Matrix<double, 3, 4> P;
  if (!firstLineP(readLines(path), path, &P)) {
    throw Error("calibration file " + path +
                ": first line must be 12 numbers of P0 (optionally labelled 'P0:')");
  }
  checkK(P.leftCols<3>(), path);
  return P;
}

Eigen::Matrix3d readIntrinsics(const std::string& path) {
  const auto lines = readLines(path);
  // 1. Our own format: a "K:" line with 9 numbers.
  for (const auto& line : lines) {
    std::string label;
    if (line.compare(0, 2, "K:") != 0) continue;
    const auto v = parseNumbers(line, &label, path);
    if (v.size() != 9) {
      throw Error("calibration file " + path + ": K needs 9 numbers, has " +
                  std::to_string(v.size()));
    }
    Eigen::Matrix3d K;
    K << v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8];
    return checkK(K, path);
  }
  // 2. KITTI calib_cam_to_cam.txt: the left colour camera's rectified projection.
  for (const auto& line : lines) {
    if (line.compare(0, 10, "P_rect_02:") == 0) return readKittiCamToCam(path, 2);
  }
  // 3. KITTI odometry calib.txt: P0 on the first line.
  Eigen::Matrix<double, 3, 4> P;
  if (firstLineP(lines, path, &P)) return checkK(P.leftCols<3>(), path);
  throw Error("calibration file " + path +
              " is in no known format (want 'K: 9 numbers', KITTI calib_cam_to_cam.txt with "
              "P_rect_02, or KITTI odometry calib.txt)");
}

void writeIntrinsics(const std::string& path, const Eigen::Matrix3d& K) {
  checkK(K, path);
  std::ofstream out(path, std::ios::trunc);
  if (!out) throw Error("cannot create calibration file " + path);
  out.imbue(std::locale::classic());
  out << std::setprecision(std::numeric_limits<double>::max_digits10) << "K:";
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) out << ' ' << K(r, c);
  out << '\n';
  out.close();
  if (!out) throw Error("error while writing calibration file " + path);
}

std::vector<Eigen::Matrix<double, 3, 4>> readOdometryPoses(const std::string& path) {
  std::ifstream probe(path);
  if (!probe) throw Error("cannot open poses file " + path);
  probe.close();
  std::vector<Eigen::Matrix<double, 3, 4>> poses;
  int line_no = 0;
  for (const auto& line : readLines(path)) {
    ++line_no;
    if (isBlank(line)) continue;
    std::string label;
    const auto v = parseNumbers(line, &label, path);
    if (v.size() != 12 || !label.empty()) {
      throw Error("poses file " + path + " line " + std::to_string(line_no) +
                  ": expected 12 numbers");
    }
    poses.push_back(toP(v));
  }
  if (poses.empty()) throw Error("poses file " + path + " holds no pose");
  return poses;
}

}  // namespace semantic_flow
