"""A round, rotating earth for the flight-path reconstruction, and the flat-earth model's errors.

The reconstruction's default kinematics (reconstruction.kinematics) take the earth as flat and
still, with standard gravity g0 = 9.80665 m/s^2. On data whose physics differ (a real aircraft,
or another simulator with WGS-84 gravity and the earth's rotation) that model error turns into
"sensor errors": a gravity offset g0 - g in the vertical accelerometer bias, the navigation
frame's rotation (earth rate Omega, transport rate v/R) in the gyro biases, and the Coriolis
acceleration in the accelerometer biases. Two calibrate options remove them:
- `gravity = "wgs84"`: normal gravity of the flight's latitude `lat` (rad) and altitude h (m),
  per sample (common.physics.normal_gravity);
- `earth_rotation = true`: the gyros measure the inertial rate w_ib; the attitudes turn with
  w_nb = w_ib - C_bn (w_ie + w_en), w_ie = Omega (cos lat, 0, -sin lat) and the transport rate
  w_en = (v_E / (R_E + h), -v_N / (R_N + h), -v_E tan(lat) / (R_E + h)) in NED (v^n from the
  reconstructed air-relative velocity: the wind's share, wind / R, is left out), and the velocity
  obeys v_b' = f + g_b - (w_ib + C_bn w_ie) x v_b (the NED navigation equation
  v^n' = f^n - (2 w_ie + w_en) x v^n + g^n written in body axes).

`environment(cols, gravity, rotation)` gives the per-sample terms [N, 6] (g, Omega_N, Omega_D,
1/(R_N + h), 1/(R_E + h), tan lat) the reconstruction reads (None: flat and still, the default
code path). `variants(cols, gravity, rotation)` gives those terms with each term the chosen
model leaves out added in turn (gravity offset, earth rate, transport rate): the fit predicts
from them, to first order, what each term does to its estimates (fitting.term_shifts), and
`hints(errors, shifts)` warns when the estimated input biases match them within their sigmas.
"""

from __future__ import annotations

import numpy as np

from ..common.physics import G0, OMEGA_EARTH, earth_radii, normal_gravity
from ..errors import TsidError

GRAVITY = ("standard", "wgs84")
INPUT_BIASES = ("bias_ax", "bias_ay", "bias_az", "bias_p", "bias_q", "bias_r")   # where the terms enter
RESOLVED_SIGMA = 3.0    # a bias is tested when its terms sum to at least this many of its sigmas,
MATCH_LEVEL = 0.95      # and the tested biases match when their misfit is within this chi-square quantile


def latitude(cols: dict, flight: str, why: str) -> np.ndarray:
    """The flight's latitude (rad); its absence is an error naming the flight and the option."""
    if "lat" not in cols:
        raise TsidError(f"flight {flight}: {why} needs the latitude channel 'lat' (rad; map the position "
                        "channel, e.g. GPS latitude, to 'lat')")
    lat = np.asarray(cols["lat"], float)
    if not np.isfinite(lat).all() or np.any(np.abs(lat) > np.pi / 2):
        raise TsidError(f"flight {flight}: channel 'lat' must be a finite latitude within +-pi/2 rad at every sample")
    return lat


def environment(cols: dict, gravity: str, rotation: bool, flight: str = "") -> np.ndarray | None:
    """Per-sample earth terms [N, 6]: g (m/s^2), Omega_N, Omega_D (rad/s), 1/(R_N + h),
    1/(R_E + h) (1/m), tan(lat); None for a flat, still earth with standard gravity."""
    if gravity == "standard" and not rotation:
        return None
    n = len(cols["t"])
    h = np.asarray(cols["h"], float)
    lat = latitude(cols, flight, 'gravity = "wgs84"' if gravity == "wgs84" else "earth_rotation = true")
    out = np.zeros((n, 6))
    out[:, 0] = normal_gravity(lat, h) if gravity == "wgs84" else G0
    if rotation:
        rn, re = earth_radii(lat)
        out[:, 1] = OMEGA_EARTH * np.cos(lat)
        out[:, 2] = -OMEGA_EARTH * np.sin(lat)
        out[:, 3] = 1.0 / (rn + h)
        out[:, 4] = 1.0 / (re + h)
        out[:, 5] = np.tan(lat)
    return out


def dcm_bn(phi, theta, psi) -> np.ndarray:
    """NED -> body direction cosines [..., 3, 3] of the 3-2-1 Euler angles (rad)."""
    sf, cf, st, ct, sp, cp = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta), np.sin(psi), np.cos(psi)
    return np.stack([
        np.stack([ct * cp, ct * sp, -st], -1),
        np.stack([sf * st * cp - cf * sp, sf * st * sp + cf * cp, sf * ct], -1),
        np.stack([cf * st * cp + sf * sp, cf * st * sp - sf * cp, cf * ct], -1),
    ], -2)


