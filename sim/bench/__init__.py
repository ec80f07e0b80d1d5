"""Benchmarks (``make bench``). Each ``bench_*.py`` module here has
``run(quick: bool) -> dict`` returning JSON-able results with a ``table`` entry: a list of
``[name, value, unit]`` rows for the summary table."""
