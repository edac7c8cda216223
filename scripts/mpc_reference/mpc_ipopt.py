#!/usr/bin/env python3
"""Reference solutions of the MPC of eq. (mpc) with CasADi Opti + IPOPT.

Solves the SAME problems as `server/src/mpc` (Rust, optimization_engine PANOC/ALM): same cost,
same improved-Euler dynamics, same bounds, same arc-length reference, same obstacle predictions,
same initial guess. Problems are read from a JSON file (written by the Rust test
`mpc::ipopt_check::write_reference_problems`), optima are written as JSON:

    python3 scripts/mpc_reference/mpc_ipopt.py scripts/mpc_reference/problems.json \
        -o scripts/mpc_reference/fixtures/ipopt_solutions.json

Formulation (identical to the Rust one, see server/src/mpc/settings.rs `MpcSettings`):

    min  gamma*alpha * sum_{k=1}^{Np} sum_i 1/sqrt(|p_k - o_i(t_k)|^2 + eps^2)
       + sum_{k=1}^{Np} q1x ex^2 + q1y ey^2 + q1phi*2(1-cos ephi) + q_speed (v_k - vref_k)^2
       + sum_{k=1}^{M} r1.(u_k - u_{k-1})^2 + r2.u_k^2        (u_0 = previous control, M = Np or Np-1)
       + q2x ex_Np^2 + q2y ey_Np^2 + q2phi*2(1-cos ephi_Np)
    s.t. zeta_k = zeta_{k-1} + Ts f(zeta_{k-1} + Ts/2 f(zeta_{k-1}, u_k), u_k), zeta_0 = state
         x_min <= x_k <= x_max, y_min <= y_k <= y_max, v_min <= v_k <= v_max   (k = 1..Np)
         |delta_k| <= max_steer, |a_k| <= max_accel

IPOPT runs on the multiple-shooting form (states are variables, dynamics equality constraints),
as the authors' generator does; the reported cost is re-evaluated by single-shooting rollout of
the optimal inputs (the form the Rust solver optimises).
"""

import argparse
import bisect
import json
import math
import sys

import casadi as ca
import numpy as np


def wrap_angle(a):
    """Into (-pi, pi], as rstp_proto::pose::wrap_angle."""
    r = (a + math.pi) % (2.0 * math.pi) - math.pi
    if r <= -math.pi:
        r += 2.0 * math.pi
    return r


class ArcPath:
    """The reference segment parameterised by arc length (server/src/mpc/reference.rs)."""

    def __init__(self, points):
        self.poses = [(p["x"], p["y"], p["yaw"]) for p in points]
        self.cum = [0.0]
        for a, b in zip(self.poses, self.poses[1:]):
            self.cum.append(self.cum[-1] + math.hypot(b[0] - a[0], b[1] - a[1]))

    def length(self):
        return self.cum[-1]

    def pose_at(self, s):
        n = len(self.poses)
        if n == 1:
            return self.poses[0]
        s = min(max(s, 0.0), self.length())
        i = min(max(bisect.bisect_right(self.cum, s) - 1, 0), n - 2)
        a, b = self.poses[i], self.poses[i + 1]
        length = self.cum[i + 1] - self.cum[i]
        if length <= 1e-12:
            return b
        t = min(max((s - self.cum[i]) / length, 0.0), 1.0)
        return (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), a[2] + t * wrap_angle(b[2] - a[2]))

    def horizon(self, s_cur, speed, ts, n, stop_decel):
        length = self.length()
        s = min(max(s_cur, 0.0), length)
        ss, vs = [], []
        for _ in range(n):
            v = min(abs(speed), math.sqrt(2.0 * stop_decel * max(length - s, 0.0)))
            s = min(s + ts * v, length)
            ss.append(s)
            vs.append(v)
        return ss, vs


def step(s, u, dt, lw, lib=ca):
    """rstp_proto::kinematics::step: improved Euler (midpoint) of the kinematic bicycle."""
    x, y, phi, v = s[0], s[1], s[2], s[3]
    delta, a = u[0], u[1]
    t = lib.tan(delta)
    phi_m = phi + 0.5 * dt * v * t / lw
    v_m = v + 0.5 * dt * a
    return [
        x + dt * v_m * lib.cos(phi_m),
        y + dt * v_m * lib.sin(phi_m),
        phi + dt * v_m * t / lw,
        v + dt * a,
    ]


