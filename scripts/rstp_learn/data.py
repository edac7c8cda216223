"""Datasets written by `rstp-server datagen` and their normalisation.

A dataset folder holds `manifest.json` (format "rstp-demonstrations/1") and the npz it names
(`file`, default demos.npz):
    tau       float16 [N, 4, L]  x, y (m), cos yaw, sin yaw of the rear axle every dt
    obstacle  float16 [N, 2, L]  (dynamic mode) the moving box's centre x, y every dt
Normalisation (config.Normalisation): x, y (and the obstacle's x, y) map linearly from the scene
bounds to [-1, 1]; cos and sin stay as they are.
"""
from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from rstp_learn.config import Normalisation


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ---- normalisation (numpy or torch; float64 constants) ---------------------------------------------

def _affine(norm: Normalisation):
    (x0, x1), (y0, y1) = norm.x, norm.y
    return (x0, 2.0 / (x1 - x0)), (y0, 2.0 / (y1 - y0))


def normalise_positions(p, norm: Normalisation, axis: int = -2):
    """p[..., 0/1 along `axis`, ...] = x, y in metres -> [-1, 1]. Works for tau [.., 4, L] and O [.., 2, L]."""
    (xl, xs), (yl, ys) = _affine(norm)
    out = p.clone() if isinstance(p, torch.Tensor) else np.array(p, copy=True)
    sl = [slice(None)] * out.ndim
    sl[axis] = 0
    out[tuple(sl)] = (p[tuple(sl)] - xl) * xs - 1.0
    sl[axis] = 1
    out[tuple(sl)] = (p[tuple(sl)] - yl) * ys - 1.0
    return out


def denormalise_positions(p, norm: Normalisation, axis: int = -2):
    (x0, x1), (y0, y1) = norm.x, norm.y
    out = p.clone() if isinstance(p, torch.Tensor) else np.array(p, copy=True)
    sl = [slice(None)] * out.ndim
    sl[axis] = 0
    out[tuple(sl)] = (p[tuple(sl)] + 1.0) * ((x1 - x0) / 2.0) + x0
    sl[axis] = 1
    out[tuple(sl)] = (p[tuple(sl)] + 1.0) * ((y1 - y0) / 2.0) + y0
    return out


def normalise_state(s, norm: Normalisation):
    """A state [..., 4] = x, y, cos, sin (metres) -> normalised; or a pose [..., 3] = x, y, yaw."""
    s = np.asarray(s, dtype=np.float64)
    if s.shape[-1] == 3:
        s = np.concatenate([s[..., :2], np.cos(s[..., 2:3]), np.sin(s[..., 2:3])], axis=-1)
    if s.shape[-1] != 4:
        raise ValueError(f"a start/goal must be [x, y, cos, sin] or [x, y, yaw], got shape {s.shape}")
    return normalise_positions(s, norm, axis=-1)


# ---- datasets ------------------------------------------------------------------------------------

@dataclass
class Demos:
    tau: np.ndarray                 # float32 [N, 4, L], metres
    obstacle: np.ndarray | None     # float32 [N, 2, L], metres
    manifests: list                 # the parsed manifest.json files
    manifest_sha256: list           # sha256 of each manifest.json file
    paths: list

    @property
    def count(self) -> int:
        return int(self.tau.shape[0])


def _resolve(path: str | Path):
    p = Path(path)
    if p.is_dir():
        man = p / "manifest.json"
        if not man.exists():
            raise FileNotFoundError(f"{p}: no manifest.json (not a datagen output folder)")
        with open(man) as f:
            manifest = json.load(f)
        npz = p / manifest.get("file", "demos.npz")
        return man, manifest, npz
    if p.suffix == ".npz":
        man = p.with_name("manifest.json")
        manifest = None
        if man.exists():
            with open(man) as f:
                manifest = json.load(f)
            if manifest.get("file", p.name) != p.name:
                man, manifest = None, None
        else:
            man = None
        return man, manifest, p
    raise ValueError(f"{p}: expected a datagen folder or an .npz file")


