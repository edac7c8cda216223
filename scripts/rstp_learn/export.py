"""ONNX export of eps(tau, time, cond, mask) with the energy gradient inside the graph.

    python -m rstp_learn.export --checkpoint out/runs/stm [--weights ema|model] --out models/stm [--name stm]
    python -m rstp_learn.export --config scripts/rstp_learn/configs/dym.json --random-init --out /tmp/dym
        (an untrained model of the right shape, for integration work before training)

Route: the hand-written VJP module (rstp_learn.vjp.EpsModule: J_f^T f written as forward ops: conv
backward = conv_transpose1d, GroupNorm backward formula, SiLU derivative, upsample backward = conv1d,
concatenation = split) exported with torch.onnx.export(dynamo=True), opset 18, dynamic batch "batch".
No autograd in the exported graph (exporting torch.autograd.grad directly breaks silently, see FACTS).

Every export is verified: onnxruntime on the written file against PyTorch autograd's eps
(torch.autograd.grad of 1/2 ||f||^2, or f for plain models) on random inputs at batch sizes 1, 8
and 24; a max abs error above --tolerance (1e-4) fails the export (files removed, exit 1).

Writes <out>/<name>.onnx and <out>/<name>.manifest.json (see README.md for the fields).
"""
from __future__ import annotations

import sys
from pathlib import Path

if __name__ == "__main__" and not __package__:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import contextlib
import datetime
import io
import json
import logging
import os
import subprocess
import warnings

import torch

from rstp_learn.config import Normalisation, load_run_config
from rstp_learn.data import sha256_file
from rstp_learn.model import RSTPModel, count_parameters
from rstp_learn.ort_model import BUNDLE_FORMAT, OnnxEps
from rstp_learn.schedule import Schedule
from rstp_learn.vjp import EpsModule

VERIFY_BATCHES = (1, 8, 24)
KIND_NAMES = {("energy", False): "unconditional", ("energy", True): "obstacle-conditioned",
              ("plain", False): "plain", ("plain", True): "plain-conditioned"}


def _git(*args) -> str | None:
    try:
        root = Path(__file__).resolve().parents[2]
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, check=True).stdout.strip()
    except Exception:
        return None


def _display_path(p: str) -> str:
    """Relative to the current directory when inside it, else absolute."""
    ap, cwd = os.path.abspath(p), os.getcwd()
    return os.path.relpath(ap, cwd) if ap.startswith(cwd + os.sep) else ap


def io_spec(model: RSTPModel) -> tuple[list, list]:
    length = model.cfg.horizon
    inputs = [
        {"name": "tau", "dtype": "float32", "shape": ["batch", model.cfg.state_dim, length],
         "doc": "noisy trajectory, normalised: rows x, y, cos(yaw), sin(yaw) of the rear axle"},
        {"name": "time", "dtype": "int64", "shape": ["batch"],
         "doc": "diffusion step index 0..T-1 (the DDIM timestep, not a time in seconds)"},
        {"name": "cond", "dtype": "float32", "shape": ["batch", model.cfg.cond_dim, length],
         "doc": "obstacle centre trajectory x, y, normalised like tau" +
                ("" if model.conditional else " (ignored by this unconditional model; pass zeros)")},
        {"name": "mask", "dtype": "float32", "shape": ["batch"],
         "doc": "1 = use cond, 0 = masked (the model's unconditional prediction)" +
                ("" if model.conditional else " (ignored by this unconditional model)")},
    ]
    outputs = [{"name": "eps", "dtype": "float32", "shape": ["batch", model.cfg.state_dim, length],
                "doc": "predicted noise = grad_tau 1/2 ||f||^2" if model.is_energy else "predicted noise = f"}]
    return inputs, outputs


def random_inputs(model: RSTPModel, batch: int, gen: torch.Generator, T: int = 100):
    length = model.cfg.horizon
    tau = torch.randn((batch, model.cfg.state_dim, length), generator=gen)
    time = torch.randint(0, T, (batch,), generator=gen)
    cond = torch.rand((batch, model.cfg.cond_dim, length), generator=gen) * 2 - 1
    mask = (torch.rand((batch,), generator=gen) < 0.7).to(torch.float32)
    if batch > 1:
        mask[0], mask[1] = 1.0, 0.0
    return tau, time, cond, mask


