"""Benchmark, metrics, latency profiler and plots (`navcmpo eval`, `navcmpo profile`).

Modules: `episodes` (benchmark sets), `agents` (expert, straight, checkpoint),
`benchmark` (the runner), `metrics` (SR, SPL), `results` (HDF5, summary JSON,
table rows), `profile` (latency), `sweep`, `plots`. Nothing heavy is imported here.
"""
