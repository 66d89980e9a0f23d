"""Publish a KITTI raw drive as a ROS 2 camera and LiDAR driver would, with Eclipse Cyclone DDS:
sensor_msgs/msg/CameraInfo, Image (bgr8, as cv_bridge gives it) and PointCloud2 (x y z intensity
float32; with --timed also time, as a Velodyne driver writes it: seconds from the sweep's start) on /camera/camera_info, /camera/image_raw and /lidar/points, at RATE Hz. With --malformed,
a bad message of each kind goes out after every tenth frame: an Image in an unknown encoding, a
PointCloud2 whose intensity field does not fit its point_step, and bytes that are no CDR at all on
the cloud topic (a writer of another type).

usage: cyclone_publish_kitti.py DRIVE_DIR FRAMES RATE [--malformed] [--timed] [--wait-subscribers S]
"""

import os
import sys
import time
from pathlib import Path

import numpy as np
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import sequence, uint8
from cyclonedds.pub import DataWriter
from cyclonedds.topic import Topic
from cyclonedds.util import duration
from dataclasses import dataclass
from PIL import Image as PilImage

from ros2_idl import CameraInfo, Header, Image, PointCloud2, PointField, RegionOfInterest, Time


@dataclass
class NotACloud(IdlStruct, typename="sensor_msgs::msg::dds_::PointCloud2_"):
    """Same type name, other layout: what a broken or mismatched writer puts on the wire."""
    junk: sequence[uint8]


def find_sync(d: Path) -> Path:
    if (d / "image_02").is_dir():
        return d
    return sorted(d.glob("**/*_sync"))[0]


def main() -> None:
    drive = find_sync(Path(sys.argv[1]))
    frames, rate = int(sys.argv[2]), float(sys.argv[3])
    malformed = "--malformed" in sys.argv
    timed = "--timed" in sys.argv
    wait_s = float(sys.argv[sys.argv.index("--wait-subscribers") + 1]) if "--wait-subscribers" in sys.argv else 10.0
    calib = {}
    for line in (drive.parent / "calib_cam_to_cam.txt").read_text().splitlines():
        key, _, rest = line.partition(":")
        calib[key] = rest.split()
    p = [float(v) for v in calib["P_rect_02"]]

    dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0")))
    qos = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(5))
    w_info = DataWriter(dp, Topic(dp, "rt/camera/camera_info", CameraInfo), qos=qos)
    w_img = DataWriter(dp, Topic(dp, "rt/camera/image_raw", Image), qos=qos)
    w_pts = DataWriter(dp, Topic(dp, "rt/lidar/points", PointCloud2), qos=qos)
    w_junk = DataWriter(dp, Topic(dp, "rt/lidar/points", NotACloud), qos=qos) if malformed else None
    # Wait until the bridge's readers are matched, as a test harness would.
    t0 = time.monotonic()
    while time.monotonic() - t0 < wait_s:
        if all(len(w.get_matched_subscriptions()) > 0 for w in (w_info, w_img, w_pts)):
            break
        time.sleep(0.05)
    else:
        sys.exit("the bridge's readers never matched")
    time.sleep(0.5)

    names = ["x", "y", "z", "intensity"] + (["time"] if timed else [])
    fields = [PointField(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(names)]
    pngs = sorted((drive / "image_02" / "data").glob("*.png"))
    start = time.monotonic()
    for f in range(frames):
        png = pngs[f % len(pngs)]
        now = time.time_ns()
        header = Header(stamp=Time(sec=now // 1_000_000_000, nanosec=now % 1_000_000_000), frame_id="camera")
        rgb = np.asarray(PilImage.open(png).convert("RGB"))
        h, w, _ = rgb.shape
        w_info.write(CameraInfo(
            header=header, height=h, width=w, distortion_model="plumb_bob", d=[0.0] * 5,
            k=[p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]], r=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], p=p,
            binning_x=0, binning_y=0, roi=RegionOfInterest(0, 0, 0, 0, False)))
        w_img.write(Image(header=header, height=h, width=w, encoding="bgr8", is_bigendian=0, step=3 * w,
                          data=rgb[:, :, ::-1].tobytes()))
        pts = np.fromfile(drive / "velodyne_points" / "data" / f"{png.stem}.bin", np.float32).reshape(-1, 4)
        if timed:
            # The HDL-64E turns clockwise at 10 Hz and faces forward half-way through its sweep.
            t = 0.05 - np.arctan2(pts[:, 1], pts[:, 0]) / (2 * np.pi * 10.0)
            pts = np.column_stack([pts, t]).astype(np.float32)
        step = 4 * len(names)
        cloud_header = Header(stamp=header.stamp, frame_id="lidar")
        w_pts.write(PointCloud2(header=cloud_header, height=1, width=len(pts), fields=fields, is_bigendian=False,
                                point_step=step, row_step=step * len(pts), data=pts.tobytes(), is_dense=True))
        if malformed and f % 10 == 5:
            w_img.write(Image(header=header, height=2, width=2, encoding="yuv422", is_bigendian=0, step=4, data=bytes(8)))
            w_pts.write(PointCloud2(header=cloud_header, height=1, width=2, fields=fields, is_bigendian=False,
                                    point_step=12, row_step=24, data=bytes(24), is_dense=True))
            w_junk.write(NotACloud(junk=[1, 2, 3]))
        time.sleep(max(0.0, start + (f + 1) / rate - time.monotonic()))
    time.sleep(1.0)
    print(f"published {frames} frames")


if __name__ == "__main__":
    main()
