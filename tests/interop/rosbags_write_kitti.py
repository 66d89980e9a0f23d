"""Write a KITTI raw drive as a rosbag2 MCAP bag with the `rosbags` library (not our writer).

Images go in as sensor_msgs/msg/CompressedImage holding the drive's PNG files as they are, clouds as
PointCloud2 (x, y, z, intensity float32, the .bin's own order), one CameraInfo per frame from
calib_cam_to_cam.txt's P_rect_02 (a rectified camera: D all zero, P applies). Header stamps are the
Velodyne's timestamps.txt, counted from its first line (KITTI triggers the camera then).

usage: rosbags_write_kitti.py DRIVE_DIR OUT_BAG [FRAMES]
"""

import sys
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore


def find_sync(d: Path) -> Path:
    if (d / "image_02").is_dir():
        return d
    hits = sorted(d.glob("**/*_sync"))
    if not hits:
        sys.exit(f"{d}: no *_sync drive folder")
    return hits[0]


def stamp_ns(line: str) -> int:
    """Nanoseconds of the day of 'YYYY-MM-DD HH:MM:SS.fffffffff', exactly."""
    _, clock = line.split()
    h, m, s = clock.split(":")
    whole, frac = s.split(".")
    return ((int(h) * 60 + int(m)) * 60 + int(whole)) * 1_000_000_000 + int(frac.ljust(9, "0")[:9])


def main() -> None:
    drive = find_sync(Path(sys.argv[1]))
    out = Path(sys.argv[2])
    frames = int(sys.argv[3]) if len(sys.argv) > 3 else None
    calib = {}
    for line in (drive.parent / "calib_cam_to_cam.txt").read_text().splitlines():
        key, _, rest = line.partition(":")
        calib[key] = rest.split()
    p = [float(v) for v in calib["P_rect_02"]]
    stamps = [stamp_ns(l) for l in (drive / "velodyne_points" / "timestamps.txt").read_text().split("\n") if l.strip()]
    pngs = sorted((drive / "image_02" / "data").glob("*.png"))[:frames]

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    with Writer(out, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        c_img = w.add_connection("/camera/image_raw/compressed", "sensor_msgs/msg/CompressedImage", typestore=ts)
        c_info = w.add_connection("/camera/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        c_pts = w.add_connection("/lidar/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        fields = [
            T["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
            for i, n in enumerate(["x", "y", "z", "intensity"])
        ]
        for png in pngs:
            index = int(png.stem)
            ns = stamps[index] - stamps[0]
            def header(frame):
                return T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000),
                    frame_id=frame,
                )
            data = png.read_bytes()
            # PNG IHDR: width and height, big endian, at bytes 16..24.
            width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
            info = T["sensor_msgs/msg/CameraInfo"](
                header=header("camera"), height=height, width=width, distortion_model="plumb_bob",
                d=np.zeros(5), k=np.array([p[0], p[1], p[2], p[4], p[5], p[6], p[8], p[9], p[10]]),
                r=np.eye(3).ravel(), p=np.array(p), binning_x=0, binning_y=0,
                roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )
            w.write(c_info, ns, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
            img = T["sensor_msgs/msg/CompressedImage"](header=header("camera"), format="png", data=np.frombuffer(data, np.uint8))
            w.write(c_img, ns, ts.serialize_cdr(img, "sensor_msgs/msg/CompressedImage"))
            pts = np.fromfile(drive / "velodyne_points" / "data" / f"{png.stem}.bin", np.float32).reshape(-1, 4)
            cloud = T["sensor_msgs/msg/PointCloud2"](
                header=header("lidar"), height=1, width=len(pts), fields=fields, is_bigendian=False,
                point_step=16, row_step=16 * len(pts), data=pts.view(np.uint8).ravel(), is_dense=True,
            )
            w.write(c_pts, ns, ts.serialize_cdr(cloud, "sensor_msgs/msg/PointCloud2"))


if __name__ == "__main__":
    main()
