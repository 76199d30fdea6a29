#include "semantic_flow/synthetic/scene.h"

#include <string>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace synthetic {

RigidMotion Scene::cameraMotion(int a, int b) const {
  return camera_poses.at(b).inverse() * camera_poses.at(a);
}

RigidMotion Scene::apparentMotion(int object, int a, int b) const {
  const SceneObject& o = objects.at(object);
  // camera a -> world -> object (at a) -> world (object at b) -> camera b
  return camera_poses.at(b).inverse() * o.poses.at(b) * o.poses.at(a).inverse() *
         camera_poses.at(a);
}

void Scene::validate() const {
  if (objects.empty() || objects[0].instance_id != 0)
    throw Error("synthetic scene: object 0 must be the background (instance id 0)");
  if (camera_poses.empty()) throw Error("synthetic scene: no camera pose");
  for (const SceneObject& o : objects)
    if (o.poses.size() != camera_poses.size())
      throw Error("synthetic scene: object " + std::to_string(o.instance_id) + " has " +
                  std::to_string(o.poses.size()) + " poses for " +
                  std::to_string(camera_poses.size()) + " frames");
  for (const Primitive& p : primitives) {
    if (p.object < 0 || p.object >= static_cast<int>(objects.size()))
      throw Error("synthetic scene: primitive with a bad object index");
    if (p.material < 0 || p.material >= static_cast<int>(materials.size()))
      throw Error("synthetic scene: primitive with a bad material index");
    if (!(p.lo.array() < p.hi.array()).all())
      throw Error("synthetic scene: primitive with empty bounds");
  }
}

}  // namespace synthetic
}  // namespace semantic_flow
