cmake_minimum_required(VERSION 3.16)
project(semantic_flow CXX)

# semantic_flow: monocular optical flow for driving scenes (Bai et al., ECCV 2016).
#  - semantic_flow_core: the ROS-free library, one source folder per stage.
#  - sf_* command-line tools on that library (src/tools).
#  - the ROS layer (src/ros): a thin nodelet + a node that loads it (needs catkin).
# Plain CMake:  cmake -S . -B _build -DPYTHON_EXECUTABLE=/usr/bin/python3 && make -C _build
# Catkin:       link the repository into a workspace's src/ and run catkin_make.

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  # The algorithms are unusable unoptimised; default to an optimised build with symbols.
  set(CMAKE_BUILD_TYPE RelWithDebInfo)
endif()
# RelWithDebInfo at -O3 instead of -O2: GCC 12's -O2 vectorises only loops it can replace
# without a scalar epilogue, so the loops over a run-time label or channel count stay scalar.
# Measured with sf_run in one session: a 1242x375 drive at --scale 0.5 7.59 / 6.28 -> 6.00 /
# 5.73 s per pair, KITTI census at full scale 12.05 / 12.97 -> 11.93 / 12.66 s, identical flow.
string(REPLACE "-O2" "-O3" CMAKE_CXX_FLAGS_RELWITHDEBINFO "${CMAKE_CXX_FLAGS_RELWITHDEBINFO}")
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
add_compile_options(-Wall -Wextra)
# The machines this runs on (a car PC, the 2-core dev boxes) are x86-64 with AVX2 at least;
# SF_NATIVE=ON tunes for the build machine (AVX-512 here), OFF gives portable AVX2 binaries.
option(SF_NATIVE "Tune for the build machine (-march=native)" ON)
if(SF_NATIVE)
  add_compile_options(-march=native)
else()
  add_compile_options(-mavx2 -mfma)
endif()

option(SF_WITH_ROS "Build the ROS nodelet, node, messages and rostests (needs catkin)" ON)

find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs highgui calib3d features2d
             video optflow ximgproc)
find_package(Eigen3 REQUIRED NO_MODULE)
find_package(nlohmann_json 3 REQUIRED)
find_package(Torch REQUIRED)
find_package(Threads REQUIRED)
find_package(GTest REQUIRED)
# Debian's libtorch page-faults on every large activation with glibc malloc; tcmalloc makes
# inference and training 2.5-3x faster (../shared/notes/cpu-budget.md). Linked into the
# executables (the package ships only the .so.4, no dev symlink).
find_library(TCMALLOC_LIB NAMES tcmalloc_minimal libtcmalloc_minimal.so.4)

set(SF_CATKIN_COMPONENTS roscpp nodelet pluginlib image_transport cv_bridge message_filters
    sensor_msgs std_msgs tf2 tf2_ros tf2_geometry_msgs pcl_conversions pcl_ros
    dynamic_reconfigure message_generation diagnostic_updater visualization_msgs rosbag)