class Resolved:
    """Everything the cost needs, resolved exactly as the Rust solver does."""

    def __init__(self, prob):
        st = prob["settings"]
        self.n = st["horizon"]
        self.ts = st["ts"]
        self.lw = prob["vehicle"]["wheelbase"]
        path = ArcPath(prob["reference"])
        ss, vs = path.horizon(prob["s_cur"], prob["v_ref"], self.ts, self.n, st["stop_decel"])
        sign = -1.0 if prob["v_ref"] < 0.0 else 1.0
        self.refs = [path.pose_at(s) for s in ss]
        self.v_refs = [sign * v for v in vs]
        self.q1, self.q2, self.r1, self.r2 = st["q1"], st["q2"], st["r1"], st["r2"]
        self.q_speed = st["q_speed"]
        self.w_obs = st["gamma"] * st["alpha"]
        self.eps2 = st["obstacle_distance_epsilon"] ** 2
        self.m_inputs = self.n if st["weight_last_input"] else self.n - 1
        self.obstacles = []
        if self.w_obs > 0.0:
            for o in prob["obstacles"]:
                pos = o["positions"]
                if pos:
                    self.obstacles.append([pos[min(k, len(pos) - 1)] for k in range(self.n)])
        s0 = prob["state"]
        self.x0 = [s0["x"], s0["y"], s0["yaw"], s0["v"]]
        pc = prob["previous_control"]
        self.u_prev = [pc["steer"], pc["accel"]]

    def cost(self, xs, us, lib=ca):
        """J for states xs[k] (k = 0..Np) and inputs us[k] (k = 0..Np-1, i.e. u_{k+1})."""
        j = 0.0
        for k in range(self.n):
            s = xs[k + 1]
            r = self.refs[k]
            ex, ey, eh = s[0] - r[0], s[1] - r[1], s[2] - r[2]
            qx, qy, qh = self.q1
            if k == self.n - 1:
                qx, qy, qh = qx + self.q2[0], qy + self.q2[1], qh + self.q2[2]
            ev = s[3] - self.v_refs[k]
            j = j + qx * ex * ex + qy * ey * ey + qh * 2.0 * (1.0 - lib.cos(eh)) + self.q_speed * ev * ev
            for o in self.obstacles:
                dx, dy = s[0] - o[k][0], s[1] - o[k][1]
                j = j + self.w_obs / lib.sqrt(dx * dx + dy * dy + self.eps2)
        for k in range(self.m_inputs):
            for c in range(2):
                prev = self.u_prev[c] if k == 0 else us[k - 1][c]
                du = us[k][c] - prev
                j = j + self.r1[c] * du * du + self.r2[c] * us[k][c] * us[k][c]
        return j

    def rollout(self, us):
        xs = [list(self.x0)]
        for u in us:
            xs.append([float(v) for v in step(xs[-1], u, self.ts, self.lw, lib=np)])
        return xs


def solve(prob, tol):
    res = Resolved(prob)
    n = res.n
    veh, b = prob["vehicle"], prob["bounds"]
    opti = ca.Opti()
    X = opti.variable(4, n + 1)
    U = opti.variable(2, n)
    xs = [X[:, k] for k in range(n + 1)]
    us = [U[:, k] for k in range(n)]
    opti.subject_to(X[:, 0] == ca.DM(res.x0))
    for k in range(n):
        nxt = step(xs[k], us[k], res.ts, res.lw)
        for i in range(4):
            opti.subject_to(X[i, k + 1] == nxt[i])
        opti.subject_to(opti.bounded(b["x_min"], X[0, k + 1], b["x_max"]))
        opti.subject_to(opti.bounded(b["y_min"], X[1, k + 1], b["y_max"]))
        opti.subject_to(opti.bounded(veh["min_speed"], X[3, k + 1], veh["max_speed"]))
        opti.subject_to(opti.bounded(-veh["max_steer"], U[0, k], veh["max_steer"]))
        opti.subject_to(opti.bounded(-veh["max_accel"], U[1, k], veh["max_accel"]))
    opti.minimize(res.cost(xs, us))
    # The same initial guess as the Rust solver (projected onto the input box).
    guess = [
        [
            min(max(g["steer"], -veh["max_steer"]), veh["max_steer"]),
            min(max(g["accel"], -veh["max_accel"]), veh["max_accel"]),
        ]
        for g in prob["initial_guess"]
    ]
    guess = [guess[min(k, len(guess) - 1)] for k in range(n)]
    x_guess = res.rollout(guess)
    opti.set_initial(U, np.array(guess).T)
    opti.set_initial(X, np.array(x_guess).T)
    opti.solver(
        "ipopt",
        {"print_time": False},
        {"print_level": 0, "tol": tol, "constr_viol_tol": tol, "max_iter": 3000, "sb": "yes"},
    )
    sol = opti.solve()
    u_opt = [[float(v) for v in sol.value(U)[:, k]] for k in range(n)]
    x_shoot = res.rollout(u_opt)
    cost = float(res.cost(x_shoot, u_opt, lib=np))
    stats = opti.stats()
    return {
        "name": prob["name"],
        "controls": [{"steer": u[0], "accel": u[1]} for u in u_opt],
        "states": [{"x": s[0], "y": s[1], "yaw": s[2], "v": s[3]} for s in x_shoot],
        "reference": [{"x": r[0], "y": r[1], "yaw": r[2]} for r in res.refs],
        "cost": cost,
        "ipopt_objective": float(sol.value(opti.f)),
        "ipopt_status": stats.get("return_status", "?"),
        "ipopt_iterations": int(stats.get("iter_count", -1)),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("problems", help="problems JSON (a list)")
    ap.add_argument("-o", "--output", required=True, help="where to write the optima (JSON)")
    ap.add_argument("--tol", type=float, default=1e-10, help="IPOPT tol and constr_viol_tol")
    args = ap.parse_args()
    with open(args.problems) as f:
        problems = json.load(f)
    out = {"solver": f"casadi {ca.__version__} + ipopt", "tol": args.tol, "solutions": []}
    for prob in problems:
        r = solve(prob, args.tol)
        print(f"{r['name']}: cost {r['cost']:.10g} ({r['ipopt_status']}, {r['ipopt_iterations']} iterations)", file=sys.stderr)
        out["solutions"].append(r)
    with open(args.output, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
