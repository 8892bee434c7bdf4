"""The speed table's cells for the authors' JAX code, on this machine, beside
``python -m quadtorch.bench.sim_speed``: steps per second of 150-step rollouts of their state hover
task (the settings of their ``examples/train_bptt_state.ipynb``: delay 0.03 s, domain randomisation,
automatic resets) with their 27-512-512-4 MLP in the loop, in the four modes of the speed table.

The authors' code (https://github.com/uzh-rpg/rpg_flightning, GPL-3.0) is not part of quadtorch and
nothing of it is copied here: this script imports it from a checkout the user makes, in a separate
environment of its own. Measured with JAX 0.4.38 and the flax and distrax of its time; JAX 0.10
refuses the surrogate rule as 0.4.38 does (the key repair below), and was not tried with the repair::

    python -m venv .jaxref
    .jaxref/bin/pip install "jax[cpu]==0.4.38" flax==0.10.2 distrax==0.1.5 "chex<0.1.90" "optax<0.2.5" \
        jax_dataclasses pyyaml matplotlib tqdm
    git clone https://github.com/uzh-rpg/rpg_flightning /tmp/rpg_flightning    # measured: a5d5619
    .jaxref/bin/python scripts/jax_reference_speed.py --flightning /tmp/rpg_flightning \
        --envs 1,10,100,1000 --repeats 5 --json jax.json
    .jaxref/bin/python scripts/jax_reference_speed.py --flightning /tmp/rpg_flightning --train
    python -m quadtorch.bench.sim_speed --envs 1,10,100,1000 --reference jax.json   # quadtorch beside it

Modes, as ``sim_speed`` names them:

* ``sim``: the simulator alone under the hover command; ``rollout``: the policy in the loop, no
  gradients (both one ``jax.lax.scan`` of 150 steps, jitted, as their BPTT rolls out);
* ``simple``: the gradient of the mean return through the rollout with their surrogate (their
  ``Quadrotor.step`` is a ``jax.custom_jvp`` whose rule is the simple model's JVP), as their
  ``algos/bptt.py`` computes it;
* ``full``: the same with the ``custom_jvp`` replaced by the plain function, so that JAX
  differentiates every 1 ms step of the full model. Their code has no switch for it.

Their rule passes the state's PRNG key through as its own tangent; JAX 0.4.38 wants ``float0``
tangents for keys, so the rule's key tangents are replaced by ``float0`` zeros (no arithmetic changes).

``--train``: their BPTT loop (``flightning.algos.bptt.train``) for 150 iterations of 100
environments, the count of quadtorch's default ``python train.py``; its time includes the jit compile.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time


def _patch_step(qobj, full: bool) -> None:
    """Give the module of ``Quadrotor`` a ``jax`` whose ``custom_jvp`` is the plain function
    (``full``) or the real one with key tangents as ``float0`` (the surrogate)."""
    import jax
    import numpy as np

    def float0_keys(tree):
        return jax.tree.map(lambda t: np.zeros(t.shape, dtype=jax.dtypes.float0)
                            if jax.dtypes.issubdtype(t.dtype, jax.dtypes.prng_key) else t, tree)

    class Plain:                     # autodiff through the function itself
        def __init__(self, fun, nondiff_argnums=()):
            self.fun = fun

        def defjvp(self, rule):
            return rule

        def __call__(self, *args):
            return self.fun(*args)

    class KeyTangents:               # the authors' rule, its key tangents as float0
        def __init__(self, fun, nondiff_argnums=()):
            self.inner = jax.custom_jvp(fun, nondiff_argnums=nondiff_argnums)

        def defjvp(self, rule):
            def fixed(*args):
                primal, tangent = rule(*args)
                return primal, float0_keys(tangent)
            self.inner.defjvp(fixed)
            return fixed

        def __call__(self, *args):
            return self.inner(*args)

    class Jax:
        def __getattr__(self, name):
            if name == "custom_jvp":
                return Plain if full else KeyTangents
            return getattr(jax, name)

    qobj.jax = Jax()


def _env():
    from flightning import FLIGHTNING_PATH
    from flightning.envs import HoveringStateEnv
    from flightning.envs.wrappers import MinMaxObservationWrapper
    return MinMaxObservationWrapper(HoveringStateEnv(
        max_steps_in_episode=150, dt=0.02, delay=0.03, velocity_std=0.1, yaw_scale=1.0, pitch_roll_scale=0.1,
        omega_std=0.1, drone_path=FLIGHTNING_PATH + "/objects/quadrotor_files/example_quad.yaml",
        reward_sharpness=5.0, action_penalty_weight=0.5))


def _policy(env):
    from flightning.modules import MLP
    return MLP([env.observation_space.shape[0], 512, 512, env.action_space.shape[0]], initial_scale=0.01,
               action_bias=env.hovering_action)


def make_cell(n: int, mode: str, steps: int):
    """``(call, carry)``: ``call(carry)`` runs one timed rollout of ``mode`` over ``n`` environments
    and returns the carry for the next (the state goes on, as quadtorch's benchmark goes on)."""
    import jax
    import jax.numpy as jnp
    import flightning.objects.quadrotor_obj as qobj
    from flightning.envs.wrappers import LogWrapper, VecEnv

    _patch_step(qobj, full=mode == "full")
    env = _env()
    net = _policy(env)
    venv = VecEnv(LogWrapper(env))                 # as their BPTT wraps the task
    key_params, key_reset, key = jax.random.split(jax.random.key(0), 3)
    params = net.initialize(key_params)
    state, obs = venv.reset(jax.random.split(key_reset, n), None)
    hover = jnp.broadcast_to(env.hovering_action, (n, 4))

    def run(params, carry):
        def step(c, _):
            s, o, k = c
            a = hover if mode == "sim" else net.apply(params, o)
            k, k_step = jax.random.split(k)
            tr = venv.step(s, a, jax.random.split(k_step, n))
            return (tr.state, tr.obs, k), tr.reward
        carry, reward = jax.lax.scan(step, carry, None, steps)
        return -reward.sum() / n, carry

    if mode in ("sim", "rollout"):
        fwd = jax.jit(lambda p, c: run(p, c)[1])
        call = lambda c: fwd(params, c)  # noqa: E731
    else:
        grad = jax.jit(jax.value_and_grad(run, has_aux=True))
        # the gradients are outputs of the compiled function: computed, and waited for with the carry
        call = lambda c: jax.block_until_ready(grad(params, c))[0][1]  # noqa: E731
    return call, (state, obs, key)


def speed_table(envs: list[int], modes: list[str], repeats: int, steps: int) -> dict:
    import jax
    out = {}
    for n in envs:
        for mode in modes:
            call, carry = make_cell(n, mode, steps)
            t0 = time.perf_counter()
            # two untimed calls: the carry that a call returns has other (strong) dtypes than the one
            # reset makes, so the second call compiles again
            for _ in range(2):
                carry = jax.block_until_ready(call(carry))
            warm = time.perf_counter() - t0
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                carry = jax.block_until_ready(call(carry))
                times.append(time.perf_counter() - t0)
            sps = n * steps / statistics.median(times)
            out[f"{n}/{mode}"] = {"envs": n, "mode": mode, "steps_per_s": sps, "warmup_s": warm, "times_s": times}
            print(f"envs={n:6d} {mode:>8s}: {sps:12,.0f} steps/s  (warm-up {warm:.1f} s)", file=sys.stderr, flush=True)
    print(f"| envs | {' | '.join(modes)} |\n|{'---|' * (len(modes) + 1)}")
    for n in envs:
        print(f"| {n:,} | " + " | ".join(f"{out[f'{n}/{m}']['steps_per_s']:,.0f}" for m in modes) + " |")
    return out


def train(iterations: int, num_envs: int) -> dict:
    import jax
    import optax
    from flax.training.train_state import TrainState
    import flightning.objects.quadrotor_obj as qobj
    from flightning.algos import bptt

    _patch_step(qobj, full=False)
    env = _env()
    net = _policy(env)
    key_init, key_bptt = jax.random.split(jax.random.key(0))
    state = TrainState.create(apply_fn=net.apply, params=net.initialize(key_init),
                              tx=optax.adam(optax.cosine_decay_schedule(1e-2, iterations)))
    t0 = time.perf_counter()
    res = bptt.train(env, state, num_epochs=iterations, num_steps_per_epoch=150, num_envs=num_envs, key=key_bptt)
    jax.block_until_ready(res["metrics"])
    seconds = time.perf_counter() - t0
    print(f"bptt.train, {iterations} iterations of {num_envs} environments: {seconds:.1f} s (jit compile included)")
    return {"iterations": iterations, "num_envs": num_envs, "train_s": seconds}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flightning", required=True, help="a checkout of uzh-rpg/rpg_flightning")
    p.add_argument("--envs", default="1,10,100,1000")
    p.add_argument("--modes", default="sim,rollout,simple,full")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--steps", type=int, default=150)
    p.add_argument("--train", action="store_true", help="time their BPTT loop instead of the table")
    p.add_argument("--iterations", type=int, default=150)
    p.add_argument("--num-envs", type=int, default=100)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    sys.path.insert(0, args.flightning)
    unknown = sorted(set(args.modes.split(",")) - {"sim", "rollout", "simple", "full"})
    if unknown:
        p.error(f"--modes: unknown mode {unknown[0]!r}; choose from sim, rollout, simple, full")
    try:
        envs = [int(x) for x in args.envs.split(",")]
    except ValueError:
        p.error(f"--envs: comma-separated whole numbers, got {args.envs!r}")
    for name, value in (("--envs", min(envs)), ("--repeats", args.repeats), ("--steps", args.steps),
                        ("--iterations", args.iterations), ("--num-envs", args.num_envs)):
        if value < 1:
            p.error(f"{name}: at least 1, got {value}")
    if args.train:
        out = train(args.iterations, args.num_envs)
    else:
        out = speed_table(envs, args.modes.split(","), args.repeats, args.steps)
    import jax
    out["machine"] = {"jax": jax.__version__, "devices": [str(d) for d in jax.devices()]}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
