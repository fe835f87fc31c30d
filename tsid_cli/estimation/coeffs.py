"""Measured aerodynamic force and moment coefficients from accelerations and rates (aircraft
family, equation error).

Forces from the specific force at the c.g. (ax, ay, az in m/s^2, what accelerometers read) minus
thrust; moments from the rigid-body moment equations in body axes about the c.g. (p, q, r rad/s,
pdot, qdot, rdot rad/s^2, inertias kg m^2, Ixz positive as in docs/models.md) minus thrust
moments. Coefficients use qbar (Pa), S (m^2), b and c (m). Angular accelerations that were not
measured come from `common.signals.rate_derivative` (Savitzky-Golay, rad/s^2). All functions
broadcast over leading axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Coefficients:
    """Body-axis force coefficients CX CY CZ, wind-axis CL CD, moment coefficients Cl Cm Cn."""

    CX: np.ndarray
    CY: np.ndarray
    CZ: np.ndarray
    CL: np.ndarray
    CD: np.ndarray
    Cl: np.ndarray
    Cm: np.ndarray
    Cn: np.ndarray


def force_coefficients(qbar, S, mass, ax, ay, az, thrust_x=0.0, thrust_y=0.0, thrust_z=0.0):
    """CX, CY, CZ = (m a - F_thrust) / (qbar S) in body axes."""
    qs = qbar * S
    return (mass * ax - thrust_x) / qs, (mass * ay - thrust_y) / qs, (mass * az - thrust_z) / qs


def moment_coefficients(qbar, S, b, c, ixx, iyy, izz, ixz, p, q, r, pdot, qdot, rdot,
                        thrust_l=0.0, thrust_m=0.0, thrust_n=0.0):
    """Cl, Cm, Cn about the c.g. from the rigid-body moment equations.

    L = Ixx p' - Ixz (r' + p q) + (Izz - Iyy) q r;  M = Iyy q' + (Ixx - Izz) p r + Ixz (p^2 - r^2);
    N = Izz r' - Ixz (p' - q r) + (Iyy - Ixx) p q.
    """
    big_l = ixx * pdot - ixz * (rdot + p * q) + (izz - iyy) * q * r - thrust_l
    big_m = iyy * qdot + (ixx - izz) * p * r + ixz * (p * p - r * r) - thrust_m
    big_n = izz * rdot - ixz * (pdot - q * r) + (iyy - ixx) * p * q - thrust_n
    qs = qbar * S
    return big_l / (qs * b), big_m / (qs * c), big_n / (qs * b)


def wind_from_body(cx, cz, alpha):
    """CL, CD (stability axes; CD positive aft) from CX, CZ at angle of attack alpha (rad)."""
    sa, ca = np.sin(alpha), np.cos(alpha)
    return cx * sa - cz * ca, -cx * ca - cz * sa


def measured(qbar, S, b, c, mass, ixx, iyy, izz, ixz, alpha, ax, ay, az, p, q, r, pdot, qdot, rdot,
             thrust_body=(0.0, 0.0, 0.0), thrust_moment=(0.0, 0.0, 0.0)) -> Coefficients:
    """All measured coefficients in one call (see force_coefficients, moment_coefficients)."""
    cx, cy, cz = force_coefficients(qbar, S, mass, ax, ay, az, *thrust_body)
    cl_, cm, cn = moment_coefficients(qbar, S, b, c, ixx, iyy, izz, ixz, p, q, r, pdot, qdot, rdot, *thrust_moment)
    lift, drag = wind_from_body(cx, cz, alpha)
    return Coefficients(CX=cx, CY=cy, CZ=cz, CL=lift, CD=drag, Cl=cl_, Cm=cm, Cn=cn)
