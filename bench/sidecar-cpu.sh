#!/usr/bin/env bash
# The daemon's CPU and accuracy through the sidecar at 10 Hz: kitti-replay -> calibrator-daemon ->
# extrinsics-listen, on a stretch of drive 0013, looped. Prints the daemon's CPU per frame (from
# /proc, and its own report, overall and once the budget applies), its update latency, the frames
# it judged, and the mean per-axis error over frames >= 10 against the replay's truth.
#
# usage: bench/sidecar-cpu.sh LOOPS [dev|val] [none|step|ramp|paper] [budget|full]
#   step: the mount turns 0.5° at frame 100; ramp: 0.1° per 10 s from frame 20 on; paper: the
#   paper's protocol (seed 1: 1° about each axis and 5 cm at frame 0, then steps every 10 frames);
#   full: [daemon] cpu_budget = 0 (every frame judged); budget: the default.
# env: LOAD=N runs N busy loops (`yes`) beside it for the replay; DAEMON=PATH measures another
#   daemon binary (a build before); KEEP_OUT=1 keeps the run's folder.
set -euo pipefail
cd "$(dirname "$0")/.."
loops=${1:?LOOPS}; stretch=${2:-dev}; drift=${3:-none}; mode=${4:-budget}
case $stretch in
  dev) drive=../shared/data/kitti/2011_09_26_drive_0013 ;;
  val) drive=../shared/data/kitti/2011_09_26_drive_0013_frames_036_071 ;;
  *) echo "stretch: dev or val" >&2; exit 2 ;;
esac
cargo build --release -q -p calib-sidecar
out=$(mktemp -d)
frames=$((36 * loops))
python3 - "$drift" "$frames" > $out/drift.json <<'PY'
import json, math, sys
kind, n = sys.argv[1], int(sys.argv[2])
def rot(axis, deg):
    a = math.radians(deg); n_ = math.sqrt(sum(v * v for v in axis)); x, y, z = (v / n_ for v in axis)
    c, s, C = math.cos(a), math.sin(a), 1 - math.cos(a)
    return [c+x*x*C, x*y*C-z*s, x*z*C+y*s, 0, y*x*C+z*s, c+y*y*C, y*z*C-x*s, 0,
            z*x*C-y*s, z*y*C+x*s, c+z*z*C, 0, 0, 0, 0, 1]
ev = {"none": [], "paper": [], "step": [{"frame": 100, "D": rot((0.3, 1, 0.2), 0.5)}],
      "ramp": [{"frame": f, "D": rot((1, 0.4, -0.3), 0.001 * f)} for f in range(20, n, 5)]}[kind]
print(json.dumps({"events": ev}))
PY
conf=()
if [ "$mode" = full ]; then printf '[daemon]\ncpu_budget = 0\n' > $out/full.toml; conf=(--config $out/full.toml); fi
prefix=cpu$$
busy=()
trap 'kill "${busy[@]}" 2> /dev/null || true' EXIT
for _ in $(seq 1 "${LOAD:-0}"); do yes > /dev/null & busy+=($!); done
"${DAEMON:-target/release/calibrator-daemon}" --prefix $prefix --initial-extrinsic $drive --state $out/state \
  --reset --latency-report $out/lat.json "${conf[@]}" 2> $out/daemon.log &
daemon=$!
target/release/extrinsics-listen --prefix $prefix --jsonl $out/ext.jsonl > /dev/null 2>&1 &
listener=$!
sleep 0.5
target/release/kitti-replay --prefix $prefix --kitti-raw $drive --loops $loops --rate 10 \
  $([ "$drift" = paper ] && echo --paper-drift 1 || echo --drift $out/drift.json) 2> $out/replay.log
if [ ${#busy[@]} -gt 0 ]; then kill "${busy[@]}"; busy=(); fi
sleep 1
read -r utime stime < <(awk '{print $14, $15}' /proc/$daemon/stat)
kill -INT $daemon; wait $daemon; kill -INT $listener; wait $listener 2>/dev/null || true
python3 - "$out" "$utime" "$stime" "$frames" "$(getconf CLK_TCK)" <<'PY'
import json, sys
out, ut, st, frames, tck = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
r = json.load(open(out + "/lat.json"))
lines = [json.loads(l) for l in open(out + "/ext.jsonl") if l.strip()]
errs = [l["rot_err_deg"] for l in lines if l.get("frame") is not None and l["frame"] >= 10 and l.get("rot_err_deg")]
c = r["counters"]
print(json.dumps({
    "cpu_ms_per_frame_proc": round((ut + st) * 1000 / tck / frames, 1),
    "cpu": r.get("cpu"),
    "update_ms": {k: r["update"][k] for k in ("p50_ms", "p99_ms")},
    "frames_judged": c["frames_processed"], "frames_lidar_only": c["frames_lidar_only"],
    "frames_coarse": c.get("frames_coarse"),
    "frames_lost": {k: c[k] for k in ("dropped_under_pressure", "shed_late", "unpaired_scans")},
    "changes": c["accepted_updates"], "rss_max_mb": round(r["rss_max_kib"] / 1024),
    "mean_axis_error_deg": round(sum(sum(abs(x) for x in e) / 3 for e in errs) / max(1, len(errs)), 4),
}, indent=1))
PY
[ -n "${KEEP_OUT:-}" ] && echo "kept: $out" || rm -rf "$out"
