"""driftd/observers.py: only overridden hooks are called, and the daemon tells an observer everything in order."""

from __future__ import annotations

from typing import Any

from driftd.config import load
from driftd.observers import HOOKS, Observer, TickHook, bind
from driftd.runtime import Daemon
from hal.clock import VirtualClock, run
from hal.samples import AnchorFix


class Everything(Observer):
    """Logs every hook it is given (and sends one operator command at its 50th tick)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, Any]] = []
        self.daemon: Any = None

    def on_start(self, daemon: Any) -> None:
        self.daemon = daemon
        self.calls.append(("start", daemon.pipeline is not None and "actuator" in daemon.devices))

    def on_push(self, sample: Any, now_ns: int) -> None:
        self.calls.append(("push", sample))

    def on_fuse(self, now_ns: int, samples: Any) -> None:
        self.calls.append(("fuse", list(samples)))

    def on_frame(self, frame: Any, fixes: Any) -> None:
        self.calls.append(("frame", list(fixes)))

    def on_step(self, step: Any, missed: int, link_ok: bool) -> None:
        self.calls.append(("step", step))

    def on_tick(self, step: Any, missed: int) -> None:
        self.calls.append(("tick", step))
        if sum(1 for k, _ in self.calls if k == "tick") == 50:
            self.daemon.command("set_reference", step.t_ns, {"radius_m": 0.9})

    def on_command(self, verb: str, args: dict[str, Any], result: Any, now_ns: int) -> None:
        self.calls.append(("command", (verb, args, result.ok)))

    def on_diag(self, now_ns: int, diag: dict[str, Any]) -> None:
        self.calls.append(("diag", diag))

    def diag_fields(self) -> dict[str, Any]:
        return {"everything": len(self.calls)}

    def on_status(self, line: str) -> None:
        self.calls.append(("status", line))

    def on_stop(self, reason: str) -> None:
        self.calls.append(("stop", reason))


def test_bind_keeps_only_the_hooks_an_observer_overrides():
    fn = print
    taps = bind([Observer(), TickHook(fn), Everything()])
    assert len(taps.on_tick) == 2 and taps.on_tick[0].__self__.fn is fn  # type: ignore[attr-defined]
    assert taps.run == ()  # nobody overrides it: no task
    for hook in set(HOOKS) - {"on_tick", "run"}:
        assert len(getattr(taps, hook)) == 1, hook  # Everything's only: the base and TickHook add nothing


def test_the_daemon_tells_an_observer_every_push_fuse_frame_tick_command_diag_and_the_stop():
    obs = Everything()
    cfg = load(None, {"telemetry": {"enabled": False}})
    daemon = Daemon(cfg, VirtualClock(), seed=1, duration_s=2.0, observers=[obs])
    summary = run(daemon.run(), daemon.clock)
    kinds = [k for k, _ in obs.calls]
    assert obs.calls[0] == ("start", True) and obs.calls[-1] == ("stop", "duration")
    # Each tick: on_step (before the send), then on_tick with the same step.
    ticks = [(k, s) for k, s in obs.calls if k in ("step", "tick")]
    assert [k for k, _ in ticks] == ["step", "tick"] * (len(ticks) // 2) and 195 <= len(ticks) // 2 <= 201
    assert all(a is b for (_, a), (_, b) in zip(ticks[::2], ticks[1::2], strict=True))
    # Every fused sample was pushed first, and the frames' fixes are the pushed AnchorFixes.
    pushed = [s for k, s in obs.calls if k == "push"]
    fused = [s for k, batch in obs.calls if k == "fuse" for s in batch]
    assert fused and set(map(id, fused)) <= set(map(id, pushed))
    fixes = [f for k, batch in obs.calls if k == "frame" for f in batch]
    assert fixes and [id(f) for f in fixes] == [id(s) for s in pushed if isinstance(s, AnchorFix)]
    # The operator command went through Daemon.command, and the observer saw its result.
    assert ("command", ("set_reference", {"radius_m": 0.9}, True)) in obs.calls
    assert daemon.pipeline is not None and daemon.pipeline.reference()[2] == 0.9
    # 1 Hz diag (with the observer's own counters), the status line every run.status_interval_s (0.5 s).
    diags = [d for k, d in obs.calls if k == "diag"]
    assert len(diags) == 2 and all(d["everything"] > 0 and d["recorder"] is None for d in diags)
    assert kinds.count("status") == 4
    assert summary["mode_final"] is not None and daemon.last_command is not None and daemon.last_command.is_safe
