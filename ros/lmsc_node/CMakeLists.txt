# lmsc_node: plain CMake against Debian's ROS 1 packages (pkg-config) and the LMSC C API.
#   cmake -S ros/lmsc_node -B ros/lmsc_node/build && cmake --build ros/lmsc_node/build   (after cargo build --release -p lmsc-capi;
#   liblmsc.so is looked for where cargo put it, CARGO_TARGET_DIR included, unless -DLMSC_LIB_DIR=DIR)
cmake_minimum_required(VERSION 3.13)
project(lmsc_node CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

get_filename_component(LMSC_ROOT "${CMAKE_CURRENT_SOURCE_DIR}/../.." ABSOLUTE)
set(LMSC_INCLUDE_DIR "${LMSC_ROOT}/capi/include" CACHE PATH "where lmsc.h is")
set(LMSC_LIB_DIR "" CACHE PATH "where liblmsc.so is (empty: cargo's release folder, CARGO_TARGET_DIR included)")
if(NOT LMSC_LIB_DIR)
  # Asked at every configure (not cached), so it follows CARGO_TARGET_DIR as cargo itself does.
  execute_process(COMMAND bash "${LMSC_ROOT}/scripts/target_dir.sh" release RESULT_VARIABLE lmsc_rc
    OUTPUT_VARIABLE LMSC_LIB_DIR ERROR_VARIABLE lmsc_err OUTPUT_STRIP_TRAILING_WHITESPACE)
  if(NOT lmsc_rc EQUAL 0)
    message(FATAL_ERROR "cannot ask cargo where liblmsc.so is: ${lmsc_err}pass -DLMSC_LIB_DIR=DIR")
  endif()
endif()
unset(LMSC_LIBRARY CACHE)  # follow LMSC_LIB_DIR when it changes
find_library(LMSC_LIBRARY NAMES lmsc PATHS "${LMSC_LIB_DIR}" NO_DEFAULT_PATH)
if(NOT LMSC_LIBRARY)
  message(FATAL_ERROR "no liblmsc.so in ${LMSC_LIB_DIR}: run `cargo build --release -p lmsc-capi` "
    "with the same CARGO_TARGET_DIR, or pass -DLMSC_LIB_DIR=DIR")
endif()

# The ROS-free core: also what a ROS 2 wrapper would link.
add_library(lmsc_core STATIC src/lmsc_core.cpp)
target_include_directories(lmsc_core PUBLIC src "${LMSC_INCLUDE_DIR}")
target_link_libraries(lmsc_core PUBLIC "${LMSC_LIBRARY}")
target_compile_options(lmsc_core PRIVATE -Wall -Wextra -Werror)
set_target_properties(lmsc_core PROPERTIES POSITION_INDEPENDENT_CODE ON)

# Offline reference: the core on a KITTI scan, without ROS (what the end-to-end test compares against).
add_executable(lmsc_reference src/reference.cpp)
target_link_libraries(lmsc_reference PRIVATE lmsc_core)
target_compile_options(lmsc_reference PRIVATE -Wall -Wextra -Werror)

find_package(PkgConfig)
if(PkgConfig_FOUND)
  pkg_check_modules(ROS1 IMPORTED_TARGET roscpp tf2_ros)
endif()
if(ROS1_FOUND AND EXISTS /usr/include/sensor_msgs/PointCloud2.h AND EXISTS /usr/include/visualization_msgs/MarkerArray.h
   AND EXISTS /usr/include/nav_msgs/OccupancyGrid.h)
  add_executable(lmsc_node src/ros1_node.cpp)
  target_link_libraries(lmsc_node PRIVATE lmsc_core PkgConfig::ROS1 pthread)
  target_compile_options(lmsc_node PRIVATE -Wall -Wextra)
  set_target_properties(lmsc_node PROPERTIES BUILD_RPATH "${LMSC_LIB_DIR}" INSTALL_RPATH "${LMSC_LIB_DIR}")
else()
  message(WARNING "roscpp, tf2_ros, sensor_msgs, visualization_msgs or nav_msgs not found: building lmsc_reference only")
endif()
set_target_properties(lmsc_reference PROPERTIES BUILD_RPATH "${LMSC_LIB_DIR}")
