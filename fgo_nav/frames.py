"""Frame conventions used everywhere in fgo_nav.

- nav frame: local East-North-Up (ENU), origin at a campaign anchor point (``nav_origin_ecef_m``).
- body frame: the IMU frame, forward-right-down (FRD).
- ``nav_R_body`` maps body vectors to ENU; ``nav_T_body`` (gtsam.Pose3) is that rotation with the IMU position in nav.
- attitude angles (roll, pitch, yaw) are the aviation convention of the body w.r.t. North-East-Down: yaw (heading)
  clockwise from north, pitch nose up positive, roll right side down positive; ``nav_R_body = ENU_R_NED @ Rz(yaw)
  Ry(pitch) Rx(roll)``.
- ``ecef_T_nav`` (gtsam.Pose3): rotation ENU->ECEF at the anchor and the anchor's ECEF position, as GTSAM's GNSS
  ``...Arm`` factors take it.
"""

from __future__ import annotations

import numpy as np

from .gnss.geodesy import ecef_to_enu_rotation, ecef_to_geodetic

ENU_R_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def rpy_to_nav_R_body(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Aviation roll/pitch/yaw [rad] to the rotation matrix body(FRD) -> nav(ENU)."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1.0]])
    ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    rx = np.array([[1.0, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return ENU_R_NED @ rz @ ry @ rx


def nav_R_body_to_rpy(nav_R_body: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_nav_R_body`: returns (roll, pitch, yaw) [rad], yaw in [0, 2 pi)."""
    ned_R_body = ENU_R_NED.T @ np.asarray(nav_R_body, float)
    pitch = -np.arcsin(np.clip(ned_R_body[2, 0], -1.0, 1.0))
    roll = np.arctan2(ned_R_body[2, 1], ned_R_body[2, 2])
    yaw = np.mod(np.arctan2(ned_R_body[1, 0], ned_R_body[0, 0]), 2 * np.pi)
    return np.array([roll, pitch, yaw])


def ecef_R_enu(origin_ecef_m) -> np.ndarray:
    """Rotation ENU -> ECEF at an ECEF origin (columns are E, N, U in ECEF)."""
    lat, lon, _ = ecef_to_geodetic(np.asarray(origin_ecef_m, float))
    return ecef_to_enu_rotation(lat, lon).T


def ecef_T_nav_pose(origin_ecef_m):
    """``gtsam.Pose3`` of the ENU nav frame in ECEF (for the GNSS ``...Arm`` factors)."""
    import gtsam

    return gtsam.Pose3(gtsam.Rot3(ecef_R_enu(origin_ecef_m)), np.asarray(origin_ecef_m, float))
