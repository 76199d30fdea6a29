#pragma once
// Camera calibration files in KITTI's formats.
#include <string>
#include <vector>

#include <Eigen/Core>

namespace semantic_flow {

// KITTI raw/flow `calib_cam_to_cam.txt`: returns K of P_rect_0<camera> (left 3x3).
Eigen::Matrix3d readKittiCamToCam(const std::string& path, int camera = 2);
// KITTI odometry `calib.txt`: the first line "P0: ..." (or an unlabelled first line of 12
// numbers); returns the 3x4 projection matrix. K is its left 3x3.
Eigen::Matrix<double, 3, 4> readOdometryP0(const std::string& path);
// The project's own per-pair calib file (`calib/<id>.txt`, written by sf_scenes): a line
// "K: fx 0 cx 0 fy cy 0 0 1". Also accepts the two KITTI formats above, so one call reads any.
Eigen::Matrix3d readIntrinsics(const std::string& path);
void writeIntrinsics(const std::string& path, const Eigen::Matrix3d& K);

// KITTI odometry poses.txt: one 3x4 camera-to-world matrix (row-major) per line.
std::vector<Eigen::Matrix<double, 3, 4>> readOdometryPoses(const std::string& path);

}  // namespace semantic_flow
