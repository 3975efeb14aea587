"""ODrive CANSimple (firmware 0.6) over python-can: wheel actuator and wheel odometry."""

from drivers.odrive.link import *  # noqa: F403
