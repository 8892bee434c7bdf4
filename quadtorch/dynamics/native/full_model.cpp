// The full quadrotor model of quadtorch/dynamics/full.py over one control interval, for many
// vehicles at once: the forward pass (what the surrogate-gradient step and every rollout without
// gradients need) and its vector-Jacobian product (BPTT through the full model, grad=full). Same
// equations, same order of operations as full.py; the backward gives what autograd through it
// gives (the tests compare both); quadtorch/dynamics/native/__init__.py builds this file with the
// system C++ compiler (against torch's headers) and loads it as the torch custom ops
// ``quadtorch::full_interval`` and ``quadtorch::full_interval_vjp``. The end of the file holds a second,
// unrelated pair: the policy's ReLU MLP forward and backward (``quadtorch::mlp_relu``), kept in this
// file because each source file the build compiles parses torch's headers again.
//
// Layout: L vehicles share one SIMD register (GCC vector extensions), a group of L vehicles
// keeps its whole state in registers over all integration steps of the interval; groups run in
// parallel (OpenMP, the thread pool torch itself uses). Inputs are the QuadState tensors and the
// two commands, each a row per vehicle with its own row stride ``rs`` (the kernel's own output
// rows come back in without a copy); the output is one row of NS values per vehicle (and one for
// the split state).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <initializer_list>
#include <optional>
#include <string>
#include <tuple>
#include <type_traits>
#include <vector>

#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/addmm.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/mm.h>
#include <ATen/ops/relu.h>
#include <ATen/ops/sum.h>
#include <ATen/ops/threshold_backward.h>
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

// What one integration step computes besides the next state: the backward recomputes a step
// from its stored start and needs these again.
// L lanes of T (GCC vector extensions); templates take T and L, as a vector type passed as a
// template argument loses its attribute.
template <typename T, int L>
struct Vec {
  typedef T type __attribute__((vector_size(sizeof(T) * L)));
};

template <typename T, int L>
struct Step {
  typedef typename Vec<T, L>::type V;
  V jw[3], fr[4], root[4], wc[4], vb[3], fb[3], jv[3], X, Y, Z, th, sa, cb, E[9], mk[4];
};

// One integration step of the full model (full.py's ``_substep``) on a group of vehicles, in
// place: the same operations in the same order as the torch code (so the values agree to rounding).
template <typename T, int L, typename V = typename Vec<T, L>::type>
inline void substep(const T *cst, const V *q, const V &decay, const V c[4], V x[3], V r[9], V u[3], V w[3], V m[4],
                    V a[3], Step<T, L> &k) {
  const T dt = cst[DT], fmin = cst[FMIN], fmax = cst[FMAX], kf = cst[KF0], wmin = cst[WMIN], wmax = cst[WMAX];
  // 1. body-rate controller and mixer (the controller's own model of the vehicle)
  for (int i = 0; i < 3; i++) k.jw[i] = q[JC + i] * w[i];
  const V wr[4] = {c[0] * q[MASSC],
                   q[JC] * q[KC] * (c[1] - w[0]) + (w[1] * k.jw[2] - w[2] * k.jw[1]),
                   q[JC + 1] * q[KC + 1] * (c[2] - w[1]) + (w[2] * k.jw[0] - w[0] * k.jw[2]),
                   q[JC + 2] * q[KC + 2] * (c[3] - w[2]) + (w[0] * k.jw[1] - w[1] * k.jw[0])};
  V ft[4];
  for (int i = 0; i < 4; i++) {
    const T *row = cst + AINV + 4 * i;
    const V f = row[0] * wr[0] + row[1] * wr[1] + row[2] * wr[2] + row[3] * wr[3];
    k.fr[i] = f;
    const V fq = (f < fmin ? fmin : (f > fmax ? fmax : f)) / kf;
    for (int l = 0; l < L; l++) k.root[i][l] = std::sqrt(fq[l]);
    k.wc[i] = k.root[i] < wmin ? wmin : (k.root[i] > wmax ? wmax : k.root[i]);
    ft[i] = q[KF] * m[i] * m[i];                     // 2. rotor thrusts from the current speeds
  }
  V wrench[4];
  for (int i = 0; i < 4; i++) {
    const T *row = cst + A + 4 * i;
    wrench[i] = row[0] * ft[0] + row[1] * ft[1] + row[2] * ft[2] + row[3] * ft[3];
  }
  // 3. body-frame drag, v_B = R^T v
  for (int i = 0; i < 3; i++) {
    k.vb[i] = r[i] * u[0] + r[3 + i] * u[1] + r[6 + i] * u[2];
    k.fb[i] = -q[KD + i] * k.vb[i] * (k.vb[i] < 0 ? -k.vb[i] : k.vb[i]);
  }
  k.fb[2] = k.fb[2] + wrench[0];
  V tz = cst[DIRS] * ((k.wc[0] - m[0]) / q[TAU]);        // rotor reaction torque
  for (int i = 1; i < 4; i++) tz = tz + cst[DIRS + i] * ((k.wc[i] - m[i]) / q[TAU]);
  tz = cst[JROT] * tz;
  // 4. rigid body: explicit Euler, exact exponential map for the attitude
  for (int i = 0; i < 3; i++) a[i] = (r[3 * i] * k.fb[0] + r[3 * i + 1] * k.fb[1] + r[3 * i + 2] * k.fb[2]) / q[MASS];
  a[2] = a[2] - cst[GRAV];
  for (int i = 0; i < 3; i++) a[i] = a[i] + q[EXT + i];
  for (int i = 0; i < 3; i++) k.jv[i] = q[J + i] * w[i];
  const V tq[3] = {wrench[1] - (w[1] * k.jv[2] - w[2] * k.jv[1]), wrench[2] - (w[2] * k.jv[0] - w[0] * k.jv[2]),
                   wrench[3] - (w[0] * k.jv[1] - w[1] * k.jv[0]) + tz};
  k.X = dt * w[0], k.Y = dt * w[1], k.Z = dt * w[2];
  const V X = k.X, Y = k.Y, Z = k.Z;
  k.th = X * X + Y * Y + Z * Z;
  k.sa = 1 - k.th / 6, k.cb = T(0.5) - k.th / 24;        // Rodrigues' coefficients, Taylor near zero
  for (int l = 0; l < L; l++)
    if (!(k.th[l] < cst[SMALL])) {
      const T t = std::sqrt(k.th[l]);
      k.sa[l] = std::sin(t) / t;
      k.cb[l] = (1 - std::cos(t)) / k.th[l];
    }
  const V sa = k.sa, cb = k.cb;
  const V E[9] = {1 - cb * (Y * Y + Z * Z), cb * (X * Y) - sa * Z, cb * (X * Z) + sa * Y,
                  cb * (X * Y) + sa * Z, 1 - cb * (X * X + Z * Z), cb * (Y * Z) - sa * X,
                  cb * (X * Z) - sa * Y, cb * (Y * Z) + sa * X, 1 - cb * (X * X + Y * Y)};
  for (int i = 0; i < 9; i++) k.E[i] = E[i];
  V rn[9];
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++) rn[3 * i + j] = E[j] * r[3 * i] + E[3 + j] * r[3 * i + 1] + E[6 + j] * r[3 * i + 2];
  for (int i = 0; i < 9; i++) r[i] = rn[i];
  for (int i = 0; i < 3; i++) {
    x[i] = x[i] + dt * u[i];
    u[i] = u[i] + dt * a[i];
    w[i] = w[i] + dt * (q[JINV + i] * tq[i]);
  }
  for (int i = 0; i < 4; i++) {                        // 5. exact first-order rotor step
    k.mk[i] = k.wc[i] + (m[i] - k.wc[i]) * decay;
    m[i] = k.mk[i] < wmin ? wmin : (k.mk[i] > wmax ? wmax : k.mk[i]);
  }
}

