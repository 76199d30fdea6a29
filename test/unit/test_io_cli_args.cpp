#include "semantic_flow/io/cli_args.h"

#include <gtest/gtest.h>

#include <vector>

#include "semantic_flow/error.h"

using semantic_flow::CliArgs;
using semantic_flow::Error;

namespace {

CliArgs makeArgs() {
  CliArgs a("tool", "test tool");
  a.option("gt", "DIR", "ground truth", true);
  a.option("count", "N", "a count", false, "7");
  a.option("scale", "X", "a scale");
  a.flag("verbose", "talk");
  return a;
}

bool parse(CliArgs& a, std::vector<const char*> argv) {
  argv.insert(argv.begin(), "tool");
  return a.parse(static_cast<int>(argv.size()), argv.data());
}

}  // namespace

TEST(CliArgs, ParsesValuesDefaultsAndFlags) {
  CliArgs a = makeArgs();
  ASSERT_TRUE(parse(a, {"--gt", "/data", "--scale=-0.5", "--verbose"}));
  EXPECT_EQ(a.get("gt"), "/data");
  EXPECT_TRUE(a.has("gt"));
  EXPECT_FALSE(a.has("count"));
  EXPECT_EQ(a.getInt("count"), 7);
  EXPECT_DOUBLE_EQ(a.getDouble("scale"), -0.5);
  EXPECT_TRUE(a.getFlag("verbose"));
}

TEST(CliArgs, NegativeNumberAsSeparateValue) {
  CliArgs a = makeArgs();
  ASSERT_TRUE(parse(a, {"--gt", "x", "--count", "-3"}));
  EXPECT_EQ(a.getInt("count"), -3);
  EXPECT_FALSE(a.getFlag("verbose"));
}

TEST(CliArgs, Errors) {
  {
    CliArgs a = makeArgs();
    EXPECT_THROW(parse(a, {"--gt", "x", "--bogus", "1"}), Error);
  }
  {
    CliArgs a = makeArgs();
    EXPECT_THROW(parse(a, {"--count", "3"}), Error);  // missing required --gt
  }
  {
    CliArgs a = makeArgs();
    EXPECT_THROW(parse(a, {"--gt"}), Error);  // missing value
  }
  {
    CliArgs a = makeArgs();
    EXPECT_THROW(parse(a, {"--gt", "--verbose"}), Error);  // value swallowed by next flag
  }
  {
    CliArgs a = makeArgs();
    EXPECT_THROW(parse(a, {"--gt", "x", "stray"}), Error);
  }
  {
    CliArgs a = makeArgs();
    EXPECT_THROW(parse(a, {"--gt", "x", "--verbose=1"}), Error);
  }
  {
    CliArgs a = makeArgs();
    ASSERT_TRUE(parse(a, {"--gt", "x", "--count", "3x"}));
    EXPECT_THROW(a.getInt("count"), Error);
    EXPECT_THROW(a.get("scale"), Error);  // no value, no default
    EXPECT_THROW(a.get("undeclared"), Error);
  }
  {
    CliArgs a = makeArgs();
    EXPECT_THROW(a.option("gt", "DIR", "again"), Error);
  }
}

TEST(CliArgs, HelpReturnsFalseAndUsageListsOptions) {
  CliArgs a = makeArgs();
  testing::internal::CaptureStdout();
  EXPECT_FALSE(parse(a, {"--help"}));
  const std::string out = testing::internal::GetCapturedStdout();
  EXPECT_NE(out.find("--gt DIR"), std::string::npos);
  EXPECT_NE(out.find("(default: 7)"), std::string::npos);
  EXPECT_NE(out.find("--verbose"), std::string::npos);
}
