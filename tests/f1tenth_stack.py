"""The F1TENTH stack's side of the ROS 2 link, played by Eclipse Cyclone DDS (PyPI `cyclonedds`,
the DDS behind rmw_cyclonedds_cpp) for tests/ros2.rs: an independent DDS implementation that
speaks to `rstp-onboard run --backend ros2` under ROS 2's DDS topic and type names.

A simulated car (the kinematic bicycle at 100 Hz: steering servo at 3.2 rad/s within +-0.4 rad,
acceleration within +-2 m/s^2, the F1TENTH's 0.319 m wheelbase) publishes its pose as
nav_msgs/Odometry on `rt/pf/pose/odom` (frame `map`, 50 Hz), drives the newest
ackermann_msgs/AckermannDriveStamped from `rt/drive`, publishes the scene's moving boxes as JSON
obstacle messages (std_msgs/String on `rt/rstp/obstacles`, 20 Hz) and reads the car's status
(`rt/rstp/status`). It prints one JSON line per event (`ready`, `driving`, `goal`,
`pose_stopped`) and, when it ends (SIGTERM, `--duration`, or `--quiet-for` after the pose stream
stopped), writes its report (every command with its arrival on the wall clock, the statuses, the
true track) to `--out`.

Run: .venv/bin/python tests/f1tenth_stack.py --domain 7 --scene scenes/cs1.toml --vehicle car1 --out r.json
"""

import argparse
import json
import math
import os
import signal
import sys
import time
import tomllib
from dataclasses import dataclass, field

# Loopback only: Cyclone on the loopback interface, no multicast, unicast discovery to 127.0.0.1.
LOOPBACK = (
    '<CycloneDDS><Domain id="any"><General><Interfaces><NetworkInterface name="lo"/></Interfaces>'
    "<AllowMulticast>false</AllowMulticast></General><Discovery><ParticipantIndex>auto</ParticipantIndex>"
    '<Peers><Peer address="127.0.0.1"/></Peers></Discovery></Domain></CycloneDDS>'
)
os.environ.setdefault("CYCLONEDDS_URI", LOOPBACK)

from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.idl.types import array, float32, float64, int32, uint32  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402

# ---- The ROS 2 messages, under the type names rosidl gives them in DDS ----


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32 = 0
    nanosec: uint32 = 0


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0
    w: float64 = 1.0


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose = field(default_factory=Pose)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64 = 0.0
    y: float64 = 0.0
    z: float64 = 0.0


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3 = field(default_factory=Vector3)
    angular: Vector3 = field(default_factory=Vector3)


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist = field(default_factory=Twist)
    covariance: array[float64, 36] = field(default_factory=lambda: [0.0] * 36)


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header = field(default_factory=Header)
    child_frame_id: str = ""
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)
    twist: TwistWithCovariance = field(default_factory=TwistWithCovariance)


@dataclass
class AckermannDrive(IdlStruct, typename="ackermann_msgs::msg::dds_::AckermannDrive_"):
    steering_angle: float32 = 0.0
    steering_angle_velocity: float32 = 0.0
    speed: float32 = 0.0
    acceleration: float32 = 0.0
    jerk: float32 = 0.0


@dataclass
class AckermannDriveStamped(IdlStruct, typename="ackermann_msgs::msg::dds_::AckermannDriveStamped_"):
    header: Header = field(default_factory=Header)
    drive: AckermannDrive = field(default_factory=AckermannDrive)


@dataclass
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str = ""


# ---- The car and the scene ----

WHEELBASE, MAX_STEER, STEER_RATE, MAX_ACCEL = 0.319, 0.4, 3.2, 2.0
GOAL_M, GOAL_YAW_DEG, GOAL_SPEED = 0.15, 20.0, 0.05


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def stamp(t):
    sec = math.floor(t)
    return Time(sec=int(sec), nanosec=min(int((t - sec) * 1e9), 999_999_999))


