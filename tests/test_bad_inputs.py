"""Bad files, settings and expressions: one line naming the file, the field and what is wrong,
exit code 2, no traceback, whichever verb reads them; and start-up stays bounded."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.config import PLANNED_PROFILE_MAX_POINTS, ConfigError, load_waypoints
from service.tracking.paths import ExpressionError, NumericCurve, WaypointPath, check_curve_finite, compile_expression

REPO = Path(__file__).resolve().parent.parent


def _bomb(levels: int) -> str:
    text = 'a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]\n'
    previous = "a"
    for index in range(levels):
        name = f"l{index}"
        text += f"{name}: &{name} [" + ", ".join([f"*{previous}"] * 9) + "]\n"
        previous = name
    return text + f"frame: local_ned\npoints: *{previous}\n"


#: (name, waypoint file text or None for "no such file"/"a directory", words the one line must hold)
WAYPOINT_FILES = [
    ("empty", "frame: local_ned\npoints: []\n", "at least 2 points"),
    ("one-point", "frame: local_ned\npoints: [[0, 0]]\n", "at least 2 points"),
    ("duplicates", "frame: local_ned\npoints: [[1, 1], [1, 1], [1, 1]]\n", "two distinct points"),
    ("nan", "frame: local_ned\npoints: [[0, 0], [.nan, 1]]\n", "points[1] is not finite"),
    ("wrong-frame", "frame: wgs84\npoints: [[0, 0], [1, 1]]\n", "frame must be 'local_ned'"),
    ("not-pairs", "frame: local_ned\npoints: [[0, 0, 0], [1, 1]]\n", "points[0] must be [x_m, y_m]"),
    ("strings", "frame: local_ned\npoints: [['a', 'b'], [1, 1]]\n", "points[0] must be"),
    ("not-yaml", "frame: local_ned\npoints: [[0, 0\n", "not valid YAML"),
    ("alias-bomb-5", _bomb(5), "aliases expand"),
    ("alias-bomb-25", _bomb(25), "aliases expand"),
    ("missing", None, "No such file"),
    ("directory", "", "is a directory"),
]


def _waypoint_file(tmp_path: Path, name: str, text: str | None) -> Path:
    path = tmp_path / f"{name}.yaml"
    if text == "":
        path.mkdir()
    elif text is not None:
        path.write_text(text)
    return path


def _neurotrack(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True, text=True,
                          timeout=timeout_s, cwd=REPO)


def _assert_one_line(result: subprocess.CompletedProcess[str], *words: str) -> None:
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert len(lines[0]) < 400, lines[0]
    for word in words:
        assert word in lines[0], (word, lines[0])


@pytest.mark.parametrize(("name", "text", "words"), WAYPOINT_FILES, ids=[w[0] for w in WAYPOINT_FILES])
def test_a_bad_waypoint_file_is_one_line_naming_config_field_and_file(tmp_path: Path, name: str,
                                                                     text: str | None, words: str) -> None:
    waypoints = _waypoint_file(tmp_path, name, text)
    config = tmp_path / "rover.yaml"
    config.write_text(f"control: {{path: {{kind: waypoints, file: '{waypoints}'}}}}\n")
    result = _neurotrack("check", str(config))
    _assert_one_line(result, "rover.yaml", "control.path", str(waypoints), words)


BAD_EXPRESSIONS = [
    ("9**9**9", "exponent"),
    ("'a' * 10**9", "only real numbers"),
    ("b'x' * 9", "only real numbers"),
    ("__import__('os')", "unknown name '__import__'"),
    ("u.__class__", "Attribute is not allowed"),
    ("(lambda: 1)()", "allowed"),
    ("[1][0]", "is not allowed"),
    ("1e-300*exp(100*u)", "at u = "),
    ("log(u - 5)", "at u = "),
    ("1/(u - u)", "at u = "),
    ("2*(u", "not a valid expression"),
    ("1j * u", "only real numbers"),
    ("u" + " + u" * 400, "the limit is 1000"),
    ("u" + "+u" * 200, "syntax nodes"),
]


@pytest.mark.parametrize(("expression", "words"), BAD_EXPRESSIONS, ids=[e[0][:20] for e in BAD_EXPRESSIONS])
def test_a_bad_expression_is_refused_at_load_by_run_check_and_scenario(tmp_path: Path, expression: str,
                                                                       words: str) -> None:
    quoted = expression.replace('"', '\\"')
    scenario = tmp_path / "expr.yaml"
    scenario.write_text(f'name: expr\nduration_s: 10\nreference: {{kind: expression, x: "{quoted}", y: "u", '
                        'duration_s: 10}\n')
    _assert_one_line(_neurotrack("scenario", str(scenario), "--no-plots"), "expr.yaml", "reference", words)
    config = tmp_path / "rover.yaml"
    config.write_text(f'control: {{path: {{kind: expression, x: "{quoted}", y: "u", duration_s: 10}}}}\n')
    _assert_one_line(_neurotrack("check", str(config)), "rover.yaml", "control.path", words)


#: (what, YAML text, words): values YAML itself cannot make (a date that does not exist, an integer of more
#: than Python's 4300 digits, a tag on the wrong text) were a ValueError: exit 4, a traceback.
UNCONSTRUCTABLE = [
    ("date", "name: 2024-31-12\n", ["line 1, column 7", "'2024-31-12': month must be in 1..12"]),
    ("digits", "control: {rate_hz: 1" + "0" * 5000 + "}\n", ["line 1, column 20", "'10000", "5001 digits"]),
    ("tag", "control: {rate_hz: !!float fast}\n", ["line 1, column 20", "'fast'"]),
    ("anchored", "control: &c {rate_hz: 2024-02-30}\n", ["line 1, column 23", "day is out of range"]),
]


@pytest.mark.parametrize(("what", "text", "words"), UNCONSTRUCTABLE, ids=[u[0] for u in UNCONSTRUCTABLE])
def test_a_value_yaml_cannot_construct_is_one_line_naming_file_and_line(tmp_path: Path, what: str, text: str,
                                                                       words: list[str]) -> None:
    config = tmp_path / "rover.yaml"
    config.write_text(text)
    _assert_one_line(_neurotrack("check", str(config)), "rover.yaml", "not valid YAML", *words)
    waypoints = tmp_path / "path.yaml"
    waypoints.write_text("frame: local_ned\npoints: [[0, 0], [4, 0]]\nsurveyed: 2024-02-30\n")
    config.write_text(f"control: {{path: {{kind: waypoints, file: '{waypoints}'}}}}\n")
    _assert_one_line(_neurotrack("check", str(config)), "rover.yaml", "control.path", "path.yaml", "line 3",
                     "day is out of range")


def test_run_refuses_before_any_device_is_opened(tmp_path: Path) -> None:
    # A missing DBC with the simulator on, duplicate node ids: exit 2, one line, nothing opened
    # (the CAN interface named here does not exist: opening it would be exit 3).
    config = tmp_path / "rover.yaml"
    config.write_text("can: {interface: socketcan, channel: nosuchcan9, dbc: /nonexistent/odrive.dbc}\n"
                      "recorder: {enabled: false}\n")
    _assert_one_line(_neurotrack("run", "--config", str(config)), "rover.yaml", "can.dbc", "not found")
    config.write_text("can: {left: {node_id: 3}, right: {node_id: 3}}\n")
    _assert_one_line(_neurotrack("run", "--config", str(config)), "rover.yaml", "node_id", "both 3")
    garbage = tmp_path / "garbage.dbc"
    garbage.write_bytes(bytes(range(256)) * 2)
    config.write_text(f"can: {{dbc: '{garbage}'}}\nrecorder: {{enabled: false}}\n")
    result = _neurotrack("run", "--config", str(config))
    _assert_one_line(result, "rover.yaml", "can.dbc", "cannot be parsed")
    assert result.stderr.isascii()


@pytest.mark.parametrize(("endpoint", "words"), [
    ("udpin:14550", "expected udpin:HOST:PORT"),
    ("udpin:0.0.0.0:99999", "port 99999 outside 0..65535"),
    ("autopilot", "expected one of udpin:HOST:PORT"),
    ("/dev/ttyACM0:115201", "baud rate 115201 not supported"),
])
def test_a_bad_mavlink_endpoint_is_refused_by_check_and_run(tmp_path: Path, endpoint: str, words: str) -> None:
    """The endpoint was parsed only by the link's constructor, after the recorder had opened: check said ok and
    run exited 4 with a traceback."""
    config = tmp_path / "rover.yaml"
    config.write_text("pose_source: {kind: mavlink}\nactuator: {kind: mavlink}\ncontrol: {path: {kind: mission}}\n"
                      f"mavlink: {{endpoint: '{endpoint}'}}\nrecorder: {{directory: '{tmp_path / 'logs'}'}}\n"
                      "live: {enabled: false}\n")
    _assert_one_line(_neurotrack("check", str(config)), "rover.yaml", "mavlink.endpoint", words)
    _assert_one_line(_neurotrack("run", "--config", str(config)), "rover.yaml", "mavlink.endpoint", words)
    assert not (tmp_path / "logs").exists()  # refused before the recorder opened


def test_setup_signing_refuses_a_bad_endpoint_in_one_line(tmp_path: Path) -> None:
    key = tmp_path / "mavlink.key"
    key.write_text("ab" * 32 + "\n")
    key.chmod(0o600)
    config = tmp_path / "rover.yaml"
    config.write_text("mavlink: {endpoint: 'tcp:5760'}\n")
    _assert_one_line(_neurotrack("mavlink", "setup-signing", "--config", str(config), "--key", str(key)),
                     "rover.yaml: mavlink.endpoint", "expected tcp:HOST:PORT")
    _assert_one_line(_neurotrack("mavlink", "setup-signing", "--config", str(config), "--key", str(key),
                                 "--endpoint", "udpin:0.0.0.0:70000"), "--endpoint", "port 70000 outside")


def test_sim_refuses_a_missing_dbc_in_one_line() -> None:
    _assert_one_line(_neurotrack("sim", "--dbc", "/nonexistent/odrive.dbc"), "--dbc", "not found")


def test_check_says_what_it_checked() -> None:
    result = _neurotrack("check", str(REPO / "config" / "rover-can.yaml"))
    assert result.returncode == 0, result.stderr
    assert "ok" in result.stdout and "nodes" in result.stdout


def test_a_waypoint_file_beyond_the_size_limit_is_refused_before_parsing(tmp_path: Path) -> None:
    path = tmp_path / "huge.yaml"
    with path.open("w") as file:
        file.write("frame: local_ned\npoints:\n")
        for index in range(1_000_000):
            file.write(f"  - [{index * 0.01:.3f}, {math.sin(index * 1e-3):.4f}]\n")
    with pytest.raises(ConfigError, match=r"the limit is 4\.2 MB"):
        load_waypoints(path)


def test_path_building_is_linear_in_the_number_of_points() -> None:
    """Ratio of the time per point at 200,000 points to that at 20,000: about 1 when linear
    (it was about 10 when arc lengths were summed per segment). Judged as a ratio of two
    runs in this process, with a wide margin for a shared machine."""
    def seconds_per_point(count: int) -> float:
        points = [(i * 0.01, math.sin(i * 1e-3)) for i in range(count)]
        best = math.inf
        for _ in range(3):
            started = time.perf_counter()
            WaypointPath(points, 1.0, 0.5, 0.5)
            best = min(best, time.perf_counter() - started)
        return best / count

    assert seconds_per_point(200_000) / seconds_per_point(20_000) < 3.0


def test_too_many_points_are_refused_with_the_limit() -> None:
    with pytest.raises(ValueError, match="at most 1000000 points"):
        WaypointPath([(float(i), 0.0) for i in range(WaypointPath.MAX_POINTS + 1)], 1.0, 0.5, 0.5)


def test_expressions_are_real_valued_and_fail_with_their_place() -> None:
    f = compile_expression("2**3 + u", "x")
    assert f(1.0) == 9.0 and isinstance(f(1.0), float)
    g = compile_expression("exp(1000*u)", "reference.x")
    with pytest.raises(ExpressionError, match=r"reference\.x: at u = 1"):
        g(1.0)
    curve = NumericCurve(compile_expression("u", "x"), compile_expression("1/(10 - u)", "y"))
    with pytest.raises(ExpressionError, match="at u = "):
        check_curve_finite(curve, 20.0, "reference (x, y)")


def test_a_start_up_timeout_names_what_was_awaited(tmp_path: Path) -> None:
    config = tmp_path / "rover.yaml"
    config.write_text("can: {channel: nobody-here, left: {node_id: 7}, right: {node_id: 9}}\n"
                      "failsafe: {startup_timeout_s: 1.0}\nrecorder: {enabled: false}\n")
    result = _neurotrack("run", "--config", str(config))
    assert result.returncode == 3, result.stderr
    assert "Traceback" not in result.stderr
    assert "CAN virtual/nobody-here" in result.stdout + result.stderr
    assert "left node 7 never heard" in result.stdout + result.stderr
    assert "right node 9 never heard" in result.stdout + result.stderr


def test_sigterm_while_waiting_for_devices_ends_the_start_up(tmp_path: Path) -> None:
    config = tmp_path / "rover.yaml"
    config.write_text("can: {channel: nobody-here-either}\nrecorder: {enabled: false}\n")
    process = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--config", str(config)], cwd=REPO,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert process.stdout is not None
    lines = []
    for line in process.stdout:
        lines.append(line)
        if "-> waiting" in line:
            break
    process.send_signal(signal.SIGTERM)
    out, _ = process.communicate(timeout=60)
    text = "".join(lines) + out
    assert process.returncode == 0, text
    assert "stop requested: SIGTERM" in text and "Traceback" not in text


def test_a_planned_path_beyond_its_point_limit_is_refused_in_one_line(tmp_path: Path) -> None:
    waypoints = tmp_path / "dense.yaml"
    waypoints.write_text("frame: local_ned\npoints:\n" + "".join(f"  - [{i * 0.1:.1f}, {(i % 2) * 0.1:.1f}]\n"
                                                                   for i in range(PLANNED_PROFILE_MAX_POINTS + 1)))
    config = tmp_path / "rover.yaml"
    config.write_text(f"control: {{path: {{kind: waypoints, file: '{waypoints}', profile: planned}}}}\n")
    _assert_one_line(_neurotrack("check", str(config)), "rover.yaml", "control.path",
                     f"at most {PLANNED_PROFILE_MAX_POINTS} points")
    config.write_text(f"control: {{path: {{kind: waypoints, file: '{waypoints}', profile: paper}}}}\n")
    assert _neurotrack("check", str(config)).returncode == 0
