"""Training CLI.

    python -m rstp_learn.train --config scripts/rstp_learn/configs/stm.json [--resume] [--seed N]
        [--steps N] [--data DIR ...] [--out DIR] [--device cpu|cuda] [--no-progress]
(from the repository root, with rstp_learn installed in .venv by scripts/install-deps.sh, or
`python scripts/rstp_learn/train.py ...`).

Run folder (config "out", default out/runs/<name>):
    config.json                  the resolved configuration
    checkpoints/step_XXXXXXX.pt  model, EMA, optimizer, step, RNG states, loss log (the newest
                                 `keep_checkpoints` are kept)
    losses.json                  [[step, mean loss of the last log_every steps], ...] and metadata
    loss.png                     the loss curve (written at every checkpoint)

Recipe: Adam lr 2e-4, batch 64, eps-prediction MSE with weight 0 at the inpainted first and last
states, condition dropout 0.2 (conditional models), EMA 0.995 updated every step from `ema_start`
on (a copy of the model before); optionally (`train.cooldown_steps`, `--cooldown`) the lr decays
linearly to `train.cooldown_lr` over the run's last steps; optionally (`train.cond_lr_scale`,
`--cond-lr-scale`) the parameters that read the obstacle (the ViT, and the U-Net input layer of the
relative input) step at a multiple of the lr, e.g. when a warm start adds them. Every random draw of the loop comes from one CPU torch.Generator
seeded with the seed, saved in the checkpoint: a resumed run is bit-exact on CPU.
"""
from __future__ import annotations

import sys
from pathlib import Path

if __name__ == "__main__" and not __package__:  # `python scripts/rstp_learn/train.py`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import argparse
import copy
import json
import random
import re
import subprocess
import time
import warnings

import numpy as np
import torch

from rstp_learn.config import RunConfig, TrainConfig, load_run_config
from rstp_learn.data import load_demos, normalised_tensors
from rstp_learn.losses import diffusion_loss, loss_weights, obstacle_loss_weights, sample_training_batch
from rstp_learn.model import RSTPModel, count_parameters
from rstp_learn.schedule import Schedule

CKPT_FORMAT = "rstp-learn-checkpoint/1"
_CKPT_RE = re.compile(r"step_(\d+)\.pt$")


def git_commit() -> str | None:
    try:
        root = Path(__file__).resolve().parents[2]
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
    except Exception:
        return None


def pick_device(name: str | None = None) -> torch.device:
    if name:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def build_model(run: RunConfig, seed: int) -> RSTPModel:
    torch.manual_seed(seed)
    return RSTPModel(copy.deepcopy(run.model))


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    d = Path(run_dir) / "checkpoints"
    if not d.is_dir():
        return []
    out = []
    for p in d.iterdir():
        m = _CKPT_RE.search(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    cks = list_checkpoints(run_dir)
    return cks[-1][1] if cks else None


def load_checkpoint(path: str | Path, map_location="cpu") -> dict:
    path = Path(path)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise FileNotFoundError(f"{path}: no checkpoints/step_*.pt")
        path = found
    ck = torch.load(path, map_location=map_location, weights_only=False)
    if not isinstance(ck, dict) or ck.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path}: not an rstp_learn checkpoint")
    ck["path"] = str(path)
    return ck


def model_from_checkpoint(ck: dict, weights: str = "ema") -> tuple[RSTPModel, RunConfig]:
    """Rebuilds the model of a checkpoint (weights 'ema' or 'model')."""
    run = RunConfig.from_dict(ck["config"])
    model = RSTPModel(copy.deepcopy(run.model))
    if weights not in ("ema", "model"):
        raise ValueError("weights must be 'ema' or 'model'")
    model.load_state_dict(ck[weights])
    return model.eval(), run


