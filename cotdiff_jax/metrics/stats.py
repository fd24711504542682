"""Success-rate statistics: Wilson score intervals and mean/std over evaluation seeds."""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
  """Wilson score interval for a binomial proportion (z = 1.96: 95%).

  Unlike the normal approximation it stays inside [0, 1] and is sensible at 0 or n successes, which
  is where small evaluation sets of robot episodes often land. n = 0 gives the vacuous (0, 1).
  """
  if n < 0 or not 0 <= successes <= n:
    raise ValueError(f'need 0 <= successes <= n, got successes={successes}, n={n}')
  if n == 0:
    return 0.0, 1.0
  p = successes / n
  z2 = z * z
  denom = 1.0 + z2 / n
  centre = (p + z2 / (2 * n)) / denom
  half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
  return max(0.0, centre - half), min(1.0, centre + half)


def mean_std(values: Sequence[float], ddof: int = 1) -> tuple[float, float]:
  """(mean, std) over seeds; sample std (ddof=1) by default, NaN std when there are too few values."""
  v = np.asarray(values, np.float64).reshape(-1)
  if v.size == 0:
    raise ValueError('mean_std of no values')
  std = float(np.std(v, ddof=ddof)) if v.size > ddof else float('nan')
  return float(v.mean()), std


def success_summary(successes_per_seed: Sequence[int], episodes_per_seed: Sequence[int],
                    z: float = 1.96) -> dict:
  """Per-seed success rates -> mean/std over seeds plus a Wilson interval of the pooled episodes."""
  s = np.asarray(successes_per_seed, np.int64)
  n = np.asarray(episodes_per_seed, np.int64)
  if s.shape != n.shape or s.size == 0 or np.any(n <= 0):
    raise ValueError(f'need matching, non-empty per-seed counts with n > 0, got {s} and {n}')
  mean, std = mean_std(s / n)
  low, high = wilson_interval(int(s.sum()), int(n.sum()), z)
  return dict(mean=mean, std=std, seeds=int(s.size), episodes=int(n.sum()),
              successes=int(s.sum()), wilson_low=low, wilson_high=high)


def mcnemar_exact(only_a: int, only_b: int) -> float:
  """Two-sided exact McNemar p-value for two methods run on the same episodes: only_a / only_b are the
  episodes that only A / only B solved. Under no difference each such episode is A's with probability
  1/2, so the p-value is a binomial tail; exact at any count, where the chi-square form is not."""
  if only_a < 0 or only_b < 0:
    raise ValueError(f'need non-negative counts, got {only_a}, {only_b}')
  n = only_a + only_b
  if n == 0:
    return 1.0
  tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1))
  return min(1.0, 2 * tail / 2 ** n)


def paired_difference(only_a: int, only_b: int, n: int, z: float = 1.96) -> tuple[float, float, float]:
  """(difference of success rates A - B, low, high) over n paired episodes, with the normal interval of a
  paired difference (its variance has only the discordant episodes in it)."""
  if n <= 0 or only_a < 0 or only_b < 0 or only_a + only_b > n:
    raise ValueError(f'need 0 <= only_a + only_b <= n and n > 0, got {only_a}, {only_b}, {n}')
  d = (only_a - only_b) / n
  var = max((only_a + only_b) / n - d * d, 0.0) / n
  half = z * math.sqrt(var)
  return d, d - half, d + half