// The inputs of one interval: rows of the QuadState tensors and the two commands (each with its
// row stride ``rs``), the per-vehicle parameter rows and the constants. ``split_at`` (>= 0, with no
// ``split`` rows): the step where every vehicle's command changes; ``renorm``: the attitude is
// re-orthonormalised there too, so that the call gives what two calls give, one per command (each
// re-orthonormalising at its end), bit for bit.
template <typename T>
struct Rows {
  const T *p, *R, *v, *om, *mo, *ac, *before, *after;
  int64_t rs[8];
  const T *veh;
  int64_t vstride;
  const T *cst;
  const int64_t *split;
  int64_t split_at;
  bool renorm;
  int n_sub;
};

// The state of a group of L vehicles (one per SIMD lane), its commands and its parameters.
template <typename T, int L>
struct Group {
  typedef typename Vec<T, L>::type V;
  V x[3], r[9], u[3], w[3], m[4], a[3], c0[4], c1[4], q[NV], sp, decay;

  Group(const Rows<T> &in, int64_t i0, int nl) {
    const int64_t *rs = in.rs;
    for (int l = 0; l < L; l++) {
      const int64_t i = i0 + (l < nl ? l : 0);   // padding lanes repeat a vehicle and are never written back
      for (int k = 0; k < 3; k++) {
        x[k][l] = in.p[rs[0] * i + k]; u[k][l] = in.v[rs[2] * i + k]; w[k][l] = in.om[rs[3] * i + k];
        a[k][l] = in.ac[rs[5] * i + k];
      }
      for (int k = 0; k < 9; k++) r[k][l] = in.R[rs[1] * i + k];
      for (int k = 0; k < 4; k++) {
        m[k][l] = in.mo[rs[4] * i + k]; c0[k][l] = in.before[rs[6] * i + k]; c1[k][l] = in.after[rs[7] * i + k];
      }
      for (int k = 0; k < NV; k++) q[k][l] = in.veh[i * in.vstride + k];
      sp[l] = in.split ? T(in.split[i]) : T(in.split_at >= 0 ? in.split_at : in.n_sub);
    }
    // exp(-dt / tau), rounded once from double as full.py does for a float tau
    for (int l = 0; l < L; l++) decay[l] = T(std::exp(-double(in.cst[DT]) / double(q[TAU][l])));
  }

  // Step ``s``'s command, in ``c``.
  void command(int s, V c[4]) const {
    const auto now = (V{} + T(s)) < sp;
    for (int k = 0; k < 4; k++) c[k] = now ? c0[k] : c1[k];
  }

  // The interval's integration steps on the group's state, in place; ``at(s)`` sees the state at
  // the start of step ``s`` (re-orthonormalised at the split where asked), ``pre`` (where given)
  // keeps the attitude from before that re-orthonormalisation.
  template <typename At>
  void run(const Rows<T> &in, At at, V *pre = nullptr) {
    for (int s = 0; s < in.n_sub; s++) {
      if (in.renorm && s == in.split_at) {   // the end of the first command's steps
        V rn[9];
        if (pre)
          for (int k = 0; k < 9; k++) pre[k] = r[k];
        polar_step<T>(r, rn);
        for (int k = 0; k < 9; k++) r[k] = rn[k];
      }
      at(s);
      V c[4];
      command(s, c);
      Step<T, L> k;
      substep<T, L>(in.cst, q, decay, c, x, r, u, w, m, a, k);
    }
  }
};

// Threads only where the work outweighs OpenMP's fork/join (small batches run on one thread).
inline bool threaded(int nthreads, int64_t N, int n_sub) { return nthreads > 1 && N * n_sub >= 8192; }

