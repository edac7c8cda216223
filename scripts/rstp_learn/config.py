"""Configuration: model shape, training recipe, data normalisation.

A run configuration is one JSON file (see configs/*.json):

{
  "name": "stm",
  "kind": "energy-unconditional" | "energy-conditional" | "plain",
  "data": "data/demos/static"            # a datagen folder (manifest.json + demos.npz), or a list of them
  "out":  "out/runs/stm",                # run folder: checkpoints, losses.json, loss.png
  "model":     { ModelConfig fields, all optional },
  "diffusion": { "T": 100, "cond_drop": 0.2 },
  "train":     { TrainConfig fields, all optional },
  "normalisation": { "x": [lo, hi], "y": [lo, hi] }
}
Relative paths are relative to the current directory (run from the repository root).
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

KINDS = ("energy-unconditional", "energy-conditional", "plain")

# Scene bounds of the lab map (scenes/ss.toml, the authors' rule from the start and goal stored in the
# CSV); the datagen manifest does not carry them.
DEFAULT_BOUNDS = {"x": [-1.4385, 5.01153], "y": [-1.49426, 5.85574]}


@dataclass
class ModelConfig:
    """Network shape. The defaults are the paper's model (U-Net channels 16/64/128, horizon 128)."""

    param: str = "energy"          # "energy": eps = grad_tau 1/2 ||f||^2 ; "plain": eps = f
    conditional: bool = False      # obstacle-conditioned (ViT over O [B,2,L]) or not
    horizon: int = 128
    state_dim: int = 4             # x, y, cos, sin
    cond_dim: int = 2              # obstacle centre x, y
    channels: list = field(default_factory=lambda: [16, 64, 128])
    kernel_size: int = 5
    groups: int = 8                # GroupNorm groups
    time_emb_dim: int = 64         # sinusoidal(channels[0]) -> Linear -> SiLU -> Linear(time_emb_dim)
    vit_patch: int = 8             # steps per patch
    vit_width: int = 64
    vit_depth: int = 2
    vit_heads: int = 4
    vit_mlp_ratio: int = 2
    endpoint_embedding: bool = False  # start and goal states (the inpainted columns) -> MLP -> + embedding
    # "relative" (conditional models): the U-Net also reads, per state, the car's offset from the
    # obstacle centre at that time, mask * (tau_xy - O), and the mask: 3 more input channels.
    cond_input: str = "none"

    @property
    def unet_in_channels(self) -> int:
        """Input channels of the U-Net: the state, plus offset x, y and mask with cond_input "relative"."""
        return self.state_dim + (3 if self.cond_input == "relative" else 0)

    def validate(self) -> None:
        if self.param not in ("energy", "plain"):
            raise ValueError(f"model.param must be 'energy' or 'plain', got {self.param!r}")
        n_down = len(self.channels) - 1
        if self.horizon % (2 ** n_down) != 0:
            raise ValueError(f"horizon {self.horizon} must be divisible by 2^{n_down}")
        for c in self.channels:
            if c % self.groups != 0:
                raise ValueError(f"channel count {c} not divisible by {self.groups} GroupNorm groups")
        if self.cond_input not in ("none", "relative"):
            raise ValueError(f"model.cond_input must be 'none' or 'relative', got {self.cond_input!r}")
        if self.cond_input != "none" and not self.conditional:
            raise ValueError("model.cond_input needs a conditional model")
        if self.conditional:
            if self.horizon % self.vit_patch != 0:
                raise ValueError("horizon must be divisible by vit_patch")
            if self.vit_width % self.vit_heads != 0:
                raise ValueError("vit_width must be divisible by vit_heads")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "ModelConfig":
        names = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown model config keys: {sorted(unknown)}")
        cfg = ModelConfig(**d)
        cfg.channels = list(cfg.channels)
        cfg.validate()
        return cfg


