"""The command line: version, equilibrium against the reference operating point, usage errors, every parser's
help, bare ``driftd``, global options anywhere, the status line."""

from __future__ import annotations

import argparse
import io
import json

import pytest

from driftd import __version__, cli, logs
from driftd.cli import main


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert __version__ in capsys.readouterr().out


def test_equilibrium_json_matches_the_reference_operating_point(capsys):
    # docs/vehicle-model.md: r 1 m, beta -1.4 rad, 4WD, D 0.20 -> delta_ff +0.0895 rad, omega_ff 178.4 rad/s,
    # speed 1.382 m/s, stable; within 2 %.
    assert main(["equilibrium", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["delta_ff_rad"] == pytest.approx(0.0895, rel=0.02)
    assert out["omega_ff_rad_s"] == pytest.approx(178.4, rel=0.02)
    assert out["speed_m_s"] == pytest.approx(1.382, rel=0.02)
    assert out["stable"] is True
    assert all(re < 0 for re, _ in out["eigenvalues"])


def test_equilibrium_at_another_radius(capsys):
    assert main(["equilibrium", "--json", "--radius", "1.5"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["radius_m"] == 1.5
    assert out["speed_m_s"] > 1.382  # a larger circle at the same friction is driven faster


def test_equilibrium_snippet_prints_values_as_toml(capsys):
    assert main(["equilibrium"]) == 0
    out = capsys.readouterr().out
    assert "stable = true" in out and "True" not in out


def test_unknown_option_is_a_usage_error():
    with pytest.raises(SystemExit) as exc:
        main(["run", "--warp", "9"])
    assert exc.value.code == 2


# --- the parser walk: every option and positional has help, no reST markup reaches --help -------------------------

def _tool_parser(name: str, monkeypatch) -> argparse.ArgumentParser:
    """The parser a TOOLS sub-command builds in its own ``main`` (captured at its ``parse_args``)."""
    captured: list[argparse.ArgumentParser] = []

    class Captured(Exception):
        pass

    def capture(self, args=None, namespace=None):
        captured.append(self)
        raise Captured

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    with pytest.raises(Captured):
        cli.main([name])
    monkeypatch.undo()
    return captured[0]


def _parsers(monkeypatch) -> list[tuple[str, argparse.ArgumentParser]]:
    top = cli._parser()
    out = [("driftd", top)]
    for action in top._actions:
        if isinstance(action, argparse._SubParsersAction):
            out.extend((f"driftd {name}", sub) for name, sub in action.choices.items() if name not in cli.TOOLS)
    out.extend((f"driftd {name}", _tool_parser(name, monkeypatch)) for name in cli.TOOLS)
    return out


def test_every_option_and_positional_of_every_command_has_help(monkeypatch):
    parsers = _parsers(monkeypatch)
    assert len(parsers) == 1 + 3 + len(cli.TOOLS)
    missing = [f"{prog}: {'/'.join(a.option_strings) or a.dest}" for prog, p in parsers for a in p._actions
               if not isinstance(a, argparse._HelpAction | argparse._VersionAction)
               and (not a.help or a.help == argparse.SUPPRESS)]
    assert missing == []


def test_no_docstring_markup_in_any_help(monkeypatch):
    for prog, p in _parsers(monkeypatch):
        text = p.format_help()
        assert "``" not in text and ":func:" not in text, prog


def test_plain_takes_the_rest_markup_out():
    doc = "``driftd report FILE``: see :func:`depth_blob_centre`"
    assert cli.plain(doc) == "driftd report FILE: see depth_blob_centre"


# --- bare driftd, config-doc --help, global options anywhere -------------------------------------------------------

def test_bare_driftd_prints_help_and_exits_2_without_starting_anything(capsys):
    assert main([]) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: driftd") and "run" in err and "--log-format" in err


def test_config_doc_help_is_help_not_the_reference(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["config-doc", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: driftd config-doc") and "| key |" not in out


@pytest.mark.parametrize("argv", [
    ["--log-level", "debug", "--log-format", "json", "cmd", "arm", "--car", "x"],
    ["cmd", "--log-level", "debug", "arm", "--car", "x", "--log-format=json"],
    ["cmd", "arm", "--car", "x", "--log-level=debug", "--log-format", "json"],
])
def test_global_options_before_or_after_any_subcommand(argv, monkeypatch):
    seen: dict = {}

    def tool(args):
        seen.update(args=args, chosen=dict(logs._CHOSEN))
        return 0

    monkeypatch.setattr("driftd.bus.cmdclient.main", tool)
    assert main(argv) == 0
    assert seen == {"args": ["arm", "--car", "x"], "chosen": {"level": "debug", "json": True}}
    assert logs._CHOSEN == {}  # forgotten when the command is done


def test_a_global_option_after_a_builtin_command(capsys, monkeypatch):
    levels: list = []
    real = logs.configure
    monkeypatch.setattr(logs, "configure", lambda *a, **k: (levels.append(logs._CHOSEN.get("level")), real(*a, **k)))
    assert main(["check-config", "config/sim-paper.toml", "--log-level", "warning"]) == 0
    assert levels == ["warning"] and "valid" in capsys.readouterr().out


def test_a_bad_global_option_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["watch", "--log-format", "xml"])
    assert exc.value.code == 2
    assert "--log-format: invalid choice: 'xml'" in capsys.readouterr().err


def test_split_globals_stops_at_a_double_dash():
    assert cli.split_globals(["a", "--log-level", "info", "--", "--log-level", "x"]) == (
        ["--log-level", "info"], ["a", "--", "--log-level", "x"])


def test_the_chosen_format_wins_over_a_tools_default():
    stream = io.StringIO()
    try:
        logs.choose("debug", "json")
        logs.configure("warning", stream=stream, json=False)  # a tool's own defaults
        logs.get("t").debug("hello")
        assert json.loads(stream.getvalue())["event"] == "hello"
    finally:
        logs.choose()
        logs.configure("info")


# --- the status line ------------------------------------------------------------------------------------------------

def test_status_line_off_a_terminal_is_off_and_says_so_or_one_line_each_on_request(capsys):
    logs.configure("info", json=True)
    assert cli._status_writer(tty=False, wanted=None) is None
    assert json.loads(capsys.readouterr().err)["event"] == "status_line_off"
    write = cli._status_writer(tty=False, wanted=True)
    write("t 1.0 s drift")
    write("t 2.0 s drift")
    assert capsys.readouterr().err == "t 1.0 s drift\nt 2.0 s drift\n"
    cli._status_writer(tty=True, wanted=None)("t 3.0 s")
    assert capsys.readouterr().err == "\rt 3.0 s"
    assert cli._status_writer(tty=True, wanted=False) is None
