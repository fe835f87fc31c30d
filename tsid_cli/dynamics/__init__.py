"""Batched integration of compiled models: fixed-step Runge-Kutta loops (`integrate`), the exact
discrete form of affine models (`linear`), and level-flight trim of the aircraft kind (`trim`)."""
