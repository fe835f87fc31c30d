"""Trim points and manoeuvres in flight logs: `steady` (trimmed level flight), `cut` (input
pulses, configuration moves and events grouped into manoeuvres), `classify` (manoeuvre kinds),
`condition` (flight-condition, configuration and trim tags per segment) and `select` (the safe
`--where` filter over the segment table).
"""
