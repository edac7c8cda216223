"""The network of the paper's section III-A.

tau [B, 4, L] (x, y, cos, sin; normalised), time [B] int64 (diffusion step 0..T-1),
cond [B, 2, L] (obstacle centre, normalised), mask [B] float (1 = use cond, 0 = masked).

Embedding      e = MLP_time(sinusoidal(time)) + mask * ViT1D(cond)        (ViT only if conditional)
                   + MLP_ends(tau[:, :, 0], tau[:, :, L-1])                 (only if endpoint_embedding)
               MLP_ends = Linear(8, E) -> SiLU -> Linear(E, E), last layer zero-initialised. The start
               and goal are the inpainted columns, i.e. conditions like the obstacle: they enter the
               embedding detached, so eps over the free states 1..L-2 stays the gradient of an energy
               of those states (the inpainted columns' own eps is overwritten by inpainting anyway).
               Without it the U-Net sees the start only as one clean column among 127 noisy ones and
               learns late to leave from it (its samples open with a jump of metres; models/README.md).
               MLP_time = Linear(c0, E) -> SiLU -> Linear(E, E); sinusoidal dimension c0 = channels[0]
               = 16, E = time_emb_dim = 64.  Each residual block adds Linear_b(SiLU(e)) after its
               first Conv1dBlock.
Relative input (model.cond_input = "relative", conditional models): the U-Net reads
               x = cat(tau, mask * (tau[:, :2] - cond), mask) [B, 7, L], so that the car's offset
               from the obstacle at each time is an input feature of every state (the ViT's class
               token alone, one vector for the whole trajectory, barely moved the samples away from
               the box: models/training/README.md). eps = J_x^T f mapped back to tau (the offset
               channels add mask * their gradient to x and y).
U-Net f        Diffuser / potential-based-diffusion temporal U-Net, channels 4 -> 16 -> 64 -> 128:
               down:  per level ResBlock(c_in, c), ResBlock(c, c), Conv1d(c, c, 3, stride 2, pad 1)
                      (no downsample at the last level)
               mid:   ResBlock(128, 128) x 2
               up:    per level (reversed, all but the first) cat(x, skip) -> ResBlock(2c, c_in),
                      ResBlock(c_in, c_in), ConvTranspose1d(c_in, c_in, 4, stride 2, pad 1)
               final: Conv1dBlock(16, 16) -> Conv1d(16, 4, 1)
               Conv1dBlock = Conv1d(k=5, pad=2) -> GroupNorm(8) -> SiLU.
               (As in Diffuser, the skip of the first level is not used by the up path.)
Energy         E = 1/2 ||f||^2 per sample, eps = grad_tau E = J_f^T f (autograd; see vjp.py for the
               hand-written version used for export).  `plain` (the Diffuser baseline): eps = f.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from rstp_learn.config import ModelConfig


# ----------------------------------------------------------------------------------------------
# Building blocks. Each tau-dependent layer has `forward` (autograd path, used in training) and
# `forward_cached` / `backward` (the hand-written VJP path, see vjp.py).
# ----------------------------------------------------------------------------------------------

def _group_norm_fwd(a: torch.Tensor, norm: nn.GroupNorm):
    """GroupNorm written out: returns (y, xhat, rstd) with xhat [B,C,L] and rstd [B,G,1]."""
    c, length = a.shape[1], a.shape[2]
    g = norm.num_groups
    ag = a.reshape(-1, g, (c // g) * length)
    mu = ag.mean(dim=-1, keepdim=True)
    d = ag - mu
    var = (d * d).mean(dim=-1, keepdim=True)
    rstd = torch.rsqrt(var + norm.eps)
    xhat = (d * rstd).reshape(-1, c, length)
    y = xhat * norm.weight.view(1, c, 1) + norm.bias.view(1, c, 1)
    return y, xhat, rstd


def _group_norm_bwd(gy: torch.Tensor, xhat: torch.Tensor, rstd: torch.Tensor, norm: nn.GroupNorm):
    """dL/da of GroupNorm: rstd * (g - mean(g) - xhat * mean(g * xhat)), g = gy * gamma, per group."""
    c, length = gy.shape[1], gy.shape[2]
    grp = norm.num_groups
    g = (gy * norm.weight.view(1, c, 1)).reshape(-1, grp, (c // grp) * length)
    xh = xhat.reshape(-1, grp, (c // grp) * length)
    m1 = g.mean(dim=-1, keepdim=True)
    m2 = (g * xh).mean(dim=-1, keepdim=True)
    return (rstd * (g - m1 - xh * m2)).reshape(-1, c, length)


def conv1d_input_grad(g: torch.Tensor, conv: nn.Conv1d, in_len: int) -> torch.Tensor:
    """VJP of Conv1d w.r.t. its input: a transposed convolution with the same weight."""
    k = conv.kernel_size[0]
    s = conv.stride[0]
    p = conv.padding[0]
    d = conv.dilation[0]
    out_len = g.shape[-1]
    op = in_len - ((out_len - 1) * s - 2 * p + d * (k - 1) + 1)
    assert 0 <= op < max(s, d), (in_len, out_len, op)
    return F.conv_transpose1d(g, conv.weight, None, stride=s, padding=p, output_padding=op, dilation=d)


def conv_transpose1d_input_grad(g: torch.Tensor, convt: nn.ConvTranspose1d) -> torch.Tensor:
    """VJP of ConvTranspose1d w.r.t. its input: a convolution with the same weight."""
    assert convt.output_padding[0] == 0
    return F.conv1d(g, convt.weight, None, stride=convt.stride[0], padding=convt.padding[0],
                    dilation=convt.dilation[0])


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> SiLU."""

    def __init__(self, cin: int, cout: int, kernel_size: int, groups: int):
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, kernel_size, padding=kernel_size // 2)
        self.norm = nn.GroupNorm(groups, cout)

    def forward(self, x):
        return F.silu(self.norm(self.conv(x)))

    def forward_cached(self, x):
        a = self.conv(x)
        n, xhat, rstd = _group_norm_fwd(a, self.norm)
        s = torch.sigmoid(n)
        return n * s, (x.shape[-1], n, s, xhat, rstd)

    def backward(self, g, cache):
        in_len, n, s, xhat, rstd = cache
        gn = g * (s * (1.0 + n * (1.0 - s)))       # SiLU'(n) = s (1 + n (1 - s))
        ga = _group_norm_bwd(gn, xhat, rstd, self.norm)
        return conv1d_input_grad(ga, self.conv, in_len)


