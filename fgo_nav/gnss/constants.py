"""Physical constants, signal frequencies and per-constellation parameters [SI units]."""

from __future__ import annotations

import math

C_MPS = 299_792_458.0                 # speed of light [m/s]
OMEGA_E_RADPS = 7.2921151467e-5       # WGS-84 Earth rotation rate [rad/s]
WGS84_A_M = 6_378_137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

# Gravitational constants [m^3/s^2] and Earth rotation rates per system (ICDs)
MU_GPS = 3.986005e14
MU_GAL = 3.986004418e14
MU_BDS = 3.986004418e14
MU_GLO = 3.9860044e14
OMEGA_E_GLO = 7.292115e-5
OMEGA_E_BDS = 7.292115e-5
GLO_A_M = 6_378_136.0
GLO_J2 = 1.0826257e-3

SYSTEMS = ("G", "R", "E", "C", "J")
SYSTEM_NAMES = {"G": "GPS", "R": "GLONASS", "E": "Galileo", "C": "BeiDou", "J": "QZSS"}

# Carrier frequencies [Hz]
FREQ_L1 = 1575.42e6
FREQ_L2 = 1227.60e6
FREQ_L5 = 1176.45e6
FREQ_E5B = 1207.14e6
FREQ_B1I = 1561.098e6
FREQ_B3I = 1268.52e6
FREQ_G1_BASE = 1602.0e6
FREQ_G1_STEP = 0.5625e6
FREQ_G2_BASE = 1246.0e6
FREQ_G2_STEP = 0.4375e6

BANDS = ("L1", "L2", "L5")

# Signal selection: for each system and band, the RINEX observation codes (band digit + attribute) in
# priority order. RINEX 3.02 names BeiDou B1I "1I" (C1I), RINEX 3.03+ names it "2I" (C2I); both map to L1.
# Galileo "L2" is E5b (band 7), BeiDou "L2" is B2I (band 7), BeiDou "L5" is B2a (band 5) or B3I (band 6).
SIGNAL_PRIORITY: dict[str, dict[str, tuple[str, ...]]] = {
    "G": {"L1": ("1C", "1W", "1P", "1X", "1S", "1L"), "L2": ("2W", "2L", "2X", "2S", "2C", "2P"),
          "L5": ("5Q", "5X", "5I")},
    "R": {"L1": ("1C", "1P"), "L2": ("2C", "2P")},
    "E": {"L1": ("1C", "1X", "1B"), "L2": ("7Q", "7X", "7I"), "L5": ("5Q", "5X", "5I")},
    "C": {"L1": ("2I", "1I", "2X", "2Q"), "L2": ("7I", "7X", "7Q"), "L5": ("6I", "6X", "5X", "5P")},
    "J": {"L1": ("1C", "1X", "1S", "1L"), "L2": ("2L", "2X", "2S"), "L5": ("5Q", "5X", "5I")},
}


def carrier_frequency_hz(system: str, band: str, glo_freq_num: int | None = None, code: str | None = None) -> float:
    """Carrier frequency of a system/band [Hz].

    Args:
        system: one of ``SYSTEMS``.
        band: ``"L1"``, ``"L2"`` or ``"L5"``.
        glo_freq_num: GLONASS frequency channel number k in [-7, 6] (required for ``"R"``).
        code: optional RINEX code (e.g. ``"6I"``) to tell BeiDou B3I from B2a.
    """
    if system in ("G", "J"):
        return {"L1": FREQ_L1, "L2": FREQ_L2, "L5": FREQ_L5}[band]
    if system == "E":
        return {"L1": FREQ_L1, "L2": FREQ_E5B, "L5": FREQ_L5}[band]
    if system == "C":
        if band == "L1":
            return FREQ_B1I
        if band == "L2":
            return FREQ_E5B
        if code is not None and code.startswith("6"):
            return FREQ_B3I
        return FREQ_L5 if code is not None and code.startswith("5") else FREQ_B3I
    if system == "R":
        if glo_freq_num is None:
            raise ValueError("GLONASS frequency requires the frequency channel number")
        if band == "L1":
            return FREQ_G1_BASE + glo_freq_num * FREQ_G1_STEP
        if band == "L2":
            return FREQ_G2_BASE + glo_freq_num * FREQ_G2_STEP
        raise ValueError(f"GLONASS has no band {band}")
    raise ValueError(f"unknown system {system!r}")


def wavelength_m(system: str, band: str, glo_freq_num: int | None = None, code: str | None = None) -> float:
    """Carrier wavelength [m] (see :func:`carrier_frequency_hz`)."""
    return C_MPS / carrier_frequency_hz(system, band, glo_freq_num, code)


DEG = math.pi / 180.0
