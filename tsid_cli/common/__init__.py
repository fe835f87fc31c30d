"""Facts and tools every other package shares, with no dependency on any of them.

`channels` the canonical channel registry (names, SI units, angles); `expr` the one safe
expression language (model files, channel maps, --where filters); `physics` g, the ISA
atmosphere and the air-data relations (SI units); `signals` derivatives, smoothing, fractional
shifts and white-noise level of sampled signals; `files` TOML reading, atomic writes, hashes
and Parquet tables with units.
"""
