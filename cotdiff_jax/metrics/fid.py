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


def trace_sqrt_product(a_centered, b_centered) -> float:
  """Tr (S1 S2)^(1/2) for S1 = A^T A / (n1 - 1), S2 = B^T B / (n2 - 1), from the centred features A
  [n1, d] and B [n2, d], without a d x d sqrtm. The nonzero eigenvalues of S1 S2 are the squared
  singular values of A B^T / sqrt((n1 - 1)(n2 - 1)), so when n <= d the trace is that matrix's nuclear
  norm (an n1 x n2 SVD, exact at any rank, no ridge). When n > d it is the same trace through two
  symmetric eigendecompositions of d x d matrices: Tr (S1^(1/2) S2 S1^(1/2))^(1/2)."""
  a, b = np.asarray(a_centered, np.float64), np.asarray(b_centered, np.float64)
  n1, n2, d = a.shape[0], b.shape[0], a.shape[1]
  scale = np.sqrt((n1 - 1) * (n2 - 1))
  if min(n1, n2) <= d:
    return float(np.linalg.svd(a @ b.T, compute_uv=False).sum() / scale)
  lam, u = np.linalg.eigh(a.T @ a / (n1 - 1))
  half = u * np.sqrt(np.clip(lam, 0.0, None))          # S1^(1/2) = half @ u^T; its eigenbasis suffices
  inner = half.T @ (b.T @ b / (n2 - 1)) @ half
  return float(np.sqrt(np.clip(np.linalg.eigvalsh(inner), 0.0, None)).sum())


def fid_fast(features1, features2) -> float:
  """FID through trace_sqrt_product: what frechet_distance returns (to round-off) wherever S1 S2 has a
  finite square root, fast enough to be recomputed a thousand times for a bootstrap."""
  f1, f2 = _as_features(features1), _as_features(features2)
  mu1, mu2 = f1.mean(0), f2.mean(0)
  a, b = f1 - mu1, f2 - mu2
  tr1 = (a * a).sum() / (f1.shape[0] - 1)
  tr2 = (b * b).sum() / (f2.shape[0] - 1)
  diff = mu1 - mu2
  return float(diff @ diff + tr1 + tr2 - 2.0 * trace_sqrt_product(a, b))


def fid_bootstrap(features_gen, features_ref, num_boot: int = 1000, seed: int = 0, level: float = 0.95) -> dict:
  """Interval of FID over paired resamples: row i of the two sets is one (generated subgoal, true
  keyframe) pair, and a resample draws pairs with replacement, so both sets move together. Duplicated
  pairs lower the effective n, and FID's bias grows as n falls, so resampled FIDs sit above the
  estimate (at n = 114, d = 768 by a third). The interval is therefore the resamples' spread around
  their own mean, put around the estimate: FID + quantiles(resampled - mean(resampled)). It says how
  far a set of this size drawn again would move, not how far FID is from its infinite-n value; tell
  planners apart with fid_paired_difference."""
  g, t = _paired(features_gen, features_ref)
  rng = np.random.default_rng(seed)
  vals = np.array([fid_fast(g[i], t[i]) for i in _resamples(rng, g.shape[0], num_boot)])
  point = fid_fast(g, t)
  lo, hi = _recentred_interval(vals, point, level)
  return dict(fid_lo=lo, fid_hi=hi, fid_boot_std=float(vals.std()), fid_boot_shift=float(vals.mean() - point),
              num_boot=num_boot, boot_seed=seed, level=level)


def fid_paired_difference(gen_a, gen_b, features_ref, num_boot: int = 1000, seed: int = 0,
                          level: float = 0.95) -> dict:
  """FID(a) - FID(b) of two planners' subgoals for the same pairs (the same reference rows), with an
  interval over resamples that draw the same pair indices for both, recentred on the estimate as in
  fid_bootstrap (duplicates inflate a real difference's resampled size), and the two-sided bootstrap
  p-value of 'no difference' (twice the smaller share of recentred resampled differences on either
  side of 0), beside each FID. Negative: a is closer to the true keyframes."""
  a, t = _paired(gen_a, features_ref)
  b, _ = _paired(gen_b, features_ref)
  rng = np.random.default_rng(seed)
  diffs = np.array([fid_fast(a[i], t[i]) - fid_fast(b[i], t[i]) for i in _resamples(rng, t.shape[0], num_boot)])
  fid_a, fid_b = fid_fast(a, t), fid_fast(b, t)
  point = fid_a - fid_b
  lo, hi = _recentred_interval(diffs, point, level)
  centred = diffs - diffs.mean() + point
  p = 1.0 if point == 0 else min(1.0, 2.0 * min(np.mean(centred <= 0), np.mean(centred >= 0)))
  return dict(fid_a=fid_a, fid_b=fid_b, difference=point, lo=lo, hi=hi, p_boot=float(p),
              boot_shift=float(diffs.mean() - point), num_boot=num_boot, boot_seed=seed, level=level,
              n_pairs=int(t.shape[0]))


