"""Training: the loss goes down, checkpoints resume bit-exactly, the CLI writes its files."""
import json

import pytest
import torch

from conftest import TINY, tiny_run
from rstp_learn.losses import diffusion_loss
from rstp_learn.train import Trainer, latest_checkpoint, load_checkpoint, main, model_from_checkpoint


def _fixed_batch_loss(trainer, n=64, seed=123):
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, trainer.tau.shape[0], (n,), generator=g)
    time = torch.randint(0, 100, (n,), generator=g)
    noise = torch.randn((n, *trainer.tau.shape[1:]), generator=g)
    cond = trainer.cond[idx] if trainer.cond is not None else torch.zeros(n, 2, trainer.tau.shape[-1])
    model = trainer.model.eval()
    loss = diffusion_loss(model, trainer.schedule, trainer.tau[idx], cond, time, noise, torch.ones(n),
                          create_graph=False)
    return float(loss.detach())


@pytest.mark.parametrize("kind", ["energy-unconditional", "energy-conditional", "plain"])
def test_a_few_steps_lower_the_loss(tmp_path, tiny_dataset, tiny_dataset_dynamic, kind):
    data = tiny_dataset_dynamic if kind == "energy-conditional" else tiny_dataset
    run = tiny_run(data, tmp_path / "run", kind=kind, steps=25, lr=3e-3, checkpoint_every=1000, batch_size=32)
    tr = Trainer(run, torch.device("cpu"), progress=False)
    before = _fixed_batch_loss(tr)
    tr.fit()
    after = _fixed_batch_loss(tr)
    assert after < 0.9 * before, (before, after)


def test_resume_continues_bit_exactly(tmp_path, tiny_dataset_dynamic):
    straight = Trainer(tiny_run(tiny_dataset_dynamic, tmp_path / "a", kind="energy-conditional", steps=4),
                       torch.device("cpu"), progress=False)
    straight.fit()
    half = Trainer(tiny_run(tiny_dataset_dynamic, tmp_path / "b", kind="energy-conditional", steps=4),
                   torch.device("cpu"), progress=False)
    half.fit(2)
    assert latest_checkpoint(tmp_path / "b").name == "step_0000002.pt"
    resumed = Trainer(tiny_run(tiny_dataset_dynamic, tmp_path / "b", kind="energy-conditional", steps=4),
                      torch.device("cpu"), resume=True, progress=False)
    assert resumed.step == 2
    resumed.fit()
    assert resumed.step == 4
    for a, b in zip(straight.model.state_dict().values(), resumed.model.state_dict().values()):
        assert torch.equal(a, b)
    for a, b in zip(straight.ema.state_dict().values(), resumed.ema.state_dict().values()):
        assert torch.equal(a, b)
    assert straight.losses == resumed.losses
    ck = load_checkpoint(tmp_path / "b")
    assert ck["step"] == 4
    model, run = model_from_checkpoint(ck)
    assert run.kind == "energy-conditional"


def test_existing_run_needs_resume(tmp_path, tiny_dataset):
    Trainer(tiny_run(tiny_dataset, tmp_path / "r", steps=2), torch.device("cpu"), progress=False).fit()
    with pytest.raises(SystemExit, match="--resume"):
        Trainer(tiny_run(tiny_dataset, tmp_path / "r", steps=2), torch.device("cpu"), progress=False)


def test_cli_two_steps_writes_checkpoint_log_and_plot(tmp_path, tiny_dataset):
    cfg = {"name": "cli", "kind": "energy-unconditional", "data": str(tiny_dataset), "out": str(tmp_path / "run"),
           "model": dict(TINY), "train": {"batch_size": 8, "steps": 2, "checkpoint_every": 1, "log_every": 1}}
    path = tmp_path / "cfg.json"
    path.write_text(json.dumps(cfg))
    assert main(["--config", str(path), "--no-progress", "--seed", "3"]) == 0
    run = tmp_path / "run"
    assert (run / "checkpoints" / "step_0000002.pt").exists()
    assert (run / "loss.png").stat().st_size > 1000
    log = json.loads((run / "losses.json").read_text())
    assert [s for s, _ in log["losses"]] == [1, 2]
    assert json.loads((run / "config.json").read_text())["train"]["seed"] == 3
    # --resume with nothing left to do keeps the step
    assert main(["--config", str(path), "--no-progress", "--resume"]) == 0
    assert load_checkpoint(run)["step"] == 2


def test_init_from_warm_starts_a_model_with_the_endpoint_embedding(tmp_path, tiny_dataset):
    """train --init-from: the older run's weights where they match, the step count continues, the new
    endpoint head starts at zero (same eps as the checkpoint's model) and then trains."""
    Trainer(tiny_run(tiny_dataset, tmp_path / "old", steps=2), torch.device("cpu"), progress=False).fit()
    old_ck = latest_checkpoint(tmp_path / "old")
    old_model, _ = model_from_checkpoint(load_checkpoint(old_ck), weights="model")
    run = tiny_run(tiny_dataset, tmp_path / "new", steps=5, start_weight=10.0, start_weight_len=2.0)
    run.model.endpoint_embedding = True
    tr = Trainer(run, torch.device("cpu"), progress=False, init_from=str(old_ck))
    assert tr.step == 2
    g = torch.Generator().manual_seed(3)
    tau = torch.randn((2, 4, tr.tau.shape[-1]), generator=g)
    args = (tau, torch.tensor([5, 60]), torch.zeros(2, 2, tau.shape[-1]), torch.zeros(2))
    assert torch.equal(tr.model.eps(*args), old_model.eps(*args))
    assert float(tr.loss_w[1]) == pytest.approx(10.0) and float(tr.loss_w[0]) == 0.0
    tr.fit()
    assert tr.step == 5
    assert tr.model.endpoint_mlp[2].weight.abs().sum() > 0
    with pytest.raises(SystemExit):   # a model without the head cannot take the new run's weights
        Trainer(tiny_run(tiny_dataset, tmp_path / "back", steps=6), torch.device("cpu"), progress=False,
                init_from=str(latest_checkpoint(tmp_path / "new")))


