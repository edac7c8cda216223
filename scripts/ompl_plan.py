#!/usr/bin/env python3
"""OMPL Reeds-Shepp RRT* / BIT* for rstp-server (server/src/classical/ompl.rs runs this as a subprocess).

Reads one JSON request on stdin (or from the file given as the first argument), writes one JSON
answer on stdout. The request:

  planner        "rrtstar" | "bitstar"
  time_budget_s  OMPL's solve time (both planners are anytime: they use all of it)
  seed           OMPL's RNG seed
  turning_radius Reeds-Shepp minimum turning radius of the rear axle (m)
  bounds         [x_min, y_min, x_max, y_max] of the rear axle
  start, goal    {x, y, yaw}
  goal_threshold Reeds-Shepp distance at which the goal counts as reached (m)
  field          {origin: [x, y], resolution, nx, ny, values: row-major distances (m) from the
                  cell centres to the nearest obstacle}
  cover          {offsets: [...], radius}: circles along the car's axis (from the rear axle) that
                  cover the footprint; a state is valid when every circle centre's lower-bound
                  distance (cell value less the distance to the cell centre) is >= radius + margin
  margin         extra clearance (m)
  check_resolution  OMPL's motion-check resolution (fraction of the space's extent)
  sample_step    spacing of the returned path's points (m)

The answer: {"status": "ok", "exact": true, "path": [{x, y, yaw, gear}], "length", "solve_s",
"setup_s"} with gear "forward"/"reverse" (the direction that reaches the point), or
{"status": "fail", "reason": "..."}.
"""

import json
import math
import os
import sys
import time


def lower_bound(field, x, y):
    ox, oy = field["origin"]
    r = field["resolution"]
    i = math.floor((x - ox) / r)
    j = math.floor((y - oy) / r)
    if i < 0 or j < 0 or i >= field["nx"] or j >= field["ny"]:
        return 0.0
    cx = ox + (i + 0.5) * r
    cy = oy + (j + 0.5) * r
    return max(field["values"][j * field["nx"] + i] - math.hypot(x - cx, y - cy), 0.0)


def plan(req):
    t_setup = time.perf_counter()
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_ERROR)
    ou.RNG.setSeed(int(req.get("seed", 0)) % (2**31 - 1) + 1)
    space = ob.ReedsSheppStateSpace(float(req["turning_radius"]))
    x0, y0, x1, y1 = req["bounds"]
    b = ob.RealVectorBounds(2)
    b.setLow(0, x0)
    b.setHigh(0, x1)
    b.setLow(1, y0)
    b.setHigh(1, y1)
    space.setBounds(b)
    ss = og.SimpleSetup(space)
    field = req["field"]
    offsets = req["cover"]["offsets"]
    need = req["cover"]["radius"] + req.get("margin", 0.0)

    def valid(s):
        x, y, yaw = s.getX(), s.getY(), s.getYaw()
        c, sn = math.cos(yaw), math.sin(yaw)
        for o in offsets:
            if lower_bound(field, x + o * c, y + o * sn) < need:
                return False
        return True

    ss.setStateValidityChecker(valid)
    si = ss.getSpaceInformation()
    si.setStateValidityCheckingResolution(float(req.get("check_resolution", 0.002)))
    start = space.allocState()
    goal = space.allocState()
    for st, p in ((start, req["start"]), (goal, req["goal"])):
        st.setX(p["x"])
        st.setY(p["y"])
        st.setYaw(p["yaw"])
    if not valid(start):
        return {"status": "fail", "reason": "start state invalid for the circle cover"}
    if not valid(goal):
        return {"status": "fail", "reason": "goal state invalid for the circle cover"}
    ss.setStartAndGoalStates(start, goal, float(req.get("goal_threshold", 0.05)))
    ss.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    name = req["planner"]
    if name == "rrtstar":
        planner = og.RRTstar(si)
    elif name == "bitstar":
        planner = og.BITstar(si)
    else:
        return {"status": "fail", "reason": f"unknown planner {name!r}"}
    ss.setPlanner(planner)
    setup_s = time.perf_counter() - t_setup
    t0 = time.perf_counter()
    solved = ss.solve(float(req["time_budget_s"]))
    if not solved or not ss.haveExactSolutionPath():
        return {"status": "fail", "reason": f"no exact solution within {req['time_budget_s']} s",
                "solve_s": time.perf_counter() - t0, "setup_s": setup_s}
    path = ss.getSolutionPath()
    length = path.length()
    n = max(2, int(math.ceil(length / float(req.get("sample_step", 0.02)))) + 1)
    path.interpolate(n)
    pts = []
    for k in range(path.getStateCount()):
        s = path.getState(k)
        pts.append([s.getX(), s.getY(), s.getYaw()])
    solve_s = time.perf_counter() - t0
    out = []
    gear = "forward"
    for k, (x, y, yaw) in enumerate(pts):
        if k > 0:
            dx, dy = x - pts[k - 1][0], y - pts[k - 1][1]
            if math.hypot(dx, dy) > 1e-9:
                gear = "forward" if dx * math.cos(yaw) + dy * math.sin(yaw) >= 0 else "reverse"
        out.append({"x": x, "y": y, "yaw": yaw, "gear": gear})
    # The first point takes the gear of the first motion.
    if len(out) > 1:
        out[0]["gear"] = out[1]["gear"]
    return {"status": "ok", "exact": True, "path": out, "length": length, "solve_s": solve_s, "setup_s": setup_s}


def main():
    text = open(sys.argv[1]).read() if len(sys.argv) > 1 else sys.stdin.read()
    try:
        ans = plan(json.loads(text))
    except Exception as e:  # the caller reports it as a planning failure
        ans = {"status": "fail", "reason": f"{type(e).__name__}: {e}"}
    sys.stdout.write(json.dumps(ans))
    sys.stdout.write("\n")
    sys.stdout.flush()
    # The nanobind module reports reference leaks at interpreter exit; skip that teardown.
    os._exit(0)


if __name__ == "__main__":
    main()
