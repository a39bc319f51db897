"""Campaign simulator: synthetic rover/base RINEX, IMU and exact truth (``fgo-nav simulate``).

Modules: :mod:`.trajectory` (vehicle motion and true IMU signals), :mod:`.imu_model` (IMU error model),
:mod:`.environment` (street canyons, NLOS, C/N0, tunnels), :mod:`.receiver` (clocks, arcs, slips),
:mod:`.campaign` (``simulate_campaign``, ``simulate_imu_along_reference``).
"""
