#!/usr/bin/env bash
# The ros group: lmsc_node inside a running ROS 1 graph, fed a bag of the real fixture scans.
#
# roscore on a free loopback port; lmsc_node (built here with CMake against liblmsc); the fixture scans
# as a bag (ros/scripts/kitti_to_bag.py) played by `rosbag play`; ros/test/check.py checks one output per
# scan, each byte for byte equal to lmsc_reference's (the C API without ROS) and its ~occupancy grid cell
# for cell equal to the map the CLI writes for the same scan (`lmsc-runtime --occupancy`; with a tf pose,
# which the CLI cannot take, the Rust library's map from occupancy_reference), hostile clouds rejected
# without output, the deadline mode's scale choice, SIGINT stopping the node within a second, the launch
# file, and a master killed and restarted under a running node. First, ros/test/kitti_to_bag_times.py
# checks the converter's --times stamps and point layout (it needs only ROS's Python packages).
# Without ROS 1 (roscore, roscpp headers) it prints "ros group: NOT RUN: ..." and exits 0.
#
# LMSC_LIB_DIR: a directory holding liblmsc.so (default: `cargo build -p lmsc-capi`, which
# scripts/test.sh's `cargo test` has already built, in cargo's debug folder as scripts/target_dir.sh
# finds it, CARGO_TARGET_DIR included; the dev profile is optimized, see Cargo.toml).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
root=$PWD

# The bag converter's --times stamps and point layout: needs only ROS's Python packages, so it runs (or
# says NOT RUN itself) before the check for the whole of ROS 1 below.
if [ -x /usr/bin/python3 ]; then
  /usr/bin/python3 ros/test/kitti_to_bag_times.py
else
  echo "ros group: kitti_to_bag --times: NOT RUN: no /usr/bin/python3"
fi

missing=()
command -v roscore >/dev/null || missing+=(roscore)
command -v rosbag >/dev/null || missing+=(rosbag)
[ -f /usr/include/ros/ros.h ] || missing+=(/usr/include/ros/ros.h)
[ -f /usr/include/sensor_msgs/PointCloud2.h ] || missing+=(sensor_msgs headers)
[ -f /usr/include/visualization_msgs/MarkerArray.h ] || missing+=(visualization_msgs headers)
[ -f /usr/include/tf2_ros/transform_listener.h ] || missing+=(tf2_ros headers)
[ -f /usr/include/nav_msgs/OccupancyGrid.h ] || missing+=(nav_msgs headers)
command -v cmake >/dev/null || missing+=(cmake)
/usr/bin/python3 -c 'import rosbag, rospy, numpy, sensor_msgs.msg, visualization_msgs.msg, tf2_msgs.msg, nav_msgs.msg' 2>/dev/null ||
  missing+=(python3 rosbag/rospy/numpy/sensor_msgs/visualization_msgs/tf2_msgs/nav_msgs)
