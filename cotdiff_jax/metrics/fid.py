"""Frechet distance (FID) and kernel inception distance (KID) between two sets of image features.

The feature network is the caller's business (Inception-v3 when weights are supplied, otherwise a
network trained on benchmark images); tables must name which, and report the sample counts these
functions return.

Sample-count caveats:
* FID is biased upward at finite n, and the bias depends on the feature dimension d and on n; values
  are only comparable at equal n (and equal feature network). With n <= d the covariances are
  rank-deficient and the sqrtm is unstable (a small ridge is added then, see frechet_distance).
  Rule of thumb: n >= 10 d for a stable number; below a few thousand samples prefer KID.
* KID's estimator is unbiased at any n, so small sets can be compared, but its variance is large at
  small n: report its std over subsets beside the mean.
"""
from __future__ import annotations

import warnings

import numpy as np
import scipy.linalg


def feature_stats(features) -> tuple[np.ndarray, np.ndarray]:
  """(mean [d], covariance [d, d]) in float64, unbiased (ddof=1) covariance."""
  f = _as_features(features)
  if f.shape[0] < 2:
    raise ValueError(f'need at least 2 feature vectors, got {f.shape[0]}')
  return f.mean(axis=0), np.cov(f, rowvar=False).reshape(f.shape[1], f.shape[1])


def frechet_distance(mu1, sigma1, mu2, sigma2, eps: float = 1e-6) -> float:
  """||mu1 - mu2||^2 + Tr(S1 + S2 - 2 (S1 S2)^(1/2)), in float64.

  When S1 S2 is singular (its square root not finite) eps * I is added to both covariances. The
  imaginary part sqrtm leaves from round-off is dropped; a large one raises (it means the inputs are
  not covariances).
  """
  mu1, mu2 = np.atleast_1d(np.asarray(mu1, np.float64)), np.atleast_1d(np.asarray(mu2, np.float64))
  s1, s2 = np.atleast_2d(np.asarray(sigma1, np.float64)), np.atleast_2d(np.asarray(sigma2, np.float64))
  if mu1.shape != mu2.shape or s1.shape != s2.shape or s1.shape != (mu1.size, mu1.size):
    raise ValueError(f'shape mismatch: mu {mu1.shape} {mu2.shape}, sigma {s1.shape} {s2.shape}')
  diff = mu1 - mu2
  covmean = scipy.linalg.sqrtm(s1 @ s2)
  if not np.all(np.isfinite(covmean)):
    offset = np.eye(s1.shape[0]) * eps
    covmean = scipy.linalg.sqrtm((s1 + offset) @ (s2 + offset))
  if np.iscomplexobj(covmean):
    imag = np.max(np.abs(covmean.imag))
    if imag > 1e-3 * max(1.0, np.max(np.abs(covmean.real))):
      raise ValueError(f'sqrtm(S1 S2) has imaginary part {imag:.3g}: inputs are not covariances')
    covmean = covmean.real
  fid = diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(covmean)
  return float(fid)   # round-off may leave a tiny negative for identical inputs; not clamped


def fid_from_features(features1, features2) -> tuple[float, int, int]:
  """(FID, n1, n2). Report n1 and n2 with the number: FID depends on them (see module doc)."""
  f1, f2 = _as_features(features1), _as_features(features2)
  if f1.shape[1] != f2.shape[1]:
    raise ValueError(f'feature dims differ: {f1.shape[1]} vs {f2.shape[1]}')
  n_min = min(f1.shape[0], f2.shape[0])
  if n_min <= f1.shape[1]:
    warnings.warn(f'FID from {n_min} samples of {f1.shape[1]}-d features: covariances are '
                  'rank-deficient, the value is strongly biased; report KID beside it', stacklevel=2)
  mu1, s1 = feature_stats(f1)
  mu2, s2 = feature_stats(f2)
  return frechet_distance(mu1, s1, mu2, s2), f1.shape[0], f2.shape[0]


def _poly_kernel(x, y, degree: int, gamma: float, coef0: float) -> np.ndarray:
  return (gamma * (x @ y.T) + coef0) ** degree


def mmd2_unbiased(x, y, degree: int = 3, gamma: float | None = None, coef0: float = 1.0) -> float:
  """Unbiased MMD^2 with the polynomial kernel k(a, b) = (gamma a.b + coef0)^degree,
  gamma = 1/d by default (KID's kernel). Diagonal terms are excluded, hence unbiased (may be < 0)."""
  x, y = _as_features(x), _as_features(y)
  m, n = x.shape[0], y.shape[0]
  if m < 2 or n < 2:
    raise ValueError(f'need at least 2 samples per set, got {m} and {n}')
  gamma = 1.0 / x.shape[1] if gamma is None else gamma
  kxx = _poly_kernel(x, x, degree, gamma, coef0)
  kyy = _poly_kernel(y, y, degree, gamma, coef0)
  kxy = _poly_kernel(x, y, degree, gamma, coef0)
  term_x = (kxx.sum() - np.trace(kxx)) / (m * (m - 1))
  term_y = (kyy.sum() - np.trace(kyy)) / (n * (n - 1))
  return float(term_x + term_y - 2.0 * kxy.mean())


def kid_from_features(features1, features2, num_subsets: int = 100, subset_size: int = 1000,
                      seed: int = 0, degree: int = 3, gamma: float | None = None,
                      coef0: float = 1.0) -> tuple[float, float, int]:
  """(KID mean, KID std over subsets, subset size used).

  Each subset draws subset_size samples (capped at the smaller set) without replacement from each
  set; the subset estimates are averaged. Fixed seed: the same inputs give the same number.
  """
  f1, f2 = _as_features(features1), _as_features(features2)
  if f1.shape[1] != f2.shape[1]:
    raise ValueError(f'feature dims differ: {f1.shape[1]} vs {f2.shape[1]}')
  size = min(subset_size, f1.shape[0], f2.shape[0])
  rng = np.random.default_rng(seed)
  vals = [mmd2_unbiased(f1[rng.choice(f1.shape[0], size, replace=False)],
                        f2[rng.choice(f2.shape[0], size, replace=False)], degree, gamma, coef0)
          for _ in range(num_subsets)]
  return float(np.mean(vals)), float(np.std(vals)), size


def fid_and_kid(features_gen, features_ref, num_subsets: int = 50, subset_size: int = 1000) -> dict:
  """FID and KID of one generated set against its reference, with both sample counts: what a fidelity
  table row needs. The small-n FID warning is silenced because KID is always reported beside it."""
  with warnings.catch_warnings():
    warnings.simplefilter('ignore')
    fid, n_gen, n_ref = fid_from_features(features_gen, features_ref)
  kid, kid_std, size = kid_from_features(features_gen, features_ref, num_subsets=num_subsets,
                                         subset_size=subset_size)
  return dict(fid=fid, kid=kid, kid_std=kid_std, kid_subset=size, n_generated=n_gen, n_reference=n_ref)


def format_kid(kid: float, kid_std: float, subset: int, n_generated: int, n_reference: int) -> str:
  """KID for a table: '± std' over subsets only when subsets are smaller than both sets; a subset of a
  whole set is the same every draw, so its spread would print as a meaningless 0."""
  if subset >= min(n_generated, n_reference):
    return f'{kid:.4f} (whole sets)'
  return f'{kid:.4f} ± {kid_std:.4f}'


def _as_features(f) -> np.ndarray:
  f = np.asarray(f, np.float64)
  if f.ndim != 2:
    raise ValueError(f'features must be [n, d], got shape {f.shape}')
  if not np.all(np.isfinite(f)):
    raise ValueError('features contain NaN or inf')
  return f
