"""The ``neurotrack`` command: ``run`` (the daemon), ``scenario``, ``sim``, ``review``, ``recover``."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from service.config import ConfigError, DaemonConfig
from service.tracking.telemetry import TrackerStep

log = logging.getLogger("neurotrack")


def _format_value(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return "null" if value is None else str(value)


def print_metrics_table(title: str, metrics: dict[str, object]) -> None:
    width = max(len(key) for key in metrics)
    print(title)
    for key, value in metrics.items():
        print(f"  {key:<{width}}  {_format_value(value)}")


# --- scenario -------------------------------------------------------------------------


def cmd_scenario(args: argparse.Namespace) -> int:
    from service.config import find_scenario, load_scenario
    from service.scenarios import build_scenario
    from sim.scenario import run_scenario

    path = find_scenario(args.scenario)
    config = load_scenario(path)
    if args.controller:
        config = config.model_copy(update={"controller": config.controller.model_copy(
            update={"kind": args.controller})})
    recorder = None
    with contextlib.ExitStack() as stack:
        on_step = None
        if args.mcap is not None:
            from service.recording.recorder import Recorder

            recorder = stack.enter_context(Recorder(
                args.mcap, run_prefix=f"scenario-{config.name}",
                metadata={"neurotrack.config": {"yaml": path.read_text(), "source": str(path)}}))
            start_ns = time.time_ns()  # log times follow the simulated clock, so the log plays back at pace
            write_step = recorder.write_step

            def on_step(step: TrackerStep) -> None:
                write_step(step, log_time_ns=start_ns + round(step.t_s * 1e9))

        result = run_scenario(build_scenario(config, path.parent), on_step=on_step)
        if recorder is not None:
            for feedback in result.feedback:
                recorder.write_feedback(feedback, log_time_ns=start_ns + round(feedback.measured_monotonic_s * 1e9))
            recorder.write("/summary", {**result.metrics, "scenario": config.name, "ended_by": result.ended_by},
                           log_time_ns=start_ns + round(result.steps[-1].t_s * 1e9))
    metrics: dict[str, object] = {"scenario": config.name, **result.metrics, "ended_by": result.ended_by}
    plot_files: list[Path] = []
    if not args.no_plots:
        from service.recording.plots import plot_run

        out_dir = args.out / config.name
        plot_files = plot_run(result.steps, out_dir, title=f"{config.name} ({config.controller.kind})",
                              feedback=result.feedback)
    if args.json:
        print(json.dumps(metrics))
    else:
        print_metrics_table(f"scenario {config.name}: {config.description}", metrics)
        for plot in plot_files:
            print(f"  plot: {plot}")
        if recorder is not None:
            for file in recorder.files:
                print(f"  log:  {file}")
    return 0


# --- run: the daemon ------------------------------------------------------------------


def cmd_run(args: argparse.Namespace) -> int:
    import asyncio

    from service.config import load_daemon_config

    config, base_dir, text = load_daemon_config(args.config)
    source = str(args.config) if args.config else "(embedded default: the simulated rover)"
    if args.no_record:
        config = config.model_copy(update={"recorder": config.recorder.model_copy(update={"enabled": False})})
    from drivers.interfaces import DriverInitError
    from service.runtime import EXIT_STARTUP

    try:
        summary = asyncio.run(run_daemon(config, base_dir, text, source))
    except DriverInitError as exc:  # no such CAN interface, a busy serial port, a port already bound
        print(f"neurotrack: cannot start: {exc}", file=sys.stderr)
        return EXIT_STARTUP
    return int(summary.exit_code)


async def run_daemon(config: DaemonConfig, base_dir: Path, config_text: str, source: str, *,
                     sim_faults: Sequence[Any] = (), observer: Any = None) -> Any:
    """The daemon: recorder first, then the simulator (if embedded), then the links;
    torn down in reverse, so the wheels are stopped before the links close and the
    log is finished last. ``sim_faults`` go to the embedded simulator; ``observer``
    sees every record the loop writes. Returns the run's summary."""
    import asyncio
    import contextlib
    import signal

    from service.runtime import ControlLoop, run_until_done
    from service.sinks import TeeTelemetry
    from service.systemd import SystemdNotifier
    from service.wiring import assemble

    notifier = SystemdNotifier()
    recorder = None
    async with contextlib.AsyncExitStack() as stack:
        stack.callback(notifier.close)
        if config.recorder.enabled:
            from service.recording.recorder import Recorder, RecorderError

            rec = config.recorder
            recorder = Recorder(Path(rec.directory), rotate_max_bytes=rec.rotate_max_bytes,
                                rotate_max_duration_s=rec.rotate_max_duration_s,
                                flush_interval_s=rec.flush_interval_s, fsync_interval_s=rec.fsync_interval_s,
                                queue_max_messages=rec.queue_max_messages, compression=rec.compression,
                                metadata={"neurotrack.config": {"yaml": config_text, "source": source}})
            try:
                await stack.enter_async_context(recorder)
            except RecorderError as exc:
                if rec.stop_on_error:
                    raise ConfigError(f"recorder: {exc}") from None
                log.error("recording disabled: %s", exc)
                recorder = None
            else:
                handler = recorder.log_handler()
                logging.getLogger().addHandler(handler)
                stack.callback(logging.getLogger().removeHandler, handler)
        assembly = assemble(config, base_dir, tap=recorder.tap if recorder else None)
        background = []
        if config.sim.enabled:
            simulator = await stack.enter_async_context(embedded_simulator(config, base_dir, sim_faults))
            background.append(simulator.run())
        for link in assembly.links:
            await stack.enter_async_context(link)
            background.append(link.run())
        sinks = [sink for sink in (recorder, observer) if sink is not None]
        loop = ControlLoop(config, assembly.pose_source, assembly.actuator, assembly.reference_factory,
                           telemetry=TeeTelemetry(*sinks), notifier=notifier)
        event_loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            event_loop.add_signal_handler(signum, loop.request_stop, signal.Signals(signum).name)
            stack.callback(event_loop.remove_signal_handler, signum)
        log.info("neurotrack running: config %s; pose from %s, actuator %s", source, assembly.pose_source.name,
                 assembly.actuator.name)
        summary = await run_until_done(loop, background)
        notifier.stopping()
        counters = {name: dict(link.counters()) for name, link in zip(
            (getattr(link, "name", "link") for link in assembly.links), assembly.links, strict=True)}
        if recorder is not None:
            recorder.write("/summary", {"ended_by": summary.ended_by, "exit_code": summary.exit_code,
                                        "failsafes": summary.failsafes, "overruns": summary.overruns,
                                        "cycles": summary.cycles, "counters": counters,
                                        **(summary.metrics or {})})
    _print_run_summary(summary, counters, recorder)
    return summary


