"""The training-loop benchmark (loop.py) behind `python -m tools.benchmark --config`; the hot-path
microbenchmarks are in tools/benchmark.py itself."""
