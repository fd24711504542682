"""Benchmark version. Bump it (and docs/changelog.md) whenever episodes, tolerances or checks change.

Older versions stay selectable (env config `version`) so that their published numbers can be reproduced
exactly; each change that differs between versions is gated by `since` at the one place it lives.
"""
BENCHMARK_VERSION = '0.3.0'
SUPPORTED_VERSIONS = ('0.2.0', '0.3.0')


def _parse(v: str) -> tuple[int, ...]:
  return tuple(int(x) for x in v.split('.'))


def since(version: str, first: str) -> bool:
  """True when benchmark `version` has the change first made in version `first`."""
  return _parse(version) >= _parse(first)
