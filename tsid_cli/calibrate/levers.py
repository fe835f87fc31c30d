"""Lever-arm kinematics of sensors off the c.g. (rigid body, body axes, SI).

Positions are body-axis vectors in m (x forward, y right, z down). A lever arm is
d = r_sensor - r_cg [..., 3]; rates omega = (p, q, r) [..., 3] in rad/s and angular accelerations
omega_dot [..., 3] in rad/s^2 share the leading axes of d (broadcasting).
- `accel_at` / `accel_to_cg`: specific force at a sensor, a_s = a_cg + omega_dot x d +
  omega x (omega x d), and its inverse (m/s^2).
- `flow_at`: air velocity at a sensor, v_s = v_cg + omega x d (m/s), read as (V, alpha, beta) by
  `air_data` (alpha = atan2(w, u), beta = asin(v / V)).
- `air_to_cg`: measured (V, alpha, beta) at the pitot, alpha-vane and beta-vane positions to the
  c.g. by a fixed-point iteration on the forward model (converges because |omega x d| << V).
"""

from __future__ import annotations

import numpy as np


def accel_at(a_cg: np.ndarray, omega: np.ndarray, omega_dot: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Specific force at lever arm d from the specific force at the c.g. (m/s^2)."""
    return a_cg + np.cross(omega_dot, d) + np.cross(omega, np.cross(omega, d))


def accel_to_cg(a_s: np.ndarray, omega: np.ndarray, omega_dot: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Specific force at the c.g. from an accelerometer at lever arm d (m/s^2)."""
    return a_s - np.cross(omega_dot, d) - np.cross(omega, np.cross(omega, d))


def flow_at(v_cg: np.ndarray, omega: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Air velocity in body axes at lever arm d from the air velocity at the c.g. (m/s)."""
    return v_cg + np.cross(omega, d)


def air_data(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V m/s, alpha rad, beta rad) of body-axis air velocities v [..., 3]."""
    speed = np.sqrt((v * v).sum(axis=-1))
    return speed, np.arctan2(v[..., 2], v[..., 0]), np.arcsin(v[..., 1] / speed)


def body_velocity(speed: np.ndarray, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """Body-axis velocity [..., 3] (m/s) from V (m/s), alpha and beta (rad)."""
    cb = np.cos(beta)
    return np.stack([speed * np.cos(alpha) * cb, speed * np.sin(beta), speed * np.sin(alpha) * cb], axis=-1)


def air_to_cg(
    speed: np.ndarray, alpha: np.ndarray, beta: np.ndarray, omega: np.ndarray,
    d_pitot: np.ndarray, d_alpha: np.ndarray, d_beta: np.ndarray, iterations: int = 6,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, alpha, beta) at the c.g. from readings at three sensor positions (m/s, rad)."""
    v_cg, a_cg, b_cg = speed, alpha, beta
    for _ in range(iterations):
        vel = body_velocity(v_cg, a_cg, b_cg)
        v_p = air_data(flow_at(vel, omega, d_pitot))[0]
        a_v = air_data(flow_at(vel, omega, d_alpha))[1]
        b_v = air_data(flow_at(vel, omega, d_beta))[2]
        v_cg = v_cg + (speed - v_p)
        a_cg = a_cg + (alpha - a_v)
        b_cg = b_cg + (beta - b_v)
    return v_cg, a_cg, b_cg
