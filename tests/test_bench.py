"""Experiment scripts: target-crossing logic on synthetic curves, and tiny end-to-end runs."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from quadtorch.bench.targets import crossings, first_crossing, fmt_time, paper_table

ROOT = Path(__file__).resolve().parent.parent


def _curve(returns, steps=1000, dt=2.0):
    return [{"iteration": i, "env_steps": i * steps, "wall_time_s": i * dt, "eval_return": r}
            for i, r in enumerate(returns)]


def test_never_reached():
    assert first_crossing(_curve([-20, -18, -16]), -15.0) is None


def test_reached_at_first_evaluation():
    c = first_crossing(_curve([-10, -9]), -11.0)
    assert c == {"env_steps": 0.0, "wall_time_s": 0.0, "iteration": 0.0}


def test_reached_then_lost_counts_the_first_crossing():
    c = first_crossing(_curve([-20, -14, -18, -13]), -15.0)
    assert c["iteration"] == 1 and c["env_steps"] == 1000 and c["wall_time_s"] == 2.0


def test_equal_to_target_counts_and_nan_is_ignored():
    assert first_crossing(_curve([float("nan"), -7.0]), -7.0)["iteration"] == 1


def test_crossings_means_only_when_all_seeds_reach():
    res = crossings([_curve([-20, -10]), _curve([-20, -20, -10])], targets=(-11.0, -5.3))
    assert res[-11.0]["reached"] == 2 and res[-11.0]["env_steps"] == pytest.approx(1500.0)
    assert res[-11.0]["wall_time_s"] == pytest.approx(3.0)
    assert res[-5.3]["reached"] == 0 and res[-5.3]["env_steps"] is None
    part = crossings([_curve([-20, -10]), _curve([-20, -20])], targets=(-11.0,))
    assert part[-11.0]["reached"] == 1 and part[-11.0]["env_steps"] is None


def test_paper_table_layout():
    res = {"ppo": crossings([_curve([-20, -14])], (-15.0, -5.3)),
           "bptt": crossings([_curve([-16, -5], steps=2_000_000, dt=65.0)], (-15.0, -5.3))}
    table = paper_table(res, (-15.0, -5.3))
    lines = table.splitlines()
    assert lines[0].startswith("| reward target | PPO samples [M] | BPTT samples [M]")
    assert lines[2] == "| -15 | 0.00 | 2.00 | 0:02.0 | 1:05.0 |"
    assert lines[3] == "| -5.3 | never | 2.00 | never | 1:05.0 |"
    assert fmt_time(125.0) == "2:05.0"


_TINY_RUN = ["compile=false", "num_envs=4", "iterations=1", "eval.every=1", "eval.num_envs=4", "eval.seconds=0.2",
             "eval.long_seconds=0.2", "policy.hidden=[16,16]", "task.sim_dt=0.005", "threads=2"]
_TINY_PPO = ["iterations=1", "algo.critic_hidden=[16,16]", "algo.frames_per_env=10", "algo.minibatches=2", "algo.epochs=1"]


def _quoted_list(key: str, items) -> str:
    """A ``key=[...]`` override of a list of overrides (entries quoted: they hold '=' and brackets)."""
    return f"{key}=[" + ",".join(f"'{x}'" for x in items) + "]"


def _extra(*more: str) -> str:
    return _quoted_list("extra", (*_TINY_RUN, *more))


TINY = [_extra()]


def _run_module(module: str, tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", module, f"out={tmp_path}", "seeds=[0]", *args],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def test_sample_efficiency_end_to_end(tmp_path):
    _run_module("quadtorch.bench.sample_efficiency", tmp_path, "obs=state", *TINY,
                _quoted_list("scales.cpu.state.ppo", _TINY_PPO), _quoted_list("scales.cpu.state.bptt", ["iterations=1"]))
    res = json.loads((tmp_path / "results.json").read_text())
    assert set(res["targets"]) == {"ppo", "bptt"}
    table = (tmp_path / "table.md").read_text()
    assert "| reward target |" in table
    assert "- -15: " in table and "- -5.3: " in table            # BPTT's share of PPO's samples and time
    for f in ("curves_samples.png", "curves_time.png"):
        assert (tmp_path / f).stat().st_size > 0
    assert list((tmp_path / "tb").glob("events.*"))


def test_ablation_pretraining_end_to_end(tmp_path):
    tiny = [_extra("pretrain.envs=4", "pretrain.steps=5", "pretrain.epochs=1", "pretrain.batch_size=8")]
    _run_module("quadtorch.bench.ablation_pretraining", tmp_path, *tiny)
    res = json.loads((tmp_path / "results.json").read_text())
    assert set(res) >= {"pretrained", "scratch", "pretraining"}
    assert (tmp_path / "ablation_pretraining.png").stat().st_size > 0


def test_ablation_gradient_end_to_end(tmp_path):
    _run_module("quadtorch.bench.ablation_gradient", tmp_path, *TINY, "interleaved_iterations=2")
    res = json.loads((tmp_path / "results.json").read_text())
    modes = {"simple", "lagged", "full"}
    rr = res["interleaved_seconds_per_iteration"]
    assert set(rr) == modes and rr["full"]["full_over_this"] == 1.0 and all(v["median_s"] > 0 for v in rr.values())
    assert set(res["final_eval_return"]) == modes and set(res["speedup_per_iteration"]) == {"simple", "lagged"}
    assert set(res["gradient_cosine"]) == {"init", "trained_simple", "trained_lagged", "trained_full"}
    for per_policy in res["gradient_cosine"].values():
        assert set(per_policy) == {"simple", "lagged"}
        assert all(-1.0 <= v["cosine"] <= 1.0 for v in per_policy.values())
    # the initial policy is the same in every mode: the same forward pass, the same return
    init = res["gradient_cosine"]["init"]
    assert init["simple"]["return"] == init["lagged"]["return"]
    assert all(res["benchmark"][m]["steps_per_s"] > 0 for m in modes)
    assert (tmp_path / "ablation_gradient.png").stat().st_size > 0
    assert "lagged" in (tmp_path / "table.md").read_text()


def test_ablation_gradient_rejects_modes_without_full(tmp_path):
    r = subprocess.run([sys.executable, "-m", "quadtorch.bench.ablation_gradient", f"out={tmp_path}",
                        "modes=[simple,lagged]"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode != 0 and "modes" in r.stderr


def test_local_parallel_launcher_runs_two_jobs(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "train.py"), "-m", "hydra/launcher=local", "seed=0,1",
                        "compile=false", "num_envs=2", "iterations=1", "eval.every=1", "eval.num_envs=2",
                        "eval.seconds=0.2", "eval.long_seconds=0.2", "policy.hidden=[8,8]", "threads=1",
                        "progress=false", "task.sim_dt=0.005", f"hydra.sweep.dir={tmp_path}"],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    summaries = sorted(tmp_path.glob("*/summary.json"))
    assert len(summaries) == 2
    assert {json.loads(p.read_text())["seed"] for p in summaries} == {0, 1}


def test_ratio_lines():
    from quadtorch.bench.sample_efficiency import ratio_lines
    res = {"bptt": {-7.0: {"env_steps": 1e6, "wall_time_s": 10.0}, -5.3: {"env_steps": 2e6, "wall_time_s": 20.0},
                    -3.0: {"env_steps": None, "wall_time_s": None}, -15.0: {"env_steps": 0.0, "wall_time_s": 0.0}},
           "ppo": {-7.0: {"env_steps": 8e6, "wall_time_s": 400.0}, -5.3: {"env_steps": None, "wall_time_s": None},
                   -3.0: {"env_steps": None, "wall_time_s": None}, -15.0: {"env_steps": 0.0, "wall_time_s": 0.0}}}
    lines = ratio_lines(res, [-7.0, -5.3, -3.0, -15.0]).splitlines()
    assert lines[0] == "- -7: BPTT used 12.5% of PPO's samples and 2.5% of its time"
    assert lines[1].startswith("- -5.3: PPO did not reach it") and "2.00 M samples" in lines[1]
    assert lines[2] == "- -3: BPTT did not reach it with every seed"
    assert lines[3] == "- -15: PPO's untrained policy already reaches it (BPTT: 0.00 M samples)"


def test_feature_probe_end_to_end(tmp_path):
    """DAgger from an (untrained, exported) state policy into a feature student, tiny scale."""
    import torch

    from conftest import make_task
    from quadtorch.policies import MLPPolicy, export_policy

    task = make_task(2, obs="state", grad="none")
    teacher = export_policy(MLPPolicy(task.obs_dim, [8], task.u_hover), task, str(tmp_path / "teacher.pt"))
    extra = _quoted_list("extra", ["compile=false", "eval.num_envs=4", "eval.seconds=0.2", "eval.long_seconds=0.2",
                                   "policy.hidden=[16,16]", "task.sim_dt=0.005", "task.episode_steps=5", "threads=2"])
    r = subprocess.run([sys.executable, "-m", "quadtorch.bench.feature_probe", f"out={tmp_path / 'probe'}",
                        f"teacher={teacher}", "num_envs=4", "rounds=2", "epochs=2", "batch_size=8", extra],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "probe" / "results.json").read_text())
    assert [row["dataset"] for row in res["rounds"]] == [20, 40]     # 4 envs x 5 steps per round, aggregated
    assert all(torch.isfinite(torch.tensor(row["fit_loss"])) for row in res["rounds"])
    assert -1e3 < res["teacher_metrics"]["eval_return"] <= 0
    assert (tmp_path / "probe" / "feature_probe.png").stat().st_size > 0
    bad = subprocess.run([sys.executable, "-m", "quadtorch.bench.feature_probe", f"out={tmp_path / 'bad'}",
                          f"teacher={tmp_path / 'missing.pt'}"], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert bad.returncode != 0 and "teacher" in bad.stderr


def test_iteration_cost_end_to_end(tmp_path):
    """Iteration timing with the modes taking turns, tiny scale: every mode and policy width measured, JSON and table."""
    from quadtorch.bench.iteration_cost import hidden_label, parse_hidden

    assert parse_hidden("512,512") == [512, 512] and parse_hidden("linear") == [] and hidden_label([]) == "linear"
    out = tmp_path / "cost.json"
    r = subprocess.run([sys.executable, "-m", "quadtorch.bench.iteration_cost", "--iterations", "2",
                        "--warmup-iterations", "0", "--block", "1", "--hidden", "8,8", "--hidden", "linear", "--json", str(out), "--",
                        "compile=false", "num_envs=4", "task.episode_steps=3", "task.sim_dt=0.005", "threads=2"],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["envs"] == 4 and set(res["results"]) == {"8x8", "linear"}
    for per_mode in res["results"].values():
        assert set(per_mode) == {"simple", "lagged", "full"}
        assert all(0 < v["min_s"] <= v["median_s"] for v in per_mode.values())
        assert per_mode["full"]["full_over_this"] == 1.0
        assert per_mode["simple"]["full_over_this"] == per_mode["full"]["median_s"] / per_mode["simple"]["median_s"]
    assert "| linear |" in r.stdout and "full / lagged" in r.stdout
    bad = subprocess.run([sys.executable, "-m", "quadtorch.bench.iteration_cost", "--modes", "simple,none"],
                         capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert bad.returncode != 0 and "--modes" in bad.stderr


def test_sim_speed_runs_every_mode_and_prints_the_ratios(tmp_path, capsys):
    from quadtorch.bench.sim_speed import MODES, main
    from quadtorch.launch import tcache_in_effect

    rows = main(["--envs", "1,3", "--steps", "4", "--repeats", "1", "--no-compile", "--hidden", "16",
                 "--json", str(tmp_path / "speed.json")])
    assert {(r["envs"], r["mode"]) for r in rows} == {(n, m) for n in (1, 3) for m in MODES}
    assert all(r["steps_per_s"] > 0 for r in rows)
    out = capsys.readouterr().out
    assert "Ratio to the policy alone" in out
    ratio_rows = [line for line in out.splitlines() if line.startswith("| 3 |")]
    assert len(ratio_rows) == 2                      # the speed table's row and the ratio table's
    by = {(r["envs"], r["mode"]): r["steps_per_s"] for r in rows}
    assert f"{by[(3, 'rollout')] / by[(3, 'policy')]:.2f}" in ratio_rows[1]
    data = json.loads((tmp_path / "speed.json").read_text())
    assert data[0]["steps"] == 4
    assert data[0]["tcache_count"] == tcache_in_effect()     # what this process runs with, recorded
    # the loop each cell ran: BPTT's as algo.loop=auto resolves it (eager: one call per step)
    assert {d["mode"]: d["loop"] for d in data if d["envs"] == 1 and d["mode"] in ("simple", "rollout")} == {
        "simple": "step", "rollout": "block"}


def test_sim_speed_passes_the_bptt_chunk_and_refuses_it_with_the_block_loop(tmp_path, capsys):
    from quadtorch.bench.sim_speed import main

    rows = main(["--envs", "2", "--steps", "4", "--repeats", "1", "--no-compile", "--hidden", "16",
                 "--modes", "simple,rollout", "--bptt-chunk", "2", "--json", str(tmp_path / "speed.json")])
    assert all(r["steps_per_s"] > 0 for r in rows)
    stored = {r["mode"]: r["chunk"] for r in json.loads((tmp_path / "speed.json").read_text())}
    assert stored == {"simple": 2, "rollout": 1}         # the gradient-free modes have no chunks
    for bad in (["--bptt-chunk", "0"], ["--bptt-chunk", "2", "--bptt-loop", "block"]):
        with pytest.raises(SystemExit):
            main(["--envs", "2", "--modes", "simple", "--no-compile", *bad])
    assert "--bptt-chunk" in capsys.readouterr().err


def test_compare_options_times_two_compiles_of_a_loop_in_turns(capsys):
    """A: the rollout loop with BLAS products; B: the stepper's own options, whose products of 3
    rows are inductor's loops on the CPU. The two compute the same returns to rounding."""
    from quadtorch.bench.compare_options import main

    rows = main(["--loop", "rollout", "--envs", "3", "--steps", "5", "--rounds", "1", "--per-round", "1",
                 "--hidden", "16", "--a", '{"cpp_wrapper": true}', "--b", "default"])
    (row,) = rows
    assert row["envs"] == 3 and row["a_steps_per_s"] > 0 and row["b_steps_per_s"] > 0
    assert row["b_over_a"] == pytest.approx(row["b_steps_per_s"] / row["a_steps_per_s"])
    assert row["max_return_diff"] < 1e-5
    assert row["decomposed_products"] == [0, 2]          # the two layers of B
    assert "rollout 3 envs: A " in capsys.readouterr().out


