"""The tracking core: the paper's equations, references, limits, kinematics, the tracker
step, metrics and the value types they share. Pure and free of I/O; it imports nothing of
the project outside itself, so the simulator, the daemon and the tools all use the same math."""
