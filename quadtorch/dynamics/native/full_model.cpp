// The full quadrotor model of quadtorch/dynamics/full.py over one control interval, for many
// vehicles at once, forward only (no autograd): what the surrogate-gradient step and every
// rollout without gradients need. Same equations, same order of operations as full.py (the tests
// compare the two); quadtorch/dynamics/native/__init__.py builds this file with the system C++
// compiler (against torch's headers) and loads it as the torch custom op ``quadtorch::full_interval``.
//
// Layout: L vehicles share one SIMD register (GCC vector extensions), a group of L vehicles
// keeps its whole state in registers over all integration steps of the interval; groups run in
// parallel (OpenMP, the thread pool torch itself uses). Inputs are the QuadState tensors and the
// two commands, each a row per vehicle with its own row stride ``rs`` (the kernel's own output
// rows come back in without a copy); the output is one row of NS values per vehicle (and one for
// the split state).
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <optional>
#include <string>
#include <tuple>

#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <torch/library.h>

namespace {

// Row layout of the per-vehicle parameters (``vehicle`` [B, NV], B = 1 or N), see __init__.py.
enum { KF = 0, KD = 1, MASS = 4, J = 5, JINV = 8, TAU = 11, EXT = 12, JC = 15, KC = 18, MASSC = 21, NV = 22 };
// One output row per vehicle: p, R (row-major), v, omega, motor, acc.
enum { OP = 0, OR = 3, OV = 12, OW = 15, OM = 18, OA = 22, NS = 25 };
// The vehicle-independent constants (``constants`` [NC]).
enum { A = 0, AINV = 16, DIRS = 32, KF0 = 36, FMIN, FMAX, WMIN, WMAX, JROT, GRAV, DT, SMALL, NC };

// One Newton step of the polar decomposition, 1.5 R - 0.5 R (R^T R): R re-orthonormalised.
template <typename T, typename V>
void polar_step(const V r[9], V o[9]) {
  V rtr[9];
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++) rtr[3 * i + j] = r[j] * r[i] + r[3 + j] * r[3 + i] + r[6 + j] * r[6 + i];
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++)
      o[3 * i + j] = T(1.5) * r[3 * i + j] - T(0.5) * (rtr[j] * r[3 * i] + rtr[3 + j] * r[3 * i + 1] + rtr[6 + j] * r[3 * i + 2]);
}

