"""Time systems. Everything downstream of the readers uses ``t_gps_s``: continuous GPS time in seconds
since the GPS epoch 1980-01-06 00:00:00 GPST (float64; 1e-7 s resolution in this era).

GLONASS time is UTC(SU) + 3 h; Galileo System Time is aligned with GPST (week offset only); BeiDou Time
BDT = GPST - 14 s.
"""

from __future__ import annotations

import datetime as _dt

SECONDS_PER_WEEK = 604_800.0
GPS_EPOCH = _dt.datetime(1980, 1, 6)
BDT_MINUS_GPST_S = -14.0

# (first UTC day on which the offset applies, GPST - UTC in seconds)
_LEAP_TABLE = (
    (_dt.datetime(2017, 1, 1), 18), (_dt.datetime(2015, 7, 1), 17), (_dt.datetime(2012, 7, 1), 16),
    (_dt.datetime(2009, 1, 1), 15), (_dt.datetime(2006, 1, 1), 14), (_dt.datetime(1999, 1, 1), 13),
    (_dt.datetime(1997, 7, 1), 12), (_dt.datetime(1996, 1, 1), 11), (_dt.datetime(1994, 7, 1), 10),
    (_dt.datetime(1993, 7, 1), 9), (_dt.datetime(1992, 7, 1), 8), (_dt.datetime(1991, 1, 1), 7),
    (_dt.datetime(1990, 1, 1), 6), (_dt.datetime(1988, 1, 1), 5), (_dt.datetime(1985, 7, 1), 4),
    (_dt.datetime(1983, 7, 1), 3), (_dt.datetime(1982, 7, 1), 2), (_dt.datetime(1981, 7, 1), 1),
)


def datetime_to_gps_s(year: int, month: int, day: int, hour: int = 0, minute: int = 0, sec: float = 0.0) -> float:
    """Calendar date/time (in the GPST scale) to ``t_gps_s``."""
    whole = int(sec // 1)
    frac = sec - whole
    d = _dt.datetime(year, month, day, hour, minute, whole)
    return (d - GPS_EPOCH).total_seconds() + frac


def gps_s_to_datetime(t_gps_s: float) -> _dt.datetime:
    """``t_gps_s`` to a naive datetime in the GPST scale (microsecond resolution)."""
    return GPS_EPOCH + _dt.timedelta(seconds=float(t_gps_s))


def gps_s_to_week_tow(t_gps_s: float) -> tuple[int, float]:
    """``t_gps_s`` to (GPS week, time of week [s])."""
    week = int(t_gps_s // SECONDS_PER_WEEK)
    return week, float(t_gps_s - week * SECONDS_PER_WEEK)


def week_tow_to_gps_s(week: int, tow_s: float) -> float:
    return week * SECONDS_PER_WEEK + tow_s


def leap_seconds(t_gps_s: float) -> int:
    """GPST - UTC [s] at a GPS time (table up to the 2017 leap second)."""
    utc_guess = gps_s_to_datetime(t_gps_s)
    for start, n in _LEAP_TABLE:
        if utc_guess - _dt.timedelta(seconds=n) >= start:
            return n
    return 0


def utc_to_gps_s(year, month, day, hour=0, minute=0, sec=0.0) -> float:
    t = datetime_to_gps_s(year, month, day, hour, minute, sec)
    return t + leap_seconds(t + 20.0)


def glonass_to_gps_s(year, month, day, hour=0, minute=0, sec=0.0) -> float:
    """GLONASS time (UTC(SU) + 3 h) to ``t_gps_s``."""
    return utc_to_gps_s(year, month, day, hour, minute, sec) - 3 * 3600.0


def nearest_week_tow(tow_s: float, t_ref_gps_s: float) -> float:
    """Resolve a time of week to the ``t_gps_s`` nearest to a reference time (handles week roll)."""
    week, _ = gps_s_to_week_tow(t_ref_gps_s)
    t = week_tow_to_gps_s(week, tow_s)
    if t - t_ref_gps_s > SECONDS_PER_WEEK / 2:
        t -= SECONDS_PER_WEEK
    elif t_ref_gps_s - t > SECONDS_PER_WEEK / 2:
        t += SECONDS_PER_WEEK
    return t
