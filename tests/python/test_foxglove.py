"""A recorded demo read back by independent readers, and its live view checked by a WebSocket
client written from the published Foxglove WebSocket protocol (foxglove.websocket.v1).

One real `rstp-server demo` on CS_1 (RSTP, the checked-in models, embedded broker, simulated car)
runs with `--record FILE.mcap --foxglove 127.0.0.1:PORT`. While it runs, the client connects
offering the `foxglove.websocket.v1` subprotocol (and `foxglove.sdk.v1`, the name the SDK's server
gives the same protocol), reads the server's `advertise`, subscribes to the map, the
car's pose and the plan events, and decodes the binary message-data frames it receives (opcode
0x01, subscription id, timestamp, payload). After the run, the MCAP file is read with PyPI `mcap`
and its messages decoded with `foxglove-schemas-protobuf`: the channels, their schemas, the message
counts against each other and the run's summary, and every planned request's candidates against
the plan event (the plan JSON) of the same request. A `plan --record --json --explain` of one
request is matched candidate by candidate against its JSON.

Run from scripts/test.sh (after `cargo test`, which builds the debug binaries)."""

import asyncio
import json
import os
import pathlib
import struct
import subprocess
import tempfile
import time
from collections import Counter

import pytest
import websockets
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.reader import make_reader

REPO = pathlib.Path(__file__).resolve().parents[2]

# Topic: (message encoding, schema name, schema encoding), as docs/foxglove.md lists them.
CHANNELS = {
    "/map": ("protobuf", "foxglove.SceneUpdate", "protobuf"),
    "/goal": ("protobuf", "foxglove.SceneUpdate", "protobuf"),
    "/tf": ("protobuf", "foxglove.FrameTransform", "protobuf"),
    "/car/footprint": ("protobuf", "foxglove.SceneUpdate", "protobuf"),
    "/car/command": ("json", "rstp.Command", "jsonschema"),
    "/car/status": ("json", "rstp.Status", "jsonschema"),
    "/car/plan": ("protobuf", "foxglove.SceneUpdate", "protobuf"),
    "/planner/candidates": ("protobuf", "foxglove.SceneUpdate", "protobuf"),
    "/planner/plan": ("protobuf", "foxglove.SceneUpdate", "protobuf"),
    "/planner/boxes": ("protobuf", "foxglove.SceneUpdate", "protobuf"),
    "/planner/events": ("json", "rstp.PlanEvent", "jsonschema"),
    "/obstacles": ("protobuf", "foxglove.SceneUpdate", "protobuf"),
    "/log": ("protobuf", "foxglove.Log", "protobuf"),
}
# The published protocol's name, and the one the Foxglove SDK's server negotiates for the same
# messages (advertise with inline schemas, subscribe, binary message data) since it was renamed.
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
VERDICTS = {"invalid", "map", "box", "map_and_box", "yaw", "tracking", "passes", "chosen"}


@pytest.fixture(scope="module")
def server_bin():
    target = pathlib.Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    subprocess.run([os.environ.get("CARGO", "cargo"), "build", "--quiet", "-p", "rstp-server", "--bin", "rstp-server"], cwd=REPO, check=True)
    return target / "debug" / "rstp-server"


def free_port():
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def live_view(port, deadline):
    """Connects, reads `advertise`, subscribes, and collects decoded messages per topic."""
    while True:
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None)
            break
        except OSError:
            if time.time() > deadline:
                raise
            await asyncio.sleep(0.1)
    async with ws:
        assert ws.subprotocol in SUBPROTOCOLS
        channels, info, got = {}, None, {}
        wanted = {"/map": 1, "/tf": 1, "/planner/events": 1}
        subscribed = {}
        while time.time() < deadline and any(len(got.get(t, [])) < n for t, n in wanted.items()):
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.time()))
            except asyncio.TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "serverInfo":
                    info = msg
                elif msg["op"] == "advertise":
                    for c in msg["channels"]:
                        channels[c["id"]] = c
                    subs = [{"id": i + 1, "channelId": c["id"]} for i, c in enumerate(channels.values()) if c["topic"] in wanted]
                    new = [s for s in subs if s["channelId"] not in subscribed.values()]
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                        subscribed.update({s["id"]: s["channelId"] for s in new})
                continue
            # Binary: opcode 0x01 message data, uint32 subscription id, uint64 timestamp (ns), payload.
            if frame[0] != 0x01:
                continue
            sub, ts = struct.unpack_from("<IQ", frame, 1)
            topic = channels[subscribed[sub]]["topic"]
            got.setdefault(topic, []).append((ts, frame[13:]))
        return info, channels, got