def embedded_simulator(config: DaemonConfig, base_dir: Path, faults: Sequence[Any] = ()) -> Any:
    """The simulated ODrive rover on the daemon's own (virtual) bus."""
    from service.config import resolve_path
    from service.scenarios import plant_params
    from sim.odrive import OdriveSimOptions, SimulatedOdriveRover

    can = config.can
    plant = plant_params(config.sim.plant, config.rover)
    return SimulatedOdriveRover(OdriveSimOptions(
        can_interface=can.interface, can_channel=can.channel, can_bitrate=can.bitrate,
        dbc_path=resolve_path(can.dbc, base_dir), left_node_id=can.left.node_id, right_node_id=can.right.node_id,
        left_direction=can.left.direction, right_direction=can.right.direction, gear_ratio=can.gear_ratio,
        plant=plant, initial_pose=config.sim.initial_pose.to_pose(), faults=tuple(faults),
        # It shares the daemon's event loop: 200 Hz physics leave the control loop its time.
        plant_rate_hz=200.0))


def _print_run_summary(summary: Any, counters: dict[str, dict[str, int]], recorder: Any) -> None:
    print(f"run ended: {summary.ended_by} (exit code {summary.exit_code})")
    for cause in summary.failsafes:
        print(f"  failsafe: {cause}")
    print(f"  control cycles {summary.cycles}, deadline overruns {summary.overruns}")
    if summary.metrics:
        print_metrics_table("  tracking metrics", summary.metrics)
    for name, values in counters.items():
        nonzero = {k: v for k, v in values.items() if v}
        print(f"  {name} counters: {nonzero}")
    if recorder is not None:
        stats = recorder.stats()
        print(f"  recorded {stats.messages_written} messages, dropped {stats.messages_dropped}, "
              f"rejected {stats.messages_rejected}")
        for file in recorder.files:
            print(f"  log: {file}")
        if recorder.failed:
            print(f"  recording failed: {recorder.failed}")