def export_onnx(model: RSTPModel, path: str | Path, opset: int = 18, quiet: bool = True) -> None:
    """Exports EpsModule(model) with a dynamic batch dimension."""
    model = model.eval()
    module = EpsModule(model).eval()
    gen = torch.Generator().manual_seed(0)
    args = random_inputs(model, 4, gen)
    batch = torch.export.Dim("batch", min=1, max=65536)
    dyn = {"tau": {0: batch}, "time": {0: batch}, "cond": {0: batch}, "mask": {0: batch}}
    logging.getLogger("torch.onnx").setLevel(logging.ERROR if quiet else logging.WARNING)
    sink = io.StringIO()
    ctx = contextlib.redirect_stdout(sink) if quiet else contextlib.nullcontext()
    with ctx, warnings.catch_warnings():
        if quiet:
            warnings.simplefilter("ignore")
        torch.onnx.export(module, args, str(path), dynamo=True, opset_version=opset,
                          input_names=["tau", "time", "cond", "mask"], output_names=["eps"],
                          dynamic_shapes=dyn, external_data=False, optimize=True, verbose=False)


def verify(model: RSTPModel, runner, batches=VERIFY_BATCHES, seed: int = 1234) -> dict:
    """Max abs error of `runner` (an OnnxEps) against PyTorch autograd's eps, per batch size."""
    gen = torch.Generator().manual_seed(seed)
    errs = {}
    scale = {}
    for b in batches:
        tau, time, cond, mask = random_inputs(model, b, gen)
        ref = model.eps(tau, time, cond, mask).detach()
        out = runner(tau, time, cond, mask)
        errs[str(b)] = float((out - ref).abs().max())
        scale[str(b)] = float(ref.abs().max())
    return {"max_abs_error": max(errs.values()), "per_batch": errs, "max_abs_reference": scale}


def build_manifest(model: RSTPModel, name: str, onnx_file: Path, opset: int, schedule: Schedule,
                   norm: Normalisation, training: dict, dataset: dict, verification: dict) -> dict:
    import onnx
    import onnxruntime

    inputs, outputs = io_spec(model)
    proto = onnx.load(str(onnx_file), load_external_data=False)
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "format": BUNDLE_FORMAT,
        "name": name,
        "kind": KIND_NAMES[(model.cfg.param, model.conditional)],
        "parameterization": model.cfg.param,
        "conditional": model.conditional,
        "onnx_file": onnx_file.name,
        "onnx_sha256": sha256_file(onnx_file),
        "opset": opset,
        "ir_version": int(proto.ir_version),
        "export_route": "hand-written VJP (rstp_learn.vjp.EpsModule) -> torch.onnx.export(dynamo=True)",
        "inputs": inputs,
        "outputs": outputs,
        "dynamic_dims": {"batch": "trajectories evaluated together, any size >= 1"},
        "horizon": model.cfg.horizon,
        "dt": 0.1,
        "state_layout": ["x", "y", "cos_yaw", "sin_yaw"],
        "state_doc": "rear-axle pose every dt; x, y normalised (see normalisation), cos/sin as they are; "
                     "arrays are channel-major [B, 4, L]",
        "cond_layout": ["x", "y"],
        "cond_doc": "centre of the moving box every dt, normalised like tau's x, y",
        "normalisation": norm.to_dict(),
        "schedule": schedule.to_manifest(8),
        "composition": {
            "paper (shared)": "eps = eps_u + sum_i nu_i (eps_i(O_i) - eps_u); eps_u = base model with mask 0",
            "per_model": "eps = eps_u + sum_i nu_i (eps_i(O_i) - eps_i(mask 0))",
            "sum": "eps = nu_base eps_u + sum_i nu_i eps_i(O_i)",
            "inpainting": "x[:, :, 0] = start and x[:, :, L-1] = goal on x_T and after every step",
        },
        "model_config": model.cfg.to_dict(),
        "parameters": count_parameters(model),
        "training": training,
        "dataset": dataset,
        "git_commit": _git("rev-parse", "HEAD"),
        "git_dirty": bool(status) if status is not None else None,
        "versions": {"torch": torch.__version__, "onnx": onnx.__version__,
                     "onnxruntime": onnxruntime.__version__},
        "verification": verification,
        "created_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }


