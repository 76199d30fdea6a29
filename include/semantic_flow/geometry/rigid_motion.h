#pragma once
// A rigid transform X' = R * X + t. Used for camera poses (camera-to-world), object poses
// (object-to-world) and frame-to-frame motions (camera 1 to camera 2).
#include <Eigen/Core>
#include <Eigen/Geometry>

namespace semantic_flow {

struct RigidMotion {
  Eigen::Matrix3d R = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = Eigen::Vector3d::Zero();

  RigidMotion() = default;
  RigidMotion(const Eigen::Matrix3d& rotation, const Eigen::Vector3d& translation)
      : R(rotation), t(translation) {}

  Eigen::Vector3d apply(const Eigen::Vector3d& X) const { return R * X + t; }
  RigidMotion inverse() const { return RigidMotion(R.transpose(), -(R.transpose() * t)); }
  // (a * b).apply(X) == a.apply(b.apply(X)).
  RigidMotion operator*(const RigidMotion& b) const { return RigidMotion(R * b.R, R * b.t + t); }
  // The 3x4 matrix [R | t].
  Eigen::Matrix<double, 3, 4> matrix() const {
    Eigen::Matrix<double, 3, 4> m;
    m << R, t;
    return m;
  }
};

// Rotation about the camera's y axis (down): positive yaw turns the optical axis (z) towards +x
// (to the right), i.e. R * (0,0,1) = (sin(yaw), 0, cos(yaw)).
inline Eigen::Matrix3d rotationY(double yaw) {
  return Eigen::AngleAxisd(yaw, Eigen::Vector3d::UnitY()).toRotationMatrix();
}
inline Eigen::Matrix3d rotationX(double pitch) {
  return Eigen::AngleAxisd(pitch, Eigen::Vector3d::UnitX()).toRotationMatrix();
}
inline Eigen::Matrix3d rotationZ(double roll) {
  return Eigen::AngleAxisd(roll, Eigen::Vector3d::UnitZ()).toRotationMatrix();
}

}  // namespace semantic_flow