@dataclass
class TrainConfig:
    batch_size: int = 64
    steps: int = 200_000
    lr: float = 2e-4
    ema_decay: float = 0.995
    ema_start: int = 1000          # before this step the EMA is a copy of the model, then updated every step
    checkpoint_every: int = 5000
    log_every: int = 10            # losses.json gets the mean loss of every log_every steps
    keep_checkpoints: int = 3      # older step_*.pt files are deleted (0 = keep all)
    seed: int = 0
    start_weight: float = 1.0      # loss weight of the first state after the inpainted start (1 = plain)
    start_weight_len: float = 8.0  # ... decaying to 1 over this many states (losses.loss_weights)
    obstacle_weight: float = 1.0   # conditional models: loss weight of the states next to the obstacle
    obstacle_sigma_m: float = 0.8  # ... 1 + (w - 1) exp(-(d / sigma)^2), d = car-obstacle distance (m)
    cooldown_steps: int = 0        # the last N of `steps` decay the lr linearly to cooldown_lr (0 = constant lr)
    cooldown_lr: float = 2e-5
    cond_lr_scale: float = 1.0     # conditional models: lr multiplier of the parameters that read the obstacle
                                   # (RSTPModel.condition_parameter_names), e.g. when they are new in a warm start

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(TrainConfig)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown train config keys: {sorted(unknown)}")
        return TrainConfig(**d)


@dataclass
class Normalisation:
    """Positions map linearly from the scene bounds to [-1, 1]; cos, sin stay as they are.

    p_n = (p - lo) * (2 / (hi - lo)) - 1      p = (p_n + 1) * ((hi - lo) / 2) + lo
    (the same map for the obstacle centres).
    """

    x: tuple = (DEFAULT_BOUNDS["x"][0], DEFAULT_BOUNDS["x"][1])
    y: tuple = (DEFAULT_BOUNDS["y"][0], DEFAULT_BOUNDS["y"][1])

    def to_dict(self) -> dict:
        return {
            "x": [float(self.x[0]), float(self.x[1])],
            "y": [float(self.y[0]), float(self.y[1])],
            "formula": "p_n = (p - lo) * (2 / (hi - lo)) - 1 for x and y (also the obstacle centre); "
                       "cos, sin unchanged",
        }

    @staticmethod
    def from_dict(d: dict | None) -> "Normalisation":
        if not d:
            return Normalisation()
        return Normalisation(x=tuple(float(v) for v in d["x"]), y=tuple(float(v) for v in d["y"]))


def kind_to_model(kind: str, model: dict) -> ModelConfig:
    """Maps a run kind to the model flags (explicit model.param / model.conditional must agree)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    d = dict(model)
    want = {
        "energy-unconditional": ("energy", False),
        "energy-conditional": ("energy", True),
        "plain": ("plain", d.get("conditional", False)),
    }[kind]
    for key, val in zip(("param", "conditional"), want):
        if key in d and d[key] != val:
            raise ValueError(f"kind {kind!r} contradicts model.{key} = {d[key]!r}")
        d[key] = val
    return ModelConfig.from_dict(d)


@dataclass
class RunConfig:
    name: str
    kind: str
    data: list
    out: str
    model: ModelConfig
    train: TrainConfig
    T: int = 100
    cond_drop: float = 0.2
    normalisation: Normalisation = field(default_factory=Normalisation)
    raw: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "kind": self.kind,
            "data": list(self.data),
            "out": self.out,
            "model": self.model.to_dict(),
            "diffusion": {"T": self.T, "cond_drop": self.cond_drop},
            "train": dataclasses.asdict(self.train),
            "normalisation": {"x": list(self.normalisation.x), "y": list(self.normalisation.y)},
        }

    @staticmethod
    def from_dict(d: dict) -> "RunConfig":
        known = {"name", "kind", "data", "out", "model", "diffusion", "train", "normalisation", "comment"}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        kind = d["kind"]
        model = kind_to_model(kind, d.get("model", {}))
        diff = d.get("diffusion", {})
        unknown = set(diff) - {"T", "cond_drop"}
        if unknown:
            raise ValueError(f"unknown diffusion config keys: {sorted(unknown)}")
        data = d.get("data", [])
        if isinstance(data, str):
            data = [data]
        name = d.get("name", kind)
        return RunConfig(
            name=name,
            kind=kind,
            data=list(data),
            out=d.get("out", f"out/runs/{name}"),
            model=model,
            train=TrainConfig.from_dict(d.get("train", {})),
            T=int(diff.get("T", 100)),
            cond_drop=float(diff.get("cond_drop", 0.2)) if model.conditional else 0.0,
            normalisation=Normalisation.from_dict(d.get("normalisation")),
            raw=d,
        )


def load_run_config(path: str | Path) -> RunConfig:
    with open(path) as f:
        d: Any = json.load(f)
    return RunConfig.from_dict(d)