def _plot_losses(losses: list, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    if losses:
        s = [v[0] for v in losses]
        l_ = [v[1] for v in losses]
        ax.plot(s, l_, lw=0.8, label="loss (mean of log_every steps)")
        if len(l_) >= 20:
            k = max(len(l_) // 50, 5)
            sm = np.convolve(l_, np.ones(k) / k, mode="valid")
            ax.plot(s[k - 1:], sm, lw=1.5, label=f"moving mean ({k})")
        ax.set_yscale("log")
        ax.legend()
    ax.set_xlabel("step")
    ax.set_ylabel("eps MSE")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)


def widen_input_channels(source: dict, target: dict) -> dict:
    """source's tensors, where the target's same-named one only has more input channels (dim 1 of a
    convolution weight) zero-padded to its shape, so the widened network computes what the source
    did until the new channels' weights are trained."""
    out = dict(source)
    for k, v in source.items():
        t = target.get(k)
        if t is None or t.shape == v.shape or t.dim() != v.dim() or t.dim() < 2:
            continue
        if t.shape[0] == v.shape[0] and t.shape[2:] == v.shape[2:] and t.shape[1] > v.shape[1]:
            w = torch.zeros(t.shape, dtype=v.dtype, device=v.device)
            w[:, :v.shape[1]] = v
            out[k] = w
    return out


def make_optimizer(model: RSTPModel, tc: TrainConfig) -> tuple[torch.optim.Adam, list[float]]:
    """Adam over the model's parameters and each parameter group's lr multiplier. One group, or
    with `cond_lr_scale` != 1 two: the rest (x 1) and the parameters that read the obstacle
    (x cond_lr_scale). The groups follow from the config alone, so a resumed run's optimizer state
    fits."""
    cond = set(model.condition_parameter_names()) if tc.cond_lr_scale != 1.0 else set()
    if not cond:
        return torch.optim.Adam(model.parameters(), lr=tc.lr), [1.0]
    rest = [p for n, p in model.named_parameters() if n not in cond]
    own = [p for n, p in model.named_parameters() if n in cond]
    return (torch.optim.Adam([{"params": rest}, {"params": own}], lr=tc.lr), [1.0, tc.cond_lr_scale])


class Trainer:
    def __init__(self, run: RunConfig, device: torch.device | None = None, resume: bool = False,
                 progress: bool = True, init_from: str | None = None):
        self.run = run
        self.tc = run.train
        self.device = pick_device(None) if device is None else device
        self.progress = progress
        self.run_dir = Path(run.out)
        self.schedule = Schedule(run.T)
        self.loss_w = loss_weights(run.model.horizon, self.device, self.tc.start_weight, self.tc.start_weight_len)

        demos = load_demos(run.data, need_obstacle=run.model.conditional)
        if demos.tau.shape[-1] != run.model.horizon:
            raise ValueError(f"dataset horizon {demos.tau.shape[-1]} != model horizon {run.model.horizon}")
        self.demos = demos
        self.tau, self.cond = normalised_tensors(demos, run.normalisation, self.device)

        self.model = build_model(run, self.tc.seed).to(self.device)
        self.ema = copy.deepcopy(self.model).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        self.opt, self.lr_scales = make_optimizer(self.model, self.tc)
        self.gen = torch.Generator().manual_seed(self.tc.seed)
        self.step = 0
        self.losses: list = []
        self.pending: list = []
        self.resumed_from: str | None = None

        existing = latest_checkpoint(self.run_dir)
        if resume and existing is not None:
            self._restore(load_checkpoint(existing, map_location=self.device))
            self.resumed_from = str(existing)
        elif init_from is not None:
            self._init_from(load_checkpoint(init_from, map_location=self.device))
            self.resumed_from = f"{init_from} (weights only)"
        elif resume:
            print(f"[train] --resume: no checkpoint in {self.run_dir}, starting at step 0", file=sys.stderr)
        elif existing is not None:
            raise SystemExit(f"{self.run_dir} already has checkpoints (latest {existing.name}); "
                             "pass --resume to continue, or choose another --out")

    # ---- checkpoints --------------------------------------------------------------------------
    def _state(self) -> dict:
        rng = {
            "generator": self.gen.get_state(),
            "torch": torch.get_rng_state(),
            "numpy": np.random.get_state(),
            "python": random.getstate(),
        }
        if torch.cuda.is_available():
            rng["cuda"] = torch.cuda.get_rng_state_all()
        return {
            "format": CKPT_FORMAT,
            "step": self.step,
            "config": self.run.to_dict(),
            "model": self.model.state_dict(),
            "ema": self.ema.state_dict(),
            "optimizer": self.opt.state_dict(),
            "rng": rng,
            "losses": self.losses,
            "pending": self.pending,
            "data": {
                "paths": self.demos.paths,
                "count": self.demos.count,
                "manifest_sha256": self.demos.manifest_sha256,
            },
            "git_commit": git_commit(),
            "torch_version": torch.__version__,
        }

    def _restore(self, ck: dict) -> None:
        saved = RunConfig.from_dict(ck["config"])
        if saved.model.to_dict() != self.run.model.to_dict():
            raise SystemExit("the checkpoint's model config differs from the config given; "
                             f"checkpoint: {saved.model.to_dict()}")
        if ck["data"]["manifest_sha256"] != self.demos.manifest_sha256:
            warnings.warn("resuming on a dataset whose manifest differs from the checkpoint's")
        self.model.load_state_dict(ck["model"])
        self.ema.load_state_dict(ck["ema"])
        if len(ck["optimizer"]["param_groups"]) != len(self.opt.param_groups):
            raise SystemExit(f"the checkpoint's optimizer has {len(ck['optimizer']['param_groups'])} parameter "
                             f"groups, this config {len(self.opt.param_groups)}: resume with the checkpoint's "
                             f"train.cond_lr_scale ({saved.train.cond_lr_scale})")
        self.opt.load_state_dict(ck["optimizer"])
        self.step = int(ck["step"])
        self.losses = list(ck["losses"])
        self.pending = list(ck["pending"])
        rng = ck["rng"]
        self.gen.set_state(rng["generator"].cpu())
        torch.set_rng_state(rng["torch"].cpu())
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])
        if "cuda" in rng and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in rng["cuda"]])

    def _init_from(self, ck: dict) -> None:
        """Warm start from another run's weights (model and EMA) where the parameters match, e.g. a
        model that gains the endpoint embedding: its new layers keep their zero initialisation, so the
        network starts as the checkpoint's; likewise a model that gains input channels
        (model.cond_input): the new channels' weights start at zero (widen_input_channels). The
        optimizer starts fresh; the step count and the loss log continue from the checkpoint's (the
        manifest's training steps count every step)."""
        for name, target in (("model", self.model), ("ema", self.ema)):
            state = widen_input_channels(ck[name], target.state_dict())
            missing, unexpected = target.load_state_dict(state, strict=False)
            if unexpected:
                raise SystemExit(f"--init-from: the checkpoint has parameters this model lacks: {unexpected}")
            if target.cond_encoder is not None and any(k.startswith("cond_encoder.") for k in missing):
                # An unconditional checkpoint: the new obstacle encoder's output starts at zero, so
                # the conditioned network starts as the checkpoint's (its inner layers keep their
                # random initialisation, which the zero output layer's gradient still reaches).
                with torch.no_grad():
                    target.cond_encoder.proj.weight.zero_()
                    target.cond_encoder.proj.bias.zero_()
            if name == "model" and missing:
                print(f"[train] --init-from: new parameters (kept at their initialisation): {missing}",
                      file=sys.stderr)
        self.step = int(ck["step"])
        self.losses = list(ck["losses"])
        self.gen.manual_seed(self.tc.seed + self.step)

    def save_checkpoint(self) -> Path:
        d = self.run_dir / "checkpoints"
        d.mkdir(parents=True, exist_ok=True)
        path = d / f"step_{self.step:07d}.pt"
        tmp = path.with_suffix(".pt.tmp")
        torch.save(self._state(), tmp)
        tmp.replace(path)
        if self.tc.keep_checkpoints > 0:
            for _, old in list_checkpoints(self.run_dir)[:-self.tc.keep_checkpoints]:
                old.unlink()
        self._write_log()
        _plot_losses(self.losses, self.run_dir / "loss.png",
                     f"{self.run.name} ({self.run.kind}), step {self.step}")
        return path

    def _write_log(self) -> None:
        log = {
            "name": self.run.name,
            "kind": self.run.kind,
            "step": self.step,
            "log_every": self.tc.log_every,
            "batch_size": self.tc.batch_size,
            "losses": self.losses,
        }
        tmp = self.run_dir / "losses.json.tmp"
        with open(tmp, "w") as f:
            json.dump(log, f)
        tmp.replace(self.run_dir / "losses.json")

    # ---- the loop ---------------------------------------------------------------------------------
    def _ema_update(self) -> None:
        with torch.no_grad():
            if self.step < self.tc.ema_start:
                for pe, pm in zip(self.ema.parameters(), self.model.parameters()):
                    pe.copy_(pm)
            else:
                d = self.tc.ema_decay
                for pe, pm in zip(self.ema.parameters(), self.model.parameters()):
                    pe.mul_(d).add_(pm, alpha=1.0 - d)
            for be, bm in zip(self.ema.buffers(), self.model.buffers()):
                be.copy_(bm)

    def lr_at(self, step: int) -> float:
        """Adam's learning rate for the update that makes step `step + 1`: `lr`, and over the last
        `cooldown_steps` of the run's `steps` a linear decay to `cooldown_lr` (a function of the step
        alone, so a resumed run takes the same updates)."""
        tc = self.tc
        n = tc.cooldown_steps
        if n <= 0:
            return tc.lr
        f = min(max((step + 1 - (tc.steps - n)) / n, 0.0), 1.0)
        return tc.lr + (tc.cooldown_lr - tc.lr) * f

    def train_step(self) -> float:
        self.model.train()
        x0, cond, time_, noise, mask = sample_training_batch(
            self.tau, self.cond, self.tc.batch_size, self.run.T, self.run.cond_drop,
            self.run.model.conditional, self.gen)
        w = self.loss_w
        if self.model.conditional and self.tc.obstacle_weight != 1.0:
            w = w.unsqueeze(0) * obstacle_loss_weights(x0, cond, self.run.normalisation, self.tc.obstacle_weight,
                                                       self.tc.obstacle_sigma_m)
        loss = diffusion_loss(self.model, self.schedule, x0, cond, time_, noise, mask, create_graph=True,
                              weights=w)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        for g, scale in zip(self.opt.param_groups, self.lr_scales):
            g["lr"] = self.lr_at(self.step) * scale
        self.opt.step()
        self.step += 1
        self._ema_update()
        return float(loss.detach())

    def fit(self, steps: int | None = None) -> Path:
        total = self.tc.steps if steps is None else steps
        (self.run_dir).mkdir(parents=True, exist_ok=True)
        with open(self.run_dir / "config.json", "w") as f:
            json.dump(self.run.to_dict(), f, indent=2)
        if self.step == 0:
            print(f"[train] {self.run.name}: {self.run.kind}, {count_parameters(self.model)} parameters, "
                  f"{self.demos.count} demos, device {self.device}", file=sys.stderr)
        else:
            print(f"[train] resumed at step {self.step} from {self.resumed_from}", file=sys.stderr)
        bar = None
        if self.progress:
            from tqdm import tqdm
            bar = tqdm(total=total, initial=self.step, desc=self.run.name, dynamic_ncols=True)
        t0, s0 = time.time(), self.step
        smooth = None
        last_ckpt = None
        while self.step < total:
            loss = self.train_step()
            self.pending.append(loss)
            if len(self.pending) >= self.tc.log_every:
                self.losses.append([self.step, float(np.mean(self.pending))])
                self.pending = []
            smooth = loss if smooth is None else 0.98 * smooth + 0.02 * loss
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", avg=f"{smooth:.4f}")
            if self.step % self.tc.checkpoint_every == 0 or self.step == total:
                last_ckpt = self.save_checkpoint()
        if bar is not None:
            bar.close()
        dt = time.time() - t0
        if self.step > s0:
            print(f"[train] {self.step - s0} steps in {dt:.1f} s "
                  f"({(self.step - s0) * self.tc.batch_size / max(dt, 1e-9):.1f} samples/s)", file=sys.stderr)
        if last_ckpt is None:
            last_ckpt = latest_checkpoint(self.run_dir)
        return last_ckpt


