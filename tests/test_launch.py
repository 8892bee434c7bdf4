"""quadtorch.launch: glibc's tcache count, set by relaunching a command at its start."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from quadtorch import launch

ROOT = Path(__file__).resolve().parents[1]
PRINT_TUNABLES = ("from quadtorch.launch import relaunch_with_tuned_malloc as r; r(); import os, sys; "
                  "print(os.environ.get('GLIBC_TUNABLES'), 'torch' in sys.modules)")


def test_the_count_is_added_to_the_tunables_and_a_users_own_is_kept():
    assert launch.tuned_environ({})["GLIBC_TUNABLES"] == f"{launch.TUNABLE}={launch.DEFAULT_TCACHE_COUNT}"
    env = launch.tuned_environ({"GLIBC_TUNABLES": "glibc.malloc.mxfast=0", launch.ENV: "300", "HOME": "/h"})
    assert env["GLIBC_TUNABLES"] == f"glibc.malloc.mxfast=0:{launch.TUNABLE}=300"
    assert env["HOME"] == "/h"
    assert launch.tcache_in_effect(env) == 300
    assert launch.tuned_environ({"GLIBC_TUNABLES": f"glibc.malloc.mxfast=0:{launch.TUNABLE}=7"}) is None
    assert launch.tuned_environ({launch.ENV: "off"}) is None
    assert launch.tuned_environ({launch.ENV: " OFF "}) is None
    assert launch.tcache_in_effect({"GLIBC_TUNABLES": "glibc.malloc.mxfast=0"}) is None
    assert launch.tcache_in_effect({}) is None


@pytest.mark.parametrize("value", ["0", "65536", "-3", "7x", "1.5", "yes"])
def test_a_bad_count_is_refused_by_name(value):
    with pytest.raises(ValueError, match=launch.ENV):
        launch.tuned_environ({launch.ENV: value})


def _run(code: str, **env) -> str:
    base = {k: v for k, v in os.environ.items()
            if k not in ("GLIBC_TUNABLES", launch.ENV, "QUADTORCH_RELAUNCHED")}
    out = subprocess.run([sys.executable, "-c", code], env={**base, **env}, capture_output=True, text=True,
                         cwd=ROOT, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


@pytest.mark.skipif(launch.glibc_version() is None, reason="glibc only")
def test_a_command_runs_again_once_with_the_count_set_before_torch_loads():
    assert _run(PRINT_TUNABLES) == f"{launch.TUNABLE}={launch.DEFAULT_TCACHE_COUNT} False"
    assert _run(PRINT_TUNABLES, **{launch.ENV: "64"}) == f"{launch.TUNABLE}=64 False"
    assert _run(PRINT_TUNABLES, **{launch.ENV: "off"}) == "None False"
    # a count the user set already: not relaunched, not changed
    assert _run(PRINT_TUNABLES, GLIBC_TUNABLES=f"{launch.TUNABLE}=20") == f"{launch.TUNABLE}=20 False"
    # what ran before the relaunch runs again: the commands call it first
    assert _run("print('start'); " + PRINT_TUNABLES).splitlines() == [
        "start", "start", f"{launch.TUNABLE}={launch.DEFAULT_TCACHE_COUNT} False"]


def test_only_a_command_relaunches_not_an_import():
    """train.py and the modules run as commands relaunch in their ``__main__`` only: importing them
    (tests, a user's script, hydra's launchers) leaves the process alone."""
    code = ("import os, sys; sys.argv = ['x']; import train, quadtorch.evaluate, quadtorch.bench.sim_speed, "
            "quadtorch.bench.iteration_cost; print(os.environ.get('GLIBC_TUNABLES'))")
    assert _run(code) == "None"
    for path in ("train.py", "quadtorch/evaluate.py", "quadtorch/bench/sim_speed.py",
                 "quadtorch/bench/iteration_cost.py"):
        head = (ROOT / path).read_text().split("\nimport ", 1)[0]   # the call comes before any import
        assert "relaunch_with_tuned_malloc()" in head, path
