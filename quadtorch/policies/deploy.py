"""Deployable forms of an exported policy: ``torch.export`` (.pt2), ONNX, and a dependency-free C header.

Every form computes the same function as :class:`~quadtorch.policies.mlp.ExportedPolicy`: the raw
observation of the documented contract (``docs/deploy.md``) in, the clipped physical command
``[c (m/s^2), wx, wy, wz (rad/s)]`` out. The C header folds the observation scaling and the
feature-history re-expression into the first layer, so the flight computer runs plain
matrix-vector products:

    python -m quadtorch.policies.deploy policy=outputs/<run>/policy.pt       # writes policy.pt2, .onnx, .h

or ``export_all(exported_module, folder)`` from Python.
"""
from __future__ import annotations

import logging
import sys
from pathlib import Path

import torch
from torch import Tensor, nn

from quadtorch.errors import ConfigError
from quadtorch.policies.mlp import ExportedPolicy, mlp
from quadtorch.utils.checkpoint import write_atomic

def load_exported(path: str | Path) -> nn.Module:
    """An exported TorchScript policy (``policy.pt`` of a run), refused naming ``policy`` if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("policy", f"no exported policy at {str(path)!r}")
    try:
        module = torch.jit.load(str(path), map_location="cpu")
    except Exception as e:        # noqa: BLE001  (torch raises several kinds for a non-TorchScript file)
        raise ConfigError("policy", f"{str(path)!r} is not an exported policy (policy.pt): {e}") from None
    for name in ("obs_scale", "obs_offset", "obs_mix_t", "action_low", "action_high"):
        if not hasattr(module, name):
            raise ConfigError("policy", f"{str(path)!r} has no {name}: not a quadtorch policy.pt")
    return module


def _layers(module: nn.Module) -> list[tuple[Tensor, Tensor, str | None]]:
    """``(weight, bias, activation after it)`` of the MLP inside an exported policy (BPTT's plain
    MLP, or PPO's deterministic policy whose mean ``center + half_range * mlp(obs)`` is folded into
    the last layer)."""
    net, post = module.net, None
    while True:
        children = dict(net.named_children())
        if "mean" in children:                                  # PPO: DeterministicPolicy -> ActionMean
            net = children["mean"]
        elif "net" in children and hasattr(net, "center") and hasattr(net, "half_range"):
            post = (net.half_range.detach().double(), net.center.detach().double())
            net = children["net"]
        elif "net" in children and len(children) == 1:          # an MLPPolicy around its Sequential
            net = children["net"]
        else:
            break
    out: list[tuple[Tensor, Tensor, str | None]] = []
    for m in net.children():
        original = getattr(m, "original_name", type(m).__name__)
        if original == "Linear":
            out.append((m.weight.detach().double(), m.bias.detach().double(), None))
        elif out and out[-1][2] is None and original in {"ReLU", "Tanh", "ELU"}:
            if original == "ELU" and float(getattr(m, "alpha", 1.0)) != 1.0:
                raise ValueError("only ELU with alpha = 1 is supported by the deployable exports")
            out[-1] = (out[-1][0], out[-1][1], original.lower())
        else:
            raise ValueError(f"the deployable exports support Linear/ReLU/Tanh/ELU MLPs, found {original}")
    if not out or out[-1][2] is not None:
        raise ValueError("the policy's network must end with a Linear layer")
    if post is not None:
        half, center = post
        w, b, _ = out[-1]
        out[-1] = (half[:, None] * w, center + half * b, None)
    return out


def folded_layers(module: nn.Module) -> list[tuple[Tensor, Tensor, str | None]]:
    """The MLP's layers with the observation affine and mix folded into the first one (float64):
    ``W1 M diag(s) raw + (W1 M o + b1)`` for ``x = M (raw * s + o)``."""
    layers = _layers(module)
    s = module.obs_scale.detach().double()
    o = module.obs_offset.detach().double()
    M = module.obs_mix_t.detach().double().T
    W1, b1, act = layers[0]
    layers[0] = ((W1 @ M) * s, b1 + W1 @ (M @ o), act)
    return layers


def _c_array(name: str, x: Tensor) -> str:
    """``static const float name[r][c] = {{...}, ...};`` (or 1-D), 9 significant digits: exact for float32."""
    def row(vals: list[float]) -> str:
        return ",\n        ".join(", ".join(f"{v:.9e}f" for v in vals[i:i + 6]) for i in range(0, len(vals), 6))
    dims = "".join(f"[{d}]" for d in x.shape)
    if x.dim() == 1:
        return f"static const float {name}{dims} = {{\n        {row(x.tolist())}\n}};\n"
    rows = ",\n".join(f"    {{\n        {row(r)}\n    }}" for r in x.tolist())
    return f"static const float {name}{dims} = {{\n{rows}\n}};\n"


def c_header(module: nn.Module, guard: str = "QUADTORCH_POLICY_H") -> str:
    """The policy as C99 source: ``void quadtorch_policy(const float obs[QUADTORCH_N_OBS], float action[4])``."""
    layers = folded_layers(module)
    n_obs = layers[0][0].shape[1]
    width = max(w.shape[0] for w, _, _ in layers)
    low = module.action_low.detach().double()
    high = module.action_high.detach().double()
    parts = [
        "/* quadtorch policy, generated by quadtorch.policies.deploy: do not edit.\n"
        " * obs: the raw observation of docs/deploy.md (observation scaling and history mix are folded\n"
        " * into the first layer); action: [c (m/s^2), wx, wy, wz (rad/s)], clipped to the bounds.\n"
        " * Plain C99, no allocation, no dependency but <math.h>. */\n",
        f"#ifndef {guard}\n#define {guard}\n\n#include <math.h>\n\n",
        f"#define QUADTORCH_N_OBS {n_obs}\n#define QUADTORCH_N_ACTIONS 4\n\n",
    ]
    for i, (w, b, _) in enumerate(layers):
        parts.append(_c_array(f"quadtorch_w{i}", w.float()))
        parts.append(_c_array(f"quadtorch_b{i}", b.float()))
    parts.append(_c_array("quadtorch_action_low", low.float()))
    parts.append(_c_array("quadtorch_action_high", high.float()))
    body = [f"static inline void quadtorch_policy(const float obs[QUADTORCH_N_OBS], float action[4])\n{{\n",
            f"    float a[{width}], b[{width}];\n", "    const float *in = obs;\n    float *out = a;\n"]
    for i, (w, _, act) in enumerate(layers):
        n_out, n_in = w.shape
        dst = "action" if i == len(layers) - 1 else "out"
        expr = {"relu": "s > 0.0f ? s : 0.0f", "tanh": "tanhf(s)", "elu": "s > 0.0f ? s : expm1f(s)",
                None: "s"}[act]
        body.append(f"    for (int i = 0; i < {n_out}; ++i) {{\n"
                    f"        float s = quadtorch_b{i}[i];\n"
                    f"        for (int j = 0; j < {n_in}; ++j) s += quadtorch_w{i}[i][j] * in[j];\n"
                    f"        {dst}[i] = {expr};\n    }}\n")
        if i < len(layers) - 1:
            body.append("    in = out;\n    out = (out == a) ? b : a;\n")
    body.append("    for (int i = 0; i < 4; ++i) {\n"
                "        if (action[i] < quadtorch_action_low[i]) action[i] = quadtorch_action_low[i];\n"
                "        if (action[i] > quadtorch_action_high[i]) action[i] = quadtorch_action_high[i];\n"
                "    }\n}\n")
    parts += body
    parts.append(f"\n#endif /* {guard} */\n")
    return "".join(parts)


def _plain(module: nn.Module) -> ExportedPolicy:
    """The exported policy as an eager :class:`ExportedPolicy` around a plain ``mlp`` (what torch.export
    and the ONNX exporter trace; a TorchScript module they cannot)."""
    layers = _layers(module)
    acts = {act for _, _, act in layers[:-1]}
    if len(acts) != 1:
        raise ValueError(f"the hidden layers must share one activation, found {sorted(map(str, acts))}")
    net = mlp(layers[0][0].shape[1], [w.shape[0] for w, _, _ in layers[:-1]], 4, acts.pop())
    linears = [m for m in net if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for lin, (w, b, _) in zip(linears, layers):
            lin.weight.copy_(w.float())
            lin.bias.copy_(b.float())
    buf = {name: getattr(module, name).detach().float() for name in
           ("obs_scale", "obs_offset", "obs_mix_t", "action_low", "action_high")}
    return ExportedPolicy(net, buf["obs_scale"], buf["obs_offset"], buf["action_low"], buf["action_high"],
                          buf["obs_mix_t"].T).eval()


def export_pt2(module: nn.Module, path: str | Path) -> Path:
    """``torch.export`` program of the policy (batch dimension dynamic), loadable with ``torch.export.load``."""
    plain = _plain(module)
    n = int(module.obs_scale.numel())
    batch = torch.export.Dim("batch", min=1, max=1 << 20)
    program = torch.export.export(plain, (torch.zeros(2, n),), dynamic_shapes=({0: batch},))
    return write_atomic(path, lambda p: torch.export.save(program, str(p)))


def export_onnx(module: nn.Module, path: str | Path) -> Path:
    """ONNX model of the policy (input ``obs [batch, N_OBS]``, output ``action [batch, 4]``), at the
    installed ``onnx``'s opset."""
    import onnx
    plain = _plain(module)
    n = int(module.obs_scale.numel())
    opset = min(onnx.defs.onnx_opset_version(), 18)   # the exporter's tested range
    out = Path(path)

    def write(p: Path) -> None:
        # the exporter lists, as warnings, every torchvision operator it cannot register: noise here
        logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
        torch.onnx.export(plain, (torch.zeros(2, n),), str(p), input_names=["obs"], output_names=["action"],
                          dynamic_shapes=({0: torch.export.Dim("batch", min=1, max=1 << 20)},), opset_version=opset,
                          dynamo=True, external_data=False, verbose=False)
    write_atomic(out, write)
    onnx.checker.check_model(onnx.load(str(out)))
    return out


