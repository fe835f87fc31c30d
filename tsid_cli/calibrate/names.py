"""Channel names of the flight-path reconstruction (no numerics: cheap to import for schemas).

STATES u v w (m/s) phi theta psi (rad) h (m); INPUTS ax ay az (m/s^2) p q r (rad/s); OUTPUTS
the air data and attitudes it predicts; GROUND the ground velocities of a reconstruction with a
wind model (m/s); AIR the outputs seen at a sensor's lever arm.
"""

STATES = ("u", "v", "w", "phi", "theta", "psi", "h")
INPUTS = ("ax", "ay", "az", "p", "q", "r")
OUTPUTS = ("v_tas", "alpha", "beta", "phi", "theta", "psi", "h")
GROUND = ("v_north", "v_east", "v_down")
AIR = ("v_tas", "alpha", "beta")
