"""The catalogue of sensor errors a reconstruction can estimate, with units and bounds.

Per input and output channel a scale factor `scale_<ch>` (1) and a bias `bias_<ch>` (the
channel's SI unit), per chosen channel a time skew `skew_<ch>` (s), and the static-source position
error coefficients `pe_k0` (1) and `pe_kalpha` (1/rad) of dp/qc = k0 + k_alpha alpha. `Param` is
one entry (also the initial states and the per-segment errors of a fit); `catalog` lists them
with their nominal values; `BOUNDS` limits scale factors, skews and position error in a fit.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..common import channels
from .names import INPUTS, STATES

STATE_UNITS = {"u": "m/s", "v": "m/s", "w": "m/s", **{x: channels.unit(x) for x in STATES[3:]}}
DEFAULT_FREE = ("bias_ax", "bias_ay", "bias_az", "bias_p", "bias_q", "bias_r",
                "scale_alpha", "bias_alpha", "scale_beta", "bias_beta")
BOUNDS = {"scale": (0.5, 2.0), "skew": (-1.0, 1.0), "position_error": (-0.2, 0.2)}


@dataclass
class Param:
    name: str
    value: float
    free: bool
    unit: str
    kind: str          # bias | scale | skew | position_error | initial
    channel: str       # sensor channel, or state name for initial values
    segment: str = ""  # the segment of an initial state or per-segment sensor error


def catalog(outputs: tuple[str, ...], free: set[str], values: dict[str, float] | None = None,
            skews: tuple[str, ...] = (), position_error: bool = False) -> list[Param]:
    """Sensor-error parameters: input and output scale factors and biases, the chosen time skews
    and (with `position_error`) the static-source coefficients pe_k0, pe_kalpha; `free` names the
    estimated ones, `values` overrides nominal values (scale 1, others 0)."""
    values = values or {}
    out = []
    for ch in (*INPUTS, *outputs):
        out.append(Param(f"scale_{ch}", 1.0, False, "1", "scale", ch))
        out.append(Param(f"bias_{ch}", 0.0, False, channels.unit(ch), "bias", ch))
    for ch in skews:
        out.append(Param(f"skew_{ch}", 0.0, False, "s", "skew", ch))
    if position_error:
        out.append(Param("pe_k0", 0.0, False, "1", "position_error", "p_static"))
        out.append(Param("pe_kalpha", 0.0, False, "1/rad", "position_error", "p_static"))
    for p in out:
        p.free = p.name in free
        p.value = float(values.get(p.name, p.value))
    return out