def load_demos(paths, need_obstacle: bool = False, check_sha: bool = True, drop_truncated: bool = True) -> Demos:
    """Reads one or several datagen outputs (folders or .npz) and concatenates them.

    With `drop_truncated` (the default), demonstrations whose MPC run was longer than the horizon
    (`length` > L, so the horizon was cut before the goal) are left out: the sampler inpaints the
    goal at the last index, and a cut demonstration would teach the model to end elsewhere.
    """
    if isinstance(paths, (str, Path)):
        paths = [paths]
    if not paths:
        raise ValueError("no dataset given (config 'data')")
    taus, obs, mans, shas = [], [], [], []
    for path in paths:
        man_path, manifest, npz = _resolve(path)
        if not npz.exists():
            raise FileNotFoundError(f"{npz}: missing")
        if manifest is not None:
            fmt = manifest.get("format", "")
            if not fmt.startswith("rstp-demonstrations/"):
                raise ValueError(f"{man_path}: unknown dataset format {fmt!r}")
            if check_sha and "file_sha256" in manifest and sha256_file(npz) != manifest["file_sha256"]:
                raise ValueError(f"{npz}: sha256 differs from {man_path} (file_sha256); the dataset is "
                                 "corrupt or does not belong to this manifest")
        with np.load(npz) as z:
            if "tau" not in z:
                raise ValueError(f"{npz}: no 'tau' array")
            tau = z["tau"].astype(np.float32)
            o = z["obstacle"].astype(np.float32) if "obstacle" in z else None
            if drop_truncated and "length" in z:
                keep = z["length"] <= tau.shape[2]
                tau = tau[keep]
                o = o[keep] if o is not None else None
        if tau.ndim != 3 or tau.shape[1] != 4:
            raise ValueError(f"{npz}: tau has shape {tau.shape}, expected [N, 4, L]")
        if need_obstacle:
            if o is None:
                raise ValueError(f"{npz}: no 'obstacle' array; a conditional model needs a dynamic-mode dataset")
            if o.shape != (tau.shape[0], 2, tau.shape[2]):
                raise ValueError(f"{npz}: obstacle has shape {o.shape}, expected {(tau.shape[0], 2, tau.shape[2])}")
        taus.append(tau)
        obs.append(o)
        mans.append(manifest)
        shas.append(sha256_file(man_path) if man_path is not None else None)
    lengths = {t.shape[2] for t in taus}
    if len(lengths) != 1:
        raise ValueError(f"datasets with different horizons: {sorted(lengths)}")
    tau = np.concatenate(taus, 0)
    o = np.concatenate(obs, 0) if need_obstacle else None
    return Demos(tau=tau, obstacle=o, manifests=mans, manifest_sha256=shas, paths=[str(p) for p in paths])


def normalised_tensors(demos: Demos, norm: Normalisation, device=None, warn_outside: bool = True):
    """(tau_n [N,4,L], obstacle_n [N,2,L] or None) as float32 tensors on `device`."""
    tau_n = normalise_positions(demos.tau.astype(np.float64), norm).astype(np.float32)
    o_n = None
    if demos.obstacle is not None:
        o_n = normalise_positions(demos.obstacle.astype(np.float64), norm).astype(np.float32)
    if warn_outside:
        out = np.abs(tau_n[:, :2]).max() if tau_n.size else 0.0
        if out > 1.0 + 1e-3:
            warnings.warn(f"trajectories leave the normalisation bounds (max |p_n| = {out:.3f}); "
                          "x0 is clipped to [-1, 1] at sampling time")
    t = torch.from_numpy(tau_n).to(device)
    return t, (torch.from_numpy(o_n).to(device) if o_n is not None else None)


def write_demos(folder: str | Path, tau: np.ndarray, obstacle: np.ndarray | None = None,
                mode: str | None = None) -> Path:
    """Writes a datagen-like folder (for tests / synthetic data)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    arrays = {"tau": tau.astype(np.float16)}
    if obstacle is not None:
        arrays["obstacle"] = obstacle.astype(np.float16)
    npz = folder / "demos.npz"
    np.savez(npz, **arrays)
    manifest = {
        "format": "rstp-demonstrations/1",
        "file": "demos.npz",
        "file_sha256": sha256_file(npz),
        "mode": mode or ("dynamic" if obstacle is not None else "static"),
        "dt": 0.1,
        "horizon": int(tau.shape[-1]),
        "count": int(tau.shape[0]),
        "synthetic": True,
    }
    with open(folder / "manifest.json", "w") as f:
        json.dump(manifest, f, indent=2)
    return folder
