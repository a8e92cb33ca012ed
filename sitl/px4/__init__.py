"""PX4 SITL as the flight controller on our plant.

Our simulator is PX4's simulator (PX4 ``src/modules/simulation/simulator_mavlink/``: a TCP
client of ours, lockstep on ``HIL_SENSOR.time_usec``), and the harness starts, configures,
arms and stops a PX4 SITL build from a directory (default ``../shared/px4-sitl-v1.14.0``).
"""