template <typename T, int L>
void interval(int64_t N, int nthreads, const Rows<T> &in, T *out, T *mid) {
  typedef typename Vec<T, L>::type V;
  const int64_t groups = (N + L - 1) / L;
  #pragma omp parallel for schedule(static) num_threads(nthreads) if (threaded(nthreads, N, in.n_sub))
  for (int64_t g = 0; g < groups; g++) {
    const int64_t i0 = g * L;
    const int nl = N - i0 < L ? int(N - i0) : L;
    Group<T, L> G(in, i0, nl);
    V *x = G.x, *r = G.r, *u = G.u, *w = G.w, *m = G.m, *a = G.a;
    G.run(in, [&](int s) {
      if (mid)   // the state at the split, where the surrogate backward needs it
        for (int l = 0; l < nl; l++)
          if (G.sp[l] == T(s)) {
            T *o = mid + NS * (i0 + l);
            for (int k = 0; k < 3; k++) { o[OP + k] = x[k][l]; o[OV + k] = u[k][l]; o[OW + k] = w[k][l]; o[OA + k] = a[k][l]; }
            for (int k = 0; k < 9; k++) o[OR + k] = r[k][l];
            for (int k = 0; k < 4; k++) o[OM + k] = m[k][l];
          }
    });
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

// ---------------------------------------------------------------------------------------------
// The backward: the vector-Jacobian product of an interval, what autograd through the torch code
// gives (``grad=full``), written out by hand. Each group runs its interval forward again, keeping
// the state at the start of every step, then goes back through the steps, each recomputed from
// its start; the saved memory of a BPTT step is its inputs only.

template <typename V>
inline V inside(const V &x, const V &lo, const V &hi, const V &g) {   // torch.clamp's gradient mask
  return (x >= lo) & (x <= hi) ? g : V{};
}

template <typename V>
inline void cross(const V a[3], const V b[3], V o[3]) {
  o[0] = a[1] * b[2] - a[2] * b[1];
  o[1] = a[2] * b[0] - a[0] * b[2];
  o[2] = a[0] * b[1] - a[1] * b[0];
}

// The backward of ``polar_step`` at ``r``: O = 1.5 R - 0.5 R M with M = R^T R, so
// dL/dR = 1.5 G - 0.5 G M - 0.5 R (H + H^T) with H = R^T G. ``g`` in, dL/dR out, in place.
template <typename T, typename V>
void polar_step_vjp(const V r[9], V g[9]) {
  V M[9], H[9], o[9];
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++) {
      M[3 * i + j] = r[i] * r[j] + r[3 + i] * r[3 + j] + r[6 + i] * r[6 + j];
      H[3 * i + j] = r[i] * g[j] + r[3 + i] * g[3 + j] + r[6 + i] * g[6 + j];
    }
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++) {
      V gm = g[3 * i] * M[j] + g[3 * i + 1] * M[3 + j] + g[3 * i + 2] * M[6 + j];
      V rh = r[3 * i] * (H[j] + H[3 * j]) + r[3 * i + 1] * (H[3 + j] + H[3 * j + 1]) +
             r[3 * i + 2] * (H[6 + j] + H[3 * j + 2]);
      o[3 * i + j] = T(1.5) * g[3 * i + j] - T(0.5) * gm - T(0.5) * rh;
    }
  for (int k = 0; k < 9; k++) g[k] = o[k];
}

// The backward of one ``substep`` from its start ``r, u, w, m`` and intermediates ``k``: the
// gradients of the next state (gx, gr, gu, gw, gm, ga) in, those of this state out, in place;
// ``gc``: the gradient of the step's command.
template <typename T, int L, typename V = typename Vec<T, L>::type>
inline void substep_vjp(const T *cst, const V *q, const V &decay, const V r[9], const V u[3], const V w[3],
                        const V m[4], const Step<T, L> &k, V gx[3], V gr[9], V gu[3], V gw[3], V gm[4], V ga[3],
                        V gc[4]) {
  const T dt = cst[DT], fmin = cst[FMIN], fmax = cst[FMAX], kf = cst[KF0], wmin = cst[WMIN], wmax = cst[WMAX];
  const V lo_w = V{} + wmin, hi_w = V{} + wmax, lo_f = V{} + fmin, hi_f = V{} + fmax;
  // 5. and 4.: the updates p += dt v, v += dt a, omega += dt J^-1 tau, the rotor step
  V gacc[3], gtq[3], gwc[4];
  for (int i = 0; i < 3; i++) {
    gacc[i] = ga[i] + dt * gu[i];
    gu[i] = gu[i] + dt * gx[i];
    gtq[i] = dt * (q[JINV + i] * gw[i]);
    ga[i] = V{};                               // the step's own acceleration does not depend on the last
  }
  for (int i = 0; i < 4; i++) {
    const V gmk = inside(k.mk[i], lo_w, hi_w, gm[i]);
    gwc[i] = gmk - gmk * decay;
    gm[i] = gmk * decay;
  }
  // the attitude, R' = R E(dt omega)
  V gE[9], grn[9];
  for (int i = 0; i < 9; i++) grn[i] = gr[i];
  for (int i = 0; i < 3; i++)
    for (int j = 0; j < 3; j++) {
      gr[3 * i + j] = grn[3 * i] * k.E[3 * j] + grn[3 * i + 1] * k.E[3 * j + 1] + grn[3 * i + 2] * k.E[3 * j + 2];
      gE[3 * i + j] = r[i] * grn[j] + r[3 + i] * grn[3 + j] + r[6 + i] * grn[6 + j];
    }
  const V X = k.X, Y = k.Y, Z = k.Z, sa = k.sa, cb = k.cb;
  const V s13 = gE[1] + gE[3], s26 = gE[2] + gE[6], s57 = gE[5] + gE[7];
  const V gsa = Z * (gE[3] - gE[1]) + Y * (gE[2] - gE[6]) + X * (gE[7] - gE[5]);
  const V gcb = s13 * (X * Y) + s26 * (X * Z) + s57 * (Y * Z) - gE[0] * (Y * Y + Z * Z) - gE[4] * (X * X + Z * Z) -
                gE[8] * (X * X + Y * Y);
  V gX = cb * (s13 * Y + s26 * Z - T(2) * X * (gE[4] + gE[8])) + sa * (gE[7] - gE[5]);
  V gY = cb * (s13 * X + s57 * Z - T(2) * Y * (gE[0] + gE[8])) + sa * (gE[2] - gE[6]);
  V gZ = cb * (s26 * X + s57 * Y - T(2) * Z * (gE[0] + gE[4])) + sa * (gE[3] - gE[1]);
  V dsa = V{} - T(1) / 6, dcb = V{} - T(1) / 24;   // d/dth of the coefficients, Taylor near zero
  for (int l = 0; l < L; l++)
    if (!(k.th[l] < cst[SMALL])) {
      const T th = k.th[l], t = std::sqrt(th), s = std::sin(t), co = std::cos(t);
      dsa[l] = (t * co - s) / (2 * t * th);
      dcb[l] = s / (2 * t * th) - (1 - co) / (th * th);
    }
  const V gth = gsa * dsa + gcb * dcb;
  gX = gX + T(2) * X * gth, gY = gY + T(2) * Y * gth, gZ = gZ + T(2) * Z * gth;
  gw[0] = gw[0] + dt * gX, gw[1] = gw[1] + dt * gY, gw[2] = gw[2] + dt * gZ;
  // the acceleration, a = R f / m - g + external
  V gs[3], gfb[3];
  for (int i = 0; i < 3; i++) gs[i] = gacc[i] / q[MASS];
  for (int j = 0; j < 3; j++) {
    gfb[j] = r[j] * gs[0] + r[3 + j] * gs[1] + r[6 + j] * gs[2];
    for (int i = 0; i < 3; i++) gr[3 * i + j] = gr[3 * i + j] + gs[i] * k.fb[j];
  }
  // the torque, tau = wrench[1:] - omega x (J omega) (+ the rotor reaction torque about z)
  V gwrench[4] = {gfb[2], gtq[0], gtq[1], gtq[2]};
  {
    const V gy[3] = {-gtq[0], -gtq[1], -gtq[2]};
    V t0[3], t1[3];
    cross(k.jv, gy, t0);
    cross(gy, w, t1);
    for (int i = 0; i < 3; i++) gw[i] = gw[i] + t0[i] + q[J + i] * t1[i];
  }
  const V gtz = cst[JROT] * gtq[2];
  for (int i = 0; i < 4; i++) {
    const V gd = cst[DIRS + i] * gtz / q[TAU];
    gwc[i] = gwc[i] + gd;
    gm[i] = gm[i] - gd;
  }
  // 3. drag, f = -k_d v_B |v_B|, v_B = R^T v
  for (int i = 0; i < 3; i++) {
    const V avb = k.vb[i] < 0 ? -k.vb[i] : k.vb[i];
    const V gvb = -q[KD + i] * gfb[i] * (T(2) * avb);
    for (int j = 0; j < 3; j++) {
      gr[3 * j + i] = gr[3 * j + i] + gvb * u[j];
      gu[j] = gu[j] + r[3 * j + i] * gvb;
    }
  }
  // 2. rotor thrusts, wrench = A (k_f m^2)
  for (int i = 0; i < 4; i++) {
    const V gft = cst[A + i] * gwrench[0] + cst[A + 4 + i] * gwrench[1] + cst[A + 8 + i] * gwrench[2] +
                  cst[A + 12 + i] * gwrench[3];
    gm[i] = gm[i] + gft * (T(2) * q[KF] * m[i]);
  }
  // 1. the controller: commanded speeds sqrt(clamp(A^-1 wrench) / k_f), clamped
  V gwr[4] = {};
  for (int i = 0; i < 4; i++) {
    const V groot = inside(k.root[i], lo_w, hi_w, gwc[i]);
    const V gfr = inside(k.fr[i], lo_f, hi_f, groot / (T(2) * k.root[i]) / kf);
    for (int j = 0; j < 4; j++) gwr[j] = gwr[j] + cst[AINV + 4 * i + j] * gfr;
  }
  gc[0] = gwr[0] * q[MASSC];
  for (int i = 0; i < 3; i++) {
    const V gain = q[JC + i] * q[KC + i];
    gc[1 + i] = gwr[1 + i] * gain;
    gw[i] = gw[i] - gwr[1 + i] * gain;
  }
  {
    const V gy[3] = {gwr[1], gwr[2], gwr[3]};   // the controller's omega x (J omega)
    V t0[3], t1[3];
    cross(k.jw, gy, t0);
    cross(gy, w, t1);
    for (int i = 0; i < 3; i++) gw[i] = gw[i] + t0[i] + q[JC + i] * t1[i];
  }
}

