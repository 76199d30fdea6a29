#pragma once
// A small command-line parser shared by the sf_* tools: "--key value" options and "--flag"
// switches, declared up front so unknown flags, missing values and missing required options are
// reported with a clear message (as semantic_flow::Error) instead of being silently ignored.
//
//   CliArgs args("sf_eval", "Scores flow results against ground truth.");
//   args.option("gt", "DIR", "ground-truth set folder", /*required=*/true);
//   args.option("max", "N", "largest value", false, "10");
//   args.flag("per-image", "print one line per pair");
//   if (!args.parse(argc, argv)) return 0;  // --help was printed
//   std::string gt = args.get("gt"); int max = args.getInt("max");
#include <map>
#include <string>
#include <vector>

#include <opencv2/core/types.hpp>

namespace semantic_flow {

class CliArgs {
 public:
  CliArgs(std::string program, std::string description);

  // Declares "--name VALUE". A required option must be given; an optional one may carry a
  // default (returned by get() when absent). Declaring a name twice throws.
  CliArgs& option(const std::string& name, const std::string& value_name, const std::string& help,
                  bool required = false, const std::string& default_value = "");
  // Declares a switch "--name" without a value.
  CliArgs& flag(const std::string& name, const std::string& help);

  // Parses argv (argv[0] is skipped). Accepts "--name value" and "--name=value". Returns false
  // when --help / -h was given (the usage has then been printed to stdout); throws
  // semantic_flow::Error (message without the program name, so a tool can print
  // "tool: " + what()) on an unknown flag, a missing value, a positional argument or a
  // missing required option.
  bool parse(int argc, const char* const* argv);

  // True when the option or switch was given on the command line (defaults do not count).
  bool has(const std::string& name) const;
  // The option's value, or its default. Throws when the option was not declared, or when it
  // has neither a value nor a default.
  std::string get(const std::string& name) const;
  // Typed getters: throw semantic_flow::Error naming the option when the text is not a number.
  int getInt(const std::string& name) const;
  double getDouble(const std::string& name) const;
  // The switch's state (false when absent).
  bool getFlag(const std::string& name) const;

  std::string usage() const;

 private:
  struct Spec {
    std::string value_name;  // empty for a switch
    std::string help;
    bool required = false;
    bool is_flag = false;
    std::string default_value;
  };
  const Spec& spec(const std::string& name) const;
  void declare(const std::string& name, Spec s);

  std::string program_;
  std::string description_;
  std::vector<std::string> order_;  // declaration order, for usage()
  std::map<std::string, Spec> specs_;
  std::map<std::string, std::string> values_;  // given on the command line
};

// A tool's main(): runs `body` and turns any exception into "name: message" on stderr and exit
// code 1, so every sf_* tool fails the same clear way.
int runTool(const char* name, int (*body)(int, char**), int argc, char** argv);

// An image size written WxH (e.g. "1242x375") as the --size option of the tools; throws
// semantic_flow::Error on anything else. Range checks are the caller's (they differ per tool).
cv::Size parseImageSize(const std::string& text);

}  // namespace semantic_flow
