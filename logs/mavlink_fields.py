"""MAVLink field decoding shared by every reader: units and "unknown" sentinels, written once.

The rules are the table in ``docs/conventions.md``. The functions take any object with the
message's field names (a pymavlink message, or :class:`logs.sim.sensors.GpsRawInt`).
"""

from __future__ import annotations

import math
from typing import Any

from fusion.types import GpsSample

UINT16_UNKNOWN = 65535
SATELLITES_UNKNOWN = 255


def gps_sample_from_gps_raw_int(m: Any, t_s: float) -> GpsSample:
    """GPS_RAW_INT -> :class:`GpsSample` at ``t_s`` (the caller places the time).

    degE7 -> degrees, mm -> m; ``h_acc`` 0 = unknown; ``eph`` (HDOP × 100) 0 or 65535 = unknown;
    velocity N/E from ``vel`` (cm/s) along ``cog`` (cdeg), unknown below a 2D fix or when either
    is 65535; 255 satellites = unknown. Lat/lon 0/0 ("no position yet") is the caller's to refuse.
    """
    vel_n = vel_e = None
    if m.fix_type >= 2 and m.vel != UINT16_UNKNOWN and m.cog != UINT16_UNKNOWN:
        cog = math.radians(m.cog / 100.0)
        vel_n, vel_e = m.vel / 100.0 * math.cos(cog), m.vel / 100.0 * math.sin(cog)
    h_acc = getattr(m, "h_acc", 0)
    return GpsSample(
        t_s, m.lat * 1e-7, m.lon * 1e-7, m.alt / 1000.0, int(m.fix_type),
        h_acc_m=h_acc / 1000.0 if h_acc else None,
        hdop=m.eph / 100.0 if m.eph not in (0, UINT16_UNKNOWN) else None,
        vel_n_mps=vel_n, vel_e_mps=vel_e,
        satellites_visible=(None if m.satellites_visible == SATELLITES_UNKNOWN
                            else int(m.satellites_visible)),
    )
