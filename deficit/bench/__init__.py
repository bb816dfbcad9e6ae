"""Benchmarks: `micro` (the muscle layer per physics step vs the bare step), `throughput` (sweep
episodes per minute, 1 vs 2 workers). `make bench` = `python -m deficit.bench` runs both.
"""