class ResidualTemporalBlock(nn.Module):
    """out = block1(block0(x) + Linear(SiLU(e))[..., None]) + residual(x)."""

    def __init__(self, cin: int, cout: int, emb_dim: int, kernel_size: int, groups: int):
        super().__init__()
        self.block0 = Conv1dBlock(cin, cout, kernel_size, groups)
        self.block1 = Conv1dBlock(cout, cout, kernel_size, groups)
        self.emb_proj = nn.Linear(emb_dim, cout)
        self.residual = nn.Conv1d(cin, cout, 1) if cin != cout else None

    def forward(self, x, e_act):
        h = self.block0(x) + self.emb_proj(e_act).unsqueeze(-1)
        out = self.block1(h)
        return out + (self.residual(x) if self.residual is not None else x)

    def forward_cached(self, x, e_act):
        h0, c0 = self.block0.forward_cached(x)
        h = h0 + self.emb_proj(e_act).unsqueeze(-1)
        out, c1 = self.block1.forward_cached(h)
        out = out + (self.residual(x) if self.residual is not None else x)
        return out, (x.shape[-1], c0, c1)

    def backward(self, g, cache):
        in_len, c0, c1 = cache
        gh = self.block1.backward(g, c1)
        gx = self.block0.backward(gh, c0)
        if self.residual is not None:
            return gx + conv1d_input_grad(g, self.residual, in_len)
        return gx + g


class SinusoidalEmbedding(nn.Module):
    """Diffuser's: [sin(time * w_i), cos(time * w_i)], w_i = exp(-ln(10000) i / (half - 1))."""

    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(torch.arange(half, dtype=torch.float32) * -(math.log(10000.0) / (half - 1)))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, time):
        arg = time.to(torch.float32).unsqueeze(-1) * self.freqs.unsqueeze(0)
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class EncoderLayer(nn.Module):
    """Pre-norm transformer encoder layer, hand-written (no fused MHA fast path)."""

    def __init__(self, width: int, heads: int, mlp_dim: int):
        super().__init__()
        self.heads = heads
        self.ln1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.ln2 = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, mlp_dim)
        self.fc2 = nn.Linear(mlp_dim, width)

    def forward(self, x):
        n, w = x.shape[1], x.shape[2]
        hd = w // self.heads
        qkv = self.qkv(self.ln1(x)).reshape(-1, n, 3, self.heads, hd).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]                       # [B, H, N, hd]
        att = torch.softmax(torch.matmul(q, k.transpose(-1, -2)) * (hd ** -0.5), dim=-1)
        o = torch.matmul(att, v).transpose(1, 2).reshape(-1, n, w)
        x = x + self.out(o)
        return x + self.fc2(F.gelu(self.fc1(self.ln2(x))))


