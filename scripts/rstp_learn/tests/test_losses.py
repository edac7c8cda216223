"""Training loss: the inpainted states do not count, per-state and per-sample weights."""
import numpy as np
import torch

from conftest import tiny_cfg
from rstp_learn.losses import diffusion_loss
from rstp_learn.model import RSTPModel
from rstp_learn.schedule import Schedule


class _Zero(torch.nn.Module):
    """A fake eps model returning a fixed pattern: errors at the inpainted indices must not count."""
    conditional = False

    def __init__(self, value):
        super().__init__()
        self.value = value

    def eps(self, tau, time, cond, mask, create_graph=False):
        return self.value.expand_as(tau)


def test_loss_ignores_the_inpainted_states():
    sched = Schedule(100)
    x0 = torch.zeros(2, 4, 16)
    noise = torch.randn(2, 4, 16)
    time = torch.tensor([3, 50])
    mask = torch.ones(2)
    pred = noise.clone()
    pred[:, :, 0] += 100.0
    pred[:, :, -1] -= 7.0

    class M:
        def eps(self, tau, time, cond, mask, create_graph=False):
            return pred

    assert diffusion_loss(M(), sched, x0, None, time, noise, mask).item() == 0.0
    pred[:, :, 5] += 1.0
    got = diffusion_loss(M(), sched, x0, None, time, noise, mask).item()
    assert abs(got - 8 / (2 * 4 * 14)) < 1e-7


def test_obstacle_loss_weights_emphasise_the_states_next_to_the_obstacle():
    from rstp_learn.config import Normalisation
    from rstp_learn.data import normalise_positions
    from rstp_learn.losses import obstacle_loss_weights
    norm = Normalisation()
    s = np.linspace(0.0, 3.0, 16)
    car = np.stack([s, 1.0 + 0 * s, 1 + 0 * s, 0 * s])[None]              # along y = 1 m
    box = np.stack([0 * s + 1.5, 1.0 + 0 * s])[None]                      # parked at (1.5, 1) m
    x0 = torch.from_numpy(normalise_positions(car, norm).astype(np.float32))
    cond = torch.from_numpy(normalise_positions(box, norm).astype(np.float32))
    w = obstacle_loss_weights(x0, cond, norm, weight=5.0, sigma_m=0.5)[0]
    d = np.abs(s - 1.5)
    assert torch.allclose(w, torch.from_numpy(1 + 4 * np.exp(-(d / 0.5) ** 2)).float(), atol=1e-4)
    assert w[0] < 1.001 and w.max() > 4.5


def test_per_sample_loss_weights_equal_the_shared_ones_when_rows_agree():
    from rstp_learn.losses import loss_weights
    torch.manual_seed(0)
    model = RSTPModel(tiny_cfg(conditional=True)).eval()
    sched = Schedule(100)
    x0 = torch.randn(3, 4, 16)
    args = (x0, torch.zeros(3, 2, 16), torch.tensor([5, 50, 90]), torch.randn(3, 4, 16), torch.ones(3))
    w = loss_weights(16)
    a = diffusion_loss(model, sched, *args, create_graph=False, weights=w)
    b = diffusion_loss(model, sched, *args, create_graph=False, weights=w.expand(3, 16))
    assert torch.allclose(a, b)
