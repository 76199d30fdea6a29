#pragma once
// A dataset folder in KITTI flow "training" layout:
//   image_2/<id>_10.png, image_2/<id>_11.png  the pair
//   flow_occ/<id>_10.png, flow_noc/<id>_10.png ground truth (optional)
//   obj_map/<id>_10.png (8-bit vehicle ids), instance/<id>_10.png (16-bit ids) (optional)
//   calib/<id>.txt (K) (optional), motion/<id>.json (synthetic ground-truth motion, optional)
#include <string>
#include <vector>

namespace semantic_flow {

struct KittiPair {
  std::string id;        // e.g. "000042"
  std::string image1;    // always present
  std::string image2;    // always present
  std::string flow_occ;  // empty when absent
  std::string flow_noc;  // empty when absent
  std::string obj_map;   // empty when absent
  std::string instance;  // empty when absent
  std::string calib;     // empty when absent
  std::string motion;    // empty when absent
};

// Lists every pair whose two images exist, sorted by id. Throws semantic_flow::Error when
// `dir` or `dir/image_2` does not exist, or when no pair is found.
std::vector<KittiPair> listKittiPairs(const std::string& dir);

}  // namespace semantic_flow
