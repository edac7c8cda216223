"""ONNX export at the real model size: ORT == PyTorch autograd, manifest, the loader's refusals."""
import json
import shutil

import numpy as np
import pytest
import torch

from rstp_learn.compose import Term, TorchEps
from rstp_learn.config import ModelConfig, Normalisation
from rstp_learn.data import sha256_file
from rstp_learn.ddim import ddim_sample
from rstp_learn.export import export_bundle, random_inputs
from rstp_learn.model import RSTPModel
from rstp_learn.ort_model import BundleError, OnnxEps
from rstp_learn.schedule import Schedule

KINDS = {"stm": dict(param="energy"), "dym": dict(param="energy", conditional=True),
         "diffuser": dict(param="plain"),
         # the shipped DyM's shape: endpoint embedding and the obstacle offset as U-Net input channels
         "dym_rel": dict(param="energy", conditional=True, endpoint_embedding=True, cond_input="relative")}


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    out = tmp_path_factory.mktemp("bundles")
    res = {}
    for i, (name, kw) in enumerate(KINDS.items()):
        torch.manual_seed(10 + i)
        model = RSTPModel(ModelConfig(**kw)).eval()
        man = export_bundle(model, out / name, name, Schedule(100), Normalisation(),
                            training={"steps": 0}, dataset={"manifest_sha256": "0" * 64})
        res[name] = (model, man)
    return res


@pytest.mark.parametrize("name", list(KINDS))
def test_onnx_matches_pytorch_autograd(bundles, name):
    model, man = bundles[name]
    ort_eps = OnnxEps(man)
    g = torch.Generator().manual_seed(99)
    for b in (1, 8, 24):
        tau, time, cond, mask = random_inputs(model, b, g)
        ref = model.eps(tau, time, cond, mask)
        got = ort_eps(tau, time, cond, mask)
        assert got.shape == (b, 4, 128)
        err = (got - ref).abs().max().item()
        assert err <= 1e-4, (name, b, err)
    v = json.loads(man.read_text())["verification"]
    assert v["passed"] and v["max_abs_error"] <= 1e-4 and v["batch_sizes"] == [1, 8, 24]


def test_manifest_describes_the_bundle(bundles):
    for name, (model, man) in bundles.items():
        m = json.loads(man.read_text())
        assert m["name"] == name
        assert m["kind"] == {"stm": "unconditional", "dym": "obstacle-conditioned", "diffuser": "plain",
                          "dym_rel": "obstacle-conditioned"}[name]
        assert m["onnx_sha256"] == sha256_file(man.parent / m["onnx_file"])
        assert [i["name"] for i in m["inputs"]] == ["tau", "time", "cond", "mask"]
        assert m["inputs"][0]["shape"] == ["batch", 4, 128] and m["inputs"][1]["dtype"] == "int64"
        assert [o["name"] for o in m["outputs"]] == ["eps"]
        assert m["horizon"] == 128 and m["dt"] == 0.1 and m["opset"] >= 18
        assert m["state_layout"] == ["x", "y", "cos_yaw", "sin_yaw"]
        assert m["normalisation"]["x"] == [-1.4385, 5.01153]
        s = m["schedule"]
        assert s["T"] == 100 and len(s["alpha_bar"]) == 100
        assert np.allclose(s["alpha_bar"], Schedule(100).alpha_bar, rtol=0, atol=0)
        assert s["ddim"]["timesteps"] == [84, 72, 60, 48, 36, 24, 12, 0]
        assert m["dataset"]["manifest_sha256"] == "0" * 64
        assert "git_commit" in m and m["training"]["steps"] == 0


def test_unconditional_graph_keeps_cond_and_mask_inputs(bundles):
    _, man = bundles["stm"]
    s = OnnxEps(man).session
    assert [i.name for i in s.get_inputs()] == ["tau", "time", "cond", "mask"]


def _copy(bundle_man, dst):
    dst.mkdir()
    m = json.loads(bundle_man.read_text())
    shutil.copy(bundle_man, dst / bundle_man.name)
    shutil.copy(bundle_man.parent / m["onnx_file"], dst / m["onnx_file"])
    return dst / bundle_man.name, dst / m["onnx_file"], m


def test_loader_refuses_a_corrupt_onnx_file(bundles, tmp_path):
    man, onnx_file, m = _copy(bundles["stm"][1], tmp_path / "c")
    data = bytearray(onnx_file.read_bytes())
    data[len(data) // 2] ^= 0xFF
    onnx_file.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="sha256"):
        OnnxEps(man)
    # a truncated file whose sha256 was "fixed" in the manifest: onnxruntime cannot load it
    onnx_file.write_bytes(bytes(data[:1000]))
    m["onnx_sha256"] = sha256_file(onnx_file)
    man.write_text(json.dumps(m))
    with pytest.raises(BundleError, match="cannot load"):
        OnnxEps(man)
    onnx_file.unlink()
    with pytest.raises(BundleError, match="missing"):
        OnnxEps(man)


def test_loader_refuses_mismatched_names(bundles, tmp_path):
    man, onnx_file, m = _copy(bundles["dym"][1], tmp_path / "n")
    m["inputs"][1]["name"] = "t"
    man.write_text(json.dumps(m))
    with pytest.raises(BundleError, match="inputs"):
        OnnxEps(man)
    # the .onnx of another model under this manifest
    m2 = json.loads(bundles["dym"][1].read_text())
    shutil.copy(bundles["diffuser"][1].parent / "diffuser.onnx", onnx_file)
    m2["onnx_sha256"] = sha256_file(onnx_file)
    m2["inputs"][0]["dtype"] = "float64"
    man.write_text(json.dumps(m2))
    with pytest.raises(BundleError, match="inputs"):
        OnnxEps(man)
    man.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(BundleError, match="not an rstp model bundle"):
        OnnxEps(man)


def test_sampler_onnx_backend_matches_eager_pytorch(bundles):
    stm, stm_man = bundles["stm"]
    dym, dym_man = bundles["dym"]
    g = torch.Generator().manual_seed(5)
    x_T = torch.randn((4, 4, 128), generator=g)
    start = torch.tensor([-0.3, -0.6, 1.0, 0.0])
    goal = torch.tensor([0.4, 0.3, 0.99, -0.09])
    obs = torch.rand((2, 128), generator=g) * 2 - 1
    sched = Schedule(100)
    a = ddim_sample(TorchEps(stm), [Term(TorchEps(dym), obs, 0.8)], x_T, start, goal, sched)
    o_stm, o_dym = OnnxEps(stm_man), OnnxEps(dym_man)
    b = ddim_sample(o_stm, [Term(o_dym, obs, 0.8)], x_T, start, goal, sched)
    assert torch.equal(b[:, :, 0], a[:, :, 0]) and torch.equal(b[:, :, -1], a[:, :, -1])
    assert (a - b).abs().max() < 1e-3
