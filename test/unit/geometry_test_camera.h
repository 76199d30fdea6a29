#pragma once
// The camera the geometry tests share: KITTI's colour camera (P_rect_02 intrinsics).
#include <Eigen/Core>

namespace semantic_flow {
namespace test {

inline Eigen::Matrix3d kittiK() {
  Eigen::Matrix3d K;
  K << 721.5, 0, 609.6, 0, 721.5, 172.9, 0, 0, 1;
  return K;
}

// Pixel of camera-frame point X (in front of the camera).
inline Eigen::Vector2d project(const Eigen::Matrix3d& K, const Eigen::Vector3d& X) {
  return (K * X).hnormalized();
}

}  // namespace test
}  // namespace semantic_flow
