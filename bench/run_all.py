"""Run driftd's benchmarks, each in its own process, and print their output and one table of the peer/scaling figures.

    python bench/run_all.py                  # the quick benches: a few minutes on an idle 2-core machine
    python bench/run_all.py --only peers ekf # a subset (names: --list)
    python bench/run_all.py --long           # + the 10-minute real-time and memory runs (bench_realtime: per variant)

Every bench is called by path (``sys.executable bench/NAME.py ARGS``, working directory the repository root), its
stdout and stderr printed under a heading with its command, exit status and wall time. A bench that fails is
reported and the others still run (exit status 1); a bench whose file is missing is only noted. bench_peers.py and
bench_scaling.py also write their rows as JSON, rendered at the end as one markdown table (figure, value, ratio to
the baseline of the same run, command). The long benches run only with ``--long``. CI does not run this.

On a shared machine prefix it with ``taskset -c 1`` (the children inherit the affinity; bench_realtime.py pins its
own loop to core 0 and its hog to core 1 itself).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


@dataclass(frozen=True)
class Bench:
    name: str
    script: str
    args: tuple[str, ...] = ()
    json_out: bool = False  # takes --json PATH (ours): its rows go into the summary table
    long: bool = False
    timeout_s: float = 900.0
    ratio: tuple[str, str] | None = None  # (regex with the ratio as group 1, figure): quoted in the summary table


def benches(long_seconds: float) -> list[Bench]:
    s = f"{long_seconds:g}"
    return [
        Bench("peers", "bench_peers.py", ("--no-existing",), json_out=True),
        Bench("scaling", "bench_scaling.py", (), json_out=True),
        Bench("ekf", "bench_ekf.py", ratio=(r"ratio filterpy/driftd: ([0-9.]+)x",
                                            "EKF predict + update, drift model: filterpy's cost / driftd's")),
        Bench("vision", "bench_vision.py", ratio=(r"naive / detect\s+median ([0-9.]+)x",
                                                  "anchor detection 640x480: naive full-frame cost / driftd's")),
        Bench("sim", "bench_sim.py", ("--repeat", "1")),
        Bench("run", "bench_run.py", ("--runs", "1")),
        Bench("loop", "bench_loop.py", ("--seconds", "5")),
        Bench("recording", "bench_recording.py", ("--duration", "10", "--rounds", "1")),
        Bench("commands", "bench_commands.py", ("--rounds", "3")),
        # the long ones: the durations the issue asks for (bench_realtime runs each of its variants this long)
        Bench("realtime", "bench_realtime.py", ("--seconds", s, "--hog"), long=True, timeout_s=math.inf),
        Bench("memory", "bench_memory.py", ("--seconds", s), long=True, timeout_s=math.inf),
    ]


def run_one(b: Bench, tmp: Path) -> tuple[int | None, list[dict[str, Any]]]:
    """Run one bench, print its output under a heading; returns (exit status or None if not run, JSON rows)."""
    path = HERE / b.script
    args = list(b.args)
    out_json = tmp / f"{b.name}.json"
    if b.json_out:
        args += ["--json", str(out_json)]
    cmd = f"python bench/{b.script} {' '.join(b.args)}".rstrip()
    print(f"\n## {b.name}: `{cmd}`\n", flush=True)
    if not path.exists():
        print(f"(not present: {path.relative_to(ROOT)})")
        return None, []
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, str(path), *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=None if math.isinf(b.timeout_s) else b.timeout_s, check=False)
        code, text = proc.returncode, proc.stdout + (("\n[stderr]\n" + proc.stderr) if proc.stderr.strip() else "")
    except subprocess.TimeoutExpired as exc:
        code = -1
        text = (exc.stdout or b"").decode(errors="replace") if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        text += f"\n[timed out after {b.timeout_s:g} s]"
    print(text.rstrip())
    print(f"\n(exit {code}, {time.perf_counter() - t0:.1f} s wall)", flush=True)
    rows: list[dict[str, Any]] = []
    if b.json_out and code == 0 and out_json.exists():
        rows = [dict(r, command=cmd) for r in json.loads(out_json.read_text())]
    if b.ratio is not None:
        m = re.search(b.ratio[0], text)
        line = next((ln.strip() for ln in text.splitlines() if m and m.group(0) in ln), "(not found in its output)")
        rows.append({"group": "existing", "figure": b.ratio[1], "ratio": float(m.group(1)) if m else None,
                     "line": line, "command": cmd})
    return code, rows


# ---------------------------------------------------------------------------------------------------- the table

def _x(v: Any) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.2f}x"


def _us(v: Any) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.1f} us"


def table_rows(rows: list[dict[str, Any]]) -> list[tuple[str, str, str, str]]:
    """(figure, value, ratio to the same run's baseline, command) for every row bench_peers/bench_scaling wrote."""
    out = []
    for r in rows:
        g, cmd = r["group"], f"`{r['command']}`"
        if g == "circle":
            out.append((f"circle fit N={r['n_points']}, {r['outliers']:.0%} outliers: {r['method']}",
                        f"{r['cost_us']:.1f} us; r err {r['radius_err_m'] * 1e3:.1f} mm, centre err "
                        f"{r['centre_err_m'] * 1e3:.1f} mm", f"{_x(r['cost_vs_resilient'])} resilient_fit's cost", cmd))
        elif g == "telemetry":
            out.append((f"telemetry encode, {r['topic']} message",
                        f"msgpack {r['msgpack_us']:.2f} us, {r['msgpack_bytes']} B; json {r['json_us']:.2f} us, "
                        f"{r['json_bytes']} B; building the dict {_us(r.get('build_us'))}",
                        f"json {_x(r['json_vs_msgpack'])} msgpack's cost", cmd))
        elif g == "window":
            out.append((f"radius window N={r['n']}: fit per 100 Hz tick (component / in the daemon)",
                        f"{_us(r['component_fit_us'])} / {_us(r['fit_us'])}; control step {_us(r['control_us'])}",
                        f"{_x(r['component_fit_us_x'])} / {_x(r['fit_us_x'])} N=150's", cmd))
        elif g == "anchors":
            init = "" if r["initialised"] else " (never initialised)"
            out.append((f"{r['anchors']} anchor(s): fuse per anchor fix / detect per frame{init}",
                        f"{_us(r['fuse_anchor_us'])} / {_us(r['detect_us'])}",
                        f"{_x(r['fuse_anchor_us_x'])} / {_x(r['detect_us_x'])} 1 anchor's", cmd))
        elif g == "existing":
            out.append((r["figure"], r["line"].replace("|", "/"), _x(r["ratio"]), cmd))
        elif g == "cars":
            what = "physics + 60 Hz rendering" if r["render"] else "physics only"
            out.append((f"{r['cars']} car(s) in one process, {what}",
                        f"{r['ms_per_sim_s']:.1f} CPU ms per simulated s ({r['realtime_factor']:.1f}x real time)",
                        f"{_x(r['per_car_x'])} one car's cost per car", cmd))
    return out


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| figure | value | ratio to the baseline (same run) | command |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in table_rows(rows)]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--long", action="store_true", help="also the long real-time and memory runs")
    ap.add_argument("--long-seconds", type=float, default=600.0, help="duration of each long run (default 600)")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these benches (see --list)")
    ap.add_argument("--list", action="store_true", help="list the benches and their commands, run nothing")
    args = ap.parse_args(argv)
    if args.long_seconds <= 0:
        ap.error(f"--long-seconds must be positive, got {args.long_seconds}")
    every = benches(args.long_seconds)
    names = {b.name for b in every}
    if args.only and not set(args.only) <= names:
        ap.error(f"unknown bench(es) {sorted(set(args.only) - names)}; known: {', '.join(b.name for b in every)}")
    chosen = [b for b in every if (b.name in args.only if args.only else (args.long or not b.long))]
    if args.list:
        for b in every:
            print(f"{b.name:10s} {'long ' if b.long else 'quick'}  python bench/{b.script} {' '.join(b.args)}")
        return 0
    print(f"# driftd benchmarks ({time.strftime('%Y-%m-%d %H:%M:%S %Z')}, {os.cpu_count()} CPUs, affinity "
          f"{sorted(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else '?'}, Python "
          f"{sys.version.split()[0]})")
    failed: list[str] = []
    missing: list[str] = []
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="driftd-bench-") as tmp:
        for b in chosen:
            code, got = run_one(b, Path(tmp))
            rows += got
            if code is None:
                missing.append(b.name)
            elif code != 0:
                failed.append(b.name)
    if rows:
        print("\n## peers and scaling: every figure against the baseline of its own run\n")
        print(markdown(rows))
    if missing:
        print(f"\nnot present (skipped): {', '.join(missing)}")
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
