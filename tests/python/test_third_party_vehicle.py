"""A vehicle written from docs/protocol.md and docs/schema/ alone (rstp_vehicle.py) against the
real `rstp-server serve` (RSTP, the checked-in models) on a real mosquitto: it reaches SS's and
CS_1's goals, and it is stopped by a stop and by a refusal. Every message it sends or receives
validates against the JSON Schemas.

Run from scripts/test.sh (after `cargo test`, which builds the debug binaries); the server binary
is built here when it is missing (`cargo build -p rstp-server`)."""

import os
import pathlib
import socket
import subprocess
import tempfile
import time

import pytest

from rstp_vehicle import REPO, Vehicle, sample

MOSQUITTO = next((p for p in ("/usr/sbin/mosquitto", "/usr/bin/mosquitto") if os.path.exists(p)), "mosquitto")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port, timeout=10):
    until = time.time() + timeout
    while time.time() < until:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"nothing listens on {port}")


@pytest.fixture(scope="module")
def server_bin():
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    subprocess.run([os.environ.get("CARGO", "cargo"), "build", "--quiet", "-p", "rstp-server", "--bin", "rstp-server"], cwd=REPO, check=True)
    return target / "debug" / "rstp-server"


class Deployment:
    def __init__(self, server_bin, scene):
        self.dir = tempfile.TemporaryDirectory()
        self.port = free_port()
        conf = pathlib.Path(self.dir.name) / "mosquitto.conf"
        conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous true\nset_tcp_nodelay true\npersistence false\n")
        self.broker = subprocess.Popen([MOSQUITTO, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_port(self.port)
        self.log = open(pathlib.Path(self.dir.name) / "server.log", "w+")
        self.server = subprocess.Popen(
            [str(server_bin), "serve", "--broker", f"mqtt://127.0.0.1:{self.port}", "--scene", str(REPO / "scenes" / scene)],
            cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT, env=dict(os.environ, RUST_LOG="info", NO_COLOR="1"))

    def server_log(self):
        self.log.flush()
        return (pathlib.Path(self.dir.name) / "server.log").read_text()

    def close(self):
        for p in (self.server, self.broker):
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        self.log.close()
        self.dir.cleanup()


@pytest.fixture
def deploy(server_bin):
    made = []

    def make(scene):
        d = Deployment(server_bin, scene)
        made.append(d)
        return d
    yield make
    for d in made:
        d.close()


@pytest.mark.parametrize("scene", ["ss.toml", "cs1.toml"])
def test_a_vehicle_written_from_the_document_reaches_the_goal(deploy, scene):
    d = deploy(scene)
    car = Vehicle(d.port, "py1", REPO / "scenes" / scene)
    try:
        reached = car.run(90)
    finally:
        car.close()
    tail = d.server_log()[-3000:]
    assert reached, f"{scene}: not at the goal {car.goal}, at {car.pose}, {car.stopped}; server: {tail}"
    assert not car.invalid, car.invalid[:5]
    plans = [p for _, p in car.plans]
    assert any(p["status"] == "ok" and "confirms" not in p for p in plans), plans[:3]
    assert any("confirms" in p for p in plans), f"{scene}: no confirmation"
    # The messages of every channel were sent and checked.
    assert {c for c, _ in car.sent} == {"pose", "request", "status", "obstacles"}
    if scene == "cs1.toml":
        # The box's observations said when it parks.
        assert any(o.get("moves_until") for c, b in car.sent if c == "request" for o in b["obstacles"])


def test_a_stop_and_a_refusal_stop_the_vehicle(deploy):
    d = deploy("ss.toml")
    car = Vehicle(d.port, "py2", REPO / "scenes" / "ss.toml")
    try:
        assert car.connected.wait(10)
        # A first plan from the start (asking again each second until the server subscribed).
        for _ in range(30):
            car.request(time.time(), 0.0, [])
            time.sleep(1.0)
            with car.lock:
                if car.pending or car.active:
                    break
        with car.lock:
            plan = car.pending or car.active
        assert plan, f"no plan: {car.plans}"
        # A box standing on the trajectory 0.5 s after the plan's start: the tracked trajectory is
        # no longer safe and there is no time to plan: stop.
        time.sleep(max(0.0, plan["origin"] - time.time()) + 0.05)
        car.step(time.time())
        now = time.time()
        x, y, yaw, _ = sample(plan["traj"], now + car.lead() - plan["origin"] + 0.5)
        box = {"id": 0, "x": x, "y": y, "vx": 0.0, "vy": 0.0, "yaw": yaw, "length": 0.3, "width": 0.2, "stamp": now}
        req = car.request(now, 0.0, [box])
        assert "tracked" in req, "the vehicle offered no trajectory"
        time.sleep(1.0)
        answer = [p for _, p in car.plans if p["request_id"] == req["request_id"]]
        assert answer and answer[0]["status"] == "stop", answer
        assert car.stopped and car.active is None
        # A start outside the scene: refused at once, with the reason.
        req = car.request(time.time(), 0.0, [], tracked=False, pose=(50.0, 0.0, 0.0, 0.0))
        time.sleep(1.0)
        answer = [p for _, p in car.plans if p["request_id"] == req["request_id"]]
        assert answer and answer[0]["status"] == "refused" and "outside the bounds" in answer[0]["reason"], answer
        assert car.stopped.startswith("refused")
        assert not car.invalid, car.invalid[:5]
    finally:
        car.close()
