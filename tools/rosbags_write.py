#!/usr/bin/env python3
"""Writes a recording's CSV (t, ax, ay, az, gx, gy, gz) as a ROS 2 bag with
the third-party `rosbags` library (tools/requirements-rosbags.txt), for
tests/rosbag2.rs: a rosbag2 folder in the sqlite3 or mcap storage whose
/imu topic holds one sensor_msgs/msg/Imu per row, header.stamp the row's
time and the bag's receive time that stamp plus --lag-s, times 1 + --drift.

    rosbags_write.py --csv REC.csv --out BAG --storage sqlite3|mcap
                     [--lag-s S] [--drift D] [--chatter]

--chatter adds a std_msgs/msg/String topic /chatter, a message every 10 rows.
"""

import argparse
import csv
import math

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--csv", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--storage", choices=["sqlite3", "mcap"], required=True)
    parser.add_argument("--lag-s", type=float, default=0.0)
    parser.add_argument("--drift", type=float, default=0.0)
    parser.add_argument("--chatter", action="store_true")
    args = parser.parse_args()

    store = get_typestore(Stores.ROS2_HUMBLE)
    imu_type = store.types["sensor_msgs/msg/Imu"]
    header_type = store.types["std_msgs/msg/Header"]
    time_type = store.types["builtin_interfaces/msg/Time"]
    vector_type = store.types["geometry_msgs/msg/Vector3"]
    quaternion_type = store.types["geometry_msgs/msg/Quaternion"]
    string_type = store.types["std_msgs/msg/String"]
    plugin = StoragePlugin.SQLITE3 if args.storage == "sqlite3" else StoragePlugin.MCAP

    with open(args.csv, newline="") as f:
        rows = list(csv.DictReader(f))
    with Writer(args.out, version=8, storage_plugin=plugin) as writer:
        imu = writer.add_connection("/imu", imu_type.__msgtype__, typestore=store)
        chatter = None
        if args.chatter:
            chatter = writer.add_connection("/chatter", string_type.__msgtype__, typestore=store)
        for i, row in enumerate(rows):
            t = float(row["t"])
            sec = math.floor(t)
            nanosec = min(round((t - sec) * 1e9), 999_999_999)
            msg = imu_type(
                header=header_type(stamp=time_type(sec=sec, nanosec=nanosec), frame_id="imu_link"),
                orientation=quaternion_type(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.zeros(9),
                angular_velocity=vector_type(
                    x=float(row["gx"]), y=float(row["gy"]), z=float(row["gz"])
                ),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=vector_type(
                    x=float(row["ax"]), y=float(row["ay"]), z=float(row["az"])
                ),
                linear_acceleration_covariance=np.zeros(9),
            )
            received_ns = round((t * (1.0 + args.drift) + args.lag_s) * 1e9)
            writer.write(imu, received_ns, store.serialize_cdr(msg, imu_type.__msgtype__))
            if chatter is not None and i % 10 == 0:
                text = string_type(data=f"row {i}")
                writer.write(chatter, received_ns, store.serialize_cdr(text, string_type.__msgtype__))


if __name__ == "__main__":
    main()
