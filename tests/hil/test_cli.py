"""The front door: every command, given bad input, says what is wrong in one line and exits 2.

Run in-process through ``hil.cli.main`` (an escaping exception fails the test, so
"no traceback" is checked by the test itself), and a few through the real
entry point in a subprocess.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hil.cli import main
from tests.helpers import ROOT

#: (argv, what the one line must name). Every one of these exits 2 before any work.
BAD_ARGS: list[tuple[list[str], str]] = [
    (["gcs", "param", "set", "PID_KP", "abc"], "abc"),
    (["gcs", "param", "set", "PID_KP", "nan"], "nan"),
    (["gcs", "param", "set", "PID_KP"], "param set NAME VALUE"),
    (["gcs", "param", "frob"], "get or set"),
    (["gcs", "mode", "HOVER"], "HOVER"),
    (["gcs", "mode"], "NAME"),
    (["gcs", "--url", "tcp:foo", "status"], "--url"),
    (["gcs", "--url", "udpin:127.0.0.1:99999", "status"], "--url"),
    (["gcs", "--key-file", "/nonexistent", "status"], "--key-file"),
    (["gcs", "--timeout-s", "0", "status"], "--timeout-s"),
    (["gcs", "logs"], "logs list"),
    (["gcs", "logs", "frob"], "logs get ID"),
    (["gcs", "logs", "get"], "logs get ID"),
    (["gcs", "logs", "get", "x", "--out", "/tmp/x"], "'x'"),
    (["gcs", "logs", "get", "0", "--out", "/tmp/x"], "1..65535"),
    (["gcs", "logs", "get", "70000", "--out", "/tmp/x"], "1..65535"),
    (["gcs", "logs", "get", "1"], "--out"),
    (["gcs", "logs", "get", "1", "--out", "/"], "exists already"),
    (["gcs", "logs", "get", "1", "--out", "/etc/hostname/dir/x"], "/etc/hostname"),
    (["gcs", "logs", "list", "3"], "logs list"),
    (["demo", "--duration-s", "100", "--switch-at-s", "150"], "--switch-at-s"),
    (["demo", "--switch-at-s", "37.5"], "whole number of periods"),
    (["demo", "--switch-at-s", "99999"], "--switch-at-s"),
    (["demo", "--duration-s", "0"], "--duration-s"),
    (["demo", "--duration-s", "-5"], "--duration-s"),
    (["demo", "--duration-s", "nan"], "--duration-s"),
    (["demo", "--duration-s", "inf"], "--duration-s"),
    (["demo", "--out", "/proc/nope", "--duration-s", "20", "--switch-at-s", "10"], "/proc/nope"),
    (["bench", "controller", "--samples", "0"], "--samples"),
    (["bench", "loop", "--seconds", "0"], "--seconds"),
    (["bench", "can", "--cycles", "-1"], "--cycles"),
    (["bench", "link", "--sources", "0"], "--sources"),
    (["bench", "link", "--sources", "64525"], "--sources"),
    (["bench", "link", "--sources", "x"], "--sources"),
    (["bench", "link", "--json", "/etc/hostname/dir/l.json"], "/etc/hostname"),
    (["lockstep", "--period-s", "0"], "--period-s"),
    (["lockstep", "--samples", "-1"], "--samples"),
    (["lockstep", "--controller", "rs"], "--freq-hz"),
    (["lockstep", "--controller", "rs", "--freq-hz", "6", "--period-s", "0.1"], "Nyquist"),
    (["run", "--duration-s", "-1"], "--duration-s"),
    (["run", "--config", "/nonexistent.toml"], "/nonexistent.toml"),
    (["run", "--out", "/proc/nope"], "/proc/nope"),
    (["replay", "/nonexistent/run"], "/nonexistent/run"),
    (["replay", "/proc/self"], "missing config.toml"),
    (["replay", "/proc/self", "--json", "/etc/hostname/dir/r.json"], "/etc/hostname"),
    (["design", "--disturbance-hz", "0.6", "--ts", "1"], "Nyquist frequency 0.5 Hz"),
    (["design", "--disturbance-hz", "0.5", "--ts", "1"], "Nyquist frequency 0.5 Hz"),
    (["design", "--ts", "0"], "--ts"),
    (["design", "--ts", "20"], "Nyquist"),
    (["design", "--json", "/etc/hostname/dir/d.json"], "/etc/hostname"),
    (["paper", "--json", "/etc/hostname/dir/p.json"], "/etc/hostname"),
    (["paper", "--jobs", "0"], "--jobs"),
    (["plant", "--fault", "pitch_sideways"], "pitch_sideways"),
    (["plant", "--fault", "slider_slow=nan"], "slider_slow"),
    (["plant", "--noise-deg", "-1"], "--noise-deg"),
    (["plant", "--interface", "udp_multicast", "--duration-s", "1"], "namespace"),
    (["plant", "--interface", "no_such_interface"], "no_such_interface"),
    (["frobnicate"], "frobnicate"),
]


def _one_line_naming(err: str, needle: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert needle.lower() in lines[0].lower(), lines[0]


@pytest.mark.parametrize(("argv", "needle"), BAD_ARGS, ids=[" ".join(a) for a, _ in BAD_ARGS])
def test_bad_arguments_are_one_line_and_exit_2(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    if argv[0] == "plant" and "udp_multicast" in argv:
        from hil.netns import outside_interfaces

        if not outside_interfaces():
            pytest.skip("this process is in a namespace with loopback only: multicast is allowed")
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    _one_line_naming(err, needle)


def test_no_partial_outputs_are_left_by_a_refusal(tmp_path: Path) -> None:
    out = tmp_path / "demo-out"
    assert main(["demo", "--out", str(out), "--duration-s", "100", "--switch-at-s", "150"]) == 2
    assert not out.exists()
    j = tmp_path / "missing" / "d.json"  # a folder that can be made, for a refused command
    assert main(["design", "--ts", "20", "--json", str(j)]) == 2
    assert not j.parent.exists()  # refused, not created


def _write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


#: (configuration text, the field the one line must name)
BAD_CONFIGS: list[tuple[str, str]] = [
    ('[design]\nts_s = "fast"\n', 'design.ts_s must be a number, not "fast"'),
    ("[loop]\nperiod_s = true\n", "loop.period_s must be a number, not true"),
    ("[design]\nts_s = nan\n", "design.ts_s"),
    ("[design]\ndisturbance_hz = inf\n", "design.disturbance_hz"),
    ("[design]\ndisturbance_hz = 0.6\n", "Nyquist frequency 0.5 Hz"),
    ("[loop]\nperiod_s = 0.1\n[supervisor]\nrs_disturbance_hz = 5.0\n", "rs_disturbance_hz"),
    ("[poles]\nzeta = 0\n", "poles.zeta"),
    ("[design]\ndelay_s = 1000000.0\n", "design.delay_s"),  # not a 1e6-degree polynomial
    ("[loop]\nperiod_s = 1e-9\n", "loop.period_s"),
    ("[design]\nts_s = 1e9\n", "design.ts_s"),
    ("[poles]\nwn_rad_s = -1\n", "poles.wn_rad_s"),
    ("[poles]\ndirect = [1, 2]\n", "poles.direct"),
    ("[glider]\nj2_kg_m2 = [1, 2]\n", "glider.j2_kg_m2"),
    ('[glider.slider]\nspeed_max_m_s = "quick"\n', "glider.slider.speed_max_m_s"),
    ("[glider]\nslider = 3\n", "glider.slider"),
    ("glider = 3\n", "[glider]"),
    ("[record]\nkeep_files = 2.5\n", "record.keep_files"),
    ("[record]\nkeep_files = true\n", "record.keep_files"),
    ("[mavlink]\nsystem_id = 1.5\n", "mavlink.system_id"),
    ('[mavlink]\nurl = "tcp:foo"\n', "mavlink.url"),
    ("[loop]\ninitial_mode = 3\n", "loop.initial_mode"),
    ('[loop]\ninitial_mode = "HOVER"\n', "loop.initial_mode"),
    ('[supervisor]\nfailsafe_on_board_fault = "yes"\n', "supervisor.failsafe_on_board_fault"),
    ("[persist]\npath = 5\n", "persist.path"),
    ("[nonsense]\nx = 1\n", "[nonsense]"),
    ("[design]\nts_s = \n", "not valid TOML"),
]


@pytest.mark.parametrize("command", ["design", "run", "plant", "lockstep", "paper", "demo"])
@pytest.mark.parametrize(("text", "needle"), BAD_CONFIGS, ids=[n for _, n in BAD_CONFIGS])
def test_bad_configuration_is_one_line_naming_the_field(
    command: str, text: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _write(tmp_path / "bad.toml", text)
    argv = [command, "--config", cfg]
    if command == "demo":
        argv += ["--out", str(tmp_path / "demo")]
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    _one_line_naming(err, needle)
    assert not (tmp_path / "demo").exists()


def test_zeta_zero_is_refused_alike_by_design_and_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = _write(tmp_path / "z.toml", "[poles]\nzeta = 0\n")
    assert main(["design", "--config", cfg]) == 2
    a = capsys.readouterr().err
    assert main(["run", "--config", cfg, "--duration-s", "1"]) == 2
    b = capsys.readouterr().err
    assert a.split(":", 1)[1] == b.split(":", 1)[1]  # the same message after "hil <command>"


# --- generated configuration files ------------------------------------------------------

#: Every numeric field of the file, by section: a wrong type must be refused naming it.
_FIELDS = {
    "design": ["ts_s", "disturbance_hz", "theta_trim_deg", "delay_s"],
    "poles": ["wn_rad_s", "zeta", "aux_rate_rad_s"],
    "glider": ["j2_kg_m2", "r_m", "m_s_kg", "k_q_kg_s"],
    "glider.slider": ["travel_min_m", "travel_max_m", "speed_max_m_s", "safe_position_m"],
    "loop": ["period_s"],
    "supervisor": ["stale_periods", "rs_disturbance_hz", "pitch_ref_rate_dps"],
    "mavlink": ["attitude_rate_hz", "system_id", "log_rate_bytes_s"],
}
_wrong = st.one_of(
    # control characters (DEL, U+0085...) are not allowed raw in a TOML string: the file
    # would be refused as TOML before any field is read
    st.text(st.characters(codec="utf-8", exclude_categories=("Cs", "Cc")), max_size=8).map(
        lambda t: json.dumps(t, ensure_ascii=False)
    ),
    st.booleans().map(lambda b: "true" if b else "false"),
    st.just("[1, 2]"),
    st.just("{ a = 1 }"),
    st.sampled_from(["nan", "inf", "-inf"]),
)
_numbers = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False, width=32).map(repr),
    st.integers(-(10**6), 10**6).map(str),
)
_SETTINGS = settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@_SETTINGS
@given(
    section=st.sampled_from(sorted(_FIELDS)),
    data=st.data(),
    value=_wrong,
)
def test_generated_wrong_types_name_their_field(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    section: str,
    data: st.DataObject,
    value: str,
) -> None:
    key = data.draw(st.sampled_from(_FIELDS[section]))
    cfg = _write(tmp_path / "gen.toml", f"[{section}]\n{key} = {value}\n")
    code = main(["design", "--config", cfg])
    err = capsys.readouterr().err
    assert code == 2, (value, err)
    _one_line_naming(err, f"{section}.{key}")


@_SETTINGS
@given(section=st.sampled_from(sorted(_FIELDS)), data=st.data(), value=_numbers)
def test_generated_numbers_are_taken_or_refused_in_one_line(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    section: str,
    data: st.DataObject,
    value: str,
) -> None:
    """Any number in any field: a design (0), a refusal naming the field (2), or a design
    that cannot be made (1); never an exception."""
    key = data.draw(st.sampled_from(_FIELDS[section]))
    cfg = _write(tmp_path / "gen.toml", f"[{section}]\n{key} = {value}\n")
    code = main(["design", "--config", cfg, "--json", str(tmp_path / "d.json")])
    err = capsys.readouterr().err
    assert code in (0, 1, 2), err
    if code != 0:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1, err
    if code == 2 and section != "glider.slider" and "Nyquist" not in err:
        assert key in err or section in err, err
    if code == 0:
        d = json.loads((tmp_path / "d.json").read_text())
        assert all(math.isfinite(x) for x in d["r"] + d["s"])


# --- the real entry point ------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["design", "--ts", "1", "--disturbance-hz", "0.7"],
        ["gcs", "param", "set", "PID_KP", "x"],
        ["demo", "--duration-s", "0"],
        ["run", "--duration-s", "-1"],
    ],
)
def test_the_installed_entry_point_never_shows_a_traceback(argv: list[str]) -> None:
    res = subprocess.run(
        [sys.executable, "-m", "hil.cli", *argv],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        check=False,
    )
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1, res.stderr


# --- help ----------------------------------------------------------------------------------


def _help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main([*argv, "--help"]) == 0
    return capsys.readouterr().out


def test_every_command_has_help_with_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    top = _help([], capsys)
    commands = ["demo", "run", "replay", "gcs", "plant", "lockstep", "paper", "design", "bench"]
    for name in commands:
        assert name in top
    for argv in (
        ["demo"],
        ["run"],
        ["replay"],
        ["gcs"],
        ["plant"],
        ["lockstep"],
        ["paper"],
        ["design"],
        ["bench", "controller"],
        ["bench", "can"],
        ["bench", "loop"],
        ["bench", "link"],
    ):
        text = _help(argv, capsys)
        assert "default" in text, argv
    bench_controller = _help(["bench", "controller"], capsys)
    assert "--samples" in bench_controller and "--seconds" not in bench_controller
    assert "adaptive" in bench_controller
    gcs = _help(["gcs"], capsys)
    for word in ("FAILSAFE", "PID", "RS", "ADAPTIVE_RS", "any case", "numbers"):
        assert word in gcs
    assert "udpin:127.0.0.1:14550" in gcs