# --- sim: the simulated rovers as their own process -------------------------------------


def cmd_sim(rest: list[str]) -> int:
    """``neurotrack sim [ODrive options]`` or ``neurotrack sim --mavlink ENDPOINT [vehicle options]``."""
    import asyncio
    import contextlib
    import signal

    mavlink = any(arg == "--mavlink" or arg.startswith("--mavlink=") for arg in rest)
    if mavlink:
        from sim import mavlink_vehicle as module
    else:
        from sim import odrive as module  # type: ignore[no-redef]
    parser = argparse.ArgumentParser(prog="neurotrack sim" + (" --mavlink" if mavlink else ""),
                                     description=module.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO (default), WARNING, ERROR")
    module.add_arguments(parser)
    sim_args = parser.parse_args(rest)
    if sim_args.log_level:
        logging.getLogger().setLevel(sim_args.log_level.upper())
    try:
        options = module.options_from_args(sim_args)
    except ValueError as exc:
        parser.error(str(exc))

    async def serve_until_signal() -> None:
        task = asyncio.current_task()
        assert task is not None
        loop = asyncio.get_running_loop()
        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, task.cancel)
        with contextlib.suppress(asyncio.CancelledError):
            await module.serve(options)

    try:
        asyncio.run(serve_until_signal())
    except OSError as exc:
        print(f"neurotrack sim: {exc}", file=sys.stderr)
        return 1
    return 0


# --- the parser -----------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="neurotrack", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    verbs = parser.add_subparsers(dest="verb")

    run = verbs.add_parser("run", help="the daemon (default: the embedded simulated rover demo)")
    run.add_argument("--config", type=Path, default=None, help="a daemon YAML config (default: the embedded demo)")
    run.add_argument("--no-record", action="store_true", help="do not record to MCAP")
    run.set_defaults(func=cmd_run)

    # `sim` takes the simulator module's own options; main() hands them over unparsed.
    verbs.add_parser("sim", add_help=False,
                     help="a simulated rover as its own process: ODrive axes on a CAN bus, or with "
                          "--mavlink an ArduPilot-Rover-like vehicle (neurotrack sim --help for its options)")

    scenario = verbs.add_parser("scenario", help="run a lock-step simulation scenario, print metrics, plot")
    scenario.add_argument("scenario", help="a shipped scenario name (config/scenarios) or a YAML file")
    scenario.add_argument("--controller", choices=["neurodynamic", "discrete", "backstepping", "pure_pursuit",
                                                   "stanley"],
                          help="override the scenario's controller (gains from the scenario)")
    scenario.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    scenario.add_argument("--out", type=Path, default=Path("out"), help="where PNG plots go (default: out/)")
    scenario.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    scenario.add_argument("--mcap", type=Path, nargs="?", const=Path("logs"), default=None,
                          help="also record the run to MCAP in this folder (default logs/)")
    scenario.set_defaults(func=cmd_scenario)

    from service.recording import mcap_recovery, review

    review_parser = verbs.add_parser("review", help="review MCAP logs: metrics per run and segment, failsafes, "
                                     "dropped messages, config, plots, CSV")
    review.add_arguments(review_parser)
    review_parser.set_defaults(func=review.run)
    recover_parser = verbs.add_parser("recover", help="turn an MCAP file cut short (crash, power loss) into a "
                                      "valid indexed one")
    mcap_recovery.add_arguments(recover_parser)
    recover_parser.set_defaults(func=mcap_recovery.run)
    from service import tune

    tune_parser = verbs.add_parser("tune", help="search the controller's gains and the speed profile for this "
                                   "rover (its limits and lag from --config) with the batch simulator")
    tune.add_arguments(tune_parser)
    tune_parser.set_defaults(func=tune.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    arguments = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if "sim" in arguments and all(a.startswith("-") for a in arguments[:arguments.index("sim")]):
        verbose = "-v" in arguments[:arguments.index("sim")] or "--verbose" in arguments[:arguments.index("sim")]
        logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                            format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        return cmd_sim(arguments[arguments.index("sim") + 1:])
    args = parser.parse_args(arguments)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.verb is None:  # plain `neurotrack`: the daemon on its embedded default
        args = parser.parse_args(["run"])
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        code: int = func(args)
    except ConfigError as exc:
        print(f"neurotrack: {exc}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
