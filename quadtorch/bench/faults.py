"""Fault injection: ``python -m quadtorch.bench.faults [kills=4] [seed=0] [out=results/faults]``.

Runs ``train.py`` as a user would and does what goes wrong on a cluster or a laptop: two runs
started into one folder at once, runs started in the same second, runs killed (SIGKILL) or stopped
(SIGTERM, SIGINT) at random points and resumed, checkpoints cut short, emptied, altered or swapped
for an exported policy. Every case ends in one of: *refused* with a message naming what to change,
*resumed exactly* (the resumed run's final return and samples equal an uninterrupted run's),
*completed* (outputs whole and consistent), *nothing to resume* (killed before its first
checkpoint, which the run says), or *lost data*, which must never happen. Prints a table and
writes ``table.md`` and ``results.json`` under ``out``.
"""
from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
# tiny eager runs: a case takes seconds
BASE = ["compile=false", "progress=false", "eval.video=false", "eval.num_envs=16", "policy.hidden=[32,32]",
        "task.sim_dt=0.005", "eval.long_seconds=1.0", "eval.throw=false", "num_envs=4", "iterations=40",
        "eval.every=10", "checkpoint_every=2", "seed=5", "threads=1"]


def _train(args: list[str], cwd: Path, wait: bool = True):
    cmd = [sys.executable, str(ROOT / "train.py"), *BASE, *args]
    p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if wait:
        out, err = p.communicate(timeout=600)
        return p.returncode, out, err
    return p


def _summary(folder: Path) -> dict | None:
    f = folder / "summary.json"
    return json.loads(f.read_text()) if f.is_file() else None


def _same(a: dict | None, b: dict) -> bool:
    return a is not None and a["final_eval_return"] == b["final_eval_return"] and a["env_steps"] == b["env_steps"]


