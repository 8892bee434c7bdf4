"""Deployable exports: torch.export (.pt2), ONNX (checked with onnxruntime) and the C header
(compiled with the system compiler), each against the TorchScript policy on 1,000 observations."""
from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest
import torch
from torch import nn

from quadtorch.algorithms.ppo import ActionMean, DeterministicPolicy
from quadtorch.errors import ConfigError
from quadtorch.policies import MLPPolicy, export_policy
from quadtorch.policies.deploy import c_header, export_all, load_exported
from quadtorch.policies.mlp import mlp

from conftest import make_task

MAIN_C = r"""
#include <stdio.h>
#include "policy.h"
int main(int argc, char **argv) {
    if (argc < 3) return 2;
    FILE *in = fopen(argv[1], "rb"), *out = fopen(argv[2], "wb");
    float obs[QUADTORCH_N_OBS], action[4];
    while (fread(obs, sizeof(float), QUADTORCH_N_OBS, in) == QUADTORCH_N_OBS) {
        quadtorch_policy(obs, action);
        fwrite(action, sizeof(float), 4, out);
    }
    fclose(in);
    fclose(out);
    return 0;
}
"""


def _run_c(folder, x: torch.Tensor) -> torch.Tensor:
    """The header ``folder/policy.h`` compiled (strict C99) and run on the rows of ``x``."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler on this machine")
    (folder / "main.c").write_text(MAIN_C)
    exe = folder / "policy_c"
    subprocess.run([cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic", "-Werror", "-o", str(exe),
                    str(folder / "main.c"), "-I", str(folder), "-lm"], check=True, capture_output=True)
    x.numpy().astype(np.float32).tofile(folder / "obs.bin")
    subprocess.run([str(exe), str(folder / "obs.bin"), str(folder / "act.bin")], check=True)
    return torch.from_numpy(np.fromfile(folder / "act.bin", dtype=np.float32).reshape(-1, 4))


def _observations(task, n: int = 1000) -> torch.Tensor:
    """Raw observations of the contract: states the task visits, perturbed (1,000 rows)."""
    g = torch.Generator().manual_seed(1)
    raw = task.raw_observation(task.state).float()
    rows = raw[torch.randint(0, raw.shape[0], (n,), generator=g)]
    return rows + 0.05 * torch.randn(rows.shape, generator=g) * rows.abs().clamp(min=0.1)


def _policy(task, kind: str, activation: str) -> nn.Module:
    torch.manual_seed(0)
    if kind == "bptt":
        return MLPPolicy(task.obs_dim, [64, 48], task.u_hover, activation, out_init_scale=0.5)
    net = mlp(task.obs_dim, [64, 48], 4, activation)
    return DeterministicPolicy(ActionMean(net, task.action_low, task.action_high), task.action_low, task.action_high)


def _reference64(module, x: torch.Tensor) -> torch.Tensor:
    """The exported policy's function in float64, layer by layer (the truth both float32 paths approximate)."""
    from quadtorch.policies.deploy import _layers
    h = (x.double() * module.obs_scale.double() + module.obs_offset.double()) @ module.obs_mix_t.double()
    for w, b, act in _layers(module):
        h = h @ w.T + b
        h = {"relu": torch.relu, "tanh": torch.tanh, "elu": nn.functional.elu, None: lambda z: z}[act](h)
    return torch.maximum(torch.minimum(h, module.action_high.double()), module.action_low.double())


@pytest.mark.parametrize("obs, kind, activation", [("state", "bptt", "relu"), ("features", "bptt", "tanh"),
                                                   ("features", "ppo", "elu"), ("state", "ppo", "relu")])
def test_every_format_computes_the_exported_policy(tmp_path, obs, kind, activation):
    task = make_task(64, obs=obs)
    path = export_policy(_policy(task, kind, activation), task, str(tmp_path / "policy.pt"))
    module = load_exported(path)
    out = export_all(module, tmp_path)
    x = _observations(task)
    with torch.no_grad():
        want = module(x)
    assert want.shape == (1000, 4)

    program = torch.export.load(out["pt2"]).module()
    torch.testing.assert_close(program(x), want, atol=1e-5, rtol=0)

    ort = pytest.importorskip("onnxruntime")
    session = ort.InferenceSession(out["onnx"])
    got = session.run(None, {"obs": x.numpy()})[0]
    np.testing.assert_allclose(got, want.numpy(), atol=1e-5, rtol=0)

    got_c = _run_c(tmp_path, x)
    truth = _reference64(module, x)
    # the header folds the observation scaling and the history mix into the first layer and runs in
    # float32: within 1e-5 of each command's range of the float64 function, as PyTorch's float32 is
    span = (module.action_high - module.action_low).double()
    assert ((got_c.double() - truth).abs() <= 1e-5 * span).all(), (got_c.double() - truth).abs().max(0)
    assert ((want.double() - truth).abs() <= 1e-5 * span).all()


def test_header_is_self_contained_and_names_its_size():
    task = make_task(4, obs="features")
    module = torch.jit.script(__import__("quadtorch.policies.mlp", fromlist=["ExportedPolicy"]).ExportedPolicy(
        _policy(task, "bptt", "relu").net, *task.observation_affine(), task.action_low, task.action_high,
        task.observation_mix()))
    text = c_header(module)
    assert "#define QUADTORCH_N_OBS 82" in text and "#include <math.h>" in text
    assert "void quadtorch_policy(const float obs[QUADTORCH_N_OBS], float action[4])" in text
    assert "malloc" not in text


