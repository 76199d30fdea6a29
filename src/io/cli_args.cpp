#include "semantic_flow/io/cli_args.h"

#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <limits>
#include <sstream>

#include "semantic_flow/error.h"

namespace semantic_flow {

CliArgs::CliArgs(std::string program, std::string description)
    : program_(std::move(program)), description_(std::move(description)) {}

void CliArgs::declare(const std::string& name, Spec s) {
  if (name.empty() || name == "help" || name == "h") {
    throw Error("CliArgs: invalid option name '" + name + "'");
  }
  if (specs_.count(name)) throw Error("CliArgs: option --" + name + " declared twice");
  order_.push_back(name);
  specs_.emplace(name, std::move(s));
}

CliArgs& CliArgs::option(const std::string& name, const std::string& value_name,
                         const std::string& help, bool required, const std::string& default_value) {
  Spec s;
  s.value_name = value_name.empty() ? "VALUE" : value_name;
  s.help = help;
  s.required = required;
  s.default_value = default_value;
  declare(name, std::move(s));
  return *this;
}

CliArgs& CliArgs::flag(const std::string& name, const std::string& help) {
  Spec s;
  s.help = help;
  s.is_flag = true;
  declare(name, std::move(s));
  return *this;
}

bool CliArgs::parse(int argc, const char* const* argv) {
  values_.clear();
  for (int i = 1; i < argc; ++i) {
    const std::string arg = argv[i];
    if (arg == "--help" || arg == "-h") {
      std::cout << usage();
      return false;
    }
    if (arg.size() < 3 || arg.compare(0, 2, "--") != 0) {
      throw Error("unexpected argument '" + arg + "' (see --help)");
    }
    std::string name = arg.substr(2);
    std::string value;
    bool inline_value = false;
    const auto eq = name.find('=');
    if (eq != std::string::npos) {
      value = name.substr(eq + 1);
      name = name.substr(0, eq);
      inline_value = true;
    }
    const auto it = specs_.find(name);
    if (it == specs_.end()) {
      throw Error("unknown option --" + name + " (see --help)");
    }
    if (it->second.is_flag) {
      if (inline_value) throw Error("switch --" + name + " takes no value");
      values_[name] = "1";
      continue;
    }
    if (!inline_value) {
      // A value may itself start with '-' (a negative number), but not with "--".
      if (i + 1 >= argc || std::string(argv[i + 1]).compare(0, 2, "--") == 0) {
        throw Error("option --" + name + " needs a value (" + it->second.value_name + ")");
      }
      value = argv[++i];
    }
    values_[name] = value;
  }
  for (const auto& name : order_) {
    if (specs_.at(name).required && !values_.count(name)) {
      throw Error("missing required option --" + name + " " + specs_.at(name).value_name +
                  " (see --help)");
    }
  }
  return true;
}

const CliArgs::Spec& CliArgs::spec(const std::string& name) const {
  const auto it = specs_.find(name);
  if (it == specs_.end()) throw Error("CliArgs: option --" + name + " was not declared");
  return it->second;
}

bool CliArgs::has(const std::string& name) const {
  spec(name);
  return values_.count(name) > 0;
}

std::string CliArgs::get(const std::string& name) const {
  const Spec& s = spec(name);
  if (s.is_flag) throw Error("CliArgs: --" + name + " is a switch; use getFlag()");
  const auto it = values_.find(name);
  if (it != values_.end()) return it->second;
  if (s.default_value.empty()) {
    throw Error("option --" + name + " was not given and has no default");
  }
  return s.default_value;
}

int CliArgs::getInt(const std::string& name) const {
  const std::string text = get(name);
  errno = 0;
  char* end = nullptr;
  const long v = std::strtol(text.c_str(), &end, 10);
  if (text.empty() || *end != '\0' || errno == ERANGE || v < std::numeric_limits<int>::min() ||
      v > std::numeric_limits<int>::max()) {
    throw Error("option --" + name + " expects an integer, got '" + text + "'");
  }
  return static_cast<int>(v);
}

double CliArgs::getDouble(const std::string& name) const {
  const std::string text = get(name);
  errno = 0;
  char* end = nullptr;
  const double v = std::strtod(text.c_str(), &end);
  if (text.empty() || *end != '\0' || errno == ERANGE) {
    throw Error("option --" + name + " expects a number, got '" + text + "'");
  }
  return v;
}

bool CliArgs::getFlag(const std::string& name) const {
  const Spec& s = spec(name);
  if (!s.is_flag) throw Error("CliArgs: --" + name + " is an option with a value; use get()");
  return values_.count(name) > 0;
}

std::string CliArgs::usage() const {
  std::ostringstream os;
  os << "usage: " << program_;
  for (const auto& name : order_) {
    const Spec& s = specs_.at(name);
    const std::string item = "--" + name + (s.is_flag ? "" : " " + s.value_name);
    os << ' ' << (s.required ? item : "[" + item + "]");
  }
  os << "\n";
  if (!description_.empty()) os << description_ << "\n";
  os << "options:\n";
  for (const auto& name : order_) {
    const Spec& s = specs_.at(name);
    std::string left = "  --" + name + (s.is_flag ? "" : " " + s.value_name);
    if (left.size() < 28) left.resize(28, ' ');
    os << left << ' ' << s.help;
    if (s.required) os << " (required)";
    if (!s.default_value.empty()) os << " (default: " << s.default_value << ")";
    os << "\n";
  }
  std::string help = "  --help";
  help.resize(28, ' ');
  os << help << " print this message\n";
  return os.str();
}

int runTool(const char* name, int (*body)(int, char**), int argc, char** argv) {
  try {
    return body(argc, argv);
  } catch (const std::exception& e) {
    std::cerr << name << ": " << e.what() << "\n";
    return 1;
  }
}

cv::Size parseImageSize(const std::string& text) {
  int w = 0, h = 0;
  char x = 0, extra = 0;
  if (std::sscanf(text.c_str(), "%d%c%d%c", &w, &x, &h, &extra) != 3 || (x != 'x' && x != 'X'))
    throw Error("--size must look like 1242x375, got '" + text + "'");
  return cv::Size(w, h);
}

}  // namespace semantic_flow
