"""The ``neurotrack`` command: ``run`` (the daemon), ``check``, ``scenario``, ``sim``, ``review``, ``recover``.

Exit codes (``neurotrack run``; the other verbs use 0, 2 and 4 alike):

- 0: the path finished, or a signal (SIGTERM, SIGINT) stopped the run smoothly;
- 1: a failsafe stopped the run (a device fault, a stale or lost pose, a CAN fault);
- 2: a bad config, path, expression or DBC, found before any device is opened;
- 3: start-up failed: the devices, a first pose or arming did not come in time;
- 4: an internal error (a bug): the run was still stopped smoothly, and the log says where.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from service.config import ConfigError, DaemonConfig
from service.tracking.telemetry import TrackerStep

log = logging.getLogger("neurotrack")

#: Exit code of an internal error (see the module docstring); service.runtime uses the same.
EXIT_INTERNAL = 4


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
    try:
        scenario = build_scenario(config, path.parent)
    except ConfigError as exc:
        raise ConfigError(f"{path}: reference: {exc}") from None
    except (ValueError, ArithmeticError) as exc:
        raise ConfigError(f"{path}: reference: {str(exc).strip().splitlines()[0][:240]}") from None
    recorder = None
    with contextlib.ExitStack() as stack:
        on_step = None
        if args.mcap is not None:
            from service.recording.recorder import Recorder

            recorder = stack.enter_context(Recorder(
                # Lock step: no real time is at stake, so a full queue waits for the writer, never drops.
                args.mcap, run_prefix=f"scenario-{config.name}", backpressure=True,
                metadata={"neurotrack.config": config_metadata(path.read_text(), str(path), config.rover)}))
            start_ns = time.time_ns()  # log times follow the simulated clock, so the log plays back at pace
            write_step = recorder.write_step

            def on_step(step: TrackerStep) -> None:
                write_step(step, log_time_ns=start_ns + round(step.t_s * 1e9))

        scenario = build_scenario(config, path.parent)
        if recorder is not None:
            from service.recording.channels import TOPIC_PLANNED_PATH, planned_path_message, planned_path_points

            recorder.write(TOPIC_PLANNED_PATH, planned_path_message(planned_path_points(scenario.reference), start_ns),
                           log_time_ns=start_ns)
        try:
            result = run_scenario(scenario, on_step=on_step)
        except (ValueError, ArithmeticError) as exc:  # an expression failing where the load check did not look
            raise ConfigError(f"{path}: the scenario failed: {str(exc).strip().splitlines()[0][:240]}") from None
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
            stats = recorder.stats()
            print(f"  recorded {stats.messages_written} messages, dropped {stats.messages_dropped}")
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
    if args.no_live or args.live:
        config = _with_live_address(config, None if args.no_live else args.live)
    from drivers.interfaces import DriverInitError
    from service import schedule
    from service.runtime import EXIT_OK, EXIT_STARTUP

    try:
        summary = schedule.run(run_daemon(config, base_dir, text, source))  # a loop with fine timers
    except DriverInitError as exc:  # no such CAN interface, a busy serial port, a port already bound
        print(f"neurotrack: cannot start: {exc}", file=sys.stderr)
        return EXIT_STARTUP
    except asyncio.CancelledError:  # a signal during start-up, before the control loop ran
        print("neurotrack: stopped by a signal during start-up; nothing was driven", file=sys.stderr)
        return EXIT_OK
    return int(summary.exit_code)


def cmd_check(args: argparse.Namespace) -> int:
    """``neurotrack check CONFIG``: every check ``run`` makes before it opens a device."""
    from service.config import load_daemon_config
    from service.wiring import needs_can, preflight

    config, base_dir, _ = load_daemon_config(args.config)
    source = str(args.config)
    reference = preflight(config, base_dir, source)
    parts = [f"pose from {config.pose_source.kind}", f"actuator {config.actuator.kind}"]
    if needs_can(config):
        parts.append(f"CAN {config.can.interface}/{config.can.channel} nodes {config.can.left.node_id} (left) and "
                     f"{config.can.right.node_id} (right)")
    if reference is None:
        parts.append("path: the autopilot's mission")
    else:
        length = getattr(reference, "length_m", None)
        points = getattr(reference, "points", None)
        parts.append(f"path: {reference.kind}" + (f", {len(points)} points, {length:.2f} m"
                                                  if points is not None and length is not None else ""))
    print(f"{source}: ok: " + "; ".join(parts))
    return 0


def _with_live_address(config: DaemonConfig, address: str | None) -> DaemonConfig:
    """The config with the live view off (``address`` None) or on ``HOST:PORT``."""
    from service.config import LiveViewConfig, parse_model

    if address is None:
        return config.model_copy(update={"live": config.live.model_copy(update={"enabled": False})})
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"--live {address!r}: expected HOST:PORT, e.g. 127.0.0.1:8765")
    live = parse_model(LiveViewConfig, {**config.live.model_dump(), "enabled": True, "host": host.strip("[]"),
                                        "port": int(port)}, "--live")
    return config.model_copy(update={"live": live})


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
    from service.wiring import assemble, preflight

    # Every config problem is found here, before the recorder or any device is opened.
    reference = preflight(config, base_dir, source)
    notifier = SystemdNotifier()
    recorder = None
    event_loop = asyncio.get_running_loop()
    main_task = asyncio.current_task()
    assert main_task is not None
    async with contextlib.AsyncExitStack() as stack:
        # Until the control loop runs, a signal cancels the start-up (opening a bus, a socket).
        for signum in (signal.SIGTERM, signal.SIGINT):
            event_loop.add_signal_handler(signum, main_task.cancel)
            stack.callback(event_loop.remove_signal_handler, signum)
        stack.callback(notifier.close)
        if config.recorder.enabled:
            from service.recording.recorder import Recorder, RecorderError

            rec = config.recorder
            recorder = Recorder(Path(rec.directory), rotate_max_bytes=rec.rotate_max_bytes,
                                rotate_max_duration_s=rec.rotate_max_duration_s,
                                flush_interval_s=rec.flush_interval_s, fsync_interval_s=rec.fsync_interval_s,
                                queue_max_messages=rec.queue_max_messages, compression=rec.compression,
                                metadata={"neurotrack.config": config_metadata(config_text, source, config.rover)})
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
        live = None
        if config.live.enabled:
            from service.recording.live import LiveView, LiveViewError

            lv = config.live
            live = LiveView(lv.host, lv.port, queue_max_messages=lv.queue_max_messages,
                            client_backlog_messages=lv.client_backlog_messages)
            try:
                await stack.enter_async_context(live)
            except LiveViewError as exc:
                log.error("%s; running without it", exc)
                live = None
        taps = [sink.tap for sink in (recorder, live) if sink is not None]
        assembly = assemble(config, base_dir, tap=fan_out(taps), reference=reference)
        background = []
        if config.sim.enabled:
            simulator = await stack.enter_async_context(embedded_simulator(config, base_dir, sim_faults))
            background.append(simulator.run())
        for link in assembly.links:
            await stack.enter_async_context(link)
            background.append(link.run())
        sinks = [sink for sink in (recorder, live, observer) if sink is not None]
        telemetry = TeeTelemetry(*sinks)
        loop = ControlLoop(config, assembly.pose_source, assembly.actuator,
                           recording_planned_path(assembly.reference_factory, telemetry),
                           telemetry=telemetry, notifier=notifier)
        for signum in (signal.SIGTERM, signal.SIGINT):  # from now on a signal is a smooth stop
            event_loop.add_signal_handler(signum, loop.request_stop, signal.Signals(signum).name)
        log.info("neurotrack running: config %s; pose from %s, actuator %s", source, assembly.pose_source.name,
                 assembly.actuator.name)
        summary = await run_until_done(loop, background)
        notifier.stopping()
        counters = {name: dict(link.counters()) for name, link in zip(
            (getattr(link, "name", "link") for link in assembly.links), assembly.links, strict=True)}
        lag_max_ms = max((values.get("rx_lag_max_ms", 0) for values in counters.values()), default=None)
        receive_lag = {} if lag_max_ms is None or not any("rx_lag_max_ms" in v for v in counters.values()) else {
            "receive_lag_max_s": lag_max_ms / 1000.0, "receive_lag_limit_s": config.can.max_receive_lag_s}
        for sink in (recorder, live):
            if sink is not None:
                sink.write("/summary", {"ended_by": summary.ended_by, "exit_code": summary.exit_code,
                                        "failsafes": summary.failsafes, "overruns": summary.overruns,
                                        "cycles": summary.cycles, "counters": counters, **receive_lag,
                                        **(summary.metrics or {})})
    _print_run_summary(summary, counters, recorder)
    if receive_lag:
        print(f"  CAN receive lag (kernel timestamp to handling): max {lag_max_ms} ms, "
              f"limit {config.can.max_receive_lag_s * 1000:.0f} ms (mean over half a second)")
    return summary


def config_metadata(text: str, source: str, rover: Any) -> dict[str, str]:
    """The ``neurotrack.config`` record: the config as given, and the wheel geometry the review needs."""
    return {"yaml": text, "source": source, "wheel_radius_m": repr(rover.wheel_radius_m),
            "track_width_m": repr(rover.track_width_m)}


def fan_out(taps: list[Any]) -> Any:
    """One raw-traffic tap feeding several (None for none)."""
    if not taps:
        return None
    if len(taps) == 1:
        return taps[0]

    def tap(topic: str, message: dict[str, Any]) -> None:
        for each in taps:
            each(topic, message)

    return tap


def recording_planned_path(factory: Any, telemetry: Any) -> Any:
    """The reference factory, writing the path it made on ``/path/planned`` (local_ned) first."""
    from service.recording.channels import TOPIC_PLANNED_PATH, planned_path_message, planned_path_points

    async def reference(robot: Any) -> Any:
        made = await factory(robot)
        telemetry.write(TOPIC_PLANNED_PATH, planned_path_message(planned_path_points(made), time.time_ns()))
        return made

    return reference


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
    if recorder is not None and recorder.stats().messages_dropped:
        print(f"  DROPPED: the recorder dropped {recorder.stats().messages_dropped} message(s): the log is not "
              "every record (neurotrack review shows where)")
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
    if not mavlink:
        from drivers.interfaces import DriverInitError
        from drivers.odrive.codec import CanSimpleCodec

        try:
            CanSimpleCodec.load(getattr(options, "dbc_path"))  # noqa: B009 (the ODrive options)
        except DriverInitError as exc:
            raise ConfigError(f"--dbc: {str(exc).strip().splitlines()[0][:240]}") from None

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


def cmd_mavlink_setup_signing(args: argparse.Namespace) -> int:
    """Put the config's (or --key's) signing key on the autopilot, or turn signing off (--disable)."""
    import asyncio

    from drivers.ardupilot.signing_setup import disable_signing, setup_signing
    from drivers.interfaces import DriverError
    from drivers.mavlink.signing import load_key
    from service.config import load_daemon_config, resolve_path

    config, base_dir, _ = load_daemon_config(args.config)
    mav = config.mavlink
    endpoint = args.endpoint or mav.endpoint
    from drivers.mavlink.endpoints import parse_endpoint

    try:
        parse_endpoint(endpoint)
    except ValueError as exc:
        raise ConfigError(f"{'--endpoint' if args.endpoint else f'{args.config}: mavlink.endpoint'}: {exc}") from None
    key_name = str(args.key) if args.key else mav.signing_key_file
    ids = {"source_system": mav.source_system, "source_component": mav.source_component,
           "target_system": mav.target_system, "target_component": mav.target_component or 1,
           "link_id": mav.signing_link_id, "timeout_s": args.timeout}
    try:
        current = load_key(args.current_key) if args.current_key else None
        if args.disable:
            if current is None:
                raise ConfigError("--disable needs --current-key: a signing vehicle only listens to its key")
            said = asyncio.run(disable_signing(endpoint, current, **ids))
        else:
            if key_name is None:
                raise ConfigError("no key: set mavlink.signing_key_file in the config or give --key FILE")
            key = load_key(resolve_path(key_name, base_dir) if not args.key else args.key)
            said = asyncio.run(setup_signing(endpoint, key, current_key=current, **ids))
    except DriverError as exc:
        print(f"neurotrack mavlink setup-signing: {exc}", file=sys.stderr)
        return 1
    print(said)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="neurotrack", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    verbs = parser.add_subparsers(dest="verb")

    run = verbs.add_parser("run", help="the daemon (default: the embedded simulated rover demo)")
    run.add_argument("--config", type=Path, default=None, help="a daemon YAML config (default: the embedded demo)")
    run.add_argument("--no-record", action="store_true", help="do not record to MCAP")
    run.add_argument("--no-live", action="store_true", help="do not serve the live view (Foxglove WebSocket)")
    run.add_argument("--live", metavar="HOST:PORT", default=None,
                     help="serve the live view on this address (default: the config's live.host and live.port, "
                          "127.0.0.1:8765)")
    run.set_defaults(func=cmd_run)

    check = verbs.add_parser("check", help="check a daemon config, its path and its DBC without opening a device")
    check.add_argument("config", type=Path, help="a daemon YAML config")
    check.set_defaults(func=cmd_check)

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

    mav_parser = verbs.add_parser("mavlink", help="MAVLink set-up tasks on the autopilot")
    mav_verbs = mav_parser.add_subparsers(dest="mavlink_verb", required=True)
    signing = mav_verbs.add_parser(
        "setup-signing", help="store the signing key on the autopilot (SETUP_SIGNING, while disarmed) and check "
        "that its frames are then signed with it")
    signing.add_argument("--config", type=Path, default=None, help="the daemon's YAML config (its mavlink section: "
                         "endpoint, ids, signing_key_file)")
    signing.add_argument("--endpoint", default=None, help="override mavlink.endpoint (e.g. tcp:127.0.0.1:5761)")
    signing.add_argument("--key", type=Path, default=None, help="the key file to store (default: "
                         "mavlink.signing_key_file)")
    signing.add_argument("--current-key", type=Path, default=None, help="the key the autopilot signs with now, "
                         "if it already signs")
    signing.add_argument("--disable", action="store_true", help="turn signing off (needs --current-key)")
    signing.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the vehicle each step")
    signing.set_defaults(func=cmd_mavlink_setup_signing)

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


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: Sequence[str] | None = None) -> int:
    # SIGTERM as SIGINT until an event loop takes both over: loading a config or a path stops at once.
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        return _main(argv)
    except ConfigError as exc:
        print(f"neurotrack: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("neurotrack: interrupted during start-up; nothing was driven", file=sys.stderr)
        return 0
    except Exception as exc:  # a bug: the traceback goes to the log, one line to the terminal
        log.critical("internal error", exc_info=True)
        print(f"neurotrack: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_INTERNAL


def _main(argv: Sequence[str] | None) -> int:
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
    code: int = func(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
