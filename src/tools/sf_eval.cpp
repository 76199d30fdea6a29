// sf_eval: scores flow results against a KITTI-layout set with the KITTI 2015 Fl metric
// (eval/flow_metrics.h), pooled over all pairs, separately for noc and occ ground truth.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>

#include "semantic_flow/error.h"
#include "semantic_flow/eval/flow_metrics.h"
#include "semantic_flow/eval/flow_visualization.h"
#include "semantic_flow/flow_source.h"
#include "semantic_flow/io/cli_args.h"
#include "semantic_flow/io/flow_io.h"
#include "semantic_flow/io/kitti_layout.h"
#include "semantic_flow/io/mask_io.h"

namespace sf = semantic_flow;
namespace fs = std::filesystem;

namespace {

// One row of the table: a ground-truth kind pooled over the pairs that have it.
struct Row {
  std::string name;  // "noc" or "occ"
  sf::FlowErrorSummary sum;
  int pairs = 0;
  int pairs_with_obj_map = 0;  // bg/fg are pooled over these pairs only
};

struct PerImage {
  std::string id, kind;
  sf::FlowErrorSummary s;
  bool has_obj_map = false;
};

std::string resultPath(const std::string& dir, const std::string& id) {
  const fs::path png = fs::path(dir) / (id + "_10.png");
  const fs::path flo = fs::path(dir) / (id + "_10.flo");
  std::error_code ec;
  if (fs::is_regular_file(png, ec)) return png.string();
  if (fs::is_regular_file(flo, ec)) return flo.string();
  throw sf::Error("missing result for pair " + id + ": neither " + png.string() + " nor " +
                  flo.string() + " exists");
}

std::string pct(double v) {
  if (std::isnan(v)) return "n/a";
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.2f", v);
  return buf;
}

nlohmann::json number(double v) {
  return std::isnan(v) ? nlohmann::json() : nlohmann::json(v);
}

nlohmann::json countsJson(const sf::FlowErrorCounts& c) {
  return {{"fl", number(c.fl())},     {"epe", number(c.epe())}, {"density", number(c.density())},
          {"gt_pixels", c.gt_pixels}, {"outliers", c.outliers}, {"est_pixels", c.est_pixels}};
}

void printTable(const std::vector<Row>& rows) {
  std::printf("%-4s %8s %8s %8s %8s %9s %6s\n", "gt", "Fl-bg", "Fl-fg", "Fl-all", "EPE", "density",
              "pairs");
  for (const auto& r : rows) {
    const bool split = r.pairs_with_obj_map > 0;
    std::printf("%-4s %8s %8s %8s %8s %9s %6d\n", r.name.c_str(),
                split ? pct(r.sum.bg.fl()).c_str() : "n/a",
                split ? pct(r.sum.fg.fl()).c_str() : "n/a", pct(r.sum.all.fl()).c_str(),
                pct(r.sum.all.epe()).c_str(), pct(r.sum.all.density()).c_str(), r.pairs);
    if (split && r.pairs_with_obj_map < r.pairs) {
      std::printf("     (Fl-bg/Fl-fg over the %d of %d pairs that have obj_map)\n",
                  r.pairs_with_obj_map, r.pairs);
    }
  }
  std::printf(
      "Fl: %% of ground-truth pixels with EPE > 3 px and > 5 %% of |gt| (KITTI 2015), "
      "pooled; EPE in px; density: %% of gt pixels with an estimate before filling\n");
}

// Fl per FlowSource, pooled: noc and occ counts per source; occluded-only = occ - noc (the same
// filled estimate is scored against both, and noc pixels are a subset of occ pixels).
struct BySource {
  std::vector<sf::FlowErrorCounts> noc, occ;
  int pairs = 0, pairs_with_both = 0;  // occluded-only needs noc and occ ground truth per pair

  static void pool(std::vector<sf::FlowErrorCounts>& into,
                   const std::vector<sf::FlowErrorCounts>& add) {
    if (add.size() > into.size()) into.resize(add.size());
    for (size_t i = 0; i < add.size(); ++i) into[i].add(add[i]);
  }