def export_c(module: nn.Module, path: str | Path) -> Path:
    text = c_header(module)
    return write_atomic(path, lambda p: p.write_text(text))


FORMATS = {"pt2": ("pt2", export_pt2), "onnx": ("onnx", export_onnx), "c": ("h", export_c)}


def export_all(module: nn.Module, folder: str | Path, formats=tuple(FORMATS), stem: str = "policy") -> dict[str, str]:
    """Write ``<stem>.pt2``, ``<stem>.onnx`` and ``<stem>.h`` (the chosen ``formats``) into ``folder``."""
    folder = Path(folder)
    unknown = sorted(set(formats) - set(FORMATS))
    if unknown:
        raise ConfigError("export_formats", f"unknown format {unknown[0]!r}; choose from {sorted(FORMATS)}")
    return {f: str(FORMATS[f][1](module, folder / f"{stem}.{FORMATS[f][0]}")) for f in formats}


def main(argv: list[str] | None = None) -> dict[str, str]:
    args = dict(a.split("=", 1) for a in (sys.argv[1:] if argv is None else argv))
    if "policy" not in args:
        raise SystemExit("usage: python -m quadtorch.policies.deploy policy=PATH/policy.pt [out=FOLDER] "
                         "[formats=pt2,onnx,c]")
    module = load_exported(args["policy"])
    formats = args["formats"].split(",") if "formats" in args else tuple(FORMATS)
    out = export_all(module, args.get("out", str(Path(args["policy"]).parent)), formats)
    for k, v in out.items():
        print(f"{k}: {v}")
    return out


if __name__ == "__main__":
    main()
