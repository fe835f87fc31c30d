"""Air-data position error: the static source reads p + dp with dp = qc (k0 + k_alpha alpha).

The pitot's total pressure is exact, so the indicated impact pressure is qc - dp. An air-data
computer turns the indicated pressures into pressure altitude, Mach, true airspeed (with SAT from
TAT and the indicated Mach), dynamic pressure and density. ISA and the pitot-static relations
are those of tsid_cli.common.physics (the simulator's sensors use the same ones).
- `indicated(h, V, alpha, k0, k_alpha)`: what the computer shows for a true pressure altitude
  h (m), true airspeed V (m/s) and alpha at the c.g. (rad): (h_ind m, V_ind m/s).
- `correct(h_ind, v_tas_ind, alpha, k0, k_alpha, sat_ind)`: the inverse, from indicated h (m),
  V (m/s) and SAT (K, ISA at h when None) back to true air data: dict of h (m), v_tas (m/s), mach,
  qbar (Pa), rho (kg/m^3), v_cas (m/s), p_static (Pa), qc (Pa), sat (K).
"""

from __future__ import annotations

import numpy as np

from ..common import physics as P
from ..common.physics import GAMMA, R_AIR, cas_from, impact_pressure, isa, mach_from, pressure_altitude


def indicated(h, V, alpha, k0, k_alpha):
    """(h_ind m, V_ind m/s) of the air-data computer for true h (m), V (m/s), alpha (rad)."""
    T, p, _, a = isa(h)
    p_i, _, mach_i, sat_i = P.indicated(p, V / a, T, alpha, k0, k_alpha)
    return pressure_altitude(p_i), mach_i * P.speed_of_sound(sat_i)


def correct(h_ind, v_tas_ind, alpha, k0, k_alpha, sat_ind=None) -> dict[str, np.ndarray]:
    """True air data from indicated altitude (m), airspeed (m/s) and SAT (K); see module doc."""
    h_ind = np.asarray(h_ind, float)
    T_isa, p_i, _, _ = isa(h_ind)
    sat_i = T_isa if sat_ind is None else np.asarray(sat_ind, float)
    mach_i = np.asarray(v_tas_ind, float) / np.sqrt(GAMMA * R_AIR * sat_i)
    qc_i = impact_pressure(p_i, mach_i)
    k = k0 + k_alpha * np.asarray(alpha, float)
    qc = qc_i / (1.0 - k)
    p = p_i - qc * k
    mach = mach_from(qc, p)
    sat = sat_i * (1.0 + 0.2 * mach_i**2) / (1.0 + 0.2 * mach**2)
    return {
        "h": pressure_altitude(p), "v_tas": mach * np.sqrt(GAMMA * R_AIR * sat), "mach": mach,
        "qbar": 0.5 * GAMMA * p * mach**2, "rho": p / (R_AIR * sat), "v_cas": cas_from(qc),
        "p_static": p, "qc": qc, "sat": sat,
    }
