"""The simulated ODrive rover: two emulated CANSimple axes with the diff-drive plant behind them."""

from sim.odrive.rover import *  # noqa: F403
