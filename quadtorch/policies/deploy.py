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
from quadtorch.utils.rotations import _SMALL_ANGLE_SQ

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
        if original == "FeaturePoseInputs" and not out:     # the fixed input layer: see input_layer()
            continue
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


def _c_geometry(g: nn.Module) -> str:
    """C99 source of :class:`~quadtorch.policies.geometry.FeaturePoseInputs` on the raw observation
    (double precision inside, as the layer computes): ``quadtorch_geometry(obs, out[16])``."""
    pts = g.points.detach().double()
    m, k = int(g.n_points), int(g.frames_used)

    def lit(v) -> str:                 # exact double literal
        return f"{float(v):.17g}"

    def vec(x: Tensor) -> str:
        return "{" + ", ".join(lit(v) for v in x.tolist()) + "}"

    def rows(x: Tensor) -> str:
        return "{" + ", ".join(vec(r) for r in x) + "}"
    alpha = float(g.alpha)
    clamp_r2 = (f"    if (r2 > {lit((1.0 - 1e-6) / (2.0 * alpha - 1.0))}) r2 = {lit((1.0 - 1e-6) / (2.0 * alpha - 1.0))};\n"
                if alpha > 0.5 else "")
    if getattr(g, "velocity_fit", False):     # least-squares slope over the distinct frames, as the layer
        velocity = f"""    double w[{k}], tm = 0.0, sw = 0.0, den = 0.0, v[3] = {{0.0, 0.0, 0.0}};
    w[0] = 1.0;
    for (int f = 1; f < {k}; ++f) {{
        double d = 0.0;
        for (int i = 0; i < 2 * {m}; ++i) {{
            double e = fabs((double)obs[(f - 1) * 2 * {m} + i] - (double)obs[f * 2 * {m} + i]);
            if (e > d) d = e;
        }}
        w[f] = d >= {lit(g.copy_tol)} ? w[f - 1] : 0.0;
    }}
    for (int f = 0; f < {k}; ++f) {{ tm += w[f] * (-{lit(g.dt)} * f); sw += w[f]; }}
    tm /= sw;
    for (int f = 0; f < {k}; ++f) {{
        double tc = w[f] * (-{lit(g.dt)} * f - tm);
        den += tc * tc;
        for (int c = 0; c < 3; ++c) v[c] += tc * p[f][c];
    }}
    for (int c = 0; c < 3; ++c) v[c] = den > 0.0 ? v[c] / (den > 1e-30 ? den : 1e-30) : 0.0;"""
    elif k < 3:
        velocity = f"""    double v[3];
    for (int c = 0; c < 3; ++c) v[c] = (p[0][c] - p[1][c]) / {lit(g.dt)};"""
    else:     # first order while the history holds copies of the first frame, as the layer
        velocity = f"""    double same = 0.0;
    for (int i = 0; i < 2 * {m}; ++i) {{
        double d = fabs((double)obs[2 * {m} + i] - (double)obs[4 * {m} + i]);
        if (d > same) same = d;
    }}
    double v[3];
    for (int c = 0; c < 3; ++c)
        v[c] = same < {lit(g.copy_tol)} ? (p[0][c] - p[1][c]) / {lit(g.dt)}
                           : (3.0 * p[0][c] - 4.0 * p[1][c] + p[2][c]) / {lit(2.0 * g.dt)};"""
    refine = ""
    helpers = ""
    if int(getattr(g, "refine", 0)) > 0:
        refine = f"""    /* Gauss-Newton on the bearing error (quadtorch.sensors.pose.refine_pose): a step is kept where it lowers it. */
    double cost = quadtorch_geo_errors(b, p, M, (double *)0);
    for (int it = 0; it < {int(g.refine)}; ++it) {{
        double Hm[6][6] = {{{{0.0}}}}, gr[6] = {{0.0}}, st[6], Mn[3][3], pn[3], E[3][3];
        for (int i = 0; i < {m}; ++i) {{
            double d[3], X[3], u[3], P[3][3], J[3][6];
            for (int c = 0; c < 3; ++c) d[c] = quadtorch_geo_points[i][c] - p[c];
            for (int r = 0; r < 3; ++r) X[r] = M[r][0] * d[0] + M[r][1] * d[1] + M[r][2] * d[2];
            double n = quadtorch_geo_norm3(X);
            if (n < 1e-12) n = 1e-12;
            for (int c = 0; c < 3; ++c) u[c] = X[c] / n;
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 3; ++c) P[r][c] = ((r == c ? 1.0 : 0.0) - u[r] * u[c]) / n;
            double S[3][3] = {{{{0.0, -X[2], X[1]}}, {{X[2], 0.0, -X[0]}}, {{-X[1], X[0], 0.0}}}};
            for (int r = 0; r < 3; ++r)
                for (int c = 0; c < 3; ++c) {{
                    double a1 = 0.0, a2 = 0.0;
                    for (int w = 0; w < 3; ++w) {{ a1 += P[r][w] * S[w][c]; a2 += P[r][w] * M[w][c]; }}
                    J[r][c] = -a1;
                    J[r][3 + c] = -a2;
                }}
            for (int r = 0; r < 3; ++r) {{
                double e = u[r] - b[i][r];
                for (int a = 0; a < 6; ++a) {{
                    gr[a] += J[r][a] * e;
                    for (int c = 0; c < 6; ++c) Hm[a][c] += J[r][a] * J[r][c];
                }}
            }}
        }}
        for (int a = 0; a < 6; ++a) Hm[a][a] += 1e-9;
        quadtorch_geo_solve6(Hm, gr, st);
        for (int a = 0; a < 6; ++a) st[a] = -st[a];
        quadtorch_geo_exp(st, E);
        for (int r = 0; r < 3; ++r)
            for (int c = 0; c < 3; ++c) Mn[r][c] = E[r][0] * M[0][c] + E[r][1] * M[1][c] + E[r][2] * M[2][c];
        for (int c = 0; c < 3; ++c) pn[c] = p[c] + st[3 + c];
        double cn = quadtorch_geo_errors(b, pn, Mn, (double *)0);
        if (cn < cost) {{
            cost = cn;
            for (int r = 0; r < 3; ++r) {{ p[r] = pn[r]; for (int c = 0; c < 3; ++c) M[r][c] = Mn[r][c]; }}
        }}
    }}
"""
        helpers = f"""/* x = H^-1 g for symmetric positive definite H (Cholesky), as quadtorch.sensors.pose.solve_spd. */
static void quadtorch_geo_solve6(double H[6][6], const double g[6], double x[6])
{{
    double L[6][6] = {{{{0.0}}}}, y[6];
    for (int j = 0; j < 6; ++j) {{
        double d = H[j][j];
        for (int k = 0; k < j; ++k) d -= L[j][k] * L[j][k];
        L[j][j] = sqrt(d > 1e-30 ? d : 1e-30);
        for (int i = j + 1; i < 6; ++i) {{
            double e = H[i][j];
            for (int k = 0; k < j; ++k) e -= L[i][k] * L[j][k];
            L[i][j] = e / L[j][j];
        }}
    }}
    for (int i = 0; i < 6; ++i) {{
        double e = g[i];
        for (int k = 0; k < i; ++k) e -= L[i][k] * y[k];
        y[i] = e / L[i][i];
    }}
    for (int i = 5; i >= 0; --i) {{
        double e = y[i];
        for (int k = i + 1; k < 6; ++k) e -= L[k][i] * x[k];
        x[i] = e / L[i][i];
    }}
}}

/* exp([w]x) of the first three entries of w (Rodrigues, Taylor branch near zero as quadtorch.utils.rotations). */
static void quadtorch_geo_exp(const double w[3], double E[3][3])
{{
    double th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2], a, c;
    if (th2 < {lit(_SMALL_ANGLE_SQ)}) {{
        a = 1.0 - th2 / 6.0;
        c = 0.5 - th2 / 24.0;
    }} else {{
        double th = sqrt(th2);
        a = sin(th) / th;
        c = (1.0 - cos(th)) / th2;
    }}
    double K[3][3] = {{{{0.0, -w[2], w[1]}}, {{w[2], 0.0, -w[0]}}, {{-w[1], w[0], 0.0}}}};
    for (int r = 0; r < 3; ++r)
        for (int s = 0; s < 3; ++s) {{
            double kk = K[r][0] * K[0][s] + K[r][1] * K[1][s] + K[r][2] * K[2][s];
            E[r][s] = (r == s ? 1.0 : 0.0) + a * K[r][s] + c * kk;
        }}
}}

"""
    return f"""#define QUADTORCH_GEO_POINTS {m}
static const double quadtorch_geo_points[{m}][3] = {rows(pts)};
static const double quadtorch_geo_R_cb[3][3] = {rows(g.R_cam_body.detach().double())};
static const double quadtorch_geo_p_scale[3] = {vec(g.p_scale.detach().double())};
static const double quadtorch_geo_p_offset[3] = {vec(g.p_offset.detach().double())};

static double quadtorch_geo_norm3(const double v[3]) {{ return sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]); }}

/* Bearing errors of the pose (p, M world -> camera) against the bearings b: their sum of squares,
 * and in *worst (unless a null pointer) the largest (the fit's residual). (C99: no const 2-D arrays.) */
static double quadtorch_geo_errors(double b[{m}][3], const double p[3], double M[3][3], double *worst)
{{
    double total = 0.0;
    if (worst) *worst = 0.0;
    for (int i = 0; i < {m}; ++i) {{
        double d[3], X[3];
        for (int c = 0; c < 3; ++c) d[c] = quadtorch_geo_points[i][c] - p[c];
        for (int r = 0; r < 3; ++r) X[r] = M[r][0] * d[0] + M[r][1] * d[1] + M[r][2] * d[2];
        double nX = quadtorch_geo_norm3(X);
        if (nX < 1e-12) nX = 1e-12;
        double e[3] = {{X[0] / nX - b[i][0], X[1] / nX - b[i][1], X[2] / nX - b[i][2]}};
        double res = quadtorch_geo_norm3(e);
        total += res * res;
        if (worst && res > *worst) *worst = res;
    }}
    return total;
}}

{helpers}
/* Pose (p, R body -> world) of one frame [x0, y0, x1, y1, ...] (normalised image coordinates) and
 * the largest bearing residual of the fit: unprojection, direct linear transform of the homography
 * (smallest eigenvector by repeated squaring), Gram-Schmidt{", Gauss-Newton" if refine else ""}, as quadtorch.sensors.pose. */
static double quadtorch_geo_pose(const float *frame, double p[3], double R[3][3])
{{
    double b[{m}][3], S[9][9] = {{{{0.0}}}}, B[9][9], T[9][9], h[9];
    for (int i = 0; i < {m}; ++i) {{
        double mx = (((double)frame[2 * i] + 1.0) * {lit(g.width / 2.0)} - {lit(g.cx)}) / {lit(g.fx)};
        double my = (((double)frame[2 * i + 1] + 1.0) * {lit(g.height / 2.0)} - {lit(g.cy)}) / {lit(g.fy)};
        double r2 = mx * mx + my * my;
{clamp_r2}        double q = 1.0 - {lit(2.0 * alpha - 1.0)} * r2;
        double mz = (1.0 - {lit(alpha * alpha)} * r2) / ({lit(alpha)} * sqrt(q > 1e-9 ? q : 1e-9) + {lit(1.0 - alpha)});
        double w = mz * mz + {lit(1.0 - g.xi * g.xi)} * r2;
        double kk = (mz * {lit(g.xi)} + sqrt(w > 1e-9 ? w : 1e-9)) / (mz * mz + r2);
        double X[3] = {{kk * mx, kk * my, kk * mz - {lit(g.xi)}}};
        double nX = quadtorch_geo_norm3(X);
        if (nX < 1e-9) nX = 1e-9;
        for (int c = 0; c < 3; ++c) b[i][c] = X[c] / nX;
        double x = quadtorch_geo_points[i][0], y = quadtorch_geo_points[i][1];
        double r[2][9] = {{{{0.0, 0.0, 0.0, -b[i][2] * x, -b[i][2] * y, -b[i][2], b[i][1] * x, b[i][1] * y, b[i][1]}},
                          {{b[i][2] * x, b[i][2] * y, b[i][2], 0.0, 0.0, 0.0, -b[i][0] * x, -b[i][0] * y, -b[i][0]}}}};
        for (int e = 0; e < 2; ++e)
            for (int u = 0; u < 9; ++u)
                for (int v = 0; v < 9; ++v) S[u][v] += r[e][u] * r[e][v];
    }}
    double tr = 0.0;
    for (int u = 0; u < 9; ++u) tr += S[u][u];
    for (int u = 0; u < 9; ++u)
        for (int v = 0; v < 9; ++v) B[u][v] = (u == v ? tr : 0.0) - S[u][v];
    for (int it = 0; it < {int(g.squarings)}; ++it) {{
        double t2 = 0.0;
        for (int u = 0; u < 9; ++u)
            for (int v = 0; v < 9; ++v) {{
                double acc = 0.0;
                for (int w = 0; w < 9; ++w) acc += B[u][w] * B[w][v];
                T[u][v] = acc;
            }}
        for (int u = 0; u < 9; ++u) t2 += T[u][u];
        if (t2 < 1e-30) t2 = 1e-30;
        for (int u = 0; u < 9; ++u)
            for (int v = 0; v < 9; ++v) B[u][v] = T[u][v] / t2;
    }}
    int col = 0;
    for (int u = 1; u < 9; ++u) if (B[u][u] > B[col][col]) col = u;
    double nh = 0.0;
    for (int u = 0; u < 9; ++u) {{ h[u] = B[u][col]; nh += h[u] * h[u]; }}
    nh = sqrt(nh);
    if (nh < 1e-30) nh = 1e-30;
    for (int u = 0; u < 9; ++u) h[u] /= nh;
    double h1[3] = {{h[0], h[3], h[6]}}, h2[3] = {{h[1], h[4], h[7]}}, h3[3] = {{h[2], h[5], h[8]}};
    double s = 0.5 * (quadtorch_geo_norm3(h1) + quadtorch_geo_norm3(h2)), dot = 0.0;
    for (int i = 0; i < {m}; ++i)
        for (int c = 0; c < 3; ++c)
            dot += (h1[c] * quadtorch_geo_points[i][0] + h2[c] * quadtorch_geo_points[i][1] + h3[c]) * b[i][c];
    double sign = dot >= 0.0 ? 1.0 : -1.0;
    s = (s > 1e-30 ? s : 1e-30) * sign;
    double e1[3], e2[3], e3[3], t[3], n1, n2, d12 = 0.0;
    for (int c = 0; c < 3; ++c) {{ e1[c] = h1[c] / s; e2[c] = h2[c] / s; t[c] = h3[c] / s; }}
    n1 = quadtorch_geo_norm3(e1);
    if (n1 < 1e-30) n1 = 1e-30;
    for (int c = 0; c < 3; ++c) e1[c] /= n1;
    for (int c = 0; c < 3; ++c) d12 += e2[c] * e1[c];
    for (int c = 0; c < 3; ++c) e2[c] -= d12 * e1[c];
    n2 = quadtorch_geo_norm3(e2);
    if (n2 < 1e-30) n2 = 1e-30;
    for (int c = 0; c < 3; ++c) e2[c] /= n2;
    e3[0] = e1[1] * e2[2] - e1[2] * e2[1];
    e3[1] = e1[2] * e2[0] - e1[0] * e2[2];
    e3[2] = e1[0] * e2[1] - e1[1] * e2[0];
    double M[3][3];    /* world -> camera, columns e1 e2 e3 */
    for (int r = 0; r < 3; ++r) {{ M[r][0] = e1[r]; M[r][1] = e2[r]; M[r][2] = e3[r]; }}
    for (int r = 0; r < 3; ++r) p[r] = -(M[0][r] * t[0] + M[1][r] * t[1] + M[2][r] * t[2]);
{refine}    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) {{
            double acc = 0.0;
            for (int w = 0; w < 3; ++w) acc += M[w][r] * quadtorch_geo_R_cb[w][c];
            R[r][c] = acc;
        }}
    double worst;
    quadtorch_geo_errors(b, p, M, &worst);
    return worst;
}}

/* The geometric input layer: [p scaled to the box, vec(R), v / v_bound, flag] from the newest {k} frames. */
static void quadtorch_geometry(const float obs[QUADTORCH_N_OBS], float out[16])
{{
    double p[{k}][3], R[{k}][3][3];
    int ok = 1;
    for (int f = 0; f < {k}; ++f)
        if (!(quadtorch_geo_pose(obs + f * 2 * {m}, p[f], R[f]) < {lit(g.max_residual)})) ok = 0;
{velocity}
    double st[15];
    for (int c = 0; c < 3; ++c) st[c] = p[0][c] * quadtorch_geo_p_scale[c] + quadtorch_geo_p_offset[c];
    for (int r = 0; r < 3; ++r)
        for (int c = 0; c < 3; ++c) st[3 + 3 * r + c] = R[0][r][c];
    for (int c = 0; c < 3; ++c) st[12 + c] = v[c] / {lit(g.v_bound)};
    for (int i = 0; i < 15; ++i) {{
        double z = st[i] < -3.0 ? -3.0 : (st[i] > 3.0 ? 3.0 : st[i]);
        out[i] = ok ? (float)z : 0.0f;
    }}
    out[15] = ok ? 1.0f : 0.0f;
}}

"""