def test_compare_options_times_the_per_step_window_of_a_gradient_mode(capsys):
    """``--loop step-window``: the BPTT window as one compiled call per step (algo.loop=step) of
    ``--grad``; A with the stepper's CPU options spelled out, B the stepper's own: the same returns.
    A's window step is the one compare_options compiled, not one of the stepper's."""
    from quadtorch.bench.compare_options import _variant, main

    (row,) = main(["--loop", "step-window", "--grad", "lagged", "--envs", "2", "--steps", "3", "--rounds", "1",
                   "--per-round", "1", "--hidden", "16", "--a", '{"cpp.simdlen": 1, "size_asserts": false}',
                   "--b", "default"])
    assert row["grad"] == "lagged" and row["a_steps_per_s"] > 0 and row["b_steps_per_s"] > 0
    assert row["max_return_diff"] < 1e-5
    assert "step-window (lagged) 2 envs: A " in capsys.readouterr().out
    own, given = (_variant("step-window", 2, options, [16], 3, "lagged") for options in ("default", {"cpp.simdlen": 1}))
    own(), given()
    assert [key[0] for key in own.stepper._compiles] == ["_window_step"] and given.stepper._compiles == {}


def test_jax_reference_script_refuses_an_unknown_mode_before_it_imports_jax():
    """scripts/jax_reference_speed.py runs the authors' code from a user's checkout; its arguments are
    checked first, so that a typo costs no JAX import (CI has no JAX)."""
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "jax_reference_speed.py"), "--flightning",
                          str(ROOT), "--modes", "sim,lagged"], capture_output=True, text=True)
    assert out.returncode == 2
    assert "--modes: unknown mode 'lagged'" in out.stderr


