"""Flight-path reconstruction (FPR): the kinematic model that calibrate fits to flight data.

States (body velocities, attitudes, altitude): u v w (m/s), phi theta psi (rad), h (m). Without
a wind model (`FprData.wind` None) the velocities are air-relative: under a steady wind they obey
the same equations as the inertial ones, so no wind parameters are needed. With one they are
ground velocities, and the air velocity is u v w less the wind W(t) (north, east, down, m/s)
turned into body axes: W(t) = sum_k wind[s, :, k] b_k(t), per segment s its own values on a basis
b [S, N, K] (one constant: a steady wind; K > 1: linear between K knots, a wind that varies as
turbulence does on time scales longer than the knot spacing). The wind values are per-segment
parameters (`wind_n<k>`, `wind_e<k>`, `wind_d<k>`); the ground-velocity outputs v_north v_east
v_down (INS/GPS, at the `ins` lever arm) tie the states to the earth. The kinematics:
    u' = r v - q w - g sin(theta) + ax      phi'   = p + (q sin(phi) + r cos(phi)) tan(theta)
    v' = p w - r u + g cos(theta) sin(phi) + ay   theta' = q cos(phi) - r sin(phi)
    w' = q u - p v + g cos(theta) cos(phi) + az   psi' = (q sin(phi) + r cos(phi)) / cos(theta)
    h' = u sin(theta) - (v sin(phi) + w cos(phi)) cos(theta)
h' is the climb rate of the states' velocity (inertial with a wind model).
Inputs (names.INPUTS): specific force at the c.g. ax ay az (m/s^2) and rates p q r (rad/s), each
read as measured = true + bias_<ch>. Outputs (names.OUTPUTS): v_tas, alpha, beta seen at the pitot and vane
positions (lever arms, `levers.flow_at`), phi theta psi h, and (with a wind model) the ground
velocities v_north v_east v_down at the INS; each read as
measured(t) = scale_<ch> * true(t - skew_<ch>) + bias_<ch>. Any channel may carry a time skew
(s), inputs included. Each segment has its own initial state, and the sensor errors named in
`per_segment` have one value per segment.

On a round, rotating earth (calibrate options `gravity`, `earth_rotation`; earth.py) the
segments carry per-sample earth terms and the kinematics are `earth.kinematics`: gravity from
latitude and altitude, the attitudes turned by the gyro rates less the earth and transport rates,
the Coriolis term in the velocity equations.

`FprData` holds the segments (padded to one length, masked); `concat` joins several flights';
`initial_states` starts each segment from its first samples; `Reconstruction.simulate(theta)`
is the model as `estimation.oem` calls it; `kinematics` the state derivative (`kinematics_along`
on trajectories [N, 7, M]).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..common.physics import G
from ..common.signals import shift
from ..estimation.oem import Rows
from ..model import compiled_by_default

if TYPE_CHECKING:
    from .sensor_errors import Param
from . import airdata, earth, levers
from .names import AIR, GROUND, INPUTS, STATES


@dataclass
class FprData:
    """Segments padded to one length N, at one step dt (s).

    t [S, N] s; u [S, N, 6] measured INPUTS (accelerations already at the c.g.); z [S, N, ny]
    measured outputs (psi unwrapped); mask [S, N]; arms: sensor (pitot, alpha, beta) ->
    lever arm [S, N, 3] m; outputs: the output channel names of z; rates [S, N, 3] (rad/s,
    optional): low-passed measured rates for the lever-arm terms of the outputs, so that the rate
    noise does not enter the predicted flow angles sample by sample (it would make the fit prefer
    time skews that average neighbouring samples); earth [S, N, 6] (optional): the earth terms of
    a round, rotating earth (earth.environment); terms: per term the chosen model leaves out,
    the earth terms with it added (earth.variants; the fit says what each does to its estimates);
    wind [S, N, K] (optional): the basis of each segment's wind (`wind_basis`), which makes the
    velocity states ground velocities.
    """

    t: np.ndarray
    u: np.ndarray
    z: np.ndarray
    mask: np.ndarray
    dt: float
    outputs: tuple[str, ...]
    arms: dict[str, np.ndarray]
    names: list[str] = field(default_factory=list)
    rates: np.ndarray | None = None
    earth: np.ndarray | None = None     # [S, N, 6] earth terms (earth.environment); None: flat, still, g0
    terms: dict[str, np.ndarray] = field(default_factory=dict)   # left-out term -> [S, N, 6] (earth.variants)
    wind: np.ndarray | None = None      # [S, N, K] wind basis (wind_basis); None: air-relative states

    @property
    def knots(self) -> int:
        """Wind values per component and segment (0: no wind model)."""
        return 0 if self.wind is None else self.wind.shape[2]

    @property
    def segments(self) -> int:
        return self.t.shape[0]


def initial_states(data: FprData, shared: list[Param], theta: np.ndarray) -> np.ndarray:
    """Start values of every segment's state [S, 7] from its first valid samples, with the
    sensor errors in theta removed (with a wind model, the ground velocities measured, the air
    velocity where one is not)."""
    x0 = np.zeros((data.segments, len(STATES)))
    z = corrected(data, shared, theta)
    for s in range(data.segments):
        k = int(np.flatnonzero(data.mask[s])[0])
        at = {ch: z[ch][s, k] for ch in z}
        x0[s, 3:] = [at.get("phi", 0.0), at.get("theta", 0.0), at.get("psi", 0.0), at.get("h", 0.0)]
        x0[s, :3] = levers.body_velocity(np.float64(at.get("v_tas", 100.0)), np.float64(at.get("alpha", 0.0)),
                                         np.float64(at.get("beta", 0.0)))
        if data.wind is not None:
            ned = body_to_ned(x0[s, :3], *x0[s, 3:6])
            for c, ch in enumerate(GROUND):
                ned[c] = at.get(ch, ned[c])
            x0[s, :3] = ned_to_body(ned, *x0[s, 3:6])
    return x0


def corrected(data: FprData, shared: list[Param], theta: np.ndarray) -> dict[str, np.ndarray]:
    """Measured outputs [S, N] with the sensor errors in theta (biases, scale factors) removed."""
    val = dict(zip([p.name for p in shared], theta, strict=True))
    return {ch: (data.z[..., j] - val[f"bias_{ch}"]) / val[f"scale_{ch}"] for j, ch in enumerate(data.outputs)}


def initial_wind(data: FprData, shared: list[Param], theta: np.ndarray) -> np.ndarray:
    """Start values of every segment's wind [S, 3 K] (north values, east, down; m/s): per sample
    the ground velocity less the air velocity measured (lever arms ignored), fitted by least
    squares on the segment's wind basis; a component without its ground velocity starts at 0."""
    S, K = data.segments, data.knots
    out = np.zeros((S, 3, K))
    z = corrected(data, shared, theta)
    if not K or not all(c in z for c in ("v_tas", "alpha", "phi", "theta", "psi")):
        return out.reshape(S, -1)
    air = levers.body_velocity(z["v_tas"], z["alpha"], z.get("beta", np.zeros_like(z["alpha"])))   # [S, N, 3]
    air_ned = body_to_ned(np.moveaxis(air, -1, 0), z["phi"], z["theta"], z["psi"])                   # [3, S, N]
    for s in range(S):
        m = data.mask[s]
        basis = data.wind[s][m]                                                # [n, K]
        for c, ch in enumerate(GROUND):
            if ch in z:
                out[s, c] = np.linalg.lstsq(basis, z[ch][s][m] - air_ned[c, s][m], rcond=None)[0]
    return out.reshape(S, -1)