def input_layer(module: nn.Module) -> nn.Module | None:
    """An eager copy of the fixed input layer in front of an exported policy's MLP (the features'
    geometric pose layer, :mod:`quadtorch.policies.geometry`), or ``None``."""
    from quadtorch.policies.geometry import FeaturePoseInputs
    for m in module.modules():
        if getattr(m, "original_name", type(m).__name__) == "FeaturePoseInputs":
            return FeaturePoseInputs.from_module(m)
    return None


def folded_layers(module: nn.Module) -> list[tuple[Tensor, Tensor, str | None]]:
    """The MLP's layers with the observation affine and mix folded into the first one (float64):
    ``W1 M diag(s) raw + (W1 M o + b1)`` for ``x = M (raw * s + o)``."""
    layers = _layers(module)
    s = module.obs_scale.detach().double()
    o = module.obs_offset.detach().double()
    M = module.obs_mix_t.detach().double().T
    W1, b1, act = layers[0]
    n = s.numel()             # columns past the observation's: the input layer's extra values, as they are
    Wo = W1[:, :n]
    layers[0] = (torch.cat(((Wo @ M) * s, W1[:, n:]), dim=1), b1 + Wo @ (M @ o), act)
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
    geometry = input_layer(module)
    layers = folded_layers(module)
    n_obs = int(module.obs_scale.numel())
    n_in = layers[0][0].shape[1]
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
    body = []
    if geometry is not None:
        parts.append(_c_geometry(geometry))
    body += [f"static inline void quadtorch_policy(const float obs[QUADTORCH_N_OBS], float action[4])\n{{\n",
             f"    float a[{width}], b[{width}];\n", "    float *out = a;\n"]
    if geometry is not None:     # the MLP reads [obs, the geometric layer's values]
        body.append(f"    float x[{n_in}];\n    for (int i = 0; i < {n_obs}; ++i) x[i] = obs[i];\n"
                    f"    quadtorch_geometry(obs, x + {n_obs});\n    const float *in = x;\n")
    else:
        body.append("    const float *in = obs;\n")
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
    inputs = input_layer(module)
    if inputs is not None:
        net = nn.Sequential(inputs.float(), *net)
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
        for name in ("onnxscript", "onnx_ir"):       # their optimiser passes log every step at INFO
            logging.getLogger(name).setLevel(logging.WARNING)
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
    folder.mkdir(parents=True, exist_ok=True)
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
