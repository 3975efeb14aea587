"""Scenario files to the simulator's objects: the one place a config becomes a plant.

``sim`` knows nothing of the config schema (it uses ``service.tracking`` only); the CLI,
the embedded demo, the benchmarks and the tests build what it runs here.
"""

from __future__ import annotations

from pathlib import Path

from service.config import (
    CONFIG_DIR,
    PlantConfig,
    RoverConfig,
    ScenarioConfig,
    build_reference,
    find_scenario,
    load_scenario,
)
from sim.plant import PlantParams
from sim.scenario import Scenario


def plant_params(plant: PlantConfig, rover: RoverConfig) -> PlantParams:
    """The plant of a config: its physics, with the rover's wheels (rim speeds become wheel rad/s)."""
    R = rover.wheel_radius_m
    return PlantParams(
        wheel_radius_m=R, track_width_m=rover.track_width_m,
        motor_time_constant_s=plant.motor_time_constant_s,
        max_wheel_speed_radps=plant.max_wheel_speed_mps / R, max_wheel_accel_radps2=plant.max_wheel_accel_mps2 / R,
        slip_fraction=plant.slip_fraction, slip_std=plant.slip_std,
        encoder_counts_per_rev=plant.encoder_counts_per_rev, encoder_noise_rad=plant.encoder_noise_rad,
        seed=plant.seed)


def build_scenario(config: ScenarioConfig, base_dir: Path | None = None) -> Scenario:
    """A fresh run of ``config``; ``base_dir`` resolves file names in it (default: ``config/scenarios``)."""
    return Scenario(
        name=config.name,
        reference=build_reference(config.reference, base_dir or CONFIG_DIR / "scenarios", config.rover),
        controller=config.controller.build(),
        limits=config.rover.rover_limits(),
        plant=plant_params(config.plant, config.rover),
        initial_pose=config.initial_pose.to_pose(),
        dt_s=config.dt_s, duration_s=config.duration_s, goal_tolerance_m=config.goal_tolerance_m,
        odometry=config.odometry)


def shipped_scenario(name_or_file: str) -> Scenario:
    """A shipped scenario by name (``paper-discrete``) or a scenario file, built."""
    path = find_scenario(name_or_file)
    return build_scenario(load_scenario(path), path.parent)
