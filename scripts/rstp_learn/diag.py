"""Diagnostics of an obstacle-conditioned model on its own (dynamic) demonstrations.

    python -m rstp_learn.diag avoidance --model CKPT|BUNDLE [--data data/demos/dynamic] [--demos 48]
        [--samples 8] [--steps 8] [--near 0.45] [--seed 0] [--json OUT]
    python -m rstp_learn.diag condition-gap --model CKPT [--data ...] [--n 512] [--seed 0] [--json OUT]

avoidance: from the start, goal and box of `--demos` seeded demonstrations, `--samples` samples each
with the model alone (8 DDIM steps, inpainting, the shipped x0 anchoring) conditioned on the
demonstration's box, masked (mask 0), and conditioned on another demonstration's box; reports the
share of samples whose car centre (rear axle + 0.16 m along the heading) comes closer than `--near`
to the box centre at the same time, and the median closest distance, beside the demonstrations' own.
A model that uses its condition comes near the box about as rarely as the demonstrations; masked and
wrong-box samples show how much of that is the condition.

condition-gap: the eps loss on noised demonstrations (t = 5, 20, 50, 80) with the true condition,
with a shuffled one and masked: how much the model's prediction depends on the obstacle.
"""
from __future__ import annotations

import sys
from pathlib import Path

if __name__ == "__main__" and not __package__:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import json

import numpy as np
import torch

from rstp_learn.compose import Term
from rstp_learn.data import denormalise_positions, load_demos, normalise_positions, normalise_state, normalised_tensors
from rstp_learn.ddim import DEFAULT_ANCHOR, ddim_sample
from rstp_learn.losses import noised
from rstp_learn.schedule import Schedule

CENTRE_OFFSET_M = 0.16   # rear axle -> footprint centre of the F1TENTH car ((0.319 + 0.13 + 0.15) / 2 - 0.15)


def closest_approach(tau: np.ndarray, obstacle: np.ndarray) -> np.ndarray:
    """tau [N, 4, L] (metres), obstacle [2, L]: each sample's smallest car-centre to box-centre distance."""
    cx = tau[:, 0] + CENTRE_OFFSET_M * tau[:, 2]
    cy = tau[:, 1] + CENTRE_OFFSET_M * tau[:, 3]
    return np.hypot(cx - obstacle[None, 0], cy - obstacle[None, 1]).min(-1)


def avoidance(model_path: str, data: str, demos: int, samples: int, steps: int, near: float, seed: int,
              progress: bool = True) -> dict:
    from rstp_learn.sample import load_model
    m = load_model(model_path)
    if not m.conditional:
        raise SystemExit(f"{model_path}: not an obstacle-conditioned model")
    norm = m.norm
    d = load_demos(data, need_obstacle=True)
    rng = np.random.default_rng(seed)
    idx = rng.choice(d.count, min(demos, d.count), replace=False)
    other = rng.permutation(idx)
    sched = Schedule(m.T)
    gen = torch.Generator().manual_seed(seed)
    res = {"conditioned": [], "masked": [], "other_box": []}
    it = zip(idx, other)
    if progress:
        from tqdm import tqdm
        it = tqdm(list(it), desc="avoidance", unit="demo")
    for i, j in it:
        tau, box = d.tau[i].astype(np.float64), d.obstacle[i].astype(np.float64)
        start = torch.as_tensor(normalise_state(tau[:, 0], norm), dtype=torch.float32)
        goal = torch.as_tensor(normalise_state(tau[:, -1], norm), dtype=torch.float32)
        x_T = torch.randn((samples, 4, m.horizon), generator=gen)
        for name, cond, w in (("conditioned", box, 1.0), ("masked", box, 0.0),
                              ("other_box", d.obstacle[j].astype(np.float64), 1.0)):
            c = torch.from_numpy(normalise_positions(cond, norm).astype(np.float32))
            x = ddim_sample(m.eps, [Term(m.eps, c, w)], x_T, start, goal, sched, steps=steps, rule="shared",
                            anchor=DEFAULT_ANCHOR)
            res[name].append(closest_approach(denormalise_positions(x.numpy().astype(np.float64), norm), box))
    demo = np.concatenate([closest_approach(d.tau[i][None].astype(np.float64), d.obstacle[i]) for i in idx])
    out = {"model": model_path, "demos": int(len(idx)), "samples_per_demo": samples, "steps": steps,
           "near_m": near, "seed": seed,
           "demonstrations": {"near": float((demo < near).mean()), "median_m": float(np.median(demo))}}
    for k, v in res.items():
        v = np.concatenate(v)
        out[k] = {"near": float((v < near).mean()), "median_m": float(np.median(v))}
    return out


def condition_gap(model_path: str, data: str, n: int, seed: int) -> dict:
    from rstp_learn.train import load_checkpoint, model_from_checkpoint
    ck = load_checkpoint(model_path, map_location="cpu")
    model, run = model_from_checkpoint(ck, "ema")
    if not model.conditional:
        raise SystemExit(f"{model_path}: not an obstacle-conditioned model")
    d = load_demos(data, need_obstacle=True)
    tau, obs = normalised_tensors(d, run.normalisation, warn_outside=False)
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, tau.shape[0], (n,), generator=g)
    x0, cond = tau[idx], obs[idx]
    shuffled = obs[torch.randint(0, tau.shape[0], (n,), generator=g)]
    sched = Schedule(run.T)
    rows = []
    for t in (5, 20, 50, 80):
        noise = torch.randn(x0.shape, generator=g)
        xt = noised(sched, x0, torch.full((n,), t), noise)
        row = {"t": t}
        for name, c, mask in (("conditioned", cond, torch.ones(n)), ("other_box", shuffled, torch.ones(n)),
                              ("masked", cond, torch.zeros(n))):
            e = model.eps(xt, torch.full((n,), t), c, mask)
            row[name] = float(((e - noise)[:, :, 1:-1] ** 2).mean())
        rows.append(row)
    return {"model": model_path, "n": n, "seed": seed, "eps_mse": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Diagnostics of an obstacle-conditioned model.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    a1 = sub.add_parser("avoidance", help="how often its samples come near the box of a demonstration")
    a2 = sub.add_parser("condition-gap", help="eps loss with the true, another and no condition")
    for a in (a1, a2):
        a.add_argument("--model", required=True)
        a.add_argument("--data", default="data/demos/dynamic")
        a.add_argument("--seed", type=int, default=0)
        a.add_argument("--threads", type=int, default=1)
        a.add_argument("--json", help="also write the result here")
    a1.add_argument("--demos", type=int, default=48)
    a1.add_argument("--samples", type=int, default=8)
    a1.add_argument("--steps", type=int, default=8)
    a1.add_argument("--near", type=float, default=0.45, help="car centre to box centre (m)")
    a1.add_argument("--no-progress", action="store_true")
    a2.add_argument("--n", type=int, default=512)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    if a.cmd == "avoidance":
        out = avoidance(a.model, a.data, a.demos, a.samples, a.steps, a.near, a.seed, not a.no_progress)
    else:
        out = condition_gap(a.model, a.data, a.n, a.seed)
    text = json.dumps(out, indent=2)
    print(text)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
