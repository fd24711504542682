"""Benchmark version. Bump it (and docs/changelog.md) whenever episodes, tolerances or checks change."""
BENCHMARK_VERSION = '0.2.0'