if [ ${#missing[@]} -gt 0 ]; then
  echo "ros group: NOT RUN: ROS 1 is not installed here (missing: ${missing[*]}); apt-get install ros-core libroscpp-dev libsensor-msgs-dev libvisualization-msgs-dev librosbag-dev python3-rosbag python3-sensor-msgs python3-visualization-msgs python3-numpy cmake libtf2-ros-dev python3-tf2-msgs libnav-msgs-dev python3-nav-msgs"
  exit 0
fi
echo "ros group: running (roscpp $(pkg-config --modversion roscpp 2>/dev/null || echo '?'))"

if [ -z "${LMSC_LIB_DIR:-}" ]; then
  cargo build -p lmsc-capi
  LMSC_LIB_DIR=$(bash scripts/target_dir.sh debug)
fi
build=$root/ros/lmsc_node/build
cmake -S ros/lmsc_node -B "$build" -DLMSC_LIB_DIR="$LMSC_LIB_DIR" >/dev/null
cmake --build "$build" -j2
bash ros/test/lib_lookup.sh "$LMSC_LIB_DIR/liblmsc.so"
export ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-$root/.lmsc/libonnxruntime.so}
export LD_LIBRARY_PATH=$LMSC_LIB_DIR${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}

tmp=$(mktemp -d)
pids=()
# Every process started here leads its own process group (setsid), so cleanup ends roscore's children too.
cleanup() {
  for p in "${pids[@]}"; do kill -INT -- "-$p" 2>/dev/null || true; done
  for _ in $(seq 30); do
    alive=0
    for p in "${pids[@]}"; do kill -0 -- "-$p" 2>/dev/null && alive=1; done
    [ $alive = 0 ] && break
    sleep 0.1
  done
  for p in "${pids[@]}"; do kill -KILL -- "-$p" 2>/dev/null || true; done
  rm -rf "$tmp"
}
trap cleanup EXIT
fail() { echo "ros group: FAIL: $*"; for f in "$tmp"/*.log; do echo "--- $f"; tail -30 "$f"; done; exit 1; }

fx=runtime/tests/fixtures/semantickitti
for f in 000000 000005; do gunzip -c $fx/$f.bin.gz >"$tmp/$f.bin"; done
/usr/bin/python3 ros/scripts/kitti_to_bag.py --out "$tmp/scans.bag" "$tmp/000000.bin" "$tmp/000005.bin"
for s in 1 2 4 8; do
  mkdir -p "$tmp/ref/s$s"
  "$build/lmsc_reference" models $s "$tmp/ref/s$s" "$tmp/000000.bin" "$tmp/000005.bin"
done

# The poses tf2 gives in the tf phases (lmsc_grid <- velodyne: x + 2 m; x + 4 m after the master
# restart), for the reference.
for dx in 2 4; do
  for s in 4 8; do
    mkdir -p "$tmp/ref_tf$dx/s$s"
    LMSC_POSE="1 0 0 $dx  0 1 0 0  0 0 1 0  0 0 0 1" \
      "$build/lmsc_reference" models $s "$tmp/ref_tf$dx/s$s" "$tmp/000000.bin" "$tmp/000005.bin"
    cmp -s "$tmp/ref/s$s/000000.voxels" "$tmp/ref_tf$dx/s$s/000000.voxels" && fail "the tf pose x + $dx m does not change the 1:$s reference"
  done
done
cmp -s "$tmp/ref_tf2/s8/000000.voxels" "$tmp/ref_tf4/s8/000000.voxels" && fail "x + 2 m and x + 4 m give the same 1:8 reference"

# ~occupancy's references: the map_server pairs (FRAME.yaml + FRAME.pgm, FRAME_1_S.* below 1:1) beside
# the voxel references. At the default mount they are the CLI's own output (`lmsc-runtime --occupancy`
# on the two scans, the node's 2 threads); with a tf pose, which the CLI cannot take, the Rust library's
# (runtime/examples/occupancy_reference.rs), which must write the CLI's bytes where both apply. The tf
# phase's node also gets occupancy parameters (a narrower band, vegetation as ground), and its 1:4
# reference the same options; they must change the map.
occ_params=(_band_min:=0.2 _band_max:=1.2 _ground_classes:=9,10,11,12,17,15
  _obstacle_classes:=1,2,3,4,5,6,7,8,13,14,16,18,19)
occ_flags=(--band 0.2 1.2 --ground 9,10,11,12,17,15 --obstacles 1,2,3,4,5,6,7,8,13,14,16,18,19)
occ_ref() { cargo run -q -p lmsc-runtime --example occupancy_reference -- models "$@" "$tmp/000000.bin" "$tmp/000005.bin"; }
cargo build -q -p lmsc-cli
cli=$(bash scripts/target_dir.sh debug)/lmsc-runtime
mkdir -p "$tmp/scans"
cp "$tmp/000000.bin" "$tmp/000005.bin" "$tmp/scans/"
for s in 1 2 4 8; do
  "$cli" --models models --scale 1_$s --input "$tmp/scans" --out "$tmp/ref/s$s" --occupancy --threads 2 --quiet ||
    fail "lmsc-runtime --occupancy at 1:$s"
  stem=000000; [ $s = 1 ] || stem=000000_1_$s
  [ -s "$tmp/ref/s$s/$stem.pgm" ] && [ -s "$tmp/ref/s$s/$stem.yaml" ] || fail "no $stem.pgm + .yaml from the CLI at 1:$s"
done
mkdir -p "$tmp/lib/s4"
occ_ref 4 "$tmp/lib/s4"
for f in 000000_1_4 000005_1_4; do
  cmp "$tmp/ref/s4/$f.pgm" "$tmp/lib/s4/$f.pgm" && cmp "$tmp/ref/s4/$f.yaml" "$tmp/lib/s4/$f.yaml" ||
    fail "the CLI's and the library's 1:4 maps of $f differ"
done
for dx in 2 4; do
  for s in 4 8; do
    flags=()
    [ "$dx$s" = 24 ] && flags=("${occ_flags[@]}")
    LMSC_POSE="1 0 0 $dx  0 1 0 0  0 0 1 0  0 0 0 1" occ_ref $s "$tmp/ref_tf$dx/s$s" "${flags[@]}"
  done
done
mkdir -p "$tmp/ref_tf2_default/s4"
LMSC_POSE="1 0 0 2  0 1 0 0  0 0 1 0  0 0 0 1" occ_ref 4 "$tmp/ref_tf2_default/s4"
cmp -s "$tmp/ref_tf2/s4/000000_1_4.pgm" "$tmp/ref_tf2_default/s4/000000_1_4.pgm" && fail "the occupancy parameters do not change the 1:4 map"

port=$(/usr/bin/python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
export ROS_MASTER_URI=http://127.0.0.1:$port ROS_IP=127.0.0.1 ROS_HOME=$tmp/ros_home ROS_LOG_DIR=$tmp/ros_log
start_master() {
  setsid roscore -p "$port" >>"$tmp/roscore.log" 2>&1 &
  master=$!
  pids+=($master)
  for _ in $(seq 100); do rosparam get /rosdistro >/dev/null 2>&1 && break; sleep 0.2; done
  rosparam get /rosdistro >/dev/null 2>&1 || fail "roscore did not come up on port $port"
}
start_master

# start_node NAME_LOG ARGS...: lmsc_node on /velodyne_points; sets $node
start_node() {
  local log=$1; shift
  setsid "$build/lmsc_node" input:=/velodyne_points _models_dir:="$root/models" _threads:=2 "$@" >"$tmp/$log" 2>&1 &
  node=$!
  pids+=($node)
}
# stop_node: SIGINT, then it must exit 0 within a second
stop_node() {
  local t0=$(date +%s%N)
  kill -INT "$node"
  for _ in $(seq 20); do kill -0 "$node" 2>/dev/null || break; sleep 0.05; done
  kill -0 "$node" 2>/dev/null && fail "lmsc_node still running 1 s after SIGINT"
  wait "$node" || fail "lmsc_node exited $? after SIGINT"
  echo "ros group: lmsc_node stopped $(( ($(date +%s%N) - t0) / 1000000 )) ms after SIGINT"
}

start_node node_fixed.log _scale:=4
png_dir=${LMSC_ROS_PNG_DIR:-$(bash scripts/target_dir.sh)/ros}
mkdir -p "$png_dir"
LMSC_ROS_PNG_DIR=$png_dir /usr/bin/python3 ros/test/check.py replay "$tmp/scans.bag" "$tmp/ref" 4 || fail "replay"
/usr/bin/python3 ros/test/check.py hostile "$tmp/scans.bag" "$tmp/ref" 4 || fail "hostile"
n=$(grep -c 'rejected a PointCloud2' "$tmp/node_fixed.log" || true)
[ "$n" = 1 ] || fail "expected one throttled 'rejected' log line for 5 hostile clouds, got $n"
grep 'rejected a PointCloud2' "$tmp/node_fixed.log"
stop_node
grep -q "lmsc_node: shut down (engine freed)" "$tmp/node_fixed.log" || fail "no clean shutdown line"

start_node node_fast.log _deadline_ms:=1000000
/usr/bin/python3 ros/test/check.py deadline "$tmp/scans.bag" "$tmp/ref" fast || fail "deadline fast"
stop_node
start_node node_slow.log _deadline_ms:=0.001
/usr/bin/python3 ros/test/check.py deadline "$tmp/scans.bag" "$tmp/ref" slow || fail "deadline slow"
stop_node
# The launch file, as the README runs it (rospack finds lmsc_node in ros/lmsc_node/build).
ROS_PACKAGE_PATH=$root/ros${ROS_PACKAGE_PATH:+:$ROS_PACKAGE_PATH} \
  setsid roslaunch ros/launch/lmsc.launch models_dir:="$root/models" scale:=2 >"$tmp/launch.log" 2>&1 &
launch=$!
pids+=($launch)
/usr/bin/python3 ros/test/check.py replay "$tmp/scans.bag" "$tmp/ref" 2 || fail "replay through ros/launch/lmsc.launch"
kill -INT "$launch"
for _ in $(seq 100); do kill -0 "$launch" 2>/dev/null || break; sleep 0.1; done
kill -0 "$launch" 2>/dev/null && fail "roslaunch still running 10 s after SIGINT"
grep -q "lmsc_node: shut down (engine freed)" "$tmp/launch.log" || fail "no clean shutdown under roslaunch"
# RViz under Xvfb, as the launch file starts it (ros/rviz/lmsc.rviz), drawing the node's markers: a
# screenshot for the README when rviz, Xvfb and python3-pil are installed (.ci/run tries to install them).
if command -v rviz >/dev/null && command -v Xvfb >/dev/null && /usr/bin/python3 -c "from PIL import ImageGrab" 2>/dev/null; then
  start_node node_rviz.log _scale:=4
  display=:$(( port % 400 + 100 ))
  setsid Xvfb "$display" -screen 0 1400x900x24 -nolisten tcp >"$tmp/xvfb.log" 2>&1 &
  pids+=($!)
  DISPLAY=$display LIBGL_ALWAYS_SOFTWARE=1 setsid rviz -d ros/rviz/lmsc.rviz >"$tmp/rviz.log" 2>&1 &
  rviz=$!
  pids+=($rviz)
  /usr/bin/python3 ros/test/check.py rviz "$tmp/scans.bag" "$display" "$png_dir/rviz_000000_1_4.png" || fail "RViz screenshot"
  kill -INT -- "-$rviz" 2>/dev/null || true
  # The map alone, from above (ros/rviz/occupancy.rviz): ~occupancy's free and occupied cells.
  for _ in $(seq 50); do kill -0 -- "-$rviz" 2>/dev/null || break; sleep 0.1; done
  DISPLAY=$display LIBGL_ALWAYS_SOFTWARE=1 setsid rviz -d ros/rviz/occupancy.rviz >"$tmp/rviz_occupancy.log" 2>&1 &
  rviz=$!
  pids+=($rviz)
  /usr/bin/python3 ros/test/check.py rviz "$tmp/scans.bag" "$display" "$png_dir/rviz_occupancy_000000_1_4.png" occupancy ||
    fail "RViz screenshot of ~occupancy"
  kill -INT -- "-$rviz" 2>/dev/null || true
  stop_node
else
  echo "ros group: RViz screenshot NOT TAKEN: needs rviz, Xvfb and python3-pil (apt-get install rviz xvfb python3-pil)"
fi
# ~grid_frame: the pose from tf2 (a static transform on /tf_static), not the default mount.
start_node node_tf.log _scale:=4 _grid_frame:=lmsc_grid "${occ_params[@]}"
/usr/bin/python3 ros/test/check.py tf "$tmp/scans.bag" "$tmp/ref_tf2" 4 || fail "replay with the pose from tf2"
grep -q "no tf" "$tmp/node_tf.log" && fail "lmsc_node did not find the static transform"
stop_node
# _name:= parameters stay on the master: the next node must not inherit the occupancy ones.
for p in band_min band_max ground_classes obstacle_classes; do rosparam delete /lmsc_node/$p; done
# Occupancy parameters the library refuses (car as ground: in both lists) stop the node at start-up.
start_node node_badocc.log _scale:=8 _ground_classes:=1
for _ in $(seq 150); do kill -0 "$node" 2>/dev/null || break; sleep 0.1; done
kill -0 "$node" 2>/dev/null && fail "lmsc_node still runs 15 s after starting with car as a ground class"
wait "$node" && fail "lmsc_node exited 0 with bad occupancy parameters"
grep -q "occupancy options: .*class 1 is in both" "$tmp/node_badocc.log" || fail "no start-up error naming the bad class"
echo "ros group: bad occupancy parameters: $(grep -o 'occupancy options: .*' "$tmp/node_badocc.log" | head -1 | sed 's/\x1b\[[0-9;]*m//g')"
rosparam delete /lmsc_node/ground_classes
# ~gate: a word it does not know stops the node at start-up, naming the parameter.
start_node node_badgate.log _scale:=8 _gate:=sometimes
for _ in $(seq 150); do kill -0 "$node" 2>/dev/null || break; sleep 0.1; done
kill -0 "$node" 2>/dev/null && fail "lmsc_node still runs 15 s after starting with ~gate sometimes"
wait "$node" && fail "lmsc_node exited 0 with ~gate sometimes"
grep -q "~gate must be auto, on or off" "$tmp/node_badgate.log" || fail "no start-up error naming ~gate"
rosparam delete /lmsc_node/gate
# ~grid_frame that tf2 never has: the parameter pose places the scans, and every status line says so.
# (With _gate:=off, which rosparam reads as the bool false: taken as the word, not refused.)
start_node node_notf.log _scale:=8 _grid_frame:=lmsc_nowhere _gate:=off
/usr/bin/python3 ros/test/check.py notf "$tmp/scans.bag" "$tmp/ref" 8 || fail "replay with tf failing (parameter pose, status pose=param_tf_failed)"
stop_node
rosparam delete /lmsc_node/gate

# The master killed and restarted: the node registers again (its /run_id watch), its tf listener too,
# and completes a replay with the new master's transform (x + 4 m; the old one, x + 2 m, is forgotten).
start_node node_restart.log _scale:=8 _grid_frame:=lmsc_grid
/usr/bin/python3 ros/test/check.py tf "$tmp/scans.bag" "$tmp/ref_tf2" 8 2 || fail "replay before the master restart"
kill -INT -- "-$master"
for _ in $(seq 100); do kill -0 -- "-$master" 2>/dev/null || break; sleep 0.1; done
kill -0 "$node" 2>/dev/null || fail "lmsc_node died with the master"
start_master
/usr/bin/python3 ros/test/check.py tf "$tmp/scans.bag" "$tmp/ref_tf4" 8 4 || fail "replay after the master restart (tf x + 4 m)"
grep -q "the master restarted" "$tmp/node_restart.log" || fail "no re-registration line"
stop_node
echo "ros group: OK"
