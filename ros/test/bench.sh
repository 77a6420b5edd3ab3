#!/usr/bin/env bash
# Throughput of lmsc_node in a live ROS 1 graph (not a timed test): the two real fixture scans looped to
# LOOPS x 2 scans at 10 Hz, replayed by `rosbag play` at their stamps, per scale; prints the scans
# completed, dropped, and p50/p95 latency from the node's status topic.
#   bash ros/test/bench.sh [LOOPS=25] [SCALES="8 4 2 1"]     (after ros/test/e2e.sh has built the node)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
root=$PWD
loops=${1:-25}
scales=${2:-8 4 2 1}
build=$root/ros/lmsc_node/build
[ -x "$build/lmsc_node" ] || { echo "bench: build the node first (bash ros/test/e2e.sh)"; exit 1; }
export ORT_DYLIB_PATH=${ORT_DYLIB_PATH:-$root/.lmsc/libonnxruntime.so}
tmp=$(mktemp -d)
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -INT -- "-$p" 2>/dev/null || true; done
  sleep 1
  for p in "${pids[@]}"; do kill -KILL -- "-$p" 2>/dev/null || true; done
  rm -rf "$tmp"
}
trap cleanup EXIT
fx=runtime/tests/fixtures/semantickitti
for f in 000000 000005; do gunzip -c $fx/$f.bin.gz >"$tmp/$f.bin"; done
/usr/bin/python3 ros/scripts/kitti_to_bag.py --loop "$loops" --out "$tmp/scans.bag" "$tmp/000000.bin" "$tmp/000005.bin" | tail -1
port=$(/usr/bin/python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
export ROS_MASTER_URI=http://127.0.0.1:$port ROS_IP=127.0.0.1 ROS_HOME=$tmp/ros_home ROS_LOG_DIR=$tmp/ros_log
setsid roscore -p "$port" >"$tmp/roscore.log" 2>&1 &
pids+=($!)
for _ in $(seq 100); do rosparam get /rosdistro >/dev/null 2>&1 && break; sleep 0.2; done
echo "bench: $(nproc) cores, load $(cut -d' ' -f1-3 /proc/loadavg), threads 2"
for s in $scales; do
  setsid "$build/lmsc_node" input:=/velodyne_points _models_dir:="$root/models" _threads:=2 _scale:="$s" \
    >"$tmp/node_$s.log" 2>&1 &
  node=$!
  pids+=($node)
  /usr/bin/python3 ros/test/check.py bench "$tmp/scans.bag" - -
  kill -INT "$node"
  wait "$node" || true
done
