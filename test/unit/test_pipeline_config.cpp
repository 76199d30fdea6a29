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

// The objects' SGM runs along the paper's 4 directions by default, as the background's does;
// --object-paths 8 adds the diagonals, and any other count is refused with a message.
TEST(PipelineConfig, ObjectSgmPathsDefaultToThePapersFourAndAcceptEight) {
  EXPECT_EQ(sf::ObjectFlowOptions().sgm.paths, 4);
  EXPECT_EQ(sf::BackgroundFlowOptions().sgm.paths, 4);
  EXPECT_EQ(optionsFrom({}).object.sgm.paths, 4);
  EXPECT_EQ(optionsFrom({"--object-paths", "8"}).object.sgm.paths, 8);
  EXPECT_EQ(optionsFrom({"--object-paths", "4"}).object.sgm.paths, 4);
  for (const char* bad : {"6", "0", "-4"}) {
    EXPECT_THROW(optionsFrom({"--object-paths", bad}), sf::Error) << bad;
  }
  EXPECT_THROW(optionsFrom({"--object-paths", "four"}), sf::Error);
}
