#pragma once
// The one exception type of the core library. Tools catch it, print what() and exit non-zero;
// the nodelet catches it and reports through ROS_WARN_THROTTLE / diagnostics.
#include <stdexcept>
#include <string>

namespace semantic_flow {

class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& what) : std::runtime_error(what) {}
};

}  // namespace semantic_flow