def test_init_from_an_unconditional_model_starts_the_obstacle_model_as_that_model(
        tmp_path, tiny_dataset, tiny_dataset_dynamic):
    """train --init-from StM into an obstacle-conditioned model (relative input): the obstacle
    encoder's output layer and the new input channels start at zero, so eps equals the unconditional
    model's for any box, masked or not; then the condition trains."""
    Trainer(tiny_run(tiny_dataset, tmp_path / "stm", steps=2), torch.device("cpu"), progress=False).fit()
    stm_ck = latest_checkpoint(tmp_path / "stm")
    run = tiny_run(tiny_dataset_dynamic, tmp_path / "dym", kind="energy-conditional", steps=6, lr=3e-3)
    run.model.cond_input = "relative"
    tr = Trainer(run, torch.device("cpu"), progress=False, init_from=str(stm_ck))
    assert tr.step == 2
    for model, weights in ((tr.model, "model"), (tr.ema, "ema")):
        stm, _ = model_from_checkpoint(load_checkpoint(stm_ck), weights=weights)
        g = torch.Generator().manual_seed(4)
        tau = torch.randn((2, 4, tr.tau.shape[-1]), generator=g)
        box = torch.randn((2, 2, tr.tau.shape[-1]), generator=g)
        time = torch.tensor([5, 60])
        for mask in (torch.zeros(2), torch.ones(2)):
            assert torch.allclose(model.eps(tau, time, box, mask), stm.eps(tau, time, box, mask), atol=1e-6)
    tr.fit()
    assert tr.model.cond_encoder.proj.weight.abs().sum() > 0


def test_cooldown_decays_the_lr_linearly_over_the_last_steps_and_resumes_exactly(tmp_path, tiny_dataset):
    run = tiny_run(tiny_dataset, tmp_path / "c", steps=10, cooldown_steps=4, cooldown_lr=1e-5)
    tr = Trainer(run, torch.device("cpu"), progress=False)
    lrs = [tr.lr_at(s) for s in range(10)]
    assert lrs[:6] == [run.train.lr] * 6
    assert lrs[-1] == pytest.approx(1e-5)
    assert all(a > b for a, b in zip(lrs[5:], lrs[6:]))
    tr.fit(7)
    assert tr.opt.param_groups[0]["lr"] == pytest.approx(tr.lr_at(6))
    again = Trainer(run, torch.device("cpu"), resume=True, progress=False)
    again.fit()
    straight = Trainer(tiny_run(tiny_dataset, tmp_path / "d", steps=10, cooldown_steps=4, cooldown_lr=1e-5),
                       torch.device("cpu"), progress=False)
    straight.fit()
    for a, b in zip(straight.model.state_dict().values(), again.model.state_dict().values()):
        assert torch.equal(a, b)


def test_cond_lr_scale_gives_the_obstacle_parameters_their_own_lr_and_resumes_exactly(
        tmp_path, tiny_dataset_dynamic):
    """train.cond_lr_scale: the obstacle encoder and the U-Net input layer that reads the offset
    from the box step at k x the lr (also through the cooldown), every other parameter at the lr;
    each parameter is in exactly one group, and a resumed run takes the same updates."""
    def run(out):
        r = tiny_run(tiny_dataset_dynamic, out, kind="energy-conditional", steps=6, cooldown_steps=3,
                     cooldown_lr=1e-5)
        r.model.cond_input = "relative"
        r.train.cond_lr_scale = 5.0
        return r

    tr = Trainer(run(tmp_path / "a"), torch.device("cpu"), progress=False)
    names = tr.model.condition_parameter_names()
    assert "cond_encoder.proj.weight" in names and "unet.downs.0.0.block0.conv.weight" in names
    assert not any(n.startswith(("time_mlp.", "unet.mid", "unet.ups", "endpoint_mlp.")) for n in names)
    groups = [{id(p) for p in g["params"]} for g in tr.opt.param_groups]
    params = dict(tr.model.named_parameters())
    assert groups[1] == {id(params[n]) for n in names}
    assert groups[0] | groups[1] == {id(p) for p in params.values()} and not groups[0] & groups[1]
    tr.fit(4)
    assert tr.opt.param_groups[0]["lr"] == pytest.approx(tr.lr_at(3))
    assert tr.opt.param_groups[1]["lr"] == pytest.approx(5.0 * tr.lr_at(3))
    assert tr.lr_at(3) < tr.tc.lr                              # inside the cooldown
    again = Trainer(run(tmp_path / "a"), torch.device("cpu"), resume=True, progress=False)
    again.fit()
    straight = Trainer(run(tmp_path / "b"), torch.device("cpu"), progress=False)
    straight.fit()
    for a, b in zip(straight.model.state_dict().values(), again.model.state_dict().values()):
        assert torch.equal(a, b)
    # resuming with another grouping is refused with the checkpoint's value, not a torch error
    other = run(tmp_path / "a")
    other.train.cond_lr_scale = 1.0
    with pytest.raises(SystemExit, match="cond_lr_scale \\(5.0\\)"):
        Trainer(other, torch.device("cpu"), resume=True, progress=False)
    # an unconditional model has no such parameters: one group, as before
    stm = tiny_run(tiny_dataset_dynamic, tmp_path / "u", steps=1)
    stm.train.cond_lr_scale = 5.0
    assert len(Trainer(stm, torch.device("cpu"), progress=False).opt.param_groups) == 1