  void add(const std::string& dir, const std::string& id, const sf::FlowField& gt_noc,
           const sf::FlowField& gt_occ, const sf::FlowField& est) {
    const fs::path file = fs::path(dir) / (id + "_10_source.png");
    const cv::Mat src = cv::imread(file.string(), cv::IMREAD_UNCHANGED);
    if (src.empty() || src.type() != CV_8UC1) {
      throw sf::Error("--by-source: cannot read " + file.string() +
                      " as an 8-bit source map (sf_run writes it)");
    }
    if (!gt_noc.empty()) pool(noc, sf::evaluateFlowByLabel(gt_noc, est, src));
    if (!gt_occ.empty()) pool(occ, sf::evaluateFlowByLabel(gt_occ, est, src));
    ++pairs;
    if (!gt_noc.empty() && !gt_occ.empty()) ++pairs_with_both;
  }

  void print() const {
    long long total = 0;
    for (const auto& c : occ) total += c.gt_pixels;
    std::printf("\nby source (%d pairs): share of occ gt pixels, Fl noc / occluded-only / occ\n",
                pairs);
    std::printf("%-20s %8s %8s %8s %8s %8s\n", "source", "share", "Fl-noc", "Fl-occl", "Fl-occ",
                "EPE-occ");
    const size_t n = std::max(noc.size(), occ.size());
    for (size_t i = 0; i < n; ++i) {
      const sf::FlowErrorCounts o = i < occ.size() ? occ[i] : sf::FlowErrorCounts{};
      const sf::FlowErrorCounts c = i < noc.size() ? noc[i] : sf::FlowErrorCounts{};
      if (o.gt_pixels == 0 && c.gt_pixels == 0) continue;
      sf::FlowErrorCounts occluded = o;
      occluded.gt_pixels -= c.gt_pixels;
      occluded.outliers -= c.outliers;
      occluded.epe_sum -= c.epe_sum;
      occluded.est_pixels -= c.est_pixels;
      const bool split = pairs_with_both == pairs && occluded.gt_pixels > 0;
      std::printf("%-20s %8s %8s %8s %8s %8s\n", sf::toString(static_cast<sf::FlowSource>(i)),
                  pct(total ? 100.0 * o.gt_pixels / total : NAN).c_str(), pct(c.fl()).c_str(),
                  pct(split ? occluded.fl() : NAN).c_str(), pct(o.fl()).c_str(),
                  pct(o.epe()).c_str());
    }
  }
};

int run(int argc, char** argv) {
  sf::CliArgs args("sf_eval",
                   "Scores flow results (RESULT_DIR/<id>_10.png KITTI flow PNG, or <id>_10.flo) "
                   "against the ground truth of a KITTI-layout set with KITTI's Fl metric.");
  args.option("gt", "SET_DIR", "set with image_2/, flow_occ/ and/or flow_noc/, obj_map/", true)
      .option("result", "RESULT_DIR", "folder with <id>_10.png or <id>_10.flo per pair", true)
      .flag("per-image", "also print one line per pair and ground-truth kind")
      .option("errors", "OUT_DIR", "write KITTI-style error images OUT_DIR/<id>_10_err.png")
      .option("json", "FILE", "also write the table (and per-image figures) as JSON")
      .flag("by-source",
            "also split Fl by where each pixel's flow came from (RESULT_DIR/<id>_10_source.png "
            "as sf_run writes it): noc pixels, occluded-only pixels (occ minus noc) and all occ");
  if (!args.parse(argc, argv)) return 0;
  const std::string gt_dir = args.get("gt"), result_dir = args.get("result");
  const bool per_image = args.getFlag("per-image");
  std::error_code ec;
  if (!fs::is_directory(result_dir, ec)) throw sf::Error("result folder not found: " + result_dir);
  std::string errors_dir;
  if (args.has("errors")) {
    errors_dir = args.get("errors");
    fs::create_directories(errors_dir, ec);
    if (ec) throw sf::Error("cannot create " + errors_dir + ": " + ec.message());
  }

  const bool by_source = args.getFlag("by-source");
  BySource sources;
  Row noc, occ;
  noc.name = "noc";
  occ.name = "occ";
  std::vector<PerImage> images;
  int scored = 0;
  for (const auto& pair : sf::listKittiPairs(gt_dir)) {
    if (pair.flow_occ.empty() && pair.flow_noc.empty()) continue;  // no ground truth
    const std::string path = resultPath(result_dir, pair.id);
    sf::FlowField est;
    cv::Mat obj;
    sf::FlowField gt_noc, gt_occ;
    try {
      est = sf::readFlow(path);
      if (!pair.obj_map.empty()) obj = sf::readInstanceMask(pair.obj_map);
      if (!pair.flow_noc.empty()) gt_noc = sf::readKittiFlow(pair.flow_noc);
      if (!pair.flow_occ.empty()) gt_occ = sf::readKittiFlow(pair.flow_occ);
      for (auto* row : {&noc, &occ}) {
        const sf::FlowField& gt = row == &noc ? gt_noc : gt_occ;
        if (gt.empty()) continue;
        const sf::FlowErrorSummary s = sf::evaluateFlow(gt, est, obj);
        row->sum.all.add(s.all);
        if (!obj.empty()) {
          row->sum.bg.add(s.bg);
          row->sum.fg.add(s.fg);
          ++row->pairs_with_obj_map;
        }
        ++row->pairs;
        images.push_back({pair.id, row->name, s, !obj.empty()});
      }
      if (by_source) sources.add(result_dir, pair.id, gt_noc, gt_occ, est);
      if (!errors_dir.empty()) {
        const cv::Mat img = gt_occ.empty() ? sf::flowErrorImage(gt_noc, est)
                                           : sf::flowErrorImage(gt_occ, gt_noc, est);
        const std::string out = (fs::path(errors_dir) / (pair.id + "_10_err.png")).string();
        if (!cv::imwrite(out, img)) throw sf::Error("cannot write " + out);
      }
    } catch (const sf::Error& e) {
      throw sf::Error("pair " + pair.id + " (" + path + "): " + e.what());
    }
    ++scored;
  }
  if (scored == 0)
    throw sf::Error("no pair in " + gt_dir + " has ground truth (flow_occ/flow_noc)");

  std::vector<Row> rows;
  for (const Row* r : {&noc, &occ})
    if (r->pairs > 0) rows.push_back(*r);
  std::printf("sf_eval: %d pair(s) of %s scored, results from %s\n", scored, gt_dir.c_str(),
              result_dir.c_str());
  if (per_image) {
    for (const auto& im : images) {
      std::printf("  %-24s %s  Fl-all %7s  EPE %7s  density %7s  Fl-bg %7s  Fl-fg %7s\n",
                  im.id.c_str(), im.kind.c_str(), pct(im.s.all.fl()).c_str(),
                  pct(im.s.all.epe()).c_str(), pct(im.s.all.density()).c_str(),
                  im.has_obj_map ? pct(im.s.bg.fl()).c_str() : "n/a",
                  im.has_obj_map ? pct(im.s.fg.fl()).c_str() : "n/a");
    }
  }
  printTable(rows);
  if (by_source) sources.print();

  if (args.has("json")) {
    nlohmann::json j;
    j["gt"] = gt_dir;
    j["result"] = result_dir;
    j["pairs"] = scored;
    for (const auto& r : rows) {
      const bool split = r.pairs_with_obj_map > 0;
      j["rows"][r.name] = {{"pairs", r.pairs},
                           {"pairs_with_obj_map", r.pairs_with_obj_map},
                           {"fl_bg", split ? number(r.sum.bg.fl()) : nlohmann::json()},
                           {"fl_fg", split ? number(r.sum.fg.fl()) : nlohmann::json()},
                           {"fl_all", number(r.sum.all.fl())},
                           {"epe", number(r.sum.all.epe())},
                           {"density", number(r.sum.all.density())},
                           {"all", countsJson(r.sum.all)},
                           {"bg", countsJson(r.sum.bg)},
                           {"fg", countsJson(r.sum.fg)}};
    }
    j["per_image"] = nlohmann::json::array();
    for (const auto& im : images) {
      j["per_image"].push_back({{"id", im.id},
                                {"gt", im.kind},
                                {"has_obj_map", im.has_obj_map},
                                {"all", countsJson(im.s.all)},
                                {"bg", countsJson(im.s.bg)},
                                {"fg", countsJson(im.s.fg)}});
    }
    const std::string file = args.get("json");
    std::ofstream out(file);
    out << j.dump(2) << '\n';
    out.close();
    if (!out) throw sf::Error("cannot write " + file);
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  return sf::runTool("sf_eval", run, argc, argv);
}
