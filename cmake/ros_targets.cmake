# ROS targets: the nodelet library, the standalone node, rostests and launch-file checks.
# Included from CMakeLists.txt once src/ros has sources.