def wind_basis(mask: np.ndarray, t: np.ndarray, knot_s: float | None, segment_s: float) -> np.ndarray:
    """Wind basis [S, N, K] of segments with valid samples mask [S, N] at times t [S, N] (s):
    knot_s None, one constant (a steady wind per segment); else hat functions on K knots spread
    evenly over each segment's valid span, linear between them and held beyond, with
    K = round(segment_s / knot_s) + 1 >= 2 for every segment (the nominal segment length sets
    it, so that every flight of one fit has the same K)."""
    S, N = mask.shape
    if knot_s is None:
        return np.ones((S, N, 1))
    K = max(2, int(round(segment_s / knot_s)) + 1)
    out = np.zeros((S, N, K))
    eye = np.eye(K)
    for s in range(S):
        ts = t[s][mask[s]]
        knots = np.linspace(ts[0], ts[-1], K)
        for k in range(K):
            out[s, :, k] = np.interp(t[s], knots, eye[k])
    return out


def body_to_ned(v: np.ndarray, phi, theta, psi) -> np.ndarray:
    """Body-axis vector components v [3, ...] in north, east, down [3, ...] (Euler angles rad,
    broadcast against v's trailing axes)."""
    sf, cf, st, ct, sp, cp = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta), np.sin(psi), np.cos(psi)
    x, y, z = v
    return np.stack([ct * cp * x + (sf * st * cp - cf * sp) * y + (cf * st * cp + sf * sp) * z,
                     ct * sp * x + (sf * st * sp + cf * cp) * y + (cf * st * sp - sf * cp) * z,
                     -st * x + sf * ct * y + cf * ct * z])


