#include "semantic_flow/io/kitti_layout.h"

#include <algorithm>
#include <filesystem>

#include "semantic_flow/error.h"

namespace semantic_flow {
namespace fs = std::filesystem;

namespace {

std::string ifExists(const fs::path& p) {
  std::error_code ec;
  return fs::is_regular_file(p, ec) ? p.string() : std::string();
}

}  // namespace

std::vector<KittiPair> listKittiPairs(const std::string& dir) {
  std::error_code ec;
  const fs::path root(dir);
  if (!fs::is_directory(root, ec)) throw Error("dataset folder not found: " + dir);
  const fs::path images = root / "image_2";
  if (!fs::is_directory(images, ec)) throw Error("dataset folder has no image_2/: " + dir);

  const std::string suffix = "_10.png";
  std::vector<KittiPair> pairs;
  for (const auto& entry : fs::directory_iterator(images, ec)) {
    const std::string name = entry.path().filename().string();
    if (name.size() <= suffix.size() ||
        name.compare(name.size() - suffix.size(), suffix.size(), suffix) != 0) {
      continue;
    }
    KittiPair p;
    p.id = name.substr(0, name.size() - suffix.size());
    p.image1 = ifExists(entry.path());
    p.image2 = ifExists(images / (p.id + "_11.png"));
    if (p.image1.empty() || p.image2.empty()) continue;
    p.flow_occ = ifExists(root / "flow_occ" / (p.id + "_10.png"));
    p.flow_noc = ifExists(root / "flow_noc" / (p.id + "_10.png"));
    p.obj_map = ifExists(root / "obj_map" / (p.id + "_10.png"));
    p.instance = ifExists(root / "instance" / (p.id + "_10.png"));
    p.calib = ifExists(root / "calib" / (p.id + ".txt"));
    p.motion = ifExists(root / "motion" / (p.id + ".json"));
    pairs.push_back(std::move(p));
  }
  if (ec) throw Error("cannot list " + images.string() + ": " + ec.message());
  if (pairs.empty()) {
    throw Error("no image pair (image_2/<id>_10.png + <id>_11.png) found in " + dir);
  }
  std::sort(pairs.begin(), pairs.end(),
            [](const KittiPair& a, const KittiPair& b) { return a.id < b.id; });
  return pairs;
}

}  // namespace semantic_flow
