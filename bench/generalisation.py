#!/usr/bin/env python3
"""The generalisation matrix: calib-eval on both stretches of drive 0013, 64/32/16 rings, with
nothing drifting and under two drift schedules, and one table of what each row measures.

    python3 bench/generalisation.py [--eval target/release/calib-eval] [--seeds 1,2,3,4] [--jobs 2]

No drift: the published extrinsic's largest per-axis distance from the calibration over every frame,
its largest translation distance, the published changes, and the share of frames whose verdict was
`miscalibrated`. Drift (`--paper-drift S` and `--axis-drift S`): the mean and max per-axis error over
frames >= 10, and the share of steps flagged `miscalibrated` within 2 frames. Only the standard
library: it runs where the workspace builds.
"""

import argparse
import concurrent.futures as cf
import json
import os
import subprocess
import sys

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "kitti")
STRETCHES = {
    "0-35": "2011_09_26_drive_0013",
    "36-71": "2011_09_26_drive_0013_frames_036_071",
}


def run(evaluator, out_root, stretch, rings, drift, seed, loops, extra):
    name = f"{stretch}_k{rings}_{drift}{seed if seed else ''}"
    out = os.path.join(out_root, name)
    cmd = [evaluator, "--kitti-raw", os.path.join(DATA, STRETCHES[stretch]), "--loops", str(loops),
           "--keep-rings", str(rings), "--out", out, "--overlays", "0"]
    if drift == "none":
        cmd += ["--skip", "0"]
    else:
        cmd += [f"--{drift}-drift", str(seed)]
    for kv in extra:
        cmd += ["--set", kv]
    res = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if res.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
    with open(os.path.join(out, "report.json")) as f:
        rep = json.load(f)
    return (stretch, rings, drift, seed), rep


def axis_means(rep):
    """Mean |error| per rotation axis (camera x, y, z) over the frames the summary counts."""
    skip = rep["summary"]["skip"]
    recs = [r for r in rep["frames"] if r["frame"] >= skip]
    return [sum(abs(r["rot_err_deg"][i]) for r in recs) / max(len(recs), 1) for i in range(3)]


def flagged_within(rep, frames=2):
    """Share of the drift steps after the first whose verdict is `miscalibrated` within `frames`."""
    recs = rep["frames"]
    events = [e["frame"] for e in rep["summary"]["events"]][1:]
    if not events:
        return None
    hit = 0
    for e in events:
        window = [r for r in recs if e <= r["frame"] <= e + frames]
        hit += any(r.get("miscalibrated") for r in window)
    return hit / len(events)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--eval", default="target/release/calib-eval")
    ap.add_argument("--out", default="target/generalisation")
    ap.add_argument("--seeds", default="1,2,3,4")
    ap.add_argument("--loops", type=int, default=3)
    ap.add_argument("--rings", default="1,2,4")
    ap.add_argument("--stretches", default="0-35,36-71")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE for every run")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",") if s]
    rings = [int(r) for r in a.rings.split(",")]
    stretches = a.stretches.split(",")
    jobs = []
    for st in stretches:
        for k in rings:
            jobs.append((st, k, "none", 0))
            for s in seeds:
                jobs.append((st, k, "paper", s))
                jobs.append((st, k, "axis", s))
    with cf.ThreadPoolExecutor(a.jobs) as pool:
        results = dict(pool.map(lambda j: run(a.eval, a.out, *j, a.loops, a.set), jobs))

    print("no drift: largest per-axis distance from the calibration (deg) / translation (cm) / "
          "changes / miscalibrated frames")
    for st in stretches:
        for k in rings:
            s = results[(st, k, "none", 0)]["summary"]
            recs = results[(st, k, "none", 0)]["frames"]
            mis = sum(bool(r.get("miscalibrated")) for r in recs) / len(recs)
            print(f"  {st:>6} {64 // k:2d} rings: {s['rot_max_deg']:.3f} / {s['trans_max_cm']:.2f} / "
                  f"{s['updates_published']} / {100 * mis:.1f} %")
    print("drift: mean / max per-axis error (deg) over frames >= 10, translation mean (cm), "
          "steps flagged within 2 frames; the mean by axis (camera x / y / z)")
    row_means = []
    for st in stretches:
        for k in rings:
            for d in ("paper", "axis"):
                reps = [results[(st, k, d, s)] for s in seeds]
                mean = sum(r["summary"]["rot_mean_deg"] for r in reps) / len(reps)
                mx = max(r["summary"]["rot_max_deg"] for r in reps)
                tr = sum(r["summary"]["trans_mean_cm"] for r in reps) / len(reps)
                fl = [flagged_within(r) for r in reps]
                fl = [f for f in fl if f is not None]
                flag = f"{100 * sum(fl) / len(fl):.0f} %" if fl else "-"
                ax = [sum(axis_means(r)[i] for r in reps) / len(reps) for i in range(3)]
                row_means.append(mean)
                print(f"  {st:>6} {64 // k:2d} rings {d:>5}: {mean:.3f} / {mx:.3f} / {tr:.2f} / {flag}"
                      f"; {ax[0]:.3f} / {ax[1]:.3f} / {ax[2]:.3f}   (seeds {a.seeds})")
    print(f"mean of the {len(row_means)} drift rows: {sum(row_means) / len(row_means):.3f}")


if __name__ == "__main__":
    main()