def export_bundle(model: RSTPModel, out_dir: str | Path, name: str, schedule: Schedule | None = None,
                  norm: Normalisation | None = None, training: dict | None = None,
                  dataset: dict | None = None, opset: int = 18, tolerance: float = 1e-4,
                  batches=VERIFY_BATCHES) -> Path:
    """Exports, verifies (raises RuntimeError above `tolerance`) and writes the manifest; returns its path."""
    if opset < 18:
        raise ValueError("opset must be >= 18")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model = model.eval().cpu()
    schedule = schedule or Schedule(100)
    norm = norm or Normalisation()
    onnx_file = out_dir / f"{name}.onnx"
    man_file = out_dir / f"{name}.manifest.json"
    for p in (onnx_file, man_file):
        if p.exists():
            p.unlink()
    export_onnx(model, onnx_file, opset)
    manifest = build_manifest(model, name, onnx_file, opset, schedule, norm, training or {}, dataset or {},
                              {"status": "pending"})
    with open(man_file, "w") as f:
        json.dump(manifest, f, indent=1)
    try:
        runner = OnnxEps(man_file, threads=1)
        ver = verify(model, runner, batches)
    except Exception:
        onnx_file.unlink(missing_ok=True)
        man_file.unlink(missing_ok=True)
        raise
    ver.update({"batch_sizes": list(batches), "tolerance": tolerance,
                "reference": "PyTorch autograd eps (torch.autograd.grad of 1/2 ||f||^2; f for plain models) "
                             "vs onnxruntime CPU on random inputs", "passed": ver["max_abs_error"] <= tolerance})
    manifest["verification"] = ver
    if not ver["passed"]:
        onnx_file.unlink(missing_ok=True)
        man_file.unlink(missing_ok=True)
        raise RuntimeError(f"ONNX export of {name} does not match PyTorch: max abs error "
                           f"{ver['max_abs_error']:.3g} > {tolerance:g} ({ver['per_batch']})")
    with open(man_file, "w") as f:
        json.dump(manifest, f, indent=1)
    return man_file


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Export an RSTP model's eps to ONNX (+ manifest), verified in onnxruntime.")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="run folder (newest checkpoint) or a checkpoints/step_*.pt file")
    src.add_argument("--config", help="run configuration JSON; with --random-init exports an untrained model")
    ap.add_argument("--random-init", action="store_true", help="with --config: random weights (seed --seed)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--weights", choices=("ema", "model"), default="ema", help="checkpoint weights (default ema)")
    ap.add_argument("--out", required=True, help="output folder")
    ap.add_argument("--name", help="bundle name (default: the config's name)")
    ap.add_argument("--opset", type=int, default=18)
    ap.add_argument("--tolerance", type=float, default=1e-4)
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)

    if a.checkpoint:
        from rstp_learn.train import load_checkpoint, model_from_checkpoint
        ck = load_checkpoint(a.checkpoint)
        model, run = model_from_checkpoint(ck, a.weights)
        tc = ck["config"]["train"]
        training = {"steps": int(ck["step"]), "weights": a.weights, "checkpoint": _display_path(ck["path"]),
                    "config_name": run.name, "config_kind": run.kind, "seed": tc.get("seed"),
                    "batch_size": tc.get("batch_size"), "lr": tc.get("lr"), "ema_decay": tc.get("ema_decay"),
                    "cond_drop": run.cond_drop, "checkpoint_git_commit": ck.get("git_commit")}
        d = ck.get("data", {})
        shas = d.get("manifest_sha256", [])
        dataset = {"manifest_sha256": shas[0] if len(shas) == 1 else shas, "paths": d.get("paths"),
                   "count": d.get("count")}
    else:
        if not a.random_init:
            ap.error("--config needs --random-init (or give --checkpoint)")
        run = load_run_config(a.config)
        torch.manual_seed(a.seed)
        model = RSTPModel(run.model).eval()
        training = {"steps": 0, "weights": "random-init", "seed": a.seed, "config_name": run.name,
                    "config_kind": run.kind}
        dataset = {"manifest_sha256": None, "note": "untrained"}
    name = a.name or run.name
    try:
        man = export_bundle(model, a.out, name, Schedule(run.T), run.normalisation, training, dataset,
                            a.opset, a.tolerance)
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    with open(man) as f:
        v = json.load(f)["verification"]
    print(f"{man}: max abs error vs PyTorch {v['max_abs_error']:.3g} at batch sizes {v['batch_sizes']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
