"""Subscribe to /tf_static with Eclipse Cyclone DDS as a late-joining tf2 listener would (reliable,
transient local, depth 1) and print the first TFMessage as JSON, or exit 1 after TIMEOUT seconds.

usage: cyclone_tf_listen.py TIMEOUT_S  (the domain is ROS_DOMAIN_ID's)
"""

import json
import os
import sys
import time

from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from ros2_idl import DiagnosticArray, TFMessage


def main() -> None:
    timeout = float(sys.argv[1])
    dp = DomainParticipant(int(os.environ.get("ROS_DOMAIN_ID", "0")))
    qos = Qos(
        Policy.Reliability.Reliable(duration(seconds=1)),
        Policy.Durability.TransientLocal,
        Policy.History.KeepLast(1),
    )
    tf = DataReader(dp, Topic(dp, "rt/tf_static", TFMessage), qos=qos)
    diag = DataReader(dp, Topic(dp, "rt/diagnostics", DiagnosticArray), qos=Qos(Policy.Reliability.Reliable(duration(seconds=1))))
    t0 = time.monotonic()
    got_tf, got_diag = None, None
    while time.monotonic() - t0 < timeout and (got_tf is None or got_diag is None):
        for m in tf.take(N=1):
            got_tf = (time.monotonic() - t0, m)
        for m in diag.take(N=1):
            got_diag = m
        time.sleep(0.02)
    if got_tf is None:
        sys.exit(f"no TFMessage on rt/tf_static within {timeout} s")
    after, m = got_tf
    t = m.transforms[0]
    out = {
        "after_s": after,
        "frame_id": t.header.frame_id,
        "child_frame_id": t.child_frame_id,
        "translation": [t.transform.translation.x, t.transform.translation.y, t.transform.translation.z],
        "rotation_xyzw": [t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w],
    }
    if got_diag is not None:
        s = got_diag.status[0]
        out["diagnostics"] = {"level": s.level, "message": s.message, "values": {kv.key: kv.value for kv in s.values}}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
