"""The whole daemon's speed: a virtual-time run (default 60 s, seed 1) of this tree, and of a baseline checkout in
the same minutes, and whether their summaries agree.

    python bench/bench_run.py [--baseline DIR] [--runs 3] [--duration 60] [--seeds 1]

Each run is ``driftd run --virtual-time --no-telemetry --summary F`` in its own process (the trees alternate, so
both see the same load); the figures are the **minimum** over ``--runs`` (this machine is shared: the minimum is the
run least disturbed by others) of the wall time and of the process's CPU time (user + system), and the median of
the summaries' ``control.tick_compute_p99_ms``. Targets: wall <= 6 s on an idle core for 60 s, tick compute p99
<= 0.4 ms. ``--baseline DIR``: a checkout holding ``driftd/`` and ``hal/`` (``git worktree add DIR <commit>``, or
``git archive <commit> | tar x -C DIR``); the ratios are baseline / this tree, and every summary figure except the
timings must be equal between the trees for the same seed (printed otherwise).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Any

_HERE = pathlib.Path(__file__).resolve().parents[1]
# Figures that measure the machine, not the drift: they may differ between any two runs.
_TIMING_KEYS = ("wall_s", "process.", "control.tick_compute", "recording")


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def drift_figures(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary's figures that must not depend on the tree's speed (everything but the timings)."""
    return {k: v for k, v in _flat(summary).items() if not k.startswith(_TIMING_KEYS)}


def run_once(tree: pathlib.Path, duration_s: float, seed: int) -> dict[str, Any]:
    """One ``driftd run`` of ``tree`` in a child process: wall s, CPU s of the child, its summary."""
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "summary.json"
        cmd = [sys.executable, "-c", "import sys; from driftd.cli import main; sys.exit(main())", "run",
               "--virtual-time", "--no-telemetry", "--duration", str(duration_s), "--seed", str(seed),
               "--summary", str(out)]
        env = dict(os.environ, PYTHONPATH=str(tree))
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        return {"wall_s": wall, "cpu_s": cpu, "summary": json.loads(out.read_text())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", help="another checkout (driftd/, hal/) measured in the same minutes")
    ap.add_argument("--runs", type=int, default=3, help="runs per tree and seed (the minimum is reported)")
    ap.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run")
    ap.add_argument("--seeds", default="1", help="comma-separated seeds")
    ap.add_argument("--json", action="store_true", help="also print the figures as one JSON object")
    a = ap.parse_args()
    trees = {"this tree": _HERE}
    if a.baseline:
        trees["baseline"] = pathlib.Path(a.baseline).resolve()
    seeds = [int(s) for s in a.seeds.split(",")]
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in trees}
    for seed in seeds:
        for _ in range(a.runs):
            for name, tree in trees.items():  # alternating: both trees in the same minutes
                runs[name].append({"seed": seed, **run_once(tree, a.duration, seed)})
    figures: dict[str, Any] = {}
    print(f"{a.duration:g} s virtual runs, seeds {a.seeds}, {a.runs} runs each, minimum over runs "
          f"(load average {os.getloadavg()[0]:.1f})")
    for name, rs in runs.items():
        f = {"wall_s": min(r["wall_s"] for r in rs), "cpu_s": min(r["cpu_s"] for r in rs),
             "tick_compute_p99_ms": statistics.median(r["summary"]["control"]["tick_compute_p99_ms"] for r in rs)}
        figures[name] = f
        print(f"  {name:10s} wall {f['wall_s']:6.2f} s   CPU {f['cpu_s']:6.2f} s   "
              f"tick compute p99 (median of runs) {f['tick_compute_p99_ms']:.3f} ms")
    if a.baseline:
        b, t = figures["baseline"], figures["this tree"]
        print(f"  ratio baseline/this tree: wall {b['wall_s'] / t['wall_s']:.2f}x, CPU {b['cpu_s'] / t['cpu_s']:.2f}x")
        differ = 0
        for mine, theirs in zip(runs["this tree"], runs["baseline"], strict=True):
            fa, fb = drift_figures(mine["summary"]), drift_figures(theirs["summary"])
            for k in sorted(set(fa) | set(fb)):
                if fa.get(k) != fb.get(k):
                    differ += 1
                    print(f"  DIFFERS seed {mine['seed']}: {k} this tree {fa.get(k)!r}, baseline {fb.get(k)!r}")
        print(f"  summaries' drift figures: {'identical' if not differ else f'{differ} differ'} "
              f"({len(drift_figures(runs['this tree'][0]['summary']))} figures per run)")
        figures["differing_figures"] = differ
    if a.json:
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