def test_sim_speed_prints_each_cell_as_a_ratio_to_a_reference_run(tmp_path, capsys):
    """--reference: the JSON of scripts/jax_reference_speed.py; cells it lacks show a dash."""
    from quadtorch.bench.sim_speed import main

    ref = tmp_path / "jax.json"
    ref.write_text(json.dumps({"2/rollout": {"steps_per_s": 10.0}, "2/sim": {"steps_per_s": 20.0},
                               "machine": {"jax": "0.4.38"}}))
    rows = main(["--envs", "1,2", "--steps", "4", "--repeats", "1", "--no-compile", "--hidden", "16",
                 "--modes", "sim,rollout,simple", "--reference", str(ref)])
    by = {(r["envs"], r["mode"]): r["steps_per_s"] for r in rows}
    out = capsys.readouterr().out
    table = out[out.index("Ratio to the reference"):].splitlines()
    assert table[2] == "| envs | sim | rollout |"           # simple: not in the reference
    assert table[4] == "| 1 | — | — |"
    assert table[5] == f"| 2 | {by[(2, 'sim')] / 20.0:.2f} | {by[(2, 'rollout')] / 10.0:.2f} |"


@pytest.mark.parametrize("text", ["[]", "{\"1/sim\": 3}", "not json", "{\"1/sim\": {\"steps_per_s\": true}}",
                                  "{\"1/sim\": {\"steps_per_s\": -1}}", b"\xff\xfe"])