// ``split_at`` (>= 0, with no ``split`` rows): the step where every vehicle's command changes;
// ``renorm``: the attitude is re-orthonormalised there too, so that the call gives what two
// calls give, one per command (each re-orthonormalising at its end), bit for bit.
template <typename T, int L>
void interval(int64_t N, int n_sub, int nthreads, const T *veh, int64_t vstride, const T *cst,
              const int64_t *split, int64_t split_at, bool renorm, const T *p, const T *R, const T *v, const T *om,
              const T *mo, const T *ac, const T *before, const T *after, const int64_t *rs, T *out, T *mid) {
  typedef T V __attribute__((vector_size(sizeof(T) * L)));
  const int64_t groups = (N + L - 1) / L;
  // threads only where the work outweighs OpenMP's fork/join (small batches run on one thread)
  #pragma omp parallel for schedule(static) num_threads(nthreads) if (nthreads > 1 && N * n_sub >= 8192)
  for (int64_t g = 0; g < groups; g++) {
    const int64_t i0 = g * L;
    const int nl = N - i0 < L ? int(N - i0) : L;
    V x[3], r[9], u[3], w[3], m[4], a[3], c0[4], c1[4], q[NV], sp;
    for (int l = 0; l < L; l++) {
      const int64_t i = i0 + (l < nl ? l : 0);   // padding lanes repeat a vehicle and are never written back
      for (int k = 0; k < 3; k++) {
        x[k][l] = p[rs[0] * i + k]; u[k][l] = v[rs[2] * i + k]; w[k][l] = om[rs[3] * i + k]; a[k][l] = ac[rs[5] * i + k];
      }
      for (int k = 0; k < 9; k++) r[k][l] = R[rs[1] * i + k];
      for (int k = 0; k < 4; k++) { m[k][l] = mo[rs[4] * i + k]; c0[k][l] = before[rs[6] * i + k]; c1[k][l] = after[rs[7] * i + k]; }
      for (int k = 0; k < NV; k++) q[k][l] = veh[i * vstride + k];
      sp[l] = split ? T(split[i]) : T(split_at >= 0 ? split_at : n_sub);
    }
    V decay;   // exp(-dt / tau), rounded once from double as full.py does for a float tau
    for (int l = 0; l < L; l++) decay[l] = T(std::exp(-double(cst[DT]) / double(q[TAU][l])));
    const T dt = cst[DT], fmin = cst[FMIN], fmax = cst[FMAX], kf = cst[KF0], wmin = cst[WMIN], wmax = cst[WMAX];
    for (int s = 0; s < n_sub; s++) {
      if (renorm && s == split_at) {   // the end of the first command's steps
        V rn[9];
        polar_step<T>(r, rn);
        for (int k = 0; k < 9; k++) r[k] = rn[k];
      }
      if (mid)   // the state at the split, where the surrogate backward needs it
        for (int l = 0; l < nl; l++)
          if (sp[l] == T(s)) {
            T *o = mid + NS * (i0 + l);
            for (int k = 0; k < 3; k++) { o[OP + k] = x[k][l]; o[OV + k] = u[k][l]; o[OW + k] = w[k][l]; o[OA + k] = a[k][l]; }
            for (int k = 0; k < 9; k++) o[OR + k] = r[k][l];
            for (int k = 0; k < 4; k++) o[OM + k] = m[k][l];
          }
      const auto now = (V{} + T(s)) < sp;
      V c[4];
      for (int k = 0; k < 4; k++) c[k] = now ? c0[k] : c1[k];
      // 1. body-rate controller and mixer (the controller's own model of the vehicle)
      const V jw[3] = {q[JC] * w[0], q[JC + 1] * w[1], q[JC + 2] * w[2]};
      const V wr[4] = {c[0] * q[MASSC],
                       q[JC] * q[KC] * (c[1] - w[0]) + (w[1] * jw[2] - w[2] * jw[1]),
                       q[JC + 1] * q[KC + 1] * (c[2] - w[1]) + (w[2] * jw[0] - w[0] * jw[2]),
                       q[JC + 2] * q[KC + 2] * (c[3] - w[2]) + (w[0] * jw[1] - w[1] * jw[0])};
      V wc[4], ft[4];
      for (int k = 0; k < 4; k++) {
        const T *row = cst + AINV + 4 * k;
        V f = row[0] * wr[0] + row[1] * wr[1] + row[2] * wr[2] + row[3] * wr[3];
        f = (f < fmin ? fmin : (f > fmax ? fmax : f)) / kf;
        V root;
        for (int l = 0; l < L; l++) root[l] = std::sqrt(f[l]);
        wc[k] = root < wmin ? wmin : (root > wmax ? wmax : root);
        ft[k] = q[KF] * m[k] * m[k];                     // 2. rotor thrusts from the current speeds
      }
      V wrench[4];
      for (int k = 0; k < 4; k++) {
        const T *row = cst + A + 4 * k;
        wrench[k] = row[0] * ft[0] + row[1] * ft[1] + row[2] * ft[2] + row[3] * ft[3];
      }
      // 3. body-frame drag, v_B = R^T v
      V fb[3];
      for (int k = 0; k < 3; k++) {
        const V vb = r[k] * u[0] + r[3 + k] * u[1] + r[6 + k] * u[2];
        fb[k] = -q[KD + k] * vb * (vb < 0 ? -vb : vb);
      }
      fb[2] = fb[2] + wrench[0];
      V tz = cst[DIRS] * ((wc[0] - m[0]) / q[TAU]);        // rotor reaction torque
      for (int k = 1; k < 4; k++) tz = tz + cst[DIRS + k] * ((wc[k] - m[k]) / q[TAU]);
      tz = cst[JROT] * tz;
      // 4. rigid body: explicit Euler, exact exponential map for the attitude
      for (int k = 0; k < 3; k++) a[k] = (r[3 * k] * fb[0] + r[3 * k + 1] * fb[1] + r[3 * k + 2] * fb[2]) / q[MASS];
      a[2] = a[2] - cst[GRAV];
      for (int k = 0; k < 3; k++) a[k] = a[k] + q[EXT + k];
      const V jv[3] = {q[J] * w[0], q[J + 1] * w[1], q[J + 2] * w[2]};
      const V tq[3] = {wrench[1] - (w[1] * jv[2] - w[2] * jv[1]), wrench[2] - (w[2] * jv[0] - w[0] * jv[2]),
                       wrench[3] - (w[0] * jv[1] - w[1] * jv[0]) + tz};
      const V X = dt * w[0], Y = dt * w[1], Z = dt * w[2], th = X * X + Y * Y + Z * Z;
      V sa = 1 - th / 6, cb = T(0.5) - th / 24;            // Rodrigues' coefficients, Taylor near zero
      for (int l = 0; l < L; l++)
        if (!(th[l] < cst[SMALL])) { const T t = std::sqrt(th[l]); sa[l] = std::sin(t) / t; cb[l] = (1 - std::cos(t)) / th[l]; }
      const V E[9] = {1 - cb * (Y * Y + Z * Z), cb * (X * Y) - sa * Z, cb * (X * Z) + sa * Y,
                      cb * (X * Y) + sa * Z, 1 - cb * (X * X + Z * Z), cb * (Y * Z) - sa * X,
                      cb * (X * Z) - sa * Y, cb * (Y * Z) + sa * X, 1 - cb * (X * X + Y * Y)};
      V rn[9];
      for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++) rn[3 * i + j] = E[j] * r[3 * i] + E[3 + j] * r[3 * i + 1] + E[6 + j] * r[3 * i + 2];
      for (int k = 0; k < 9; k++) r[k] = rn[k];
      for (int k = 0; k < 3; k++) {
        x[k] = x[k] + dt * u[k];
        u[k] = u[k] + dt * a[k];
        w[k] = w[k] + dt * (q[JINV + k] * tq[k]);
      }
      for (int k = 0; k < 4; k++) {                        // 5. exact first-order rotor step
        const V mk = wc[k] + (m[k] - wc[k]) * decay;
        m[k] = mk < wmin ? wmin : (mk > wmax ? wmax : mk);
      }
    }
    V rn[9];   // re-orthonormalised at the end of the interval
    polar_step<T>(r, rn);
    for (int k = 0; k < 9; k++)
      for (int l = 0; l < nl; l++) out[NS * (i0 + l) + OR + k] = rn[k][l];
    for (int l = 0; l < nl; l++) {
      T *o = out + NS * (i0 + l);
      for (int k = 0; k < 3; k++) { o[OP + k] = x[k][l]; o[OV + k] = u[k][l]; o[OW + k] = w[k][l]; o[OA + k] = a[k][l]; }
      for (int k = 0; k < 4; k++) o[OM + k] = m[k][l];
    }
  }
}

