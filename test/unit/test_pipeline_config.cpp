#include <gtest/gtest.h>

#include <string>
#include <vector>

#include "semantic_flow/error.h"
#include "semantic_flow/pipeline/pipeline_config.h"

namespace sf = semantic_flow;

namespace {

// The pipeline options that the command line `extra` gives (the tool's name comes first).
sf::PipelineOptions optionsFrom(const std::vector<std::string>& extra) {
  sf::CliArgs args("test", "pipeline options");
  sf::addPipelineArguments(args);
  std::vector<const char*> argv{"test"};
  for (const std::string& s : extra) argv.push_back(s.c_str());
  if (!args.parse(static_cast<int>(argv.size()), argv.data())) throw sf::Error("--help");
  return sf::pipelineOptionsFromArguments(args);
}

}  // namespace

// The objects' SGM runs along the paper's 4 directions below full resolution and along 8 at it
// (the better of the two at each scale measured); --object-paths 4 / 8 fixes the count, and any
// other value is refused with a message, on the command line and in the pipeline's options.
TEST(PipelineConfig, ObjectSgmPathsFollowTheScaleUnlessGiven) {
  sf::PipelineOptions o = optionsFrom({});
  EXPECT_EQ(o.object_sgm_paths, 0);
  EXPECT_EQ(sf::objectSgmPaths(o), 8);  // processing_scale 1 by default
  o = optionsFrom({"--scale", "0.5"});
  EXPECT_EQ(sf::objectSgmPaths(o), 4);
  o = optionsFrom({"--scale", "0.5", "--object-paths", "8"});
  EXPECT_EQ(sf::objectSgmPaths(o), 8);
  o = optionsFrom({"--object-paths", "4"});
  EXPECT_EQ(sf::objectSgmPaths(o), 4);
  EXPECT_EQ(optionsFrom({"--object-paths", "auto"}).object_sgm_paths, 0);
  for (const char* bad : {"6", "0", "-4", "four"}) {
    EXPECT_THROW(optionsFrom({"--object-paths", bad}), sf::Error) << bad;
  }
  sf::PipelineOptions bad;
  bad.descriptor = sf::Descriptor::kCensus;  // no model file needed
  bad.object_sgm_paths = 6;
  EXPECT_THROW(sf::FlowPipeline{bad}, sf::Error);
}