def rates(c_bn: np.ndarray, v_b: np.ndarray, env: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Earth rate and transport rate in body axes [..., 3] (rad/s) from the direction cosines
    [..., 3, 3], the body velocity [..., 3] (m/s) and the earth terms [..., 6]."""
    v_n = np.einsum("...ji,...j->...i", c_bn, v_b)
    w_ie = np.stack([env[..., 1], np.zeros_like(env[..., 1]), env[..., 2]], -1)
    w_en = np.stack([v_n[..., 1] * env[..., 4], -v_n[..., 0] * env[..., 3], -v_n[..., 1] * env[..., 4] * env[..., 5]],
                    -1)
    return np.einsum("...ij,...j->...i", c_bn, w_ie), np.einsum("...ij,...j->...i", c_bn, w_en)


def kinematics(x: np.ndarray, a: np.ndarray, env: np.ndarray) -> np.ndarray:
    """State derivative [7, ...] of the reconstruction on a round, rotating earth: states x (u v w
    phi theta psi h) [7, ...], inputs a (ax ay az specific force, p q r inertial rates) [6, ...],
    earth terms env [6, ...] (`environment`; Omega and 1/R zero: no rotation)."""
    u, v, w, phi, th, psi, _ = x
    g = env[0]
    c_bn = dcm_bn(phi, th, psi)
    v_b = np.stack([u, v, w], -1)
    w_ie, w_en = rates(c_bn, v_b, np.moveaxis(env, 0, -1))
    w_ib = np.stack([a[3], a[4], a[5]], -1)
    p, q, r = np.moveaxis(w_ib - w_ie - w_en, -1, 0)           # the attitudes turn with w_nb
    sphi, cphi, sth, cth = np.sin(phi), np.cos(phi), np.sin(th), np.cos(th)
    cor = np.moveaxis(np.cross(w_ib + w_ie, v_b), -1, 0)
    out = np.empty_like(x)
    out[0] = a[0] - g * sth - cor[0]
    out[1] = a[1] + g * cth * sphi - cor[1]
    out[2] = a[2] + g * cth * cphi - cor[2]
    qr = q * sphi + r * cphi
    out[3] = p + qr * sth / cth
    out[4] = q * cphi - r * sphi
    out[5] = qr / cth
    out[6] = u * sth - (v * sphi + w * cphi) * cth
    return out


def variants(cols: dict, gravity: str, rotation: bool) -> dict[str, np.ndarray]:
    """Earth terms [N, 6] of the chosen model with one left-out term added, per term: 'gravity
    offset' (WGS-84 gravity in place of g0; needs `lat`), 'earth rate' (needs `lat`), 'transport
    rate' (radii at latitude 0 without `lat`). Empty when the model has them all, or the flight
    has no altitude."""
    if "h" not in cols or gravity == "wgs84" and rotation:
        return {}
    n = len(cols["t"])
    h = np.asarray(cols["h"], float)
    lat = np.asarray(cols["lat"], float) if "lat" in cols else None
    if lat is not None and (not np.isfinite(lat).all() or np.any(np.abs(lat) > np.pi / 2)):
        lat = None
    base = environment(cols, gravity, rotation) if lat is not None else None
    if base is None:
        base = np.zeros((n, 6))
        base[:, 0] = G0
    out = {}
    if gravity == "standard" and lat is not None:
        out["gravity offset"] = base.copy()
        out["gravity offset"][:, 0] = normal_gravity(lat, h)
    if not rotation:
        if lat is not None:
            out["earth rate"] = base.copy()
            out["earth rate"][:, 1], out["earth rate"][:, 2] = OMEGA_EARTH * np.cos(lat), -OMEGA_EARTH * np.sin(lat)
        rn, re = earth_radii(lat if lat is not None else np.zeros(n))
        out["transport rate"] = base.copy()
        out["transport rate"][:, 3], out["transport rate"][:, 4] = 1.0 / (rn + h), 1.0 / (re + h)
        out["transport rate"][:, 5] = np.tan(lat) if lat is not None else 0.0
    return out


def hints(errors: list[dict], shifts: dict[str, dict[str, float]], lat: float | None, h: float, gravity: str,
          rotation: bool) -> list[str]:
    """Warnings for estimated input biases that match what the left-out terms make of them:
    `shifts` {term: {error name: first-order change of its estimate}} (fitting.term_shifts). The
    biases tested are those whose shifts sum to at least RESOLVED_SIGMA std_total from zero;
    they match when, together, sum ((bias - shift) / std_total)^2 stays within the MATCH_LEVEL
    quantile of chi-square with one degree of freedom per bias (a sensor error that happens to lie
    near one term is not enough: every resolved term must be there). One line per bias; `lat`
    (rad) and `h` (m) describe the flight."""
    from scipy.stats import chi2

    tested = []
    for e in errors:
        name = e["name"]
        parts = {t: v[name] for t, v in shifts.items() if name in v}
        sigma = e.get("std_total") or e.get("std")
        if name not in INPUT_BIASES or not parts or not e.get("estimated") or not sigma:
            continue
        total = sum(parts.values())
        if abs(total) >= RESOLVED_SIGMA * sigma:
            tested.append((e, parts, total, sigma))
    misfit = sum(((e["value"] - total) / sigma) ** 2 for e, _, total, sigma in tested)
    if not tested or misfit > chi2.ppf(MATCH_LEVEL, len(tested)):
        return []
    out = []
    for e, parts, total, sigma in tested:
        shown = [f"{t} {v:+.3g}" for t, v in parts.items() if abs(v) >= 0.1 * abs(total)]
        fix = []
        if "gravity offset" in parts and abs(parts["gravity offset"]) >= 0.1 * abs(total):
            fix.append('gravity = "wgs84"')
        if any(abs(parts.get(t, 0.0)) >= 0.1 * abs(total) for t in ("earth rate", "transport rate")):
            fix.append("earth_rotation = true")
        where = f" at lat {np.rad2deg(lat):.1f} deg, h {h:.0f} m" if lat is not None else ""
        out.append(f"{e['name']} = {e['value']:+.3g} +- {sigma:.2g} {e['unit']} matches what the flat-earth model "
                   f"{'with g0 = 9.80665 m/s^2 ' if gravity == 'standard' else ''}makes of a round, rotating earth"
                   f"{where} ({', '.join(shown)} {e['unit']}; with "
                   f"{', '.join(x['name'] for x, *_ in tested if x is not e) or 'no other bias'} alike): model "
                   f"error, not a sensor error; set {' and '.join(fix)} in [calibrate]")
    return out
