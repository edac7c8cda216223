"""The reference sampler CLI end to end (tiny checkpoint)."""
import json

import numpy as np
import torch

from conftest import tiny_run
from rstp_learn.config import Normalisation
from rstp_learn.data import normalise_state
from rstp_learn.sample import main
from rstp_learn.train import Trainer


def test_sample_cli_json_and_npz(tmp_path, tiny_dataset_dynamic):
    Trainer(tiny_run(tiny_dataset_dynamic, tmp_path / "dym", kind="energy-conditional", steps=2),
            torch.device("cpu"), progress=False).fit()
    L = 16
    t = np.arange(L) * 0.1
    start, goal = [0.86, 0.03, 0.0], [2.79, 3.37, -0.089]
    x_T = np.random.default_rng(0).standard_normal((3, 4, L)).astype(np.float32)
    prob = {"x_T": x_T.tolist(), "start": start, "goal": goal,
            "obstacles": [[(3.5 - 0.4 * t).tolist(), (1.2 + 0 * t).tolist()]], "weights": [0.6]}
    (tmp_path / "p.json").write_text(json.dumps(prob))
    ck = str(tmp_path / "dym")
    out = tmp_path / "r.json"
    assert main(["--input", str(tmp_path / "p.json"), "--out", str(out), "--base", ck, "--term-model", ck,
                 "--trace"]) == 0
    r = json.loads(out.read_text())
    tau, tau_n = np.array(r["tau"]), np.array(r["tau_n"])
    assert tau.shape == (3, 4, L) and np.array(r["trace_n"]).shape == (9, 3, 4, L)
    assert r["timesteps"] == [84, 72, 60, 48, 36, 24, 12, 0]
    s = normalise_state(start, Normalisation()).astype(np.float32)
    assert np.array_equal(tau_n[:, :, 0], np.broadcast_to(s, (3, 4)))
    assert np.allclose(tau[:, :2, 0], [0.86, 0.03], atol=1e-5)
    assert np.allclose(tau[:, :2, -1], [2.79, 3.37], atol=1e-5)
    assert np.allclose(np.array(r["yaw"])[:, -1], -0.089, atol=1e-5)
    # npz in/out, the same problem, per_model rule, seed-drawn x_T
    np.savez(tmp_path / "p.npz", start=np.array(start), goal=np.array(goal),
             obstacles=np.array(prob["obstacles"]), weights=np.array([0.6]))
    assert main(["--input", str(tmp_path / "p.npz"), "--out", str(tmp_path / "r.npz"), "--base", ck,
                 "--term-model", ck, "--rule", "per_model", "--seed", "1", "--num", "2"]) == 0
    with np.load(tmp_path / "r.npz") as z:
        assert z["tau"].shape == (2, 4, L)
        assert json.loads(str(z["meta"]))["rule"] == "per_model"
