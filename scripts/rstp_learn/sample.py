"""Reference sampler: 8-step DDIM with inpainting and diffusion composition (the paper's pipeline).

    python -m rstp_learn.sample --input problem.npz|problem.json --out result.npz|result.json \
        --base MODEL [--term-model MODEL ...] [--rule shared|per_model|sum] [--steps 8]
        [--weights ema|model] [--threads 1] [--trace] [--seed S --num N]

MODEL: a run folder or checkpoints/step_*.pt (eager PyTorch, autograd eps), or an exported bundle
(<name>.manifest.json or <name>.onnx, run in onnxruntime). The same path given twice is one model
(its calls are batched together, e.g. a conditional model as its own unconditional base).
--term-model: one model for every obstacle, or one per obstacle (in order).

Input (npz arrays or JSON keys; metres, world frame):
    x_T        [N, 4, L] initial noise in the normalised space (or pass --seed and --num to draw it
               with torch.randn(N, 4, L, generator=torch.Generator().manual_seed(seed)))
    start      [4] x, y, cos, sin | [3] x, y, yaw | [N, 4] | [N, 3]       (inpainted at index 0)
    goal       same                                                      (inpainted at index L-1)
    obstacles  [K, 2, L] centre trajectories O_i of the moving obstacles (optional)
    weights    [K] nu_i (optional, default 1)
    base_weight  scalar, only for --rule sum (default 1)
Output:
    tau_n [N, 4, L] (normalised), tau [N, 4, L] (metres; x, y de-normalised, cos/sin as sampled),
    yaw [N, L] = atan2(sin, cos), x_T, timesteps; with --trace also trace_n [steps + 1, N, 4, L]
    (x after inpainting x_T, then after each step). JSON output has the same keys as nested lists.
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

from rstp_learn.compose import RULES, Term, TorchEps
from rstp_learn.config import Normalisation
from rstp_learn.data import denormalise_positions, normalise_positions, normalise_state
from rstp_learn.ddim import DEFAULT_ANCHOR, ddim_sample
from rstp_learn.schedule import Schedule


class LoadedModel:
    def __init__(self, eps, conditional: bool, norm: Normalisation, T: int, horizon: int, source: str,
                 backend: str):
        self.eps = eps
        self.conditional = conditional
        self.norm = norm
        self.T = T
        self.horizon = horizon
        self.source = source
        self.backend = backend


def load_model(path: str, weights: str = "ema", threads: int = 1, device: str = "cpu") -> LoadedModel:
    p = Path(path)
    is_bundle = p.suffix == ".onnx" or p.name.endswith(".manifest.json") or (
        p.is_dir() and any(p.glob("*.manifest.json")) and not (p / "checkpoints").is_dir())
    if is_bundle:
        from rstp_learn.ort_model import OnnxEps
        m = OnnxEps(p, threads=threads)
        man = m.manifest
        return LoadedModel(m, m.conditional, Normalisation.from_dict(man["normalisation"]),
                           int(man["schedule"]["T"]), m.horizon, str(p), "onnxruntime")
    from rstp_learn.train import load_checkpoint, model_from_checkpoint
    ck = load_checkpoint(p, map_location="cpu")
    model, run = model_from_checkpoint(ck, weights)
    model = model.to(device)
    return LoadedModel(TorchEps(model, torch.device(device)), model.conditional, run.normalisation, run.T,
                       model.cfg.horizon, ck["path"], f"torch ({weights})")


def _read_input(path: str) -> dict:
    p = Path(path)
    if p.suffix == ".npz":
        with np.load(p) as z:
            return {k: z[k] for k in z.files}
    with open(p) as f:
        d = json.load(f)
    return {k: np.asarray(v) if isinstance(v, list) else v for k, v in d.items()}


def _write_output(path: str, res: dict) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.suffix == ".npz":
        np.savez(p, **{k: v for k, v in res.items() if isinstance(v, np.ndarray)},
                 meta=np.array(json.dumps(res.get("meta", {}))))
    else:
        with open(p, "w") as f:
            json.dump({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in res.items()}, f)


def run_sampler(base: LoadedModel | None, term_models: list, problem: dict, rule: str = "shared",
                steps: int = 8, trace: bool = False, chunk: int | None = None, progress: bool = False,
                anchor: float = DEFAULT_ANCHOR) -> dict:
    """problem: x_T [N,4,L] (normalised), start, goal (metres), obstacles [K,2,L] (metres), weights [K].

    chunk: denoise the N samples in batches of this size (each sample's result is independent of the
    others; per-sample starts/goals [N, .] are split with them), so hundreds of planning problems run
    in one process at the planner's batch size.
    """
    ref = base or term_models[0]
    norm, T, L = ref.norm, ref.T, ref.horizon
    for m in [base, *term_models]:
        if m is None:
            continue
        if m.norm.to_dict() != norm.to_dict() or m.T != T or m.horizon != L:
            raise ValueError(f"{m.source}: normalisation / T / horizon differ from {ref.source}")
    x_T = torch.as_tensor(np.asarray(problem["x_T"], dtype=np.float32))
    if x_T.dim() != 3 or x_T.shape[1:] != (4, L):
        raise ValueError(f"x_T must be [N, 4, {L}], got {tuple(x_T.shape)}")
    start = torch.as_tensor(normalise_state(problem["start"], norm), dtype=torch.float32)
    goal = torch.as_tensor(normalise_state(problem["goal"], norm), dtype=torch.float32)
    obstacles = problem.get("obstacles")
    obstacles = np.zeros((0, 2, L)) if obstacles is None else np.asarray(obstacles, dtype=np.float64)
    if obstacles.ndim == 2:
        obstacles = obstacles[None]
    k = obstacles.shape[0]
    if obstacles.shape[1:] != (2, L):
        raise ValueError(f"obstacles must be [K, 2, {L}], got {obstacles.shape}")
    weights = problem.get("weights")
    weights = np.ones(k) if weights is None else np.atleast_1d(np.asarray(weights, dtype=np.float64))
    if weights.shape != (k,):
        raise ValueError(f"weights must have one value per obstacle ({k}), got {weights.shape}")
    if k and not term_models:
        raise ValueError("obstacles given but no --term-model")
    if k and len(term_models) not in (1, k):
        raise ValueError(f"{len(term_models)} term models for {k} obstacles (give 1 or {k})")
    obs_n = normalise_positions(obstacles, norm).astype(np.float32)
    terms = []
    for i in range(k):
        m = term_models[i] if len(term_models) == k else term_models[0]
        if not m.conditional:
            raise ValueError(f"{m.source}: a term model must be obstacle-conditioned")
        terms.append(Term(m.eps, torch.from_numpy(obs_n[i]), float(weights[i])))
    sched = Schedule(T)
    n = x_T.shape[0]
    chunk = n if not chunk or chunk >= n else chunk
    xs, trs = [], []
    bounds = range(0, n, chunk)
    if progress:
        from tqdm import tqdm
        bounds = tqdm(bounds, desc="sampling", unit="batch")
    for a in bounds:
        b = min(a + chunk, n)
        s_c = start[a:b] if start.dim() == 2 else start
        g_c = goal[a:b] if goal.dim() == 2 else goal
        out = ddim_sample(base.eps if base else None, terms, x_T[a:b], s_c, g_c, sched, steps=steps, rule=rule,
                          base_weight=float(problem.get("base_weight", 1.0)), return_trace=trace, anchor=anchor)
        x_c, tr_c = out if trace else (out, None)
        xs.append(x_c)
        if tr_c is not None:
            trs.append(torch.stack(tr_c))
    x = torch.cat(xs)
    tr = list(torch.cat(trs, dim=1)) if trs else None
    tau_n = x.numpy()
    tau = denormalise_positions(tau_n.astype(np.float64), norm).astype(np.float32)
    res = {
        "tau_n": tau_n,
        "tau": tau,
        "yaw": np.arctan2(tau[:, 3], tau[:, 2]).astype(np.float32),
        "x_T": x_T.numpy(),
        "timesteps": np.asarray([c.t for c in sched.ddim_coefficients(steps)], dtype=np.int64),
        "meta": {"rule": rule, "steps": steps, "anchor": anchor, "base": base.source if base else None,
                 "terms": [m.source for m in term_models], "weights": weights.tolist(),
                 "backend": (base or term_models[0]).backend},
    }
    if tr is not None:
        res["trace_n"] = torch.stack(tr).numpy()
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="RSTP reference sampler (DDIM + inpainting + composition).")
    ap.add_argument("--input", required=True, help="problem .npz or .json")
    ap.add_argument("--out", required=True, help="result .npz or .json")
    ap.add_argument("--base", help="unconditional base model (StM, or a conditional model used with mask 0)")
    ap.add_argument("--term-model", action="append", default=[], help="obstacle-conditioned model(s)")
    ap.add_argument("--rule", choices=RULES, default="shared")
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--weights", choices=("ema", "model"), default="ema", help="checkpoint weights")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", help="torch device for checkpoints")
    ap.add_argument("--trace", action="store_true", help="also write every intermediate x")
    ap.add_argument("--seed", type=int, help="draw x_T with this seed instead of reading it")
    ap.add_argument("--num", type=int, default=8, help="with --seed: number of samples")
    ap.add_argument("--chunk", type=int, help="denoise in batches of this many samples (default: all at once)")
    ap.add_argument("--progress", action="store_true", help="progress bar over the batches")
    ap.add_argument("--anchor", type=float, default=DEFAULT_ANCHOR,
                    help=f"x0 anchoring ramp in states (default {DEFAULT_ANCHOR:g}, as the Rust sampler; "
                         "0 = the paper's sampler: inpainting only)")
    a = ap.parse_args(argv)
    if a.anchor < 0:
        ap.error("--anchor must be >= 0")
    torch.set_num_threads(a.threads)
    if a.base is None and a.rule != "sum":
        ap.error(f"--rule {a.rule} needs --base")
    cache: dict = {}

    def get(path):
        key = str(Path(path).resolve())
        if key not in cache:
            cache[key] = load_model(path, a.weights, a.threads, a.device)
        return cache[key]

    base = get(a.base) if a.base else None
    terms = [get(p) for p in a.term_model]
    problem = _read_input(a.input)
    if a.seed is not None:
        L = (base or terms[0]).horizon
        problem["x_T"] = torch.randn((a.num, 4, L), generator=torch.Generator().manual_seed(a.seed)).numpy()
    elif "x_T" not in problem:
        ap.error("the input has no x_T (or pass --seed)")
    res = run_sampler(base, terms, problem, a.rule, a.steps, a.trace, a.chunk, a.progress, a.anchor)
    _write_output(a.out, res)
    print(f"{a.out}: {res['tau'].shape[0]} trajectories, rule {a.rule}, {a.steps} DDIM steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