class ViT1D(nn.Module):
    """1D Vision Transformer over the obstacle trajectory O [B, C, L]: patches of `patch` steps
    (C * patch values, time-major inside the patch: [x_0..x_7, y_0..y_7]) -> Linear(width), a learnable
    class token, learnable positional embedding, pre-norm encoder layers, LayerNorm, the class token's
    output -> Linear(out_dim)."""

    def __init__(self, cond_dim: int, horizon: int, patch: int, width: int, depth: int, heads: int,
                 mlp_ratio: int, out_dim: int):
        super().__init__()
        self.patch = patch
        self.n_patches = horizon // patch
        self.cond_dim = cond_dim
        self.patch_embed = nn.Linear(cond_dim * patch, width)
        self.cls_token = nn.Parameter(torch.randn(1, 1, width) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(1, self.n_patches + 1, width) * 0.02)
        self.layers = nn.ModuleList([EncoderLayer(width, heads, mlp_ratio * width) for _ in range(depth)])
        self.norm = nn.LayerNorm(width)
        self.proj = nn.Linear(width, out_dim)

    def forward(self, cond):
        c, n, p = self.cond_dim, self.n_patches, self.patch
        x = cond.reshape(-1, c, n, p).permute(0, 2, 1, 3).reshape(-1, n, c * p)
        x = self.patch_embed(x)
        cls = self.cls_token.expand(x.shape[0], -1, -1)
        x = torch.cat([cls, x], dim=1) + self.pos_embed
        for layer in self.layers:
            x = layer(x)
        return self.proj(self.norm(x[:, 0]))


