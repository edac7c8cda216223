"""Loads an exported model bundle (<name>.onnx + <name>.manifest.json) in onnxruntime.

The loader refuses, with a BundleError that says what is wrong:
  - a manifest that is not an rstp model bundle, or lacks fields;
  - a missing .onnx file, or one whose sha256 differs from the manifest's (corrupt / replaced file);
  - a file onnxruntime cannot load;
  - inputs / outputs whose names, element types or ranks differ from the manifest, or from the one
    interface every model has: tau [B,4,L] f32, time [B] i64, cond [B,2,L] f32, mask [B] f32 -> eps [B,4,L] f32.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from rstp_learn.data import sha256_file

BUNDLE_FORMAT = "rstp-model-bundle/1"
INTERFACE_INPUTS = [("tau", "float32", 3), ("time", "int64", 1), ("cond", "float32", 3), ("mask", "float32", 1)]
INTERFACE_OUTPUTS = [("eps", "float32", 3)]
_ORT_TYPES = {"tensor(float)": "float32", "tensor(int64)": "int64", "tensor(double)": "float64",
              "tensor(int32)": "int32", "tensor(float16)": "float16"}


class BundleError(RuntimeError):
    pass


def manifest_path_for(path: str | Path) -> Path:
    p = Path(path)
    if p.suffix == ".onnx":
        return p.with_name(p.stem + ".manifest.json")
    if p.is_dir():
        found = sorted(p.glob("*.manifest.json"))
        if len(found) != 1:
            raise BundleError(f"{p}: expected exactly one *.manifest.json, found {len(found)}")
        return found[0]
    return p


def read_manifest(path: str | Path) -> tuple[dict, Path]:
    mp = manifest_path_for(path)
    if not mp.exists():
        raise BundleError(f"{mp}: manifest not found")
    try:
        with open(mp) as f:
            man = json.load(f)
    except json.JSONDecodeError as e:
        raise BundleError(f"{mp}: not valid JSON ({e})") from None
    if not isinstance(man, dict) or man.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{mp}: not an rstp model bundle manifest (format != {BUNDLE_FORMAT!r})")
    for key in ("name", "kind", "onnx_file", "onnx_sha256", "inputs", "outputs", "horizon", "normalisation",
                "schedule"):
        if key not in man:
            raise BundleError(f"{mp}: manifest lacks {key!r}")
    return man, mp


class OnnxEps:
    """eps(tau, time, cond, mask) of an exported bundle, in onnxruntime (CPU unless providers say)."""

    def __init__(self, path: str | Path, threads: int = 1, providers=None):
        import onnxruntime as ort

        self.manifest, self.manifest_path = read_manifest(path)
        man = self.manifest
        onnx_path = self.manifest_path.parent / man["onnx_file"]
        if not onnx_path.exists():
            raise BundleError(f"{onnx_path}: ONNX file named by {self.manifest_path.name} is missing")
        sha = sha256_file(onnx_path)
        if sha != man["onnx_sha256"]:
            raise BundleError(f"{onnx_path}: sha256 {sha} differs from the manifest's {man['onnx_sha256']}; "
                              "the file is corrupt or belongs to another export")
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(str(onnx_path), so,
                                                providers=providers or ["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            raise BundleError(f"{onnx_path}: onnxruntime cannot load it: {e}") from None
        self._check_io(onnx_path)
        self.onnx_path = onnx_path
        self.name = man["name"]
        self.kind = man["kind"]
        self.conditional = bool(man.get("conditional", man["kind"] == "obstacle-conditioned"))
        self.horizon = int(man["horizon"])

    def _check_io(self, onnx_path: Path) -> None:
        man = self.manifest
        got_in = [(i.name, _ORT_TYPES.get(i.type, i.type), len(i.shape)) for i in self.session.get_inputs()]
        got_out = [(o.name, _ORT_TYPES.get(o.type, o.type), len(o.shape)) for o in self.session.get_outputs()]
        want_in = [(d["name"], d["dtype"], len(d["shape"])) for d in man["inputs"]]
        want_out = [(d["name"], d["dtype"], len(d["shape"])) for d in man["outputs"]]
        for what, got, want in (("inputs", got_in, want_in), ("outputs", got_out, want_out)):
            if got != want:
                raise BundleError(f"{onnx_path}: graph {what} {got} differ from the manifest's {want}")
        if want_in != INTERFACE_INPUTS or want_out != INTERFACE_OUTPUTS:
            raise BundleError(f"{self.manifest_path}: inputs {want_in} -> outputs {want_out} are not the "
                              f"model interface {INTERFACE_INPUTS} -> {INTERFACE_OUTPUTS}")
        length = int(man["horizon"])
        for i, d in zip(self.session.get_inputs(), man["inputs"]):
            static = [v for v in i.shape[1:]]
            if static != list(d["shape"][1:]):
                raise BundleError(f"{onnx_path}: input {i.name} has shape {i.shape}, manifest says {d['shape']}")
        if man["inputs"][0]["shape"][-1] != length:
            raise BundleError(f"{self.manifest_path}: tau length {man['inputs'][0]['shape'][-1]} != horizon {length}")

    def run_numpy(self, tau, time, cond, mask) -> np.ndarray:
        feeds = {
            "tau": np.ascontiguousarray(tau, dtype=np.float32),
            "time": np.ascontiguousarray(time, dtype=np.int64),
            "cond": np.ascontiguousarray(cond, dtype=np.float32),
            "mask": np.ascontiguousarray(mask, dtype=np.float32),
        }
        return self.session.run(["eps"], feeds)[0]

    def __call__(self, tau, time, cond, mask) -> torch.Tensor:
        out = self.run_numpy(tau.detach().cpu().numpy(), time.detach().cpu().numpy(),
                             cond.detach().cpu().numpy(), mask.detach().cpu().numpy())
        return torch.from_numpy(out)
