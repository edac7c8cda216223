"""A third-party vehicle for the rstp MQTT protocol, written from docs/protocol.md and
docs/schema/ alone (no Rust source): paho-mqtt, MQTT v5, TCP_NODELAY.

The car is ideal: its pose is the adopted plan's timed trajectory, sampled exactly (no controller,
no noise). It simulates its scene's moving boxes (the scene file's [[obstacles]], docs/scenes.md)
and sends them as observations, with `moves_until` while a box moves (revision 1.2). Every message
it sends or receives is validated against the JSON Schemas.
"""

import bisect
import json
import math
import pathlib
import socket
import threading
import time
import tomllib

import jsonschema
import paho.mqtt.client as mqtt
from paho.mqtt.properties import Properties
from paho.mqtt.packettypes import PacketTypes

REPO = pathlib.Path(__file__).resolve().parents[2]
SCHEMAS = {c: json.loads((REPO / "docs/schema" / f"{c}.schema.json").read_text())
           for c in ("pose", "request", "plan", "status", "obstacles")}
VALIDATORS = {c: jsonschema.Draft202012Validator(s) for c, s in SCHEMAS.items()}

# The goal criterion (protocol.md, "The goal").
GOAL_M, GOAL_DEG, GOAL_SPEED = 0.15, 20.0, 0.05


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def at_goal(x, y, yaw, v, goal):
    return (math.hypot(x - goal[0], y - goal[1]) <= GOAL_M
            and abs(math.degrees(wrap(yaw - goal[2]))) <= GOAL_DEG and abs(v) < GOAL_SPEED)


def sample(traj, t):
    """The trajectory's point at time t (linear, yaw along the shorter arc; clamped to its ends)."""
    ts = [p["t"] for p in traj]
    if t <= ts[0]:
        p = traj[0]
        return p["x"], p["y"], p["yaw"], 0.0 if t < ts[0] else p["v"]
    if t >= ts[-1]:
        p = traj[-1]
        return p["x"], p["y"], p["yaw"], 0.0
    i = bisect.bisect_right(ts, t) - 1
    a, b = traj[i], traj[i + 1]
    f = (t - a["t"]) / (b["t"] - a["t"])
    return (a["x"] + f * (b["x"] - a["x"]), a["y"] + f * (b["y"] - a["y"]),
            a["yaw"] + f * wrap(b["yaw"] - a["yaw"]), a["v"] + f * (b["v"] - a["v"]))


class Box:
    """A scene box: stands until t_start, drives straight at `speed` until t_end, then stands."""

    def __init__(self, d):
        self.d = d

    def observe(self, i, tau, stamp):
        d = self.d
        t0, t1 = d.get("t_start", 0.0), d["t_end"]
        s = d["speed"] * max(0.0, min(tau, t1) - t0)
        x, y = d["x"] + s * math.cos(d["yaw"]), d["y"] + s * math.sin(d["yaw"])
        moving = t0 <= tau < t1 and d["speed"] > 0
        v = d["speed"] if moving else 0.0
        o = {"id": i, "x": x, "y": y, "vx": v * math.cos(d["yaw"]), "vy": v * math.sin(d["yaw"]),
             "yaw": d["yaw"], "length": d["length"], "width": d["width"], "stamp": stamp}
        if moving:
            o["moves_until"] = stamp + (t1 - tau)
        return o


