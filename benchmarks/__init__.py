"""Benchmarks run by `bin/benchmark NAME`: each module has `main(argv) -> int`."""
