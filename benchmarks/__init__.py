"""Speed and memory figures; run from the repository root as modules, e.g. `python -m benchmarks.bench_tsdf`."""