class Vehicle:
    def __init__(self, port, vehicle, scene_file, start=None, goal=None):
        scene = tomllib.loads(pathlib.Path(scene_file).read_text())
        self.scene = scene["name"]
        s = start or scene["start"]
        g = goal or scene["goal"]
        self.pose = [s["x"], s["y"], s["yaw"], 0.0]
        self.goal = (g["x"], g["y"], g["yaw"])
        self.boxes = [Box(b) for b in scene.get("obstacles", [])]
        self.vehicle = vehicle
        self.lock = threading.Lock()
        self.plans = []          # (arrival, plan) of every valid answer
        self.sent = []           # every message sent, (channel, body)
        self.invalid = []        # schema violations (channel, error)
        self.issued = {}         # request_id -> stamp
        self.newest_answered = 0
        self.active = None       # {"plan_id", "traj", "origin"}
        self.pending = None      # an adopted plan whose start is still ahead
        self.stopped = "waiting for the first plan"
        self.arrived = False
        self.round_trips = []
        self.request_id = 0
        self.connected = threading.Event()
        self.c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"py-{vehicle}", protocol=mqtt.MQTTv5)
        self.c.will_set(self.topic("status"), json.dumps(self.status_body("offline", "connection lost (last will)")), qos=1, retain=True)
        self.c.on_connect = self.on_connect
        self.c.on_message = self.on_message
        self.c.connect("127.0.0.1", port, keepalive=5, clean_start=True)
        sock = self.c.socket()
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.c.loop_start()

    def topic(self, channel):
        return f"rstp/v1/{self.vehicle}/{channel}"

    def status_body(self, state, reason=None):
        b = {"v": 1, "vehicle": self.vehicle, "state": state, "stamp": time.time()}
        if reason:
            b["reason"] = reason
        return b

    def validate(self, channel, body):
        for e in VALIDATORS[channel].iter_errors(body):
            self.invalid.append((channel, e.message))

    def publish(self, channel, body, qos, retain=False):
        self.validate(channel, body)
        self.sent.append((channel, body))
        self.c.publish(self.topic(channel), json.dumps(body), qos=qos, retain=retain)

    def on_connect(self, client, userdata, flags, reason_code, properties):
        client.subscribe(self.topic("plan"), qos=1)
        self.publish("status", self.status_body("online"), 1, True)
        self.connected.set()

    def lead(self):
        """protocol.md, Latency compensation: min(2 s, nearest-rank 90 % quantile + 50 ms)."""
        rt = sorted(self.round_trips[-20:])
        if not rt:
            return 0.3
        q = rt[max(0, math.ceil(0.9 * len(rt)) - 1)]
        return min(2.0, q + 0.05)

    def on_message(self, client, userdata, msg):
        now = time.time()
        try:
            plan = json.loads(msg.payload)
        except ValueError:
            self.invalid.append(("plan", "not JSON"))
            return
        self.validate("plan", plan)
        with self.lock:
            rid = plan.get("request_id")
            if self.issued.get(rid) is None or abs(self.issued[rid] - plan["request_stamp"]) > 1e-6:
                return  # answers none of our requests
            self.plans.append((now, plan))
            if plan["status"] != "refused" and "confirms" not in plan:
                self.round_trips.append(now - plan["request_stamp"])
            if rid < self.newest_answered:
                return  # an older request's answer
            self.newest_answered = rid
            start = plan.get("start_stamp", plan["request_stamp"])
            if now - start > 0.5:
                return  # stale
            if plan["status"] in ("stop", "refused"):
                self.active, self.pending = None, None
                self.stopped = f"{plan['status']}: {plan.get('reason', '')}"
                self.pose[3] = 0.0
                return
            if plan.get("goal_reached"):
                self.arrived = True
                self.active = self.pending = None
                return
            if "confirms" in plan:
                return  # the schedule is kept
            # A new plan (or a replacement): driven from its start, or from its arrival when late.
            self.pending = {"plan_id": plan["plan_id"], "traj": plan["trajectory"], "origin": max(start, now)}
            self.stopped = None

    def step(self, now):
        with self.lock:
            if self.pending and now >= self.pending["origin"]:
                self.active, self.pending = self.pending, None
            if self.active and not self.stopped:
                x, y, yaw, v = sample(self.active["traj"], now - self.active["origin"])
                self.pose = [x, y, yaw, v]
            if not self.arrived and at_goal(*self.pose, self.goal):
                # Arrived when the rest of the trajectory stays within the criterion too.
                rest = []
                if self.active:
                    tt = now - self.active["origin"]
                    rest = [p for p in self.active["traj"] if p["t"] >= tt]
                if all(at_goal(p["x"], p["y"], p["yaw"], p["v"], self.goal) for p in rest):
                    self.arrived = True

    def request(self, now, tau, obstacles, tracked=True, pose=None):
        with self.lock:
            self.request_id += 1
            lead = self.lead()
            x, y, yaw, v = pose or self.pose
            req = {"v": 1, "vehicle": self.vehicle, "request_id": self.request_id, "stamp": now, "scene": self.scene,
                   "pose": {"x": x, "y": y, "yaw": yaw, "speed": v}, "start_stamp": now + lead,
                   "goal": {"x": self.goal[0], "y": self.goal[1], "yaw": self.goal[2]}, "obstacles": obstacles}
            a = self.active
            if tracked and a and not self.stopped and now >= a["origin"] and not self.pending:
                t0 = now + lead - a["origin"]
                rest = [p for p in a["traj"] if p["t"] > t0 + 1e-3]
                if rest:
                    x0, y0, yaw0, v0 = sample(a["traj"], t0)
                    pts = [{"t": 0.0, "x": x0, "y": y0, "yaw": yaw0, "v": v0}] + [dict(p, t=p["t"] - t0) for p in rest]
                    if len(pts) >= 2:
                        req["tracked"] = {"plan_id": a["plan_id"], "trajectory": pts}
            self.issued[self.request_id] = now
        self.publish("request", req, 1)
        return req

    def run(self, timeout_s):
        """Drives until the goal (True) or the timeout (False): 50 Hz steps, poses and observations
        at 20 Hz, requests at 5 Hz, the status on every change and once a second."""
        assert self.connected.wait(10), "not connected"
        t_begin = time.time()
        tick, state_sent = 0, None
        while time.time() - t_begin < timeout_s:
            now = time.time()
            tau = now - t_begin
            self.step(now)
            obstacles = [b.observe(i, tau, now) for i, b in enumerate(self.boxes)]
            if tick % 10 == 0:
                x, y, yaw, v = self.pose
                self.publish("pose", {"v": 1, "vehicle": self.vehicle, "seq": tick // 10 + 1, "stamp": now,
                                      "x": x, "y": y, "yaw": yaw, "speed": v}, 0)
                self.publish("obstacles", {"v": 1, "vehicle": self.vehicle, "seq": tick // 10 + 1, "stamp": now,
                                           "obstacles": obstacles}, 0)
            state = "goal" if self.arrived else ("stopped" if self.stopped else "driving")
            if state != state_sent or tick % 50 == 0:
                self.publish("status", self.status_body(state, self.stopped if state == "stopped" else None), 1, True)
                state_sent = state
            if self.arrived:
                return True
            if tick % 10 == 0:
                self.request(now, tau, obstacles)
            tick += 1
            time.sleep(max(0.0, t_begin + tick * 0.02 - time.time()))
        return False

    def close(self):
        info = self.c.publish(self.topic("status"), json.dumps(self.status_body("offline", "run ended")), qos=1, retain=True)
        info.wait_for_publish(2)
        self.c.disconnect()
        self.c.loop_stop()