def test_load_exported_refuses_other_files(tmp_path):
    with pytest.raises(ConfigError, match="policy"):
        load_exported(tmp_path / "missing.pt")
    bad = tmp_path / "notes.pt"
    bad.write_text("not a policy")
    with pytest.raises(ConfigError, match="not an exported policy"):
        load_exported(bad)
    with pytest.raises(ConfigError, match="export_formats"):
        export_all(load_exported(export_policy(_policy(make_task(2), "bptt", "relu"), make_task(2),
                                               str(tmp_path / "p.pt"))), tmp_path, ["tflite"])


@pytest.mark.parametrize("obs", ["state", "features"])
def test_onboard_controller_issues_the_simulator_loops_commands(tmp_path, obs):
    """The onboard loop, fed only the poses of a simulated flight, issues the commands the
    simulator loop issued on that flight (the same observations: the pose and feature parts bit
    for bit, the command history to the last bits a batch-of-one matrix product may differ by)."""
    from quadtorch.policies.onboard import OnboardController
    task = make_task(3, obs=obs, randomize=True)
    module = load_exported(export_policy(_policy(task, "bptt", "relu"), task, str(tmp_path / "policy.pt")))
    poses, observations, commands = [], [], []
    with torch.no_grad():
        for _ in range(60):
            q = task.state.quad
            poses.append((q.p.clone(), q.R.clone(), q.v.clone()))
            raw = task.raw_observation(task.state)
            u = module(raw)
            observations.append(raw)
            commands.append(u)
            task.step(u, auto_reset=False)
    ctrl = OnboardController.from_policy(tmp_path / "policy.pt")
    assert ctrl.kind == obs
    for i in range(3):
        ctrl.reset()
        for (p, R, v), raw, u in zip(poses, observations, commands):
            command = ctrl(p[i], R[i], v[i] if obs == "state" else None)
            k = raw.shape[1] - 12                                   # the last 3 commands follow
            torch.testing.assert_close(ctrl.last_observation[:k], raw[i, :k], atol=0, rtol=0)
            torch.testing.assert_close(ctrl.last_observation[k:], raw[i, k:], atol=1e-6, rtol=1e-6)
            torch.testing.assert_close(command, u[i], atol=1e-5, rtol=1e-6)


@pytest.mark.parametrize("frames, refine, velocity", [(3, 0, "difference"), (2, 0, "difference"), (5, 1, "fit")])
def test_geometric_feature_policy_computes_the_same_in_every_format(tmp_path, frames, refine, velocity):
    """A feature policy with the geometric pose layer in front (policy.geometry): .pt2, ONNX and the
    C header (the layer in double precision C) against the TorchScript policy, on the task's own
    observations (the layer's fits hold), on slightly noisy ones (the Gauss-Newton steps move the
    pose) and on perturbed ones (its flag drops)."""
    from quadtorch.config import load_config
    from quadtorch.policies.geometry import EXTRA_INPUTS, FeaturePoseInputs
    geo = {**load_config(["algo=bptt", "obs=features"]).policy.geometry, "frames": frames, "refine": refine,
           "velocity": velocity}
    task = make_task(500, obs="features", randomize=True)
    torch.manual_seed(0)
    policy = MLPPolicy(task.obs_dim, [64, 48], task.u_hover, "relu", out_init_scale=0.5,
                       inputs=FeaturePoseInputs.from_task(task, geo), extra_inputs=EXTRA_INPUTS)
    state = task.task.reset(task.generator, init="throw")
    hover = task.u_hover.expand(task.num_envs, 4)
    for _ in range(3):
        state, _ = task.task.step(state, hover, task.generator, auto_reset=False)
    raw = task.raw_observation(state).float()
    g = torch.Generator().manual_seed(1)
    x = torch.cat((raw, raw[:100] + 0.05 * torch.randn(100, raw.shape[1], generator=g),
                   raw[100:200] + 0.002 * torch.randn(100, raw.shape[1], generator=g)))
    module = load_exported(export_policy(policy, task, str(tmp_path / "policy.pt")))
    out = export_all(module, tmp_path)
    with torch.no_grad():
        want = module(x)
        flags = policy.inputs(task.encoder(x))[:, -1]
    assert 0.5 < flags.mean() < 1.0               # both branches of the layer are exercised
    span = (module.action_high - module.action_low)
    torch.testing.assert_close(torch.export.load(out["pt2"]).module()(x), want, atol=1e-5, rtol=0)
    ort = pytest.importorskip("onnxruntime")
    got = ort.InferenceSession(out["onnx"]).run(None, {"obs": x.numpy()})[0]
    np.testing.assert_allclose(got, want.numpy(), atol=1e-5, rtol=0)
    got_c = _run_c(tmp_path, x)
    # the header reads the raw frames directly (the torch layer recovers them from the encoded
    # observation, float32 rounding): within 1e-4 of each command's range
    assert ((got_c - want).abs() <= 1e-4 * span).all(), (got_c - want).abs().max(0)
