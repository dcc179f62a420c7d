"""Benchmarks run by `bin/benchmark NAME` (outside the library: nothing in decompgail_jax imports them):
each module has `main(argv) -> int`."""