def train(run: RunConfig, resume: bool = False, device: str | None = None, progress: bool = True,
          steps: int | None = None, init_from: str | None = None) -> Path:
    return Trainer(run, pick_device(device), resume=resume, progress=progress, init_from=init_from).fit(steps)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Train an RSTP diffusion model (StM / DyM / Diffuser).")
    ap.add_argument("--config", required=True, help="run configuration JSON (configs/*.json)")
    ap.add_argument("--resume", action="store_true", help="continue from the newest checkpoint of the run folder")
    ap.add_argument("--seed", type=int, help="override train.seed")
    ap.add_argument("--steps", type=int, help="override train.steps (total optimizer steps)")
    ap.add_argument("--data", nargs="+", help="override the dataset folder(s)")
    ap.add_argument("--out", help="override the run folder")
    ap.add_argument("--device", help="cpu, cuda, cuda:1 (default: cuda when available)")
    ap.add_argument("--checkpoint-every", type=int, help="override train.checkpoint_every")
    ap.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    ap.add_argument("--cooldown", type=int, help="override train.cooldown_steps: the last N steps of --steps "
                    "decay the lr linearly to train.cooldown_lr")
    ap.add_argument("--cooldown-lr", type=float, help="override train.cooldown_lr")
    ap.add_argument("--cond-lr-scale", type=float, help="override train.cond_lr_scale: lr multiplier of the "
                    "parameters that read the obstacle (resume with the value the run started with)")
    ap.add_argument("--init-from", help="warm start from this checkpoint's weights where they match (new "
                    "layers keep their initialisation, fresh optimizer); ignored when --resume finds a checkpoint")
    ap.add_argument("--threads", type=int,
                    help="torch CPU threads (on a shared, loaded CPU 1 is much faster than oversubscribing)")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    run = load_run_config(a.config)
    if a.seed is not None:
        run.train.seed = a.seed
    if a.steps is not None:
        run.train.steps = a.steps
    if a.data:
        run.data = a.data
    if a.out:
        run.out = a.out
    if a.checkpoint_every:
        run.train.checkpoint_every = a.checkpoint_every
    if a.cooldown is not None:
        run.train.cooldown_steps = a.cooldown
    if a.cooldown_lr is not None:
        run.train.cooldown_lr = a.cooldown_lr
    if a.cond_lr_scale is not None:
        run.train.cond_lr_scale = a.cond_lr_scale
    ck = train(run, resume=a.resume, device=a.device, progress=not a.no_progress, init_from=a.init_from)
    print(ck)
    return 0


if __name__ == "__main__":
    sys.exit(main())