// The op's CPU kernel: checks, output rows, and one call of ``interval`` (C++ throughout: at a few
// vehicles the call, not the integration, is most of an interval).
void refuse_unless(bool ok, const char *name, std::initializer_list<int64_t> shape, const at::Tensor &t,
                   const char *dtype) {
  if (ok) return;
  std::string want = "(";
  for (auto d : shape) want += std::to_string(d) + ", ";
  want = want.substr(0, want.size() - 2) + (shape.size() == 1 ? ",)" : ")");
  TORCH_CHECK_VALUE(false, "quadtorch::full_interval: ", name, " must be a CPU tensor of shape ", want, " and ", dtype,
                    ", got ", t.sizes(), " ", t.scalar_type(), " on ", t.device());
}

// ``t`` as the kernel reads it: a row per vehicle, compact inside the row (any row stride, 0 for
// a broadcast); a copy only where it is not.
at::Tensor compact(const at::Tensor &t) {
  return t.stride(-1) == 1 && (t.dim() < 3 || t.stride(-2) == t.size(-1)) ? t : t.contiguous();
}

std::tuple<at::Tensor, at::Tensor> full_interval(const at::Tensor &p, const at::Tensor &R, const at::Tensor &v,
                                                 const at::Tensor &omega, const at::Tensor &motor,
                                                 const at::Tensor &acc, const at::Tensor &before,
                                                 const at::Tensor &after, const std::optional<at::Tensor> &split,
                                                 const at::Tensor &vehicle, const at::Tensor &constants,
                                                 int64_t n_substeps, bool keep_split, int64_t split_at,
                                                 bool renorm_at_split) {
  const int64_t n = p.size(0);
  const auto dtype = p.scalar_type();
  const bool f64 = dtype == at::kDouble;
  const char *dname = f64 ? "torch.float64" : "torch.float32";
  TORCH_CHECK_VALUE(dtype == at::kFloat || f64, "quadtorch::full_interval: p must be float32 or float64, got ", dtype);
  const at::Tensor *rows_in[8] = {&p, &R, &v, &omega, &motor, &acc, &before, &after};
  const char *names[8] = {"p", "R", "v", "omega", "motor", "acc", "before", "after"};
  const int tails[8] = {3, 3, 3, 3, 4, 3, 4, 4};
  at::Tensor rows[8];
  for (int i = 0; i < 8; i++) {
    const at::Tensor &t = *rows_in[i];
    const bool matrix = i == 1;
    const bool ok = t.scalar_type() == dtype && t.is_cpu() && t.dim() == (matrix ? 3 : 2) && t.size(0) == n &&
                    t.size(1) == tails[i] && (!matrix || t.size(2) == 3);
    if (matrix) refuse_unless(ok, names[i], {n, 3, 3}, t, dname);
    else refuse_unless(ok, names[i], {n, tails[i]}, t, dname);
    rows[i] = compact(t);
  }
  refuse_unless(vehicle.scalar_type() == dtype && vehicle.is_cpu() && vehicle.dim() == 2 &&
                    (vehicle.size(0) == n || vehicle.size(0) == 1) && vehicle.size(1) == NV,
                "vehicle", {n, NV}, vehicle, dname);
  refuse_unless(constants.scalar_type() == dtype && constants.is_cpu() && constants.dim() == 1 && constants.size(0) == NC,
                "constants", {NC}, constants, dname);
  at::Tensor sp;
  if (split.has_value()) {
    const at::Tensor &s = *split;
    refuse_unless(!s.is_floating_point() && s.is_cpu() && s.dim() == 1 && s.size(0) == n, "split", {n}, s,
                  "an integer dtype");
    sp = s.to(at::kLong).contiguous();
  }
  TORCH_CHECK_VALUE(split_at < 0 || (!split.has_value() && split_at <= n_substeps),
                    "quadtorch::full_interval: split_at must be -1 or, without split, a step in [0, n_substeps], got ",
                    split_at);
  TORCH_CHECK_VALUE(!renorm_at_split || (split_at > 0 && split_at < n_substeps),
                    "quadtorch::full_interval: renorm_at_split needs split_at strictly inside the interval, got ", split_at);
  const at::Tensor veh = vehicle.contiguous(), cst = constants.contiguous();
  at::Tensor out = at::empty({n, NS}, p.options());
  at::Tensor mid = at::empty(keep_split ? at::IntArrayRef{n, NS} : at::IntArrayRef{0}, p.options());
  int64_t rs[8];
  for (int i = 0; i < 8; i++) rs[i] = rows[i].stride(0);
  const int64_t vstride = vehicle.size(0) > 1 ? NV : 0;
  const int64_t *spp = sp.defined() ? sp.data_ptr<int64_t>() : nullptr;
  const int threads = at::get_num_threads();
  if (f64) {
    const double *d[8];
    for (int i = 0; i < 8; i++) d[i] = rows[i].data_ptr<double>();
    interval<double, 4>(n, int(n_substeps), threads, veh.data_ptr<double>(), vstride, cst.data_ptr<double>(), spp,
                        split_at, renorm_at_split, d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7], rs, out.data_ptr<double>(),
                        keep_split ? mid.data_ptr<double>() : nullptr);
  } else {
    const float *d[8];
    for (int i = 0; i < 8; i++) d[i] = rows[i].data_ptr<float>();
    interval<float, 8>(n, int(n_substeps), threads, veh.data_ptr<float>(), vstride, cst.data_ptr<float>(), spp,
                       split_at, renorm_at_split, d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7], rs, out.data_ptr<float>(),
                       keep_split ? mid.data_ptr<float>() : nullptr);
  }
  return {out, mid};
}

}  // namespace

// The schema is defined in __init__.py (with the op's fake for tracing); this is its CPU kernel.
TORCH_LIBRARY_IMPL(quadtorch, CPU, m) { m.impl("full_interval", &full_interval); }

extern "C" {
int quadtorch_layout(int which) { return which == 0 ? int(NV) : which == 1 ? int(NC) : int(NS); }
}