def box_at(b, t):
    """A scene box's pose and velocity at scene time t (it moves from t_start to t_end)."""
    t0, t1 = b.get("t_start", 0.0), b.get("t_end", math.inf)
    moving = t0 <= t < t1
    s = b.get("speed", 0.0) * (min(max(t, t0), t1) - t0)
    yaw = b.get("yaw", 0.0)
    v = b.get("speed", 0.0) if moving else 0.0
    return b["x"] + s * math.cos(yaw), b["y"] + s * math.sin(yaw), yaw, v * math.cos(yaw), v * math.sin(yaw)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--domain", type=int, required=True)
    ap.add_argument("--scene", required=True)
    ap.add_argument("--vehicle", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--duration", type=float, default=120.0, help="end after this long (s)")
    ap.add_argument("--stop-pose-after-driving", type=float, default=None,
                    help="stop the pose stream this long (s) after the first driving command")
    ap.add_argument("--quiet-for", type=float, default=1.5, help="end this long (s) after the pose stream stopped")
    a = ap.parse_args()

    with open(a.scene, "rb") as f:
        scene = tomllib.load(f)
    start, goal = scene["start"], scene["goal"]
    boxes = scene.get("obstacles", [])
    x, y, yaw, v, steer = start["x"], start["y"], start.get("yaw", 0.0), 0.0, 0.0

    dp = DomainParticipant(a.domain)
    best_effort = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(10))
    reliable = Qos(Policy.Reliability.Reliable(max_blocking_time=0), Policy.History.KeepLast(10))
    latched = Qos(Policy.Reliability.Reliable(max_blocking_time=0), Policy.Durability.TransientLocal, Policy.History.KeepLast(1))
    # The particle filter publishes reliable (rclpy's default); the car subscribes best effort.
    pose_w = DataWriter(dp, Topic(dp, "rt/pf/pose/odom", Odometry), qos=reliable)
    obst_w = DataWriter(dp, Topic(dp, "rt/rstp/obstacles", String), qos=best_effort)
    # ackermann_mux's subscription: reliable, like rclcpp's default.
    drive_r = DataReader(dp, Topic(dp, "rt/drive", AckermannDriveStamped), qos=reliable)
    status_r = DataReader(dp, Topic(dp, "rt/rstp/status", String), qos=latched)

    ended = {"why": None}
    signal.signal(signal.SIGTERM, lambda *_: ended.update(why="sigterm"))
    signal.signal(signal.SIGINT, lambda *_: ended.update(why="sigint"))

    def say(ev, **kw):
        print(json.dumps({"ev": ev, "wall": time.time(), **kw}), flush=True)

    commands, statuses, track = [], [], []
    cmd = None  # (speed, steer)
    dt, t, seq = 0.01, 0.0, 0
    t_start = time.monotonic()
    first_driving, pose_stopped_at, last_pose_wall, at_goal = None, None, None, False
    say("ready")
    while ended["why"] is None:
        now = time.monotonic()
        if now - t_start > a.duration:
            ended["why"] = "duration"
            break
        for m in drive_r.take(N=100):
            if not isinstance(m, AckermannDriveStamped):
                continue  # a writer's state change (the car left), not a command
            wall = time.time()
            commands.append({"wall": wall, "speed": m.drive.speed, "steer": m.drive.steering_angle,
                             "frame": m.header.frame_id, "stamp": m.header.stamp.sec + m.header.stamp.nanosec * 1e-9})
            cmd = (float(m.drive.speed), float(m.drive.steering_angle))
            if first_driving is None and abs(cmd[0]) > 0.05:
                first_driving = now
                say("driving")
        for m in status_r.take(N=100):
            if not isinstance(m, String):
                continue
            try:
                statuses.append({"wall": time.time(), **json.loads(m.data)})
            except ValueError:
                statuses.append({"wall": time.time(), "unparsed": m.data})
        # The car: the newest command (none yet: stand).
        target_speed, target_steer = cmd if cmd is not None else (0.0, steer)
        target_steer = max(-MAX_STEER, min(MAX_STEER, target_steer))
        steer += max(-STEER_RATE * dt, min(STEER_RATE * dt, target_steer - steer))
        acc = max(-MAX_ACCEL, min(MAX_ACCEL, (target_speed - v) / dt))
        x += v * math.cos(yaw) * dt
        y += v * math.sin(yaw) * dt
        yaw = wrap(yaw + v / WHEELBASE * math.tan(steer) * dt)
        v += acc * dt
        t += dt
        seq += 1
        if seq % 10 == 0:
            track.append([round(t, 3), x, y, yaw, v])
        near = math.hypot(x - goal["x"], y - goal["y"]) <= GOAL_M and abs(math.degrees(wrap(yaw - goal["yaw"]))) <= GOAL_YAW_DEG
        if near and abs(v) < GOAL_SPEED and not at_goal:
            at_goal = True
            say("goal", x=x, y=y, yaw=yaw, t=t)
        if a.stop_pose_after_driving is not None and first_driving is not None and pose_stopped_at is None:
            if now - first_driving >= a.stop_pose_after_driving:
                pose_stopped_at = now
                say("pose_stopped", last_pose_wall=last_pose_wall, speed=v)
        if pose_stopped_at is not None and now - pose_stopped_at >= a.quiet_for:
            ended["why"] = "quiet"
            break
        wall = time.time()
        if seq % 2 == 0 and pose_stopped_at is None:
            o = Odometry()
            o.header = Header(stamp=stamp(wall), frame_id="map")
            o.child_frame_id = "base_link"
            o.pose.pose.position = Point(x=x, y=y, z=0.0)
            o.pose.pose.orientation = Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
            o.twist.twist.linear = Vector3(x=v, y=0.0, z=0.0)
            pose_w.write(o)
            last_pose_wall = wall
        if seq % 5 == 0 and boxes:
            obs = []
            for i, b in enumerate(boxes):
                bx, by, byaw, vx, vy = box_at(b, t)
                o = {"id": i, "x": bx, "y": by, "vx": vx, "vy": vy, "yaw": byaw, "length": b["length"], "width": b["width"],
                     "stamp": wall}
                if "t_end" in b and t < b["t_end"]:
                    o["moves_until"] = wall + (b["t_end"] - t)
                obs.append(o)
            obst_w.write(String(data=json.dumps({"v": 1, "vehicle": a.vehicle, "seq": seq, "stamp": wall, "obstacles": obs})))
        time.sleep(max(0.0, t_start + t - time.monotonic()))
    report = {"ended": ended["why"], "at_goal": at_goal, "final": [x, y, yaw, v], "commands": commands, "statuses": statuses,
              "track": track, "last_pose_wall": last_pose_wall}
    with open(a.out, "w") as f:
        json.dump(report, f)
    say("ended", why=ended["why"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