def main(argv: list[str] | None = None) -> dict:
    args = dict(a.split("=", 1) for a in (sys.argv[1:] if argv is None else argv))
    out = Path(args.get("out", "results/faults")).resolve()
    rng = random.Random(int(args.get("seed", 0)))
    n_kills = int(args.get("kills", 4))
    out.mkdir(parents=True, exist_ok=True)
    cases: list[dict] = []

    def record(name: str, outcome: str, detail: str = "") -> None:
        cases.append({"case": name, "outcome": outcome, "detail": detail})
        print(f"{name:<44} {outcome:<18} {detail}", flush=True)

    rc, _, err = _train([f"hydra.run.dir={out / 'reference'}"], out)
    ref = _summary(out / "reference")
    if rc != 0 or ref is None:
        raise SystemExit(f"the reference run failed:\n{err[-3000:]}")

    # 1. two runs into one folder at the same moment: one must be refused, the other whole
    shared = out / "shared"
    procs = [_train([f"hydra.run.dir={shared}"], out, wait=False) for _ in range(2)]
    results = [(p.wait(timeout=600), p.stderr.read()) for p in procs]
    refused = [e for rc, e in results if rc == 2 and "in use by another run" in e]
    ok = _same(_summary(shared), ref)
    record("two runs, one folder, same moment", "refused" if len(refused) == 1 and ok else "lost data",
           f"{len(refused)} refused, the other's summary {'equals' if ok else 'differs from'} the reference")

    # 2. two runs with default folders started in the same second: their own folders
    procs = [subprocess.Popen([sys.executable, str(ROOT / "train.py"), *BASE, "hydra.run.dir=" + str(out / "same_second")
                               + "/${now:%H-%M-%S}_${run_id:}"], cwd=out, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
             for _ in range(2)]
    for p in procs:
        p.wait(timeout=600)
    folders = sorted((out / "same_second").iterdir())
    whole = len(folders) == 2 and all(_same(_summary(f), ref) for f in folders)
    record("two runs started in the same second", "completed" if whole else "lost data",
           f"{len(folders)} folders, each summary equals the reference: {whole}")

    # 3. kills and stops at random points, then resume
    stops = [("SIGKILL", signal.SIGKILL)] * n_kills + [("SIGTERM", signal.SIGTERM), ("SIGINT", signal.SIGINT)]
    for i, (name, sig) in enumerate(stops):
        folder = out / f"killed_{i}"
        p = _train([f"hydra.run.dir={folder}"], out, wait=False)
        deadline = time.time() + 120
        # a kill waits for the first checkpoint (the first one, before it, has nothing to resume);
        # a stop only for training to run
        mark = folder / ("checkpoint.pt" if sig == signal.SIGKILL and i > 0 else "tb")
        while not mark.exists() and time.time() < deadline and p.poll() is None:
            time.sleep(0.05)
        delay = rng.uniform(0.0, 2.0)
        time.sleep(delay)
        p.send_signal(sig)
        _, err = p.communicate(timeout=600)
        label = f"{name} {delay:.1f} s after {'its first checkpoint' if mark.name == 'checkpoint.pt' else 'start'}"
        if p.returncode == 0:
            record(label, "completed" if _same(_summary(folder), ref) else "lost data", "finished before the signal")
            continue
        ckpt = folder / "checkpoint.pt"
        if not ckpt.is_file():
            said = sig == signal.SIGKILL or "no checkpoint" in err
            record(label, "nothing to resume" if said else "lost data", "killed before its first checkpoint")
            continue
        if sig != signal.SIGKILL and "resume=" not in err:
            record(label, "lost data", "stopped without saying how to resume")
            continue
        rc, _, err = _train([f"hydra.run.dir={folder}_resumed", f"resume={ckpt}"], out)
        ok = rc == 0 and _same(_summary(Path(f"{folder}_resumed")), ref)
        record(label, "resumed exactly" if ok else "lost data",
               "final return and samples equal the uninterrupted run's" if ok else err[-300:])

    # 4. damaged checkpoints and the wrong file
    good = (out / "reference" / "checkpoint.pt").read_bytes()
    outer = torch.load(out / "reference" / "checkpoint.pt", weights_only=True)
    flipped = bytearray(outer["payload"])
    flipped[len(flipped) // 2] ^= 0x10
    outer["payload"] = bytes(flipped)
    bad = out / "bad"
    bad.mkdir(exist_ok=True)
    torch.save(outer, bad / "altered.pt")
    (bad / "truncated.pt").write_bytes(good[: len(good) // 3])
    (bad / "empty.pt").write_bytes(b"")
    (bad / "text.pt").write_text("a note, not a checkpoint\n")
    files = {"a byte altered inside a tensor": bad / "altered.pt", "cut short": bad / "truncated.pt",
             "empty": bad / "empty.pt", "not a checkpoint": bad / "text.pt",
             "the exported policy.pt": out / "reference" / "policy.pt"}
    for label, path in files.items():
        rc, _, err = _train([f"hydra.run.dir={bad / ('run_' + path.stem)}", f"resume={path}"], out)
        clear = rc == 2 and "resume:" in err and str(path) in err and "Traceback" not in err
        record(f"resume from a checkpoint: {label}", "refused" if clear else "lost data",
               err.strip().splitlines()[-1][:120] if err.strip() else "")

    # 5. resume with a changed configuration
    rc, _, err = _train([f"hydra.run.dir={bad / 'run_seed'}", f"resume={out / 'reference' / 'checkpoint.pt'}", "seed=7"],
                        out)
    record("resume with another seed", "refused" if rc == 2 and "seed" in err else "lost data",
           err.strip().splitlines()[-1][:120] if err.strip() else "")

    counts: dict[str, int] = {}
    for c in cases:
        counts[c["outcome"]] = counts.get(c["outcome"], 0) + 1
    lines = ["| case | outcome | detail |", "|---|---|---|"]
    lines += [f"| {c['case']} | {c['outcome']} | {c['detail'].replace('|', '/')} |" for c in cases]
    lines += ["", f"cases tried: {len(cases)}; " + "; ".join(f"{k}: {v}" for k, v in sorted(counts.items()))]
    (out / "table.md").write_text("\n".join(lines) + "\n")
    report = {"cases": cases, "counts": counts, "lost_data": counts.get("lost data", 0)}
    (out / "results.json").write_text(json.dumps(report, indent=2))
    print("\n".join(lines[-1:]))
    if report["lost_data"]:
        raise SystemExit(f"lost data in {report['lost_data']} case(s)")
    return report


if __name__ == "__main__":
    main()
