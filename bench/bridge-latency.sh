#!/usr/bin/env bash
# The ROS 2 bridge's added latency (DDS sample complete -> written into shared memory), with the
# calibrator daemon working beside it: Eclipse Cyclone DDS (Python) publishes FRAMES KITTI frames at
# 10 Hz as a camera and LiDAR driver would; the bridge's latency report is printed.
#
# usage: bench/bridge-latency.sh [FRAMES]   (needs CALIB_INTEROP_PYTHON, as .ci/run makes it)
set -euo pipefail
cd "$(dirname "$0")/.."
frames=${1:-100}
py=${CALIB_INTEROP_PYTHON:?set CALIB_INTEROP_PYTHON to a Python with tests/interop/requirements.txt}
cargo build --release -q -p calib-sidecar -p calib-ros2
out=$(mktemp -d)
export ROS_DOMAIN_ID=$(( ($$ % 100) + 120 ))
prefix=bench$$
drive=$PWD/../shared/data/kitti/2011_09_26_drive_0013
target/release/calibrator-daemon --prefix $prefix --initial-extrinsic "$drive" --state $out/state \
  --reset --latency-report $out/daemon.json 2> $out/daemon.log &
daemon=$!
target/release/ros2-bridge --prefix $prefix --latency-report $out/bridge.json 2> $out/bridge.log &
bridge=$!
(cd tests/interop && "$py" cyclone_publish_kitti.py "$drive" "$frames" 10)
kill -INT $bridge; wait $bridge
kill -INT $daemon; wait $daemon
cat $out/bridge.json
python3 -c "import json,sys; d=json.load(open('$out/daemon.json')); print('daemon:', json.dumps(d['counters']))"
rm -rf "$out"
