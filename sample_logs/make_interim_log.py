"""Writes sample_logs/interim_shortperiod.csv: a small honest log until `tsid simulate` fills
sample_logs/ with the synthetic campaign.

A 30 s, 50 Hz record of an elevator 3-2-1-1 from a linear short-period model with the ATTAS
"test case 11" derivatives published in ../shared/data/flight/README.md (alpha_dot = Z0 + Za
alpha + (1 + Zq) q + Zde de, q_dot = M0 + Ma alpha + Mq q + Mde de, angles in rad, about the trim
point), integrated with RK4 (input held over the step). Pitch attitude integrates q; speed and
altitude are near constant; the vertical specific force is az = V (alpha_dot - q) - g cos(theta -
alpha). Gaussian sensor noise is added and the values are written in engineering units (deg,
deg/s, kt, ft, g) with a names row and a units row, like a recorder's CSV export.

    .venv/bin/python sample_logs/make_interim_log.py     # rewrites the CSV (seeded, reproducible)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "interim_shortperiod.csv"
RATE_HZ, DURATION_S = 50.0, 30.0
G = 9.80665  # m/s^2
V = 131.0  # m/s, true airspeed
ALPHA0, THETA0, DE0 = np.deg2rad(2.2), np.deg2rad(2.2), np.deg2rad(-1.9)  # trim, rad
ZA, ZQ, ZDE = -0.483362, 0.104198, 0.676322  # 1/s, -, 1/s (published TC11, Z0 and M0 absorbed in trim)
MA, MQ, MDE = -4.92651, -2.00573, -7.20806  # 1/s^2, 1/s, 1/s^2
NOISE = {"alpha": 0.05, "q": 0.08, "theta": 0.03, "de": 0.02, "v": 0.3, "h": 3.0, "az": 0.004}  # record units


def elevator(t: np.ndarray) -> np.ndarray:
    """3-2-1-1 about trim starting at 5 s with a 0.5 s unit step, amplitude 1 deg (rad out)."""
    u = np.zeros_like(t)
    edges = 5.0 + 0.5 * np.cumsum([0, 3, 2, 1, 1])
    for (a, b), sign in zip(zip(edges[:-1], edges[1:], strict=True), (1, -1, 1, -1), strict=True):
        u[(t >= a) & (t < b)] = sign
    return np.deg2rad(1.0) * u


def derivative(x: np.ndarray, de: float) -> np.ndarray:
    alpha, q = x
    return np.array([ZA * alpha + (1 + ZQ) * q + ZDE * de, MA * alpha + MQ * q + MDE * de])


def simulate(t: np.ndarray, de: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """States (alpha, q) as perturbations (rad, rad/s) and their derivatives at each sample."""
    dt = t[1] - t[0]
    x = np.zeros((t.size, 2))
    for k in range(t.size - 1):
        f1 = derivative(x[k], de[k])
        f2 = derivative(x[k] + dt / 2 * f1, de[k])
        f3 = derivative(x[k] + dt / 2 * f2, de[k])
        f4 = derivative(x[k] + dt * f3, de[k])
        x[k + 1] = x[k] + dt / 6 * (f1 + 2 * f2 + 2 * f3 + f4)
    xdot = np.array([derivative(x[k], de[k]) for k in range(t.size)])
    return x, xdot


def main() -> None:
    rng = np.random.default_rng(20240611)
    t = np.arange(int(DURATION_S * RATE_HZ) + 1) / RATE_HZ
    de = elevator(t)
    x, xdot = simulate(t, de)
    alpha, q = ALPHA0 + x[:, 0], x[:, 1]
    theta = THETA0 + np.concatenate([[0.0], np.cumsum((q[1:] + q[:-1]) / 2) / RATE_HZ])
    az = V * (xdot[:, 0] - q) - G * np.cos(theta - alpha)
    h = 4800.0 + np.cumsum(V * np.sin(theta - alpha)) / RATE_HZ  # m
    v = V + 0.2 * np.sin(0.05 * t)  # m/s, slow drift

    def noisy(value: np.ndarray, key: str) -> np.ndarray:
        return value + rng.normal(0.0, NOISE[key], value.size)

    columns = {
        "TIME": (t, "s", "{:.2f}"),
        "ALPHA": (noisy(np.rad2deg(alpha), "alpha"), "deg", "{:.4f}"),
        "Q": (noisy(np.rad2deg(q), "q"), "deg/s", "{:.4f}"),
        "THETA": (noisy(np.rad2deg(theta), "theta"), "deg", "{:.4f}"),
        "DELV": (noisy(np.rad2deg(DE0 + de), "de"), "deg", "{:.4f}"),
        "VTAS": (noisy(v / (1852 / 3600), "v"), "kt", "{:.2f}"),
        "HP": (noisy(h / 0.3048, "h"), "ft", "{:.1f}"),
        "AZ": (noisy(az / G, "az"), "g", "{:.5f}"),
        "GEAR": (np.zeros_like(t), "bool", "{:.0f}"),
    }
    lines = [",".join(columns), ",".join(u for _, u, _ in columns.values())]
    formats = [f for _, _, f in columns.values()]
    data = np.column_stack([c for c, _, _ in columns.values()])
    lines += [",".join(f.format(v) for f, v in zip(formats, row, strict=True)) for row in data]
    OUT.write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT} ({t.size} rows, {len(columns)} columns)")


if __name__ == "__main__":
    main()