def test_sim_speed_refuses_a_reference_without_cells_naming_the_option(tmp_path, capsys, text):
    from quadtorch.bench.sim_speed import main

    ref = tmp_path / "ref.json"
    ref.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(SystemExit):
        main(["--envs", "1", "--modes", "sim", "--no-compile", "--reference", str(ref)])
    assert "--reference" in capsys.readouterr().err


def test_products_times_both_choices_and_restores_the_configured_one(capsys):
    """``quadtorch.bench.products``: the op forward, and forward and backward, with BLAS and oneDNN
    products per batch size, the ratio printed, the process's choice as it was afterwards; bad batch
    sizes refused naming the option."""
    from quadtorch.bench import products
    from quadtorch.dynamics import native

    if not native.prepare():
        pytest.skip("no C++ compiler builds the native kernels here")
    before = native.products()
    rows = products.main(["--rows", "8", "--hidden", "16", "--seconds", "0.01"])
    assert [(r["rows"], r["backward"]) for r in rows] == [(8, False), (8, True)]
    assert all(r["blas_s"] > 0 and r["onednn_s"] > 0 for r in rows)
    assert native.products() == before
    out = capsys.readouterr().out
    assert "| 8 | forward and backward |" in out and "products=auto here:" in out
    with pytest.raises(SystemExit):
        products.main(["--rows", "0"])
    assert "--rows" in capsys.readouterr().err
