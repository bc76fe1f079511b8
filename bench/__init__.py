"""Benchmarks (kernels: bench.kernels; the served system: bench.server)."""
