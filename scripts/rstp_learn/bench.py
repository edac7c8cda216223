"""Short timing measurements (no training run).

    python -m rstp_learn.bench [--train-steps 5] [--batch 64] [--ort BUNDLE ...] [--threads 1] [--device cpu]
    python -m rstp_learn.bench --train-steps 0 --sampler STM [DYM] [--repeats 10]

Prints the training throughput (samples/s of the energy model's training step: forward, eps by
autograd with create_graph, backward, Adam) on synthetic data, and the time of one eps call in
onnxruntime at batch sizes 1, 8, 16, 24 for each given bundle (median and min of repeated calls).
--sampler times the reference sampler's planning call (8 DDIM steps, 8 candidates, start and goal
inpainted): STM alone and, with DYM, STM + one DyM term (the shared rule), for checkpoints (eager
PyTorch, the yardstick) or bundles (onnxruntime); scripts/bench-planning.sh runs it beside the Rust
benchmark.
"""
from __future__ import annotations

import sys
from pathlib import Path

if __name__ == "__main__" and not __package__:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import json
import time

import numpy as np
import torch

from rstp_learn.config import ModelConfig
from rstp_learn.losses import diffusion_loss
from rstp_learn.model import RSTPModel
from rstp_learn.schedule import Schedule


def bench_training(param: str = "energy", conditional: bool = False, steps: int = 5, batch: int = 64,
                   device: str = "cpu") -> dict:
    torch.manual_seed(0)
    dev = torch.device(device)
    model = RSTPModel(ModelConfig(param=param, conditional=conditional)).to(dev).train()
    opt = torch.optim.Adam(model.parameters(), lr=2e-4)
    sched = Schedule(100)
    x0 = (torch.rand(batch, 4, 128) * 2 - 1).to(dev)
    cond = (torch.rand(batch, 2, 128) * 2 - 1).to(dev)
    times = []
    for i in range(steps + 1):
        t = torch.randint(0, 100, (batch,)).to(dev)
        noise = torch.randn(batch, 4, 128).to(dev)
        mask = (torch.rand(batch) > 0.2).float().to(dev)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        loss = diffusion_loss(model, sched, x0, cond, t, noise, mask, create_graph=True)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        if i > 0:  # the first step warms up
            times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    return {"param": param, "conditional": conditional, "batch": batch, "device": device,
            "step_s_median": med, "step_s_min": float(min(times)), "samples_per_s": batch / med}


def bench_ort(bundle: str, batches=(1, 8, 16, 24), repeats: int = 20, threads: int = 1) -> dict:
    from rstp_learn.ort_model import OnnxEps

    m = OnnxEps(bundle, threads=threads)
    rng = np.random.default_rng(0)
    out = {"bundle": bundle, "threads": threads}
    for b in batches:
        tau = rng.standard_normal((b, 4, m.horizon), dtype=np.float32)
        tm = np.full((b,), 50, dtype=np.int64)
        cond = rng.uniform(-1, 1, (b, 2, m.horizon)).astype(np.float32)
        mask = np.ones((b,), dtype=np.float32)
        for _ in range(3):
            m.run_numpy(tau, tm, cond, mask)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            m.run_numpy(tau, tm, cond, mask)
            ts.append(time.perf_counter() - t0)
        out[str(b)] = {"median_ms": 1e3 * float(np.median(ts)), "min_ms": 1e3 * float(min(ts))}
    return out


def bench_sampler(stm: str, dym: str | None, repeats: int = 10, threads: int = 1) -> dict:
    from rstp_learn.compose import Term
    from rstp_learn.ddim import ddim_sample
    from rstp_learn.sample import load_model
    base = load_model(stm, threads=threads)
    cases = [("stm", [])]
    if dym:
        d = load_model(dym, threads=threads)
        obs = torch.zeros(2, base.horizon)
        obs[0] = torch.linspace(0.3, -0.2, base.horizon)
        obs[1] = -0.1
        cases.append(("stm+dym", [Term(d.eps, obs, 1.0)]))
    g = torch.Generator().manual_seed(0)
    start = torch.tensor([-0.6, -0.5, 1.0, 0.0])
    goal = torch.tensor([0.3, 0.4, 1.0, 0.0])
    sched = Schedule(base.T)
    out = {"backend": base.backend, "base": base.source}
    for name, terms in cases:
        ts = []
        for i in range(repeats + 1):
            x_T = torch.randn((8, 4, base.horizon), generator=g)
            t0 = time.perf_counter()
            ddim_sample(base.eps, terms, x_T, start, goal, sched, steps=8)
            if i > 0:  # the first call warms up
                ts.append(time.perf_counter() - t0)
        out[name] = {"median_ms": 1e3 * float(np.median(ts)), "min_ms": 1e3 * float(np.min(ts)), "n": repeats}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train-steps", type=int, default=5, help="0 = skip the training measurement")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--param", choices=("energy", "plain"), default="energy")
    ap.add_argument("--conditional", action="store_true")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--ort", nargs="*", default=[], help="bundle manifests / .onnx files to time")
    ap.add_argument("--threads", type=int, default=1, help="torch and onnxruntime intra-op threads")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--sampler", nargs="+", metavar="MODEL", help="STM [DYM]: time the reference sampler")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    res = {"torch_threads": a.threads}
    if a.train_steps > 0:
        res["training"] = bench_training(a.param, a.conditional, a.train_steps, a.batch, a.device)
    res["ort"] = [bench_ort(b, repeats=a.repeats, threads=a.threads) for b in a.ort]
    if a.sampler:
        res["sampler"] = bench_sampler(a.sampler[0], a.sampler[1] if len(a.sampler) > 1 else None,
                                       repeats=min(a.repeats, 10), threads=a.threads)
    print(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
