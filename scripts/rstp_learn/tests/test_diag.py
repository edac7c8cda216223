"""The conditional-model diagnostics (rstp_learn.diag) on a tiny checkpoint."""
import json

import numpy as np
import torch

from conftest import tiny_run
from rstp_learn.diag import CENTRE_OFFSET_M, closest_approach, main
from rstp_learn.train import Trainer


def test_closest_approach_is_the_car_centre_to_box_centre_minimum():
    s = np.linspace(0.0, 2.0, 11)
    car = np.stack([s, 0 * s, 1 + 0 * s, 0 * s])[None]            # heading +x along y = 0
    box = np.stack([0 * s + 1.0, 0 * s + 0.3])                     # parked at (1, 0.3)
    d = closest_approach(car, box)
    x = s + CENTRE_OFFSET_M
    assert np.isclose(d[0], np.hypot(x - 1.0, 0.3).min())


def test_diag_cli_runs_on_a_conditional_checkpoint(tmp_path, tiny_dataset_dynamic):
    Trainer(tiny_run(tiny_dataset_dynamic, tmp_path / "dym", kind="energy-conditional", steps=2),
            torch.device("cpu"), progress=False).fit()
    ck = str(tmp_path / "dym" / "checkpoints" / "step_0000002.pt")
    out = tmp_path / "a.json"
    assert main(["avoidance", "--model", ck, "--data", str(tiny_dataset_dynamic), "--demos", "3",
                 "--samples", "2", "--no-progress", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["demos"] == 3 and set(r) >= {"demonstrations", "conditioned", "masked", "other_box"}
    assert all(0.0 <= r[k]["near"] <= 1.0 for k in ("conditioned", "masked", "other_box"))
    gap = tmp_path / "g.json"
    assert main(["condition-gap", "--model", ck, "--data", str(tiny_dataset_dynamic), "--n", "8",
                 "--json", str(gap)]) == 0
    rows = json.loads(gap.read_text())["eps_mse"]
    assert [r["t"] for r in rows] == [5, 20, 50, 80]
    assert all(np.isfinite(r[k]) for r in rows for k in ("conditioned", "other_box", "masked"))