def _recentred_interval(vals: np.ndarray, point: float, level: float) -> tuple[float, float]:
  lo, hi = np.quantile(vals - vals.mean(), [(1 - level) / 2, (1 + level) / 2])
  return float(point + lo), float(point + hi)


def compare_feature_files(sets_a: dict, meta_a: dict, sets_b: dict, meta_b: dict, num_boot: int = 1000,
                          seed: int = 0) -> dict:
  """Paired FID comparison of two experiments.fidelity --features_out files: for every family/mode both
  hold, FID of each, FID(a) - FID(b) with its paired bootstrap interval (fid_paired_difference). Refuses
  files whose reference keyframes differ (other episodes, seed or feature net), which would not pair."""
  for key in ('features_sha256', 'eval_seed', 'level', 'episodes_per_task'):
    if meta_a.get(key) != meta_b.get(key):
      raise ValueError(f'{key} differs ({meta_a.get(key)!r} vs {meta_b.get(key)!r}): the two files do not '
                       'hold the same reference pairs')
  rows, unpaired = [], []
  for name in sorted({k.rsplit('/', 1)[0] for k in sets_a} | {k.rsplit('/', 1)[0] for k in sets_b}):
    ref_a, ref_b = sets_a.get(f'{name}/reference'), sets_b.get(f'{name}/reference')
    if ref_a is None or ref_b is None:
      unpaired.append(name)
      continue
    if ref_a.shape != ref_b.shape or not np.allclose(ref_a, ref_b, rtol=1e-5, atol=1e-5):
      raise ValueError(f'{name}: the reference features differ between the files, so their pairs are not '
                       'the same (other episodes or tasks)')
    ga, gb = sets_a[f'{name}/generated'], sets_b[f'{name}/generated']
    family, mode = name.split('/')
    rows.append(dict(family=family, mode=mode,
                     **fid_paired_difference(ga, gb, ref_a, num_boot=num_boot, seed=seed)))
  return dict(rows=rows, unpaired=unpaired)


def _paired(features_gen, features_ref) -> tuple[np.ndarray, np.ndarray]:
  g, t = _as_features(features_gen), _as_features(features_ref)
  if g.shape != t.shape:
    raise ValueError(f'paired sets need the same shape, got {g.shape} and {t.shape}: row i of each is one '
                     '(generated, true) pair')
  if g.shape[0] < 3:
    raise ValueError(f'need at least 3 pairs to resample, got {g.shape[0]}')
  return g, t


def _resamples(rng, n: int, num_boot: int):
  if num_boot < 1:
    raise ValueError(f'num_boot must be >= 1, got {num_boot}')
  for _ in range(num_boot):
    yield rng.integers(0, n, n)


def save_features(path: str, sets: dict[str, np.ndarray], meta: dict) -> None:
  """Feature sets (name -> [n, d]) and a JSON-able meta dict to one .npz, written to a temporary name
  and renamed so that an interrupted run never leaves half a file under the real name."""
  import json
  import os
  bad = [k for k in sets if k.count('/') != 2]
  if bad or 'meta' in sets:
    raise ValueError(f'feature set names must be family/mode/(generated|reference): {bad or ["meta"]}')
  tmp = f'{path}.tmp.npz'
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  np.savez_compressed(tmp, meta=np.array(json.dumps(meta, default=float)),
                      **{k: _as_features(v).astype(np.float32) for k, v in sets.items()})
  os.replace(tmp, path)


def load_features(path: str) -> tuple[dict[str, np.ndarray], dict]:
  """(sets, meta) as save_features wrote them."""
  import json
  with np.load(path, allow_pickle=False) as z:
    meta = json.loads(str(z['meta']))
    return {k: np.asarray(z[k], np.float64) for k in z.files if k != 'meta'}, meta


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
