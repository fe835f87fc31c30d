"""Physics shared by the estimator and the simulator: gravity, the earth, the ISA atmosphere, air data.

`G` (= `G0`) standard gravity, m/s^2. `normal_gravity(lat, h)`: WGS-84 normal gravity (m/s^2)
at geodetic latitude lat (rad) and height h (m) above the ellipsoid, Somigliana's closed form on
the ellipsoid with the second-order free-air correction (NIMA TR8350.2, eqs. 4-1 and 4-3);
`earth_radii(lat)`: the meridian and prime-vertical radii of curvature (m); `OMEGA_EARTH` the
earth's rotation rate (rad/s). `isa(h)` with h in m (pressure altitude; troposphere to
11 km, isothermal layer to 20 km, values above 20 km extrapolated isothermally) returns
temperature T (K), pressure p (Pa), density rho (kg/m^3) and speed of sound a (m/s), each with
the shape of h; `pressure_altitude(p)` is its inverse.

Pitot-static relations (subsonic, gamma = 1.4): impact pressure qc = p ((1 + 0.2 M^2)^3.5 - 1)
(`impact_pressure`, inverse `mach_from`), calibrated airspeed from qc (`cas_from`, and
`cas_to_tas`), total temperature T (1 + 0.2 M^2) with recovery 1 (`total_temperature`), speed of
sound sqrt(gamma R T), dynamic pressure gamma/2 p M^2, density p / (R T).
`indicated(p, mach, T, alpha, k0, k_alpha)`: what an air-data computer reads when its static
source sees p + dp, dp = qc (k0 + k_alpha alpha), with an exact total pressure (the static-source
position error): indicated static and impact pressure, Mach and SAT (from TAT and the indicated
Mach); altitude, airspeeds, qbar and density follow from those with the functions above.
Pressures Pa, temperatures K, speeds m/s, altitudes m, alpha rad. Arrays broadcast.
"""

from __future__ import annotations

import numpy as np

T0 = 288.15          # K, sea-level temperature
P0 = 101325.0        # Pa, sea-level pressure
LAPSE = 0.0065       # K/m, troposphere lapse rate
R_AIR = 287.05287    # J/(kg K)
G0 = 9.80665         # m/s^2, standard gravity
G = G0
GAMMA = 1.4
H_TROPO = 11000.0    # m
WGS84_A = 6378137.0                    # m, semi-major axis
WGS84_F = 1.0 / 298.257223563          # flattening
WGS84_E2 = 6.69437999013e-3            # first eccentricity squared
WGS84_GE = 9.7803253359                # m/s^2, normal gravity at the equator
WGS84_K = 1.93185265241e-3             # Somigliana's constant b g_p / (a g_e) - 1
WGS84_M = 3.44978650684e-3             # omega^2 a^2 b / GM
OMEGA_EARTH = 7.292115e-5              # rad/s, the earth's rotation rate (WGS-84)
T11 = T0 - LAPSE * H_TROPO
P11 = P0 * (T11 / T0) ** (G0 / (LAPSE * R_AIR))
EXP_TROPO = G0 / (LAPSE * R_AIR)


def isa(h):
    """(T K, p Pa, rho kg/m^3, a m/s) at pressure altitude h (m)."""
    h = np.asarray(h, dtype=float)
    ht = np.minimum(h, H_TROPO)
    T = T0 - LAPSE * ht
    p_tropo = P0 * (T / T0) ** EXP_TROPO
    above = h > H_TROPO
    if np.any(above):
        p = np.where(above, P11 * np.exp(-G0 * (h - H_TROPO) / (R_AIR * T11)), p_tropo)
    else:
        p = p_tropo
    rho = p / (R_AIR * T)
    a = np.sqrt(GAMMA * R_AIR * T)
    return T, p, rho, a


A0 = float(np.sqrt(GAMMA * R_AIR * T0))  # m/s, sea-level speed of sound


def normal_gravity(lat, h=0.0):
    """WGS-84 normal gravity (m/s^2) at geodetic latitude lat (rad) and height h (m): Somigliana
    g0 = g_e (1 + k sin^2 lat) / sqrt(1 - e^2 sin^2 lat), then
    g = g0 (1 - 2/a (1 + f + m - 2 f sin^2 lat) h + 3 h^2 / a^2)."""
    s2 = np.sin(np.asarray(lat, float)) ** 2
    g0 = WGS84_GE * (1.0 + WGS84_K * s2) / np.sqrt(1.0 - WGS84_E2 * s2)
    h = np.asarray(h, float)
    return g0 * (1.0 - 2.0 / WGS84_A * (1.0 + WGS84_F + WGS84_M - 2.0 * WGS84_F * s2) * h + 3.0 * h * h / WGS84_A**2)


def earth_radii(lat):
    """(R_N meridian, R_E prime vertical) radii of curvature (m) at geodetic latitude lat (rad)."""
    w = 1.0 - WGS84_E2 * np.sin(np.asarray(lat, float)) ** 2
    return WGS84_A * (1.0 - WGS84_E2) / w**1.5, WGS84_A / np.sqrt(w)


def pressure_altitude(p):
    """ISA pressure altitude (m) of static pressure p (Pa), troposphere and 11-20 km layer."""
    p = np.asarray(p, float)
    tropo = T0 / LAPSE * (1.0 - (p / P0) ** (1.0 / EXP_TROPO))
    strato = H_TROPO - R_AIR * T11 / G0 * np.log(p / P11)
    return np.where(p >= P11, tropo, strato)


def impact_pressure(p, mach):
    """Subsonic impact pressure qc (Pa) = p ((1 + 0.2 M^2)^3.5 - 1)."""
    return p * ((1.0 + 0.2 * mach**2) ** 3.5 - 1.0)


def mach_from(qc, p):
    """Mach number of impact pressure qc over static pressure p (both Pa)."""
    return np.sqrt(5.0 * ((qc / p + 1.0) ** (2.0 / 7.0) - 1.0))


def cas_from(qc):
    """Calibrated airspeed (m/s) from impact pressure (Pa)."""
    return A0 * np.sqrt(5.0 * ((qc / P0 + 1.0) ** (2.0 / 7.0) - 1.0))


def cas_to_tas(v_cas, h):
    """True airspeed (m/s) and Mach of a calibrated airspeed (m/s) at pressure altitude h (m)."""
    T, p, _, a = isa(h)
    mach = mach_from(impact_pressure(P0, v_cas / A0), p)
    return mach * a, mach


def total_temperature(T, mach):
    """Total air temperature (K) of static temperature T (K) at Mach (recovery factor 1)."""
    return T * (1.0 + 0.2 * mach**2)


def speed_of_sound(T):
    """Speed of sound (m/s) at temperature T (K)."""
    return np.sqrt(GAMMA * R_AIR * T)


def indicated(p, mach, T, alpha, k0, k_alpha):
    """(p_static Pa, qc Pa, mach, sat K) an air-data computer derives from a static source with
    position error dp = qc (k0 + k_alpha alpha) and an exact total pressure, for true static
    pressure p (Pa), Mach, temperature T (K) and alpha (rad); SAT from the true TAT over the
    indicated Mach."""
    qc = impact_pressure(p, mach)
    dp = qc * (k0 + k_alpha * alpha)
    p_i, qc_i = p + dp, qc - dp
    mach_i = mach_from(qc_i, p_i)
    return p_i, qc_i, mach_i, total_temperature(T, mach) / (1.0 + 0.2 * mach_i**2)