class TemporalUnet(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        dims = [cfg.unet_in_channels, *cfg.channels]
        in_out = list(zip(dims[:-1], dims[1:]))
        k, g, e = cfg.kernel_size, cfg.groups, cfg.time_emb_dim
        self.n_levels = len(in_out)
        self.downs = nn.ModuleList()
        for i, (cin, cout) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.downs.append(nn.ModuleList([
                ResidualTemporalBlock(cin, cout, e, k, g),
                ResidualTemporalBlock(cout, cout, e, k, g),
                nn.Conv1d(cout, cout, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        mid = dims[-1]
        self.mid1 = ResidualTemporalBlock(mid, mid, e, k, g)
        self.mid2 = ResidualTemporalBlock(mid, mid, e, k, g)
        self.ups = nn.ModuleList()
        for cin, cout in reversed(in_out[1:]):
            self.ups.append(nn.ModuleList([
                ResidualTemporalBlock(cout * 2, cin, e, k, g),
                ResidualTemporalBlock(cin, cin, e, k, g),
                nn.ConvTranspose1d(cin, cin, 4, stride=2, padding=1),
            ]))
        c0 = cfg.channels[0]
        self.final_block = Conv1dBlock(c0, c0, k, g)
        self.final_conv = nn.Conv1d(c0, cfg.state_dim, 1)

    def forward(self, x, emb):
        e = F.silu(emb)
        hs = []
        for r1, r2, down in self.downs:
            x = r2(r1(x, e), e)
            hs.append(x)
            x = down(x)
        x = self.mid2(self.mid1(x, e), e)
        for r1, r2, up in self.ups:
            x = torch.cat([x, hs.pop()], dim=1)
            x = up(r2(r1(x, e), e))
        return self.final_conv(self.final_block(x))

    # ---- the hand-written VJP path ----------------------------------------------------------
    def forward_cached(self, x, emb):
        e = F.silu(emb)
        cache = {"down": [], "up": []}
        hs = []
        for r1, r2, down in self.downs:
            x, c1 = r1.forward_cached(x, e)
            x, c2 = r2.forward_cached(x, e)
            hs.append(x)
            cache["down"].append((c1, c2, x.shape[-1]))
            if isinstance(down, nn.Conv1d):
                x = down(x)
        x, cm1 = self.mid1.forward_cached(x, e)
        x, cm2 = self.mid2.forward_cached(x, e)
        cache["mid"] = (cm1, cm2)
        for r1, r2, up in self.ups:
            cx = x.shape[1]
            x = torch.cat([x, hs.pop()], dim=1)
            x, c1 = r1.forward_cached(x, e)
            x, c2 = r2.forward_cached(x, e)
            x = up(x)
            cache["up"].append((c1, c2, cx))
        x, cf = self.final_block.forward_cached(x)
        cache["final"] = (cf, x.shape[-1])
        return self.final_conv(x), cache

    def backward(self, g, cache):
        """J_f^T g for the f evaluated by forward_cached (g: cotangent [B, 4, L])."""
        cf, flen = cache["final"]
        g = conv1d_input_grad(g, self.final_conv, flen)
        g = self.final_block.backward(g, cf)
        skip_grad = {}
        n = self.n_levels
        for j in reversed(range(len(self.ups))):
            r1, r2, up = self.ups[j]
            c1, c2, cx = cache["up"][j]
            g = conv_transpose1d_input_grad(g, up)
            g = r1.backward(r2.backward(g, c2), c1)
            skip_grad[n - 1 - j] = g[:, cx:]           # ups[j] consumed the skip of level n-1-j
            g = g[:, :cx]
        cm1, cm2 = cache["mid"]
        g = self.mid1.backward(self.mid2.backward(g, cm2), cm1)
        for i in reversed(range(n)):
            r1, r2, down = self.downs[i]
            c1, c2, hlen = cache["down"][i]
            if isinstance(down, nn.Conv1d):
                g = conv1d_input_grad(g, down, hlen)
            if i in skip_grad:
                g = g + skip_grad[i]
            g = r1.backward(r2.backward(g, c2), c1)
        return g


class RSTPModel(nn.Module):
    """One interface for every model: eps(tau, time, cond, mask) -> [B, 4, L].

    Unconditional models take cond and mask and ignore them."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        c0, e = cfg.channels[0], cfg.time_emb_dim
        self.time_mlp = nn.Sequential(SinusoidalEmbedding(c0), nn.Linear(c0, e), nn.SiLU(), nn.Linear(e, e))
        self.cond_encoder = (
            ViT1D(cfg.cond_dim, cfg.horizon, cfg.vit_patch, cfg.vit_width, cfg.vit_depth, cfg.vit_heads,
                  cfg.vit_mlp_ratio, e)
            if cfg.conditional else None
        )
        self.endpoint_mlp = None
        if cfg.endpoint_embedding:
            self.endpoint_mlp = nn.Sequential(nn.Linear(2 * cfg.state_dim, e), nn.SiLU(), nn.Linear(e, e))
            nn.init.zeros_(self.endpoint_mlp[2].weight)
            nn.init.zeros_(self.endpoint_mlp[2].bias)
        self.unet = TemporalUnet(cfg)

    def condition_parameter_names(self) -> list[str]:
        """The parameters that read the obstacle condition: the obstacle encoder's, and with
        cond_input "relative" the U-Net input layers, whose input channels include the offset from
        the obstacle (their weights cover tau's channels too: a parameter is one tensor). Empty for
        an unconditional model. `train.cond_lr_scale` gives these their own learning rate."""
        if not self.conditional:
            return []
        names = [n for n, _ in self.named_parameters() if n.startswith("cond_encoder.")]
        if self.cfg.cond_input != "none":
            first = self.unet.downs[0][0]
            names += [f"unet.downs.0.0.{n}" for n, p in first.named_parameters()
                      if p.dim() == 3 and p.shape[1] > self.cfg.state_dim]
        return names

    @property
    def is_energy(self) -> bool:
        return self.cfg.param == "energy"

    @property
    def conditional(self) -> bool:
        return self.cfg.conditional

    def embed(self, time, cond, mask, tau=None):
        """The embedding e (constant in tau: the endpoints enter detached)."""
        emb = self.time_mlp(time)
        if self.cond_encoder is not None:
            emb = emb + mask.to(emb.dtype).unsqueeze(-1) * self.cond_encoder(cond)
        if self.endpoint_mlp is not None:
            if tau is None:
                raise ValueError("this model embeds the start and goal: embed() needs tau")
            ends = torch.cat([tau[:, :, 0], tau[:, :, -1]], dim=1).detach()
            emb = emb + self.endpoint_mlp(ends)
        return emb

    def unet_input(self, tau, cond, mask):
        """The U-Net's input: tau, or with cond_input "relative" cat(tau, m (tau_xy - O), m)."""
        if self.cfg.cond_input == "none":
            return tau
        m = mask.to(tau.dtype).view(-1, 1, 1)
        rel = m * (tau[:, :2] - cond.to(tau.dtype))
        return torch.cat([tau, rel, m.expand(-1, 1, tau.shape[-1])], dim=1)

    def tau_grad(self, g, mask):
        """Maps a cotangent of the U-Net input (unet_input) back to tau."""
        if self.cfg.cond_input == "none":
            return g
        s = self.cfg.state_dim
        m = mask.to(g.dtype).view(-1, 1, 1)
        return torch.cat([g[:, :2] + m * g[:, s:s + 2], g[:, 2:s]], dim=1)

    def f(self, tau, time, cond, mask):
        return self.unet(self.unet_input(tau, cond, mask), self.embed(time, cond, mask, tau))

    def energy(self, tau, time, cond, mask):
        f = self.f(tau, time, cond, mask)
        return 0.5 * (f * f).sum(dim=(1, 2))

    def eps(self, tau, time, cond, mask, create_graph: bool = False):
        if not self.is_energy:
            return self.f(tau, time, cond, mask)
        with torch.enable_grad():
            x = tau if tau.requires_grad else tau.detach().requires_grad_(True)
            energy = self.energy(x, time, cond, mask)
            (eps,) = torch.autograd.grad(energy.sum(), x, create_graph=create_graph)
        return eps

    def forward(self, tau, time, cond, mask):
        return self.eps(tau, time, cond, mask, create_graph=self.training)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