// Gradient rows: p, R, v, omega, motor, acc (the state's NS), then before and after.
enum { GB = NS, GA = NS + 4, NG = NS + 8 };

template <typename T, int L>
void interval_vjp(int64_t N, int nthreads, const Rows<T> &in, const T *grad, T *out) {
  typedef typename Vec<T, L>::type V;
  const int64_t groups = (N + L - 1) / L;
  const int n_sub = in.n_sub;
  #pragma omp parallel for schedule(static) num_threads(nthreads) if (threaded(nthreads, N, n_sub))
  for (int64_t g = 0; g < groups; g++) {
    const int64_t i0 = g * L;
    const int nl = N - i0 < L ? int(N - i0) : L;
    Group<T, L> G(in, i0, nl);
    V *r = G.r, *u = G.u, *w = G.w, *m = G.m;
    std::vector<V> starts(size_t(n_sub) * 19);   // r, u, w, m at the start of every step
    V before_renorm[9];
    G.run(in, [&](int s) {
      V *st = starts.data() + 19 * s;
      for (int k = 0; k < 9; k++) st[k] = r[k];
      for (int k = 0; k < 3; k++) { st[9 + k] = u[k]; st[12 + k] = w[k]; }
      for (int k = 0; k < 4; k++) st[15 + k] = m[k];
    }, before_renorm);
    V gx[3], gr[9], gu[3], gw[3], gm[4], ga[3], gb[4] = {}, gf[4] = {};
    for (int l = 0; l < L; l++) {
      const T *gi = grad + NS * (i0 + (l < nl ? l : 0));
      for (int k = 0; k < 3; k++) { gx[k][l] = gi[OP + k]; gu[k][l] = gi[OV + k]; gw[k][l] = gi[OW + k]; ga[k][l] = gi[OA + k]; }
      for (int k = 0; k < 9; k++) gr[k][l] = gi[OR + k];
      for (int k = 0; k < 4; k++) gm[k][l] = gi[OM + k];
    }
    polar_step_vjp<T>(r, gr);                     // the end's re-orthonormalisation
    for (int s = n_sub - 1; s >= 0; s--) {
      const V *st = starts.data() + 19 * s;
      V rs[9], us[3], ws[3], ms[4], xs[3] = {}, as[3], c[4];
      for (int k = 0; k < 9; k++) rs[k] = st[k];
      for (int k = 0; k < 3; k++) { us[k] = st[9 + k]; ws[k] = st[12 + k]; }
      for (int k = 0; k < 4; k++) ms[k] = st[15 + k];
      V r0[9], u0[3], w0[3], m0[4];
      for (int k = 0; k < 9; k++) r0[k] = rs[k];
      for (int k = 0; k < 3; k++) { u0[k] = us[k]; w0[k] = ws[k]; }
      for (int k = 0; k < 4; k++) m0[k] = ms[k];
      G.command(s, c);
      Step<T, L> k;
      substep<T, L>(in.cst, G.q, G.decay, c, xs, rs, us, ws, ms, as, k);   // the step again, for its intermediates
      V gc[4];
      substep_vjp<T, L>(in.cst, G.q, G.decay, r0, u0, w0, m0, k, gx, gr, gu, gw, gm, ga, gc);
      const auto now = (V{} + T(s)) < G.sp;
      for (int j = 0; j < 4; j++) {
        gb[j] = gb[j] + (now ? gc[j] : V{});
        gf[j] = gf[j] + (now ? V{} : gc[j]);
      }
      if (in.renorm && s == in.split_at) polar_step_vjp<T>(before_renorm, gr);
    }
    for (int l = 0; l < nl; l++) {
      T *o = out + NG * (i0 + l);
      for (int k = 0; k < 3; k++) { o[OP + k] = gx[k][l]; o[OV + k] = gu[k][l]; o[OW + k] = gw[k][l]; o[OA + k] = ga[k][l]; }
      for (int k = 0; k < 9; k++) o[OR + k] = gr[k][l];
      for (int k = 0; k < 4; k++) { o[OM + k] = gm[k][l]; o[GB + k] = gb[k][l]; o[GA + k] = gf[k][l]; }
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

// The checked inputs of one call: the rows (compacted where needed) and what the kernel reads.
struct Checked {
  at::Tensor rows[8], veh, cst, sp;
  int64_t rs[8], vstride;
  bool f64;

  template <typename T>
  Rows<T> view(int64_t n_substeps, int64_t split_at, bool renorm) const {
    Rows<T> in;
    const T *d[8];
    for (int i = 0; i < 8; i++) { d[i] = rows[i].data_ptr<T>(); in.rs[i] = rs[i]; }
    in.p = d[0], in.R = d[1], in.v = d[2], in.om = d[3], in.mo = d[4], in.ac = d[5], in.before = d[6], in.after = d[7];
    in.veh = veh.data_ptr<T>(), in.vstride = vstride, in.cst = cst.data_ptr<T>();
    in.split = sp.defined() ? sp.data_ptr<int64_t>() : nullptr;
    in.split_at = split_at, in.renorm = renorm, in.n_sub = int(n_substeps);
    return in;
  }
};

Checked check(const at::Tensor &p, const at::Tensor &R, const at::Tensor &v, const at::Tensor &omega,
              const at::Tensor &motor, const at::Tensor &acc, const at::Tensor &before, const at::Tensor &after,
              const std::optional<at::Tensor> &split, const at::Tensor &vehicle, const at::Tensor &constants,
              int64_t n_substeps, int64_t split_at, bool renorm_at_split) {
  Checked c;
  const int64_t n = p.size(0);
  const auto dtype = p.scalar_type();
  c.f64 = dtype == at::kDouble;
  const char *dname = c.f64 ? "torch.float64" : "torch.float32";
  TORCH_CHECK_VALUE(dtype == at::kFloat || c.f64, "quadtorch::full_interval: p must be float32 or float64, got ", dtype);
  const at::Tensor *rows_in[8] = {&p, &R, &v, &omega, &motor, &acc, &before, &after};
  const char *names[8] = {"p", "R", "v", "omega", "motor", "acc", "before", "after"};
  const int tails[8] = {3, 3, 3, 3, 4, 3, 4, 4};
  for (int i = 0; i < 8; i++) {
    const at::Tensor &t = *rows_in[i];
    const bool matrix = i == 1;
    const bool ok = t.scalar_type() == dtype && t.is_cpu() && t.dim() == (matrix ? 3 : 2) && t.size(0) == n &&
                    t.size(1) == tails[i] && (!matrix || t.size(2) == 3);
    if (matrix) refuse_unless(ok, names[i], {n, 3, 3}, t, dname);
    else refuse_unless(ok, names[i], {n, tails[i]}, t, dname);
    c.rows[i] = compact(t);
    c.rs[i] = c.rows[i].stride(0);
  }
  refuse_unless(vehicle.scalar_type() == dtype && vehicle.is_cpu() && vehicle.dim() == 2 &&
                    (vehicle.size(0) == n || vehicle.size(0) == 1) && vehicle.size(1) == NV,
                "vehicle", {n, NV}, vehicle, dname);
  refuse_unless(constants.scalar_type() == dtype && constants.is_cpu() && constants.dim() == 1 && constants.size(0) == NC,
                "constants", {NC}, constants, dname);
  if (split.has_value()) {
    const at::Tensor &s = *split;
    refuse_unless(!s.is_floating_point() && s.is_cpu() && s.dim() == 1 && s.size(0) == n, "split", {n}, s,
                  "an integer dtype");
    c.sp = s.to(at::kLong).contiguous();
  }
  TORCH_CHECK_VALUE(split_at < 0 || (!split.has_value() && split_at <= n_substeps),
                    "quadtorch::full_interval: split_at must be -1 or, without split, a step in [0, n_substeps], got ",
                    split_at);
  TORCH_CHECK_VALUE(!renorm_at_split || (split_at > 0 && split_at < n_substeps),
                    "quadtorch::full_interval: renorm_at_split needs split_at strictly inside the interval, got ", split_at);
  c.veh = vehicle.contiguous(), c.cst = constants.contiguous();
  c.vstride = vehicle.size(0) > 1 ? NV : 0;
  return c;
}

std::tuple<at::Tensor, at::Tensor> full_interval(const at::Tensor &p, const at::Tensor &R, const at::Tensor &v,
                                                 const at::Tensor &omega, const at::Tensor &motor,
                                                 const at::Tensor &acc, const at::Tensor &before,
                                                 const at::Tensor &after, const std::optional<at::Tensor> &split,
                                                 const at::Tensor &vehicle, const at::Tensor &constants,
                                                 int64_t n_substeps, bool keep_split, int64_t split_at,
                                                 bool renorm_at_split) {
  const Checked c = check(p, R, v, omega, motor, acc, before, after, split, vehicle, constants, n_substeps, split_at,
                          renorm_at_split);
  const int64_t n = p.size(0);
  at::Tensor out = at::empty({n, NS}, p.options());
  at::Tensor mid = at::empty(keep_split ? at::IntArrayRef{n, NS} : at::IntArrayRef{0}, p.options());
  const int threads = at::get_num_threads();
  if (c.f64)
    interval<double, 4>(n, threads, c.view<double>(n_substeps, split_at, renorm_at_split), out.data_ptr<double>(),
                        keep_split ? mid.data_ptr<double>() : nullptr);
  else
    interval<float, 8>(n, threads, c.view<float>(n_substeps, split_at, renorm_at_split), out.data_ptr<float>(),
                       keep_split ? mid.data_ptr<float>() : nullptr);
  return {out, mid};
}

// The interval's vector-Jacobian product: ``grad`` [N, NS] the gradient of the end state's rows;
// returns [N, NG] rows of the gradients of p, R, v, omega, motor, acc, before and after.
at::Tensor full_interval_vjp(const at::Tensor &p, const at::Tensor &R, const at::Tensor &v, const at::Tensor &omega,
                             const at::Tensor &motor, const at::Tensor &acc, const at::Tensor &before,
                             const at::Tensor &after, const std::optional<at::Tensor> &split,
                             const at::Tensor &vehicle, const at::Tensor &constants, int64_t n_substeps,
                             int64_t split_at, bool renorm_at_split, const at::Tensor &grad) {
  const Checked c = check(p, R, v, omega, motor, acc, before, after, split, vehicle, constants, n_substeps, split_at,
                          renorm_at_split);
  const int64_t n = p.size(0);
  refuse_unless(grad.scalar_type() == p.scalar_type() && grad.is_cpu() && grad.dim() == 2 && grad.size(0) == n &&
                    grad.size(1) == NS,
                "grad", {n, NS}, grad, c.f64 ? "torch.float64" : "torch.float32");
  const at::Tensor g = grad.contiguous();
  at::Tensor out = at::empty({n, NG}, p.options());
  const int threads = at::get_num_threads();
  if (c.f64)
    interval_vjp<double, 4>(n, threads, c.view<double>(n_substeps, split_at, renorm_at_split), g.data_ptr<double>(),
                            out.data_ptr<double>());
  else
    interval_vjp<float, 8>(n, threads, c.view<float>(n_substeps, split_at, renorm_at_split), g.data_ptr<float>(),
                           out.data_ptr<float>());
  return out;
}

// ---------------------------------------------------------------------------------------------
// The policy's MLP (quadtorch/policies/mlp.py) with ReLU hidden layers, for the compiled BPTT step:
// there inductor writes scalar code (cpp.simdlen=1, quadtorch/tasks/runner.py), which suits the
// state's 3- and 4-element rows but runs the hidden layers' ReLU, its backward and the bias
// gradients element by element. Here they are torch's own vectorised kernels, in one op call each
// way (docs/benchmarks.md, session 28). The products are the BLAS calls of nn.Linear (MKL in torch's
// CPU wheels) or, with ``onednn``, oneDNN's, which torch links as well: on CPUs where MKL runs a
// slower code path than the CPU allows, oneDNN's own code for the CPU's vector width is faster
// (docs/benchmarks.md, session 34). Both give the product to float rounding.

}  // namespace

// torch's entry to oneDNN's matrix product (ATen/native/mkldnn/Matmul.cpp; not in the installed
// headers): result = beta * result + alpha * (mat1 @ mat2). Weak, so that a torch without it loads
// this library all the same, its products then the BLAS ones.
namespace at::native {
TORCH_API void mkldnn_matmul(const Tensor &mat1, const Tensor &mat2, const Tensor &result, float beta, float alpha)
    __attribute__((weak));
}

namespace {

// the product (in multiply-adds) from which oneDNN's call, dearer than MKL's, gains
// (docs/benchmarks.md, session 34)
constexpr int64_t ONEDNN_MIN_PRODUCT = int64_t(1) << 20;

// ``a @ b`` (+ ``bias``, broadcast over the rows, where given): oneDNN where asked for and it applies
// (float32, torch built with it, a product of at least ONEDNN_MIN_PRODUCT), else torch's BLAS call.
at::Tensor product(const at::Tensor &a, const at::Tensor &b, const at::Tensor *bias, bool onednn) {
  if (onednn && a.scalar_type() == at::kFloat && a.size(0) * a.size(1) * b.size(1) >= ONEDNN_MIN_PRODUCT &&
      at::native::mkldnn_matmul != nullptr) {
    at::Tensor out = bias ? bias->expand({a.size(0), b.size(1)}).contiguous() : at::empty({a.size(0), b.size(1)}, a.options());
    at::native::mkldnn_matmul(a, b, out, bias ? 1.f : 0.f, 1.f);
    return out;
  }
  return bias ? at::addmm(*bias, a, b) : at::mm(a, b);
}

// Products of a few rows (a BPTT step of a few vehicles), written out, with ``onednn``: there a call of
// BLAS or oneDNN costs more than its arithmetic, and a product that reads a weight matrix once, the
// rows' sums in registers, in torch's threads (each thread's share of the matrix stays in its own
// cache), runs faster (docs/benchmarks.md, session 36). Float32; 16 lanes (GCC vector
// extensions, which -march=native maps to the CPU's registers); sums in the order of k within a
// lane, so the values are the BLAS ones to rounding.
namespace rows {
constexpr int64_t MAX_ROWS = 16;
#if defined(__AVX512F__)
constexpr bool AVAILABLE = true;
#else
constexpr bool AVAILABLE = false;  // narrower registers: the 16-lane sums spill, slower than BLAS (session 36)
#endif
typedef float V16 __attribute__((vector_size(64)));
typedef float V8 __attribute__((vector_size(32)));
typedef float V4 __attribute__((vector_size(16)));
inline V16 load(const float *p) { V16 v; std::memcpy(&v, p, sizeof v); return v; }
inline void store(float *p, const V16 &v) { std::memcpy(p, &v, sizeof v); }
inline float hsum(const V16 &v) {  // a tree of adds, not 15 in a row
  V8 a, b;
  std::memcpy(&a, &v, sizeof a);
  std::memcpy(&b, reinterpret_cast<const char *>(&v) + sizeof a, sizeof b);
  const V8 s8 = a + b;
  V4 c, d;
  std::memcpy(&c, &s8, sizeof c);
  std::memcpy(&d, reinterpret_cast<const char *>(&s8) + sizeof c, sizeof d);
  const V4 s4 = c + d;
  return (s4[0] + s4[2]) + (s4[1] + s4[3]);
}

// y[r, j] = b[j] + sum_i x[r, i] w[j, i] for j in [j0, j1): x [R, K], w [N, K], y [R, N]; two outputs
// at a time where their 2R sums fit the registers (each load of a row then serves both)
template <int R>
void forward(const float *x, const float *w, const float *b, float *y, int64_t n, int64_t k, int64_t j0, int64_t j1) {
  const int64_t k16 = k / 16 * 16;
  int64_t j = j0;
  if constexpr (R <= 8) {
    for (; j + 2 <= j1; j += 2) {
      const float *w0 = w + j * k, *w1 = w0 + k;
      V16 a0[R] = {}, a1[R] = {};
      for (int64_t i = 0; i < k16; i += 16) {
        const V16 u0 = load(w0 + i), u1 = load(w1 + i);
        for (int r = 0; r < R; r++) {
          const V16 xv = load(x + r * k + i);
          a0[r] += xv * u0;
          a1[r] += xv * u1;
        }
      }
      for (int r = 0; r < R; r++) {
        float s0 = hsum(a0[r]), s1 = hsum(a1[r]);
        for (int64_t i = k16; i < k; i++) {
          s0 += x[r * k + i] * w0[i];
          s1 += x[r * k + i] * w1[i];
        }
        y[r * n + j] = s0 + b[j];
        y[r * n + j + 1] = s1 + b[j + 1];
      }
    }
  }
  for (; j < j1; j++) {
    const float *wj = w + j * k;
    V16 acc[R] = {};
    for (int64_t i = 0; i < k16; i += 16) {
      const V16 u = load(wj + i);
      for (int r = 0; r < R; r++) acc[r] += load(x + r * k + i) * u;
    }
    for (int r = 0; r < R; r++) {
      float s = hsum(acc[r]);
      for (int64_t i = k16; i < k; i++) s += x[r * k + i] * wj[i];
      y[r * n + j] = s + b[j];
    }
  }
}

// y[r, i] = sum_j g[r, j] w[j, i] for the columns i in [i0, i1) (i0 a multiple of 16): g [R, N], w [N, K], y [R, K]
template <int R>
void input_grad(const float *g, const float *w, float *y, int64_t n, int64_t k, int64_t i0, int64_t i1) {
  int64_t i = i0;
  for (; i + 16 <= i1; i += 16) {
    V16 acc[R] = {};
    for (int64_t j = 0; j < n; j++) {
      const V16 u = load(w + j * k + i);
      for (int r = 0; r < R; r++) acc[r] += g[r * n + j] * u;
    }
    for (int r = 0; r < R; r++) store(y + r * k + i, acc[r]);
  }
  for (; i < i1; i++)
    for (int r = 0; r < R; r++) {
      float s = 0.f;
      for (int64_t j = 0; j < n; j++) s += g[r * n + j] * w[j * k + i];
      y[r * k + i] = s;
    }
}

// y[j, i] = sum_r g[r, j] h[r, i] for j in [j0, j1): g [R, N], h [R, K], y [N, K]; each row of y written once
template <int R>
void weight_grad(const float *g, const float *h, float *y, int64_t n, int64_t k, int64_t j0, int64_t j1) {
  const int64_t k16 = k / 16 * 16;
  for (int64_t j = j0; j < j1; j++) {
    float c[R];
    for (int r = 0; r < R; r++) c[r] = g[r * n + j];
    float *yj = y + j * k;
    for (int64_t i = 0; i < k16; i += 16) {
      V16 acc = c[0] * load(h + i);
      for (int r = 1; r < R; r++) acc += c[r] * load(h + r * k + i);
      store(yj + i, acc);
    }
    for (int64_t i = k16; i < k; i++) {
      float s = c[0] * h[i];
      for (int r = 1; r < R; r++) s += c[r] * h[r * k + i];
      yj[i] = s;
    }
  }
}

// f(std::integral_constant<int, rows>) for rows in [1, R]
template <int R, class F>
void dispatch(int64_t rows, F &&f) {
  if (rows == R) f(std::integral_constant<int, R>{});
  else if constexpr (R > 1) dispatch<R - 1>(rows, f);
}
// torch's thread pool splits a loop of ``per_unit`` multiply-adds per unit in shares of about 2^15 at least
inline int64_t grain(int64_t per_unit) { return std::max<int64_t>(1, (int64_t(1) << 15) / std::max<int64_t>(1, per_unit)); }

inline bool applies(bool own, const at::Tensor &a, int64_t rows) {
  return AVAILABLE && own && a.scalar_type() == at::kFloat && rows >= 1 && rows <= MAX_ROWS;
}

// x [R, K] times w [N, K] transposed, plus b [N]; above 8 rows in two blocks one after the other on a
// thread's outputs (its share of w then read from its cache the second time)
at::Tensor linear(const at::Tensor &x_, const at::Tensor &w_, const at::Tensor &b_) {
  const at::Tensor x = x_.contiguous(), w = w_.contiguous(), b = b_.contiguous();
  const int64_t R = x.size(0), K = x.size(1), N = w.size(0);
  at::Tensor y = at::empty({R, N}, x.options());
  const float *xp = x.data_ptr<float>(), *wp = w.data_ptr<float>(), *bp = b.data_ptr<float>();
  float *yp = y.data_ptr<float>();
  const int64_t r1 = R > 8 ? (R + 1) / 2 : R, r2 = R - r1;
  at::parallel_for(0, N, grain(R * K), [&](int64_t j0, int64_t j1) {
    dispatch<8>(r1, [&](auto r) { forward<decltype(r)::value>(xp, wp, bp, yp, N, K, j0, j1); });
    if (r2) dispatch<8>(r2, [&](auto r) { forward<decltype(r)::value>(xp + r1 * K, wp, bp, yp + r1 * N, N, K, j0, j1); });
  });
  return y;
}

// g [R, N] times w [N, K]
at::Tensor grad_input(const at::Tensor &g_, const at::Tensor &w_) {
  const at::Tensor g = g_.contiguous(), w = w_.contiguous();
  const int64_t R = g.size(0), N = w.size(0), K = w.size(1);
  at::Tensor y = at::empty({R, K}, g.options());
  const float *gp = g.data_ptr<float>(), *wp = w.data_ptr<float>();
  float *yp = y.data_ptr<float>();
  const int64_t blocks = (K + 15) / 16;     // in blocks of 16 columns, the last one partial
  dispatch<MAX_ROWS>(R, [&](auto r) {
    at::parallel_for(0, blocks, grain(R * N * 16), [&](int64_t a, int64_t b) {
      input_grad<decltype(r)::value>(gp, wp, yp, N, K, a * 16, std::min(b * 16, K));
    });
  });
  return y;
}

// g [R, N] transposed times h [R, K]: the weight gradient [N, K]
at::Tensor grad_weight(const at::Tensor &g_, const at::Tensor &h_) {
  const at::Tensor g = g_.contiguous(), h = h_.contiguous();
  const int64_t R = g.size(0), N = g.size(1), K = h.size(1);
  at::Tensor y = at::empty({N, K}, g.options());
  const float *gp = g.data_ptr<float>(), *hp = h.data_ptr<float>();
  float *yp = y.data_ptr<float>();
  dispatch<MAX_ROWS>(R, [&](auto r) {
    at::parallel_for(0, N, grain(R * K), [&](int64_t j0, int64_t j1) {
      weight_grad<decltype(r)::value>(gp, hp, yp, N, K, j0, j1);
    });
  });
  return y;
}
}  // namespace rows

// ``x`` [N, D], ``weights[k]`` [D_k+1, D_k], ``biases[k]`` [D_k+1]: returns the output and then the
// hidden layers' activations (what the backward needs), the values of nn.Linear and nn.ReLU (to
// rounding with ``onednn``).
std::vector<at::Tensor> mlp_relu(const at::Tensor &x, at::TensorList weights, at::TensorList biases, bool onednn) {
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(),
              "quadtorch::mlp_relu: weights and biases: one of each per layer, at least one layer; got ",
              weights.size(), " weights and ", biases.size(), " biases");
  const size_t last = weights.size() - 1;
  const bool few = rows::applies(onednn, x, x.size(0));
  auto layer = [&](const at::Tensor &h, size_t k) {
    return few ? rows::linear(h, weights[k], biases[k]) : product(h, weights[k].t(), &biases[k], onednn);
  };
  std::vector<at::Tensor> out(weights.size());
  at::Tensor h = x;
  for (size_t k = 0; k < last; k++) {
    h = layer(h, k);
    h.relu_();
    out[k + 1] = h;
  }
  out[0] = layer(h, last);
  return out;
}

// The backward of ``mlp_relu``: ``grad`` [N, D_out] the output's gradient, ``hidden`` the activations
// it returned; returns the gradients of x, of every weight and of every bias, in that order.
std::vector<at::Tensor> mlp_relu_backward(const at::Tensor &grad, const at::Tensor &x, at::TensorList weights,
                                          at::TensorList hidden, bool onednn) {
  const size_t layers = weights.size();
  TORCH_CHECK(layers >= 1 && hidden.size() == layers - 1,
              "quadtorch::mlp_relu_backward: hidden: one activation per hidden layer (", layers - 1, "), got ",
              hidden.size());
  const bool few = rows::applies(onednn, grad, grad.size(0));
  std::vector<at::Tensor> out(1 + 2 * layers);
  at::Tensor g = grad;
  for (size_t k = layers; k-- > 0;) {
    const at::Tensor &in = k == 0 ? x : hidden[k - 1];
    out[1 + k] = few ? rows::grad_weight(g, in) : product(g.t(), in, nullptr, onednn);
    out[1 + layers + k] = g.sum(0);
    g = few ? rows::grad_input(g, weights[k]) : product(g, weights[k], nullptr, onednn);
    if (k > 0) g = at::threshold_backward(g, hidden[k - 1], 0);
  }
  out[0] = g;
  return out;
}

// ``steps`` steps' random numbers at once, in the order the steps draw them one by one: for each
// step t in turn, ``out[k][t]`` for each k in turn, standard normal where ``normal[k]``, else uniform
// on [0, 1). torch.randn and torch.rand are ``empty(shape).normal_(0, 1)`` and ``.uniform_(0, 1)``,
// and a row of a compact ``[T, ...]`` tensor is compact, so the numbers are theirs bit for bit; only
// the Python call per draw is gone.
void step_draws(at::TensorList out, at::IntArrayRef normal, const std::optional<at::Generator> &generator) {
  TORCH_CHECK_VALUE(out.size() == normal.size(), "quadtorch::step_draws: normal: one flag per tensor of out (",
                    out.size(), "), got ", normal.size());
  const int64_t steps = out.empty() ? 0 : out[0].size(0);
  for (size_t k = 0; k < out.size(); k++)
    TORCH_CHECK_VALUE(out[k].dim() >= 1 && out[k].size(0) == steps && out[k].is_contiguous() && out[k].is_cpu() &&
                          out[k].is_floating_point(),
                      "quadtorch::step_draws: out[", k, "]: a compact floating-point CPU tensor of ", steps,
                      " rows (the steps), got ", out[k].sizes(), " ", out[k].scalar_type());
  for (int64_t t = 0; t < steps; t++)
    for (size_t k = 0; k < out.size(); k++) {
      at::Tensor row = out[k].select(0, t);
      if (normal[k]) row.normal_(0, 1, generator);
      else row.uniform_(0, 1, generator);
    }
}

}  // namespace

// The schemas are defined in __init__.py (with the ops' fakes for tracing); these are their CPU kernels.
TORCH_LIBRARY_IMPL(quadtorch, CPU, m) {
  m.impl("full_interval", &full_interval);
  m.impl("full_interval_vjp", &full_interval_vjp);
  m.impl("mlp_relu", &mlp_relu);
  m.impl("mlp_relu_backward", &mlp_relu_backward);
  m.impl("step_draws", &step_draws);
}

extern "C" {
int quadtorch_layout(int which) {
  return which == 0   ? int(NV)
         : which == 1 ? int(NC)
         : which == 2 ? int(NS)
         : which == 3 ? int(NG)
         : which == 4 ? int(rows::MAX_ROWS)
                      : int(rows::AVAILABLE);
}
}
