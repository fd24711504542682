"""Benchmark version. Bump it (and docs/changelog.md) whenever episodes, tolerances or checks change.

Older versions stay selectable (env config `version`) so that their published numbers can be reproduced
exactly; each change that differs between versions is gated by `since` at the one place it lives.
"""
BENCHMARK_VERSION = '0.3.0'
SUPPORTED_VERSIONS = ('0.2.0', '0.3.0')


def parse(v: str) -> tuple[int, ...]:
  """'0.3.0' -> (0, 3, 0); ValueError for anything else."""
  return tuple(int(x) for x in v.split('.'))


def since(version: str, first: str) -> bool:
  """True when benchmark `version` has the change first made in version `first`."""
  return parse(version) >= parse(first)


# Evaluation JSONs written before they recorded benchmark_version (commit acf3910) name only the env
# config hash of their weights; these hashes identify the version those runs evaluated (the gpu-preset
# env of releases/gpu_h100, docs/results.md; the tiny-preset env of releases/cpu_tiny, session 2 of
# docs/results_cpu_tiny.md). Used by experiments.report to label old rows.
ENV_HASH_VERSIONS = {'454b005c9b3b44e3': '0.2.0', '0d70c166e3d63134': '0.1.0'}