def ned_to_body(v: np.ndarray, phi, theta, psi) -> np.ndarray:
    """North, east, down components v [3, ...] in body axes [3, ...] (the transpose of body_to_ned)."""
    sf, cf, st, ct, sp, cp = np.sin(phi), np.cos(phi), np.sin(theta), np.cos(theta), np.sin(psi), np.cos(psi)
    n, e, d = v
    return np.stack([ct * cp * n + ct * sp * e - st * d,
                     (sf * st * cp - cf * sp) * n + (sf * st * sp + cf * cp) * e + sf * ct * d,
                     (cf * st * cp + sf * sp) * n + (cf * st * sp - sf * cp) * e + cf * ct * d])


class Reconstruction:
    """The FPR model as `simulate(theta[B, P]) -> (y, diverged[B, S])` for oem, y as oem's `Rows`
    (the distinct output histories [M, N, ny] and the row of every member and segment [B, S]).

    theta = shared sensor-error parameters, then per segment a block of its 7 initial states, its
    own values of the `per_segment` sensor errors (whose shared entries are placeholders the
    blocks override) and, with a wind model, its 3 K wind values (north, east, down; m/s).
    Members that share one segment's parameters (the finite-difference perturbations of another
    segment's block) are integrated once, and members that differ in the wind only share it.
    """

    def __init__(self, data: FprData, shared: list[Param], per_segment: tuple[str, ...] = ()):
        self.data = data
        self.shared = shared
        self.ns = len(shared)
        self.index = {p.name: i for i, p in enumerate(shared)}
        self.per_segment = tuple(per_segment)
        self.local = np.array([self.index[n] for n in self.per_segment], int)
        self.nw = 3 * data.knots
        self.block = len(STATES) + len(self.per_segment) + self.nw
        self.skews = [(p.channel, i) for i, p in enumerate(shared) if p.kind == "skew"]
        self.driving = np.array([i for i, p in enumerate(shared) if p.channel in INPUTS], int)

    def names(self) -> list[str]:
        seg = self.data.names or [str(s) for s in range(self.data.segments)]
        return [p.name for p in self.shared] + [
            name for n in seg for name in (*(f"x0_{x}_{n}" for x in STATES), *(f"{e}_{n}" for e in self.per_segment),
                                           *(f"{w}_{n}" for w in self.wind_names()))]

    def wind_names(self) -> list[str]:
        """Names of one segment's wind values (wind_n0.., wind_e0.., wind_d0..)."""
        K = self.data.knots
        return [f"wind_{c}{k}" for c in "ned" for k in range(K)]

    def split(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each segment's sensor errors par [B, S, ns] (shared ones with the segment's own
        per-segment values in place) and initial states x0 [B, S, 7] of a batch theta [B, P]."""
        nb, ns, S, nx = theta.shape[0], self.ns, self.data.segments, len(STATES)
        blocks = theta[:, ns:].reshape(nb, S, self.block)
        par = np.repeat(theta[:, None, :ns], S, axis=1)
        par[:, :, self.local] = blocks[:, :, nx: nx + self.local.size]
        return par, blocks[:, :, :nx]

    def wind_of(self, theta: np.ndarray) -> np.ndarray:
        """Each segment's wind values [B, S, 3 K] of a batch theta [B, P] (K = 0: empty)."""
        nb, S = theta.shape[0], self.data.segments
        return theta[:, self.ns:].reshape(nb, S, self.block)[:, :, self.block - self.nw:]

    def simulate(self, theta: np.ndarray) -> tuple[Rows, np.ndarray]:
        d, ns = self.data, self.ns
        rows, seg_of, inverse = self.members(theta)
        nx = len(STATES)
        y = self._run(rows[:, :ns], rows[:, ns: ns + nx], seg_of, rows[:, ns + nx:])     # [M, N, ny]
        bad_row = ~np.isfinite(np.where(d.mask[seg_of][..., None], y, 0.0)).all(axis=(1, 2))
        return Rows(y, inverse), bad_row[inverse]

    def members(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The distinct (segment sensor errors, initial state, wind) rows [M, ns + 7 + 3 K] of a
        batch theta [B, P], their segments [M] and the row of every (member, segment) [B, S]."""
        nb, S = theta.shape[0], self.data.segments
        par, x0 = self.split(theta)
        wind = self.wind_of(theta)
        rows, seg_of, inverse = [], [], np.empty((nb, S), int)
        count = 0
        for s in range(S):
            key = np.concatenate([par[:, s], x0[:, s], wind[:, s]], axis=1)
            uniq, inv = np.unique(key, axis=0, return_inverse=True)
            inverse[:, s] = count + inv.reshape(-1)
            count += len(uniq)
            rows.append(uniq)
            seg_of.append(np.full(len(uniq), s))
        return np.concatenate(rows), np.concatenate(seg_of), inverse

    def _run(self, par: np.ndarray, x0: np.ndarray, seg: np.ndarray, wind: np.ndarray) -> np.ndarray:
        """Outputs [M, N, ny] of M members with shared parameters par [M, ns], x0 [M, 7] and wind
        values [M, 3 K]; members that differ only in output-sensor errors or the wind share one
        integration."""
        key = np.concatenate([par[:, self.driving], x0, seg[:, None]], axis=1)
        _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
        inv = inv.reshape(-1)
        u = self.inputs(par[first], seg[first])
        x = self.integrate(u, x0[first], seg[first])
        return self.observe(x, u, par, seg, traj=inv, wind=wind)

    def inputs(self, par: np.ndarray, seg: np.ndarray) -> np.ndarray:
        """True inputs [N, 6, M]: measured ones skewed back and with their biases removed."""
        d = self.data
        u = np.moveaxis(d.u[seg], 0, -1)                                  # [N, 6, M]
        for ch, i in self.skews:
            if ch in INPUTS:
                j = INPUTS.index(ch)
                u[:, j] = _shift(u[:, j].T, -par[:, i] / d.dt).T
        bias = np.stack([par[:, self.index[f"bias_{ch}"]] for ch in INPUTS])   # [6, M]
        scale = np.stack([par[:, self.index[f"scale_{ch}"]] for ch in INPUTS])
        return (u - bias[None]) / scale[None]

    def integrate(self, u: np.ndarray, x0: np.ndarray, seg: np.ndarray | None = None) -> np.ndarray:
        """States [N, 7, M] from x0 [M, 7] under inputs u [N, 6, M] (RK4, inputs linear in a step)
        of members in segments seg [M] (needed with earth terms, which are linear in a step too):
        compiled (kernel.py) unless TSID_BACKEND = "numpy" or numba is missing."""
        env = None if self.data.earth is None else self.data.earth[seg]             # [M, N, 6]
        if compiled_by_default():
            from .kernel import integrate as compiled_integrate

            return compiled_integrate(u.transpose(2, 0, 1), x0, self.data.dt, env).transpose(1, 2, 0)
        return integrate_states(u, x0, self.data.dt, None if env is None else np.moveaxis(env, 0, -1))

    def derivative(self, x: np.ndarray, u: np.ndarray, seg: np.ndarray) -> np.ndarray:
        """The kinematics on trajectories x [N, 7, M], u [N, 6, M] of segments seg [M] -> [N, 7, M]."""
        if self.data.earth is None:
            return kinematics_along(x, u)
        env = np.moveaxis(self.data.earth[seg], 0, -1)
        return np.moveaxis(earth.kinematics(np.moveaxis(x, 1, 0), np.moveaxis(u, 1, 0), np.moveaxis(env, 1, 0)),
                           0, 1)

    def observe(self, x: np.ndarray, u: np.ndarray, par: np.ndarray, seg: np.ndarray,
                skew: bool = True, traj: np.ndarray | None = None, wind: np.ndarray | None = None) -> np.ndarray:
        """Measured-output model [M, N, ny] of M members with parameters par [M, ns] and wind
        values wind [M, 3 K] in segments seg [M], from the states x [N, 7, T] and true inputs
        u [N, 6, T] of their trajectories traj [M] (default: one trajectory per member). The
        true outputs are computed once per trajectory, position-error coefficients and wind."""
        d = self.data
        ix = self.index
        m = par.shape[0]
        traj = np.arange(m) if traj is None else traj
        wind = np.zeros((m, 0)) if wind is None else wind
        pe = [ix[k] for k in ("pe_k0", "pe_kalpha") if k in ix]
        key = np.concatenate([traj[:, None], par[:, pe], wind], axis=1)
        _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
        at = traj[first]
        val = self.true_outputs(x[:, :, at], u[:, :, at], par[first], seg[first], wind[first])    # [ny, T, N]
        inv = inv.reshape(-1)
        y = np.empty((len(d.outputs), m, val.shape[-1]))
        lags = dict(self.skews) if skew else {}
        for j, ch in enumerate(d.outputs):
            y[j] = par[:, ix[f"scale_{ch}"], None] * val[j][inv] + par[:, ix[f"bias_{ch}"], None]
            if ch in lags:
                y[j] = _shift(y[j], par[:, lags[ch]] / d.dt)
        return np.ascontiguousarray(np.moveaxis(y, 0, -1))

    def true_outputs(self, x: np.ndarray, u: np.ndarray, par: np.ndarray, seg: np.ndarray,
                     wind: np.ndarray | None = None) -> np.ndarray:
        """Sensor-error-free outputs [ny, M, N] (air data at the sensors, with the static-source
        position error when modelled; ground velocities at the INS) from states x [N, 7, M],
        true inputs u [N, 6, M] and (with a wind model) the wind values [M, 3 K]."""
        d = self.data
        ix = self.index
        if d.rates is None:
            omega = u[:, 3:6]
        else:
            bias = np.stack([par[:, ix[f"bias_{ch}"]] for ch in ("p", "q", "r")])
            scale = np.stack([par[:, ix[f"scale_{ch}"]] for ch in ("p", "q", "r")])
            omega = (np.moveaxis(d.rates[seg], 0, -1) - bias[None]) / scale[None]
        vel = x[:, 0:3]
        ground = vel
        if d.wind is not None:
            K = d.knots
            w_ned = np.einsum("mnk,mck->cnm", d.wind[seg], wind.reshape(-1, 3, K))       # [3, N, M]
            w_body = ned_to_body(w_ned, x[:, 3], x[:, 4], x[:, 5])
            vel = vel - np.moveaxis(w_body, 0, 1)
        pe = "pe_k0" in ix
        if pe:
            alpha_cg = np.arctan2(x[:, 2], x[:, 0])
            speed_cg = np.sqrt((vel * vel).sum(axis=1))
            h_ind, v_ind = airdata.indicated(x[:, 6], speed_cg, alpha_cg, par[:, ix["pe_k0"]], par[:, ix["pe_kalpha"]])
        out = np.empty((len(d.outputs), x.shape[2], x.shape[0]))
        fast = compiled_by_default()
        if fast:
            from . import kernel
        for j, ch in enumerate(d.outputs):
            if pe and ch == "h":
                val = h_ind
            elif pe and ch == "v_tas":
                val = v_ind
            elif ch in AIR and fast:
                out[j] = kernel.air(vel, omega, np.moveaxis(d.arms[_SENSOR[ch]][seg], 0, -1), AIR.index(ch))
                continue
            elif ch in AIR:
                arm = np.moveaxis(d.arms[_SENSOR[ch]][seg], 0, -1)         # [N, 3, M]
                local = vel + np.cross(omega, arm, axis=1)
                speed = np.sqrt((local * local).sum(axis=1))
                if ch == "v_tas":
                    val = speed
                elif ch == "alpha":
                    val = np.arctan2(local[:, 2], local[:, 0])
                else:
                    val = np.arcsin(local[:, 1] / speed)
            elif ch in GROUND:
                arm = np.moveaxis(d.arms["ins"][seg], 0, -1)
                at_ins = np.moveaxis(ground + np.cross(omega, arm, axis=1), 1, 0)              # [3, N, M]
                val = body_to_ned(at_ins, x[:, 3], x[:, 4], x[:, 5])[GROUND.index(ch)]
            else:
                val = x[:, STATES.index(ch)]
            out[j] = val.T
        return out


_SENSOR = {"v_tas": "pitot", "alpha": "alpha", "beta": "beta"}


def _shift(y: np.ndarray, lag: np.ndarray) -> np.ndarray:
    """common.signals.shift of rows y [M, N] by lag [M] samples, compiled where the backend is."""
    if compiled_by_default():
        from .kernel import shift as compiled_shift

        return compiled_shift(y, lag)
    return shift(y, lag)


def kinematics(x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """State derivative [7, ...] of states x [7, ...] under inputs a = (ax ay az p q r) [6, ...]."""
    u, v, w, phi, th, _, _ = x
    ax, ay, az, p, q, r = a
    sphi, cphi, sth, cth = np.sin(phi), np.cos(phi), np.sin(th), np.cos(th)
    qr = q * sphi + r * cphi
    out = np.empty_like(x)
    out[0] = r * v - q * w - G * sth + ax
    out[1] = p * w - r * u + G * cth * sphi + ay
    out[2] = q * u - p * v + G * cth * cphi + az
    out[3] = p + qr * sth / cth
    out[4] = q * cphi - r * sphi
    out[5] = qr / cth
    out[6] = u * sth - (v * sphi + w * cphi) * cth
    return out


def integrate_states(u: np.ndarray, x0: np.ndarray, dt: float, env: np.ndarray | None = None) -> np.ndarray:
    """States [N, 7, M] from x0 [M, 7] under inputs u [N, 6, M] and earth terms env [N, 6, M]
    (None: flat, still) by classical RK4 with both linear over a step (s): the numpy path."""
    from ..dynamics.integrate import integrate

    u_mid = 0.5 * (u[1:] + u[:-1])
    if env is None:
        def rhs(x, k, c):
            return kinematics(x, u[k] if c == 0.0 else (u_mid[k] if c == 0.5 else u[k + 1]))
    else:
        env_mid = 0.5 * (env[1:] + env[:-1])

        def rhs(x, k, c):
            if c == 0.0:
                return earth.kinematics(x, u[k], env[k])
            if c == 0.5:
                return earth.kinematics(x, u_mid[k], env_mid[k])
            return earth.kinematics(x, u[k + 1], env[k + 1])

    return integrate(rhs, x0.T.copy(), u.shape[0] - 1, dt, "rk4")


def kinematics_along(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """kinematics on trajectories x [N, 7, M], u [N, 6, M] -> [N, 7, M]."""
    return np.moveaxis(kinematics(np.moveaxis(x, 1, 0), np.moveaxis(u, 1, 0)), 0, 1)


def concat(parts: list[FprData], prefixes: list[str]) -> FprData:
    """Segments of several flights in one FprData (padded to the longest), for one fit of sensor
    errors shared by every flight; segment names become '<prefix>/<name>'."""
    n = max(p.t.shape[1] for p in parts)

    def pad(x, fill_last=True):
        extra = n - x.shape[1]
        if extra == 0:
            return x
        tail = np.repeat(x[:, -1:], extra, axis=1)
        return np.concatenate([x, tail], axis=1)

    dts = {round(p.dt, 9) for p in parts}
    if len(dts) > 1:
        raise ValueError(f"flights with different sample steps {sorted(dts)} cannot share one fit")
    mask = np.concatenate([np.pad(p.mask, ((0, 0), (0, n - p.mask.shape[1]))) for p in parts])
    rates = None if any(p.rates is None for p in parts) else np.concatenate([pad(p.rates) for p in parts])
    if len({p.earth is None for p in parts}) > 1:
        raise ValueError("flights with and without earth terms cannot share one fit")
    env = None if parts[0].earth is None else np.concatenate([pad(p.earth) for p in parts])
    if len({p.knots for p in parts}) > 1:
        raise ValueError("flights with different wind models cannot share one fit")
    wind = None if parts[0].wind is None else np.concatenate([pad(p.wind) for p in parts])
    common = set.intersection(*(set(p.terms) for p in parts))
    terms = {k: np.concatenate([pad(p.terms[k]) for p in parts]) for k in parts[0].terms if k in common}
    return FprData(
        t=np.concatenate([np.concatenate([p.t, p.t[:, -1:] + p.dt * np.arange(1, n - p.t.shape[1] + 1)], axis=1)
                          for p in parts]),
        u=np.concatenate([pad(p.u) for p in parts]), z=np.concatenate([pad(p.z) for p in parts]), mask=mask,
        dt=parts[0].dt, outputs=parts[0].outputs,
        arms={k: np.concatenate([pad(p.arms[k]) for p in parts]) for k in parts[0].arms},
        names=[f"{pre}/{nm}" for p, pre in zip(parts, prefixes, strict=True) for nm in p.names], rates=rates,
        earth=env, terms=terms, wind=wind,
    )
