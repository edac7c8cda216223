"""eps without autograd: the hand-written vector-Jacobian product J_f^T f.

The embedding (time MLP, ViT over the obstacle, the detached start/goal) does not depend on tau, so only the U-Net is
differentiated: Conv1d -> conv_transpose1d with the same weight (stride / padding / output_padding
chosen to give the input length back), the downsample (stride 2) likewise, ConvTranspose1d (the
upsample) -> conv1d, GroupNorm -> rstd (g - mean g - xhat mean(g xhat)) with g = gamma * dy,
SiLU -> s (1 + n (1 - s)), concatenation -> channel split, the embedding addition -> nothing; the
relative obstacle channels (model.cond_input) -> RSTPModel.tau_grad.

EpsModule(model)(tau, time, cond, mask) is a plain forward graph, exported to ONNX by export.py.
"""
from __future__ import annotations

import torch
import torch.nn as nn

from rstp_learn.model import RSTPModel


class EpsModule(nn.Module):
    """eps(tau, time, cond, mask) as a forward-only module (energy: J_f^T f by hand; plain: f)."""

    def __init__(self, model: RSTPModel):
        super().__init__()
        self.model = model

    def forward(self, tau, time, cond, mask):
        m = self.model
        emb = m.embed(time, cond, mask, tau)
        x = m.unet_input(tau, cond, mask)
        if not m.is_energy:
            return m.unet(x, emb)
        f, cache = m.unet.forward_cached(x, emb)
        return m.tau_grad(m.unet.backward(f, cache), mask)


@torch.no_grad()
def eps_vjp(model: RSTPModel, tau, time, cond, mask):
    return EpsModule(model)(tau, time, cond, mask)
