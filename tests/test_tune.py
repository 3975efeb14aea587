"""neurotrack tune end to end: a small search on a short path, its JSON, its plot, Ctrl-C."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from service.cli import main
from service.config import DaemonConfig, parse_model
from service.tracking.types import Pose2D

CONFIG = {
    "rover": {"wheel_radius_m": 0.1, "track_width_m": 0.5, "actuator_lag_s": 0.05,
              "limits": {"max_speed_mps": 1.0, "max_turn_rate_radps": 2.0, "max_wheel_speed_mps": 1.5,
                         "max_accel_mps2": 1.0, "max_ang_accel_radps2": 3.0}},
    "control": {"controller": {"kind": "discrete", "A": 10.0, "B": 3.0, "D": 3.0, "k2": 2.0, "k3": 2.0},
                "path": {"kind": "waypoints", "file": "path.yaml", "v0_mps": 0.8}},
}


def write_rover(tmp_path: Path) -> tuple[Path, Path]:
    path = tmp_path / "path.yaml"
    path.write_text(yaml.safe_dump({"frame": "local_ned", "points": [[0.0, 0.0], [2.5, 0.0], [2.5, 2.5]]}))
    config = tmp_path / "rover.yaml"
    config.write_text(yaml.safe_dump(CONFIG))
    return config, path


def test_tune_prints_a_snippet_that_is_a_valid_config_and_no_worse_than_the_current(
        tmp_path: Path, capsys: object) -> None:
    config, path = write_rover(tmp_path)
    png = tmp_path / "tradeoff.png"
    code = main(["tune", "--config", str(config), "--path", str(path), "--candidates", "24", "--json",
                 "--png", str(png)])
    assert code == 0
    out = capsys.readouterr().out  # type: ignore[attr-defined]
    result = json.loads(out)
    assert "worst case" in result["objective"] and "jerk" in result["objective"]
    assert not result["stopped_early"]
    assert result["candidates_evaluated"] == 24
    assert result["variations"] == ["nominal", "slow-actuator", "weak-accel", "seed"]
    current, chosen = result["current"]["figures"], result["chosen"]["figures"]
    # The current gains are among the candidates and the bounds are theirs: the choice is no worse.
    assert chosen["objective_m"] <= current["objective_m"] + 1e-12
    assert chosen["peak_jerk_mps3"] <= current["peak_jerk_mps3"] + 1e-6
    assert chosen["all_arrived"]
    # The snippet pastes into the config and parses as the daemon's schema.
    snippet = yaml.safe_load(result["snippet"].replace("{...,", "{"))
    merged = {**CONFIG, "control": {**CONFIG["control"], "controller": snippet["control"]["controller"]}}
    parsed = parse_model(DaemonConfig, merged, "snippet")
    assert float(f"{result['chosen']['gains']['A']:.3g}") == parsed.control.controller.A
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_ctrl_c_stops_the_search_cleanly(tmp_path: Path) -> None:
    """SIGINT during the search: the command ends by itself with the best found so far, or says that
    nothing had been evaluated yet; never a traceback."""
    config, path = write_rover(tmp_path)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    process = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "tune", "--config", str(config), "--path", str(path),
         "--candidates", "4000", "--json", "--png", str(tmp_path / "t.png")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=Path(__file__).parents[1])
    assert process.stderr is not None
    started = process.stderr.readline()  # the search announces itself once SIGINT is its own
    assert "Ctrl-C stops with the best so far" in started, started
    time.sleep(2.0)  # into the search (how far it got does not matter)
    process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=120)
    assert "Traceback" not in err
    if process.returncode == 0:
        result = json.loads(out)
        assert result["stopped_early"]
        assert 0 < result["candidates_evaluated"] <= 4000
        assert "nominal rover only" in result["checked"]  # the finalists' check over the variations was cut
    else:
        assert process.returncode == 1
        assert "stopped before any candidate" in err


def test_stopping_hopeless_candidates_early_changes_no_finalist_and_no_choice(tmp_path: Path,
                                                                            monkeypatch: object) -> None:
    """Stage 1 runs a first sample in full and stops the others once their cross-track error alone
    is worse than the sample's Nth best: the search must end with the same finalists' figures and
    the same choice as when every candidate runs to its end."""
    import service.tune as tune_module
    from service.config import load_daemon_config

    config_path, path = write_rover(tmp_path)
    config, _, _ = load_daemon_config(config_path)
    # The path, and a start far off it (whose cross-track does not count: its runs stop with the others).
    paths = [tune_module.path_from_file(path),
             tune_module.TunePath("off", [(0.0, 0.0), (3.0, 0.0)], Pose2D(-1.0, 1.0, 3.0), starts_off_path=True)]
    setattr_ = monkeypatch.setattr  # type: ignore[attr-defined]
    setattr_(tune_module, "STAGE2_CANDIDATES", 6)
    results = {}
    for sample in (100, 10**9):
        setattr_(tune_module, "FIRST_SAMPLE", sample)
        result, _, stage1, _, top = tune_module.tune(config, "rover", paths, 150, 3, None, None, False)
        results[sample] = (result, stage1, top)
    pruned, full = results[100], results[10**9]
    assert pruned[0].ruled_out_early >= 10  # the bound did stop candidates
    # Some stopped on their jerk alone: their cross-track was within the finalists' last bound (the
    # 6th best objective within the bounds, below every round's), their jerk past the current's worst.
    jerk_bound = pruned[0].current["figures"]["peak_jerk_mps3"]
    stage1 = pruned[1]
    finished = stage1.feasible(math.inf, jerk_bound + 1e-9) & ~stage1.ruled_out
    last_bound = np.sort(stage1.objective_m[finished])[5]
    assert (stage1.ruled_out & (stage1.xt_max_m < last_bound) & (stage1.jerk_mps3 > jerk_bound + 1e-9)).any()
    assert full[0].ruled_out_early == 0
    assert pruned[2].tolist() == full[2].tolist()  # the same finalists
    assert pruned[0].chosen == full[0].chosen
    assert pruned[0].current == full[0].current
    assert pruned[0].candidate_steps < full[0].candidate_steps


def test_a_search_split_into_shards_gives_each_candidate_the_figures_of_the_whole(tmp_path: Path) -> None:
    """Candidates never interact: the stage-1 figures of two shards of the candidate table, each
    searched alone (as on two machines), are those of the whole table searched at once."""
    import numpy as np

    import service.tune as tune_module
    from service.config import load_daemon_config

    config_path, path = write_rover(tmp_path)
    config, _, _ = load_daemon_config(config_path)
    rover = tune_module.Rover(config)
    paths = [tune_module.path_from_file(path)]
    candidates = tune_module.random_candidates(30, tune_module.current_gains(config), np.random.default_rng(4))
    nominal = tune_module.variations(rover.lag_s)[:1]

    def search(rows: np.ndarray) -> tune_module.Figures:
        figures, complete, _ = tune_module.evaluate(rover, candidates.take(rows), paths, nominal,
                                                    tune_module.Progress(1.0, False), [False])
        assert complete
        return figures

    whole = search(np.arange(30))
    shards = [np.arange(0, 30, 2), np.arange(1, 30, 2)]
    for rows in shards:
        part = search(rows)
        for name, value in vars(part).items():
            np.testing.assert_array_equal(value, getattr(whole, name)[rows], err_msg=name)
    assert len(set(np.round(whole.objective_m, 9))) > 10  # different candidates, different figures