if(SF_WITH_ROS)
  # Debian's ROS Python modules live in /usr/bin/python3's path; a pyenv/venv python3 first on
  # PATH breaks catkin ("No module named catkin_pkg") and ament's templates (pluginlib).
  if(EXISTS /usr/bin/python3)
    set(PYTHON_EXECUTABLE /usr/bin/python3 CACHE FILEPATH "Python for catkin")
    set(Python3_EXECUTABLE /usr/bin/python3 CACHE FILEPATH "Python for ament/pluginlib")
  endif()
  find_package(catkin REQUIRED COMPONENTS ${SF_CATKIN_COMPONENTS})
  file(GLOB SF_MSG_FILES RELATIVE ${CMAKE_CURRENT_SOURCE_DIR}/msg CONFIGURE_DEPENDS msg/*.msg)
  add_message_files(FILES ${SF_MSG_FILES})
  generate_dynamic_reconfigure_options(cfg/SemanticFlow.cfg)
  generate_messages(DEPENDENCIES std_msgs)
  catkin_package(
    INCLUDE_DIRS include
    CATKIN_DEPENDS roscpp nodelet sensor_msgs std_msgs message_runtime)
endif()

# ---------------------------------------------------------------- core library (no ROS)
# One static library per stage folder (src/<stage>/*.cpp, include/semantic_flow/<stage>/),
# each naming the stages it builds on, so the dependency graph below *is* the architecture.
# semantic_flow_core is the umbrella that the nodelet and the pipeline users link.
add_library(sf_base INTERFACE)
target_include_directories(sf_base INTERFACE
  $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include> ${OpenCV_INCLUDE_DIRS})
target_link_libraries(sf_base INTERFACE ${OpenCV_LIBS} Eigen3::Eigen nlohmann_json::nlohmann_json
                      Threads::Threads)

add_library(semantic_flow_core INTERFACE)
function(sf_stage name)
  file(GLOB srcs CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/src/${name}/*.cpp)
  if(NOT srcs)
    return()
  endif()
  add_library(sf_${name} STATIC ${srcs})
  target_link_libraries(sf_${name} PUBLIC sf_base)
  foreach(dep ${ARGN})
    if(TARGET sf_${dep})
      target_link_libraries(sf_${name} PUBLIC sf_${dep})
    elseif(TARGET ${dep} OR dep MATCHES "^/")
      target_link_libraries(sf_${name} PUBLIC ${dep})
    endif()
  endforeach()
  target_link_libraries(semantic_flow_core INTERFACE sf_${name})
endfunction()

sf_stage(io)
sf_stage(eval io)
sf_stage(geometry)
sf_stage(synthetic io geometry)
sf_stage(sgm geometry)
sf_stage(interpolation)
sf_stage(matcher io geometry ${TORCH_LIBRARIES})
sf_stage(background geometry sgm matcher interpolation)
sf_stage(pipeline io geometry matcher sgm background interpolation)
if(TARGET sf_pipeline)
  target_compile_definitions(sf_pipeline PRIVATE SF_MODEL_DIR="${CMAKE_CURRENT_SOURCE_DIR}/models")
endif()

function(sf_link_executable target)
  foreach(dep ${ARGN})
    if(TARGET sf_${dep})
      target_link_libraries(${target} PRIVATE sf_${dep})
    else()
      message(FATAL_ERROR "${target} needs stage '${dep}', which has no sources yet")
    endif()
  endforeach()
  if(TCMALLOC_LIB)
    target_link_libraries(${target} PRIVATE ${TCMALLOC_LIB})
  endif()
endfunction()

# ---------------------------------------------------------------- command-line tools
# sf_tool(<name> <stages...>): src/tools/<name>.cpp, linked to the stages it uses.
# Tools always land in _build/bin, with or without catkin, so the README can name them.
function(sf_tool name)
  set(src ${CMAKE_CURRENT_SOURCE_DIR}/src/tools/${name}.cpp)
  if(NOT EXISTS ${src})
    return()
  endif()
  # The eval stage's library is itself called sf_eval: such a tool gets the target <name>_tool
  # (make sf_eval_tool) but keeps its binary name.
  set(target ${name})
  if(TARGET ${name})
    set(target ${name}_tool)
  endif()
  add_executable(${target} ${src})
  sf_link_executable(${target} ${ARGN})
  set_target_properties(${target} PROPERTIES OUTPUT_NAME ${name}
                        RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/bin)
endfunction()

sf_tool(sf_scenes synthetic)
sf_tool(sf_eval eval)
sf_tool(sf_baseline eval)
sf_tool(sf_train matcher)
sf_tool(sf_match_bench matcher eval)
sf_tool(sf_background_bench background eval io)
sf_tool(sf_run pipeline eval)
sf_tool(sf_object_bench pipeline eval io geometry sgm matcher)

# ---------------------------------------------------------------- unit tests (gtest, no ROS)
# test/unit/test_<stage>_<what>.cpp links sf_<stage> (and what it builds on).
enable_testing()
file(GLOB SF_UNIT_TESTS CONFIGURE_DEPENDS test/unit/test_*.cpp)
foreach(src ${SF_UNIT_TESTS})
  get_filename_component(name ${src} NAME_WE)
  string(REGEX REPLACE "^test_([a-z]+).*$" "\\1" stage ${name})
  add_executable(${name} ${src})
  sf_link_executable(${name} ${stage})
  # The synthetic scenes are every test's data source; eval scores them.
  foreach(extra synthetic eval)
    if(TARGET sf_${extra})
      target_link_libraries(${name} PRIVATE sf_${extra})
    endif()
  endforeach()
  target_link_libraries(${name} PRIVATE GTest::gtest GTest::gtest_main)
  set_target_properties(${name} PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR}/test_bin)
  add_test(NAME ${name} COMMAND ${name} WORKING_DIRECTORY ${CMAKE_BINARY_DIR})
  set_tests_properties(${name} PROPERTIES TIMEOUT 900)
endforeach()

# ---------------------------------------------------------------- tool tests (scripts, no ROS)
# test/tools/<tool>_<what>.sh BIN_DIR runs the command-line tools on a small synthetic clip.
file(GLOB SF_TOOL_TESTS CONFIGURE_DEPENDS test/tools/*.sh)
foreach(script ${SF_TOOL_TESTS})
  get_filename_component(name ${script} NAME_WE)
  add_test(NAME tool_${name} COMMAND bash ${script} ${CMAKE_BINARY_DIR}/bin)
  set_tests_properties(tool_${name} PROPERTIES TIMEOUT 600)
endforeach()

# ---------------------------------------------------------------- ROS layer
if(SF_WITH_ROS)
  file(GLOB SF_ROS_SOURCES CONFIGURE_DEPENDS src/ros/*.cpp)
  if(SF_ROS_SOURCES)
    include(${CMAKE_CURRENT_SOURCE_DIR}/cmake/ros_targets.cmake)
  endif()
  install(DIRECTORY include/${PROJECT_NAME}/ DESTINATION ${CATKIN_PACKAGE_INCLUDE_DESTINATION})
  install(DIRECTORY launch rviz DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})
endif()