def read_mcap(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(ch.topic, m.log_time, m.data) for _, ch, m in reader.iter_messages(log_time_order=True)]
    return summary, messages


def decode(topic, data):
    if CHANNELS[topic][0] == "json":
        return json.loads(data)
    cls = {"foxglove.SceneUpdate": SceneUpdate, "foxglove.FrameTransform": FrameTransform, "foxglove.Log": Log}[CHANNELS[topic][1]]
    m = cls()
    m.ParseFromString(data)
    return m


def meta(entity):
    return {kv.key: kv.value for kv in entity.metadata}


def test_a_recorded_demo_reads_back_and_its_live_view_serves_the_same_channels(server_bin):
    with tempfile.TemporaryDirectory() as d:
        mcap_path = pathlib.Path(d) / "cs1.mcap"
        port = free_port()
        demo = subprocess.Popen(
            [str(server_bin), "demo", "--scene", "scenes/cs1.toml", "--json", "--svg", str(pathlib.Path(d) / "cs1.svg"),
             "--record", str(mcap_path), "--foxglove", f"127.0.0.1:{port}"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=dict(os.environ, NO_COLOR="1"))
        try:
            info, advertised, live = asyncio.run(live_view(port, time.time() + 90))
            out, err = demo.communicate(timeout=180)
        finally:
            if demo.poll() is None:
                demo.kill()
        assert demo.returncode == 0, err.decode()[-3000:]
        run = json.loads(out)

        # The live view: every channel advertised with its schema; the subscribed ones delivered.
        assert info is not None and info["op"] == "serverInfo"
        by_topic = {c["topic"]: c for c in advertised.values()}
        assert set(by_topic) == set(CHANNELS)
        for topic, (encoding, schema_name, schema_encoding) in CHANNELS.items():
            assert (by_topic[topic]["encoding"], by_topic[topic]["schemaName"]) == (encoding, schema_name), topic
            assert by_topic[topic]["schema"], topic
        live_map = decode("/map", live["/map"][0][1])
        assert any(len(line.points) >= 3 for e in live_map.entities for line in e.lines)
        live_tf = decode("/tf", live["/tf"][0][1])
        assert (live_tf.parent_frame_id, live_tf.child_frame_id) == ("map", "demo")
        assert "request_id" in decode("/planner/events", live["/planner/events"][0][1])

        # The recording: channels and schemas.
        summary, messages = read_mcap(mcap_path)
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == set(CHANNELS)
        for topic, (encoding, schema_name, schema_encoding) in CHANNELS.items():
            schema = summary.schemas[topics[topic].schema_id]
            assert (topics[topic].message_encoding, schema.name, schema.encoding) == (encoding, schema_name, schema_encoding)
        counts = Counter(t for t, _, _ in messages)
        stats = summary.statistics.channel_message_counts
        assert {c.topic: stats.get(i, 0) for i, c in summary.channels.items()} == {t: counts.get(t, 0) for t in CHANNELS}

        # Message counts against each other and against the run's summary.
        events = [decode("/planner/events", data) for t, _, data in messages if t == "/planner/events"]
        assert counts["/map"] >= 1 and counts["/goal"] >= 1
        assert counts["/tf"] == counts["/car/footprint"] >= run["duration_s"] * 10
        assert counts["/car/command"] >= run["duration_s"] * 40
        assert counts["/planner/plan"] == len(events) >= run["plans"]
        assert counts["/car/plan"] >= run["plans"] - run["plans_refused"]
        assert counts["/car/status"] >= 2 and counts["/log"] >= 5
        planned = [e for e in events if "batches" in e]
        assert planned, "no planned request in the run"
        assert counts["/planner/candidates"] == sum(len(e["batches"]) for e in planned)
        assert counts["/planner/boxes"] == len(planned)
        times = [t for _, t, _ in messages]
        assert times == sorted(times) and (times[-1] - times[0]) / 1e9 >= run["duration_s"] * 0.9

        # Every planned request's candidates against its plan event.
        cands = {}
        for t, _, data in messages:
            if t == "/planner/candidates":
                for e in decode(t, data).entities:
                    m = meta(e)
                    cands.setdefault(m["request"], []).append((m, [(p.x, p.y) for p in e.lines[0].points]))
        for e in planned:
            mine = cands[f"demo/{e['request_id']}"]
            for b in e["batches"]:
                batch = [c for c in mine if int(c[0]["batch"]) == b["batch"]]
                assert len(batch) == b["candidates"]
                assert dict(Counter(c[0]["verdict"] for c in batch)) == b["counts"]
                assert {c[0]["verdict"] for c in batch} <= VERDICTS
            chosen = [c for c in mine if c[0]["verdict"] == "chosen"]
            if e["status"] == "ok" and e["escape"] is None and e["wait"] is None:
                assert len(chosen) == 1
                b = int(chosen[0][0]["batch"])
                assert int(chosen[0][0]["index"]) == e["batches"][b]["chosen"]
                plan = [(p["x"], p["y"]) for p in e["trajectory"]]
                assert len(plan) == len(chosen[0][1])
                assert max(abs(a[0] - p[0]) + abs(a[1] - p[1]) for a, p in zip(chosen[0][1], plan)) < 1e-6
            elif e["status"] == "stop":
                assert not chosen

        # And a picture of a moment of it.
        png = pathlib.Path(d) / "moment.png"
        r = subprocess.run([str(server_bin), "render", str(mcap_path), "--at", "5", "--png", str(png)], cwd=REPO, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_recorded_plan_request_matches_its_json_candidate_by_candidate(server_bin):
    with tempfile.TemporaryDirectory() as d:
        mcap_path = pathlib.Path(d) / "plan.mcap"
        r = subprocess.run([str(server_bin), "plan", "--scene", "scenes/cs1.toml", "--json", "--explain", "--record", str(mcap_path)],
                           cwd=REPO, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-3000:]
        report = json.loads(r.stdout)
        _, messages = read_mcap(mcap_path)
        recorded = {}
        for t, _, data in messages:
            if t == "/planner/candidates":
                for e in decode(t, data).entities:
                    m = meta(e)
                    recorded[(int(m["batch"]), int(m["index"]))] = (m, [(p.x, p.y) for p in e.lines[0].points])
        explained = report["explain"]["candidates"]
        assert len(recorded) == len(explained) > 0
        for c in explained:
            m, points = recorded[(c["batch"], c["index"])]
            assert m["stage"] == c["stage"]
            assert (m["verdict"] == "chosen") == c["chosen"]
            assert len(points) == len(c["poses"])
            assert max(abs(a[0] - p[0]) + abs(a[1] - p[1]) for a, p in zip(points, c["poses"])) < 1e-9
        events = [decode(t, data) for t, _, data in messages if t == "/planner/events"]
        assert len(events) == 1 and events[0]["status"] == report["status"]


def eval_rows(csv_path):
    import csv
    with open(csv_path) as f:
        return list(csv.DictReader(f))


def test_a_recorded_eval_holds_every_request_on_its_own_span_and_changes_no_result(server_bin):
    with tempfile.TemporaryDirectory() as d:
        d = pathlib.Path(d)
        mcap_path = d / "eval.mcap"
        base = [str(server_bin), "eval", "--scene", "scenes/cs1.toml", "--starts", "data/test_sets/d_c.json", "--limit", "2",
                "--planner", "rstp", "--tracker", "pure-pursuit"]
        results = {}
        for name, extra in [("plain", []), ("recorded", ["--record", str(mcap_path)])]:
            r = subprocess.run(base + ["--csv", str(d / f"{name}.csv")] + extra, cwd=REPO, capture_output=True, text=True, timeout=120,
                               env=dict(os.environ, NO_COLOR="1"))
            assert r.returncode == 0, r.stderr[-3000:]
            results[name] = eval_rows(d / f"{name}.csv")
        # The same results with and without the recording (the computation times aside).
        timing = {"ct_s", "ws_s"}
        strip = lambda rows: [{k: v for k, v in row.items() if k not in timing} for row in rows]
        assert strip(results["plain"]) == strip(results["recorded"])
        rows = results["recorded"]
        assert len(rows) == 2

        summary, messages = read_mcap(mcap_path)
        # The channels with messages (the car's commands, status, received plans and observations
        # are not the evaluation's), with their schemas.
        topics = {c.topic: c for c in summary.channels.values()}
        assert {"/map", "/goal", "/tf", "/car/footprint", "/planner/candidates", "/planner/plan", "/planner/boxes",
                "/planner/events"} <= set(topics) <= set(CHANNELS)
        for topic, c in topics.items():
            assert summary.schemas[c.schema_id].name == CHANNELS[topic][1]
        counts = Counter(t for t, _, _ in messages)
        assert counts["/map"] == 1 and counts["/goal"] == 1
        first = messages[0][1]
        events = [(decode(t, data), (lt - first) / 1e9) for t, lt, data in messages if t == "/planner/events"]
        # One request per start (--requests 1), start k at k x 60 s, in the order of the CSV.
        assert [(e["start"], e["attempt"], e["vehicle"]) for e, _ in events] == [(int(row["index"]), 0, f"start{row['index']}") for row in rows]
        for k, (e, at) in enumerate(events):
            assert abs(at - 60 * k) < 1e-3 and e["planner"] == "rstp" and e["t0"] == 0
        # Every request planned: one candidate set (a message per batch) against its event.
        cands = {}
        for t, _, data in messages:
            if t == "/planner/candidates":
                u = decode(t, data)
                for e in u.entities:
                    cands.setdefault(meta(e)["request"], []).append(meta(e))
        assert set(cands) == {f"{e['vehicle']}/0" for e, _ in events}
        assert counts["/planner/candidates"] == sum(len(e["batches"]) for e, _ in events)
        assert counts["/planner/boxes"] == counts["/planner/plan"] == len(events)
        for (e, _), row in zip(events, rows):
            assert e["stages"] and "total" in e["timing_ms"]
            mine = cands[f"{e['vehicle']}/0"]
            for b in e["batches"]:
                batch = [c for c in mine if int(c["batch"]) == b["batch"]]
                assert len(batch) == b["candidates"] and dict(Counter(c["verdict"] for c in batch)) == b["counts"]
            # The planner's answer; the evaluation may still fail a plan it checks afterwards.
            assert (e["status"] == "ok") == (row["failure"] == "" or row["failure"].startswith(("plan collides", "invalid plan")))
            chosen = sum(c["verdict"] == "chosen" for c in mine)
            if e["status"] == "ok" and e["escape"] is None and e["wait"] is None:
                assert chosen == 1
            elif e["status"] == "stop" and e["escape"] is None:
                assert chosen == 0
        # The car: standing at its start at its span's origin, then its tracked run inside the span.
        for k, row in enumerate(rows):
            poses = [(lt - first) / 1e9 for t, lt, data in messages if t == "/tf" and decode(t, data).child_frame_id == f"start{row['index']}"]
            assert poses and min(poses) == pytest.approx(60 * k, abs=1e-3) and max(poses) < 60 * (k + 1)
            if row["tracked"] == "true":
                assert len(poses) > 10
        assert counts["/tf"] == counts["/car/footprint"]

        # The second start's request as a picture.
        png = d / "start1.png"
        r = subprocess.run([str(server_bin), "render", str(mcap_path), "--at", "60.5", "--png", str(png)], cwd=REPO, capture_output=True, text=True)
        assert r.returncode == 0, r.stderr
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
