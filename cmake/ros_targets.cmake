# ROS targets: the nodelet library, the standalone node, rostests and launch-file checks.
# Included from CMakeLists.txt once src/ros has sources.
add_library(semantic_flow_nodelet src/ros/flow_nodelet.cpp src/ros/message_conversions.cpp)
target_include_directories(semantic_flow_nodelet PUBLIC ${catkin_INCLUDE_DIRS}
                           ${CATKIN_DEVEL_PREFIX}/include)
target_link_libraries(semantic_flow_nodelet PUBLIC sf_pipeline sf_eval ${catkin_LIBRARIES})
# A plugin's missing symbol otherwise shows only when the manager first calls it (sf_eval's
# flowToColor, once something subscribed to flow_color): fail at link time instead.
target_link_options(semantic_flow_nodelet PRIVATE -Wl,--no-undefined)
if(TCMALLOC_LIB)
  target_link_libraries(semantic_flow_nodelet PUBLIC ${TCMALLOC_LIB})
endif()
add_dependencies(semantic_flow_nodelet ${PROJECT_NAME}_generate_messages_cpp ${PROJECT_NAME}_gencfg)

add_executable(semantic_flow_node src/ros/flow_node.cpp)
target_link_libraries(semantic_flow_node PRIVATE ${catkin_LIBRARIES})
if(TCMALLOC_LIB)
  target_link_libraries(semantic_flow_node PRIVATE ${TCMALLOC_LIB})
endif()

# synthetic_drive: a synthetic drive published like a camera, each flow scored (demo.launch).
add_executable(synthetic_drive src/ros/synthetic_drive_node.cpp)
target_include_directories(synthetic_drive PRIVATE ${catkin_INCLUDE_DIRS}
                           ${CATKIN_DEVEL_PREFIX}/include)
target_link_libraries(synthetic_drive PRIVATE sf_synthetic sf_eval ${catkin_LIBRARIES})
add_dependencies(synthetic_drive ${PROJECT_NAME}_generate_messages_cpp)

# sf_bag: writes rosbags from drives, pairs or synthetic drives. Its core (src/ros/bag_*.cpp) is a
# library so test_bag_writer can write and read back a bag.
add_library(semantic_flow_bag STATIC src/ros/bag_sources.cpp src/ros/bag_writer.cpp)
target_include_directories(semantic_flow_bag PUBLIC ${catkin_INCLUDE_DIRS})
target_link_libraries(semantic_flow_bag PUBLIC sf_synthetic sf_io ${catkin_LIBRARIES})
sf_tool(sf_bag)
target_link_libraries(sf_bag PRIVATE semantic_flow_bag)

install(TARGETS semantic_flow_nodelet semantic_flow_node synthetic_drive
  ARCHIVE DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
  LIBRARY DESTINATION ${CATKIN_PACKAGE_LIB_DESTINATION}
  RUNTIME DESTINATION ${CATKIN_PACKAGE_BIN_DESTINATION})
install(FILES nodelet_plugins.xml DESTINATION ${CATKIN_PACKAGE_SHARE_DESTINATION})

if(CATKIN_ENABLE_TESTING)
  find_package(rostest REQUIRED)
  find_package(roslaunch REQUIRED)
  file(GLOB SF_LAUNCH_FILES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/launch/*.launch)
  foreach(launch ${SF_LAUNCH_FILES})
    if(launch MATCHES "/play_bag.launch$")
      # bag:= has no default (it is the one thing a user must give); the check only parses.
      roslaunch_add_file_check(${launch} bag:=/tmp/check.bag)
    else()
      roslaunch_add_file_check(${launch})
    endif()
  endforeach()
  # rviz under Xvfb on demo.launch: screenshots checked not to be blank (scripts/rviz_screenshot.sh).
  find_program(SF_XVFB_RUN xvfb-run)
  find_program(SF_RVIZ rviz)
  find_program(SF_IMPORT import)
  if(SF_XVFB_RUN AND SF_RVIZ AND SF_IMPORT)
    add_test(NAME rviz_screenshot
             COMMAND ${CMAKE_CURRENT_SOURCE_DIR}/scripts/rviz_screenshot.sh
                     ${CMAKE_BINARY_DIR}/rviz_screenshot.png --build ${CMAKE_BINARY_DIR})
    set_tests_properties(rviz_screenshot PROPERTIES TIMEOUT 400 SKIP_RETURN_CODE 77)
  endif()
  # gtest without a master: sf_bag's writer, round trip through rosbag::View.
  catkin_add_gtest(test_bag_writer test/ros/test_bag_writer.cpp)
  if(TARGET test_bag_writer)
    target_link_libraries(test_bag_writer semantic_flow_bag)
  endif()
  # gtest without a master: the nodelet's message conversions.
  catkin_add_gtest(test_message_conversions test/ros/test_message_conversions.cpp)
  if(TARGET test_message_conversions)
    target_link_libraries(test_message_conversions semantic_flow_nodelet)
  endif()
  file(GLOB SF_ROSTESTS CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/test/ros/*.test)
  foreach(t ${SF_ROSTESTS})
    get_filename_component(name ${t} NAME_WE)
    set(src ${CMAKE_CURRENT_SOURCE_DIR}/test/ros/${name}.cpp)
    if(EXISTS ${src})
      add_rostest_gtest(${name} test/ros/${name}.test ${src})
      target_link_libraries(${name} sf_synthetic sf_eval sf_pipeline ${catkin_LIBRARIES})
      target_include_directories(${name} PRIVATE ${CATKIN_DEVEL_PREFIX}/include)
      add_dependencies(${name} semantic_flow_nodelet semantic_flow_node)
    endif()
  endforeach()
endif()
