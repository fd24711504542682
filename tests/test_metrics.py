import numpy as np
import pytest

from cotdiff_jax.metrics import fid, stats


def _spd(rng, d):
  a = rng.normal(size=(d, d))
  return a @ a.T + 0.5 * np.eye(d)


def _sqrt_psd(m):
  w, v = np.linalg.eigh(m)
  return (v * np.sqrt(np.clip(w, 0, None))) @ v.T


def test_frechet_distance_matches_closed_form_of_two_gaussians():
  rng = np.random.default_rng(0)
  d = 5
  mu1, mu2 = rng.normal(size=d), rng.normal(size=d)
  s1, s2 = _spd(rng, d), _spd(rng, d)
  # Symmetric form of the trace term, computed through eigendecompositions rather than sqrtm.
  r1 = _sqrt_psd(s1)
  expected = np.sum((mu1 - mu2) ** 2) + np.trace(s1 + s2 - 2 * _sqrt_psd(r1 @ s2 @ r1))
  assert fid.frechet_distance(mu1, s1, mu2, s2) == pytest.approx(expected, rel=1e-9)
  # Diagonal case: |dmu|^2 + sum (sqrt a - sqrt b)^2.
  a, b = np.array([1.0, 4.0, 9.0]), np.array([4.0, 4.0, 1.0])
  got = fid.frechet_distance(np.zeros(3), np.diag(a), np.ones(3), np.diag(b))
  assert got == pytest.approx(3.0 + 1.0 + 0.0 + 4.0, rel=1e-12)


def test_fid_from_samples_approaches_closed_form_and_zero_for_identical_sets():
  rng = np.random.default_rng(1)
  n, d = 20000, 4
  f1 = rng.normal(size=(n, d))
  f2 = 2.0 * rng.normal(size=(n, d)) + np.array([1.0, 0.0, -1.0, 0.0])
  value, n1, n2 = fid.fid_from_features(f1, f2)
  assert (n1, n2) == (n, n)
  assert value == pytest.approx(2.0 + 4 * (2.0 - 1.0) ** 2, abs=0.15)
  same, _, _ = fid.fid_from_features(f1[:500], f1[:500])
  assert abs(same) < 1e-6


def test_fid_warns_when_rank_deficient_and_rejects_bad_input():
  rng = np.random.default_rng(2)
  with pytest.warns(UserWarning, match='rank-deficient'):
    fid.fid_from_features(rng.normal(size=(8, 16)), rng.normal(size=(8, 16)))
  with pytest.raises(ValueError, match='feature dims'):
    fid.fid_from_features(rng.normal(size=(8, 3)), rng.normal(size=(8, 4)))


def test_kid_near_zero_for_same_distribution_and_positive_when_shifted():
  rng = np.random.default_rng(3)
  d = 8
  a, b = rng.normal(size=(600, d)), rng.normal(size=(600, d))
  shifted = rng.normal(size=(600, d)) + 0.5
  same_mean, same_std, size = fid.kid_from_features(a, b, num_subsets=20, subset_size=200)
  shift_mean, shift_std, _ = fid.kid_from_features(a, shifted, num_subsets=20, subset_size=200)
  assert size == 200
  assert abs(same_mean) < 0.02
  assert shift_mean > 0.1 and shift_mean > 10 * abs(same_mean)
  # Unbiasedness: the estimate's mean over subsets straddles 0 for equal distributions.
  assert abs(same_mean) < 3 * same_std + 1e-3
  assert fid.kid_from_features(a, b, num_subsets=5, subset_size=50, seed=7) == \
      fid.kid_from_features(a, b, num_subsets=5, subset_size=50, seed=7)


def test_kid_of_whole_small_sets_prints_no_spread():
  rng = np.random.default_rng(4)
  a, b = rng.normal(size=(40, 4)), rng.normal(size=(40, 4))
  row = fid.fid_and_kid(a, b)
  # Every subset of a 40-sample set at subset size min(1000, 40) is the whole set: no spread to report.
  assert row['kid_subset'] == 40 and row['kid_std'] < 1e-12
  assert '±' not in fid.format_kid(row['kid'], row['kid_std'], row['kid_subset'], 40, 40)
  assert '±' in fid.format_kid(0.1, 0.02, 20, 40, 40)


def test_fast_fid_equals_the_sqrtm_reference_below_and_above_the_feature_dimension():
  """fid_fast (nuclear norm when n <= d, two eigh when n > d) against frechet_distance's sqrtm."""
  rng = np.random.default_rng(5)
  for n, d in [(300, 6), (24, 40), (60, 60)]:
    f1 = rng.normal(size=(n, d)) @ rng.normal(size=(d, d))
    f2 = 1.5 * rng.normal(size=(n + 3, d)) + 0.3
    mu1, s1 = fid.feature_stats(f1)
    mu2, s2 = fid.feature_stats(f2)
    assert fid.fid_fast(f1, f2) == pytest.approx(fid.frechet_distance(mu1, s1, mu2, s2), rel=1e-6, abs=1e-8)
  same = rng.normal(size=(30, 50))
  assert abs(fid.fid_fast(same, same)) < 1e-8


def test_paired_fid_bootstrap_is_seeded_zero_for_a_planner_against_itself_and_finds_a_worse_one():
  rng = np.random.default_rng(6)
  n, d = 80, 12
  ref = rng.normal(size=(n, d))
  good = ref + 0.3 * rng.normal(size=(n, d))      # close to its own true keyframe, pair by pair
  bad = ref + 1.0 * rng.normal(size=(n, d)) + 0.4
  boot = fid.fid_bootstrap(good, ref, num_boot=200)
  assert boot == fid.fid_bootstrap(good, ref, num_boot=200)
  assert boot['fid_lo'] < boot['fid_hi'] and boot['num_boot'] == 200
  self_diff = fid.fid_paired_difference(good, good, ref, num_boot=200)
  assert self_diff['difference'] == 0 and self_diff['lo'] == self_diff['hi'] == 0 and self_diff['p_boot'] == 1
  d_gb = fid.fid_paired_difference(good, bad, ref, num_boot=300)
  assert d_gb['hi'] < 0 and d_gb['p_boot'] < 0.01 and d_gb['n_pairs'] == n
  d_bg = fid.fid_paired_difference(bad, good, ref, num_boot=300)
  assert d_bg['difference'] == pytest.approx(-d_gb['difference'])
  assert d_gb['difference'] == pytest.approx(fid.fid_fast(good, ref) - fid.fid_fast(bad, ref))
  with pytest.raises(ValueError, match='same shape'):
    fid.fid_bootstrap(good[:-1], ref)


def test_feature_files_round_trip_and_compare_refuses_other_reference_pairs(tmp_path):
  from experiments import compare
  rng = np.random.default_rng(7)
  ref = rng.normal(size=(40, 6))
  meta = dict(features_sha256='abc', eval_seed=0, level='L1', episodes_per_task=8, features='synthetic')
  a = {'rearrange/autoregressive/generated': ref + 0.2 * rng.normal(size=ref.shape),
       'rearrange/autoregressive/reference': ref}
  b = {'rearrange/autoregressive/generated': ref + 0.8 * rng.normal(size=ref.shape),
       'rearrange/autoregressive/reference': ref, 'reasoning/autoregressive/generated': ref,
       'reasoning/autoregressive/reference': ref}
  fid.save_features(str(tmp_path / 'a.npz'), a, dict(meta, label='a'))
  fid.save_features(str(tmp_path / 'b.npz'), b, dict(meta, label='b'))
  sa, ma = fid.load_features(str(tmp_path / 'a.npz'))
  assert ma['label'] == 'a' and np.allclose(sa['rearrange/autoregressive/reference'], ref, atol=1e-6)
  sb, mb = fid.load_features(str(tmp_path / 'b.npz'))
  r = fid.compare_feature_files(sa, ma, sb, mb, num_boot=200)
  assert r['unpaired'] == ['reasoning/autoregressive'] and len(r['rows']) == 1
  assert r['rows'][0]['hi'] < 0
  with pytest.raises(ValueError, match='eval_seed'):
    fid.compare_feature_files(sa, ma, sb, dict(mb, eval_seed=1))
  other = dict(sb, **{'rearrange/autoregressive/reference': ref + 1.0})
  with pytest.raises(ValueError, match='reference features differ'):
    fid.compare_feature_files(sa, ma, other, mb)
  with pytest.raises(ValueError, match='family/mode'):
    fid.save_features(str(tmp_path / 'c.npz'), {'rearrange': ref}, meta)
  out = tmp_path / 'cmp.json'
  assert compare.main([str(tmp_path / 'a.npz'), str(tmp_path / 'b.npz'), '--boot', '200', '--json', str(out)]) == 0
  assert out.exists()
  assert compare.main([str(tmp_path / 'a.npz'), str(tmp_path / 'b.npz'), '--boot', '5']) == 2


def test_wilson_interval_known_values():
  lo, hi = stats.wilson_interval(8, 10)
  assert (lo, hi) == (pytest.approx(0.4902, abs=1e-4), pytest.approx(0.9433, abs=1e-4))
  lo, hi = stats.wilson_interval(0, 10)
  assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
  lo, hi = stats.wilson_interval(10, 10)
  assert lo == pytest.approx(0.7225, abs=1e-4) and hi == 1.0
  lo, hi = stats.wilson_interval(50, 100)
  assert (lo, hi) == (pytest.approx(0.4038, abs=1e-4), pytest.approx(0.5962, abs=1e-4))
  assert stats.wilson_interval(0, 0) == (0.0, 1.0)
  with pytest.raises(ValueError):
    stats.wilson_interval(11, 10)


def test_mean_std_and_success_summary():
  mean, std = stats.mean_std([0.5, 0.7, 0.9])
  assert mean == pytest.approx(0.7) and std == pytest.approx(0.2)
  assert np.isnan(stats.mean_std([0.3])[1])
  s = stats.success_summary([8, 5, 2], [10, 10, 10])
  assert s['mean'] == pytest.approx(0.5) and s['std'] == pytest.approx(0.3)
  assert (s['wilson_low'], s['wilson_high']) == stats.wilson_interval(15, 30)
  assert s['episodes'] == 30 and s['seeds'] == 3


def test_subgoal_error_separates_changed_and_still_pixels():
  from cotdiff_jax import eval as evallib
  from cotdiff_jax.metrics import pixels
  prev = np.full((2, 1, 8, 8, 3), 100, np.uint8)
  prev[:, :, 0:2, 0:2] = 30                       # the object before its move (2 x 2 pixels)
  true = np.full_like(prev, 100)
  true[:, :, 2:4, 2:4] = 250                      # ... and after it
  mask = np.zeros(prev.shape[:-1], bool)
  mask[:, :, 0:2, 0:2] = mask[:, :, 2:4, 2:4] = True   # the rollout's change mask: both places
  err = pixels.subgoal_pixel_errors
  perfect, copy = err(true, true, prev, mask), err(prev, true, prev, mask)
  assert perfect['mse'] == 0.0 and perfect['change_mse'] == 0.0
  assert copy['mse'] == pytest.approx(copy['copy_mse']) and copy['still_mse'] == 0.0
  assert copy['change_mse'] == pytest.approx(copy['copy_change_mse']) and copy['change_mse'] > 0.0
  assert perfect['changed_fraction'] == pytest.approx(8 / 64)
  ghost = true.copy()
  ghost[:, :, 6:8, 6:8] = 250                     # the right change plus an invented object
  g = pixels.subgoal_pixel_errors(ghost, true, prev, mask)
  assert g['change_mse'] == 0.0 and g['still_mse'] > 0.0 and g['mse'] > 0.0
  with pytest.raises(ValueError, match='change_mask'):
    pixels.subgoal_pixel_errors(true, true, prev, mask[:, 0])
  assert evallib.parse_sampler_setting('10:1,2') == (10, (1.0, 2.0), None)
  assert evallib.parse_sampler_setting('0:') == (0, None, None)
  assert evallib.parse_sampler_setting('10:1,1@0.3') == (10, (1.0, 1.0), 0.3)
  with pytest.raises(ValueError, match='STEPS:W1,W2'):
    evallib.parse_sampler_setting('ten:1')
  with pytest.raises(ValueError, match='GATE in'):
    evallib.parse_sampler_setting('10:1,1@1.5')
  gate = np.zeros_like(mask)
  gate[:, :, 0:4, 0:3] = True                     # holds the source (4 px) and half the target (2 of 4)
  cov = pixels.gate_coverage(gate, mask)
  assert cov['gate_fraction'] == pytest.approx(12 / 64) and cov['gate_recall'] == pytest.approx(6 / 8)


def test_patch_mask_scores_count_the_moved_object_and_what_else_is_marked():
  from cotdiff_jax.metrics import pixels
  truth = np.zeros((2, 1, 4, 4), bool)
  truth[:, 0, 0, 0:2] = True                      # the moved object: two patches per step
  wrong = np.zeros_like(truth)
  wrong[:, 0, 3, 2:4] = True                      # the distractor's patches instead
  half = truth.copy()
  half[:, 0, 0, 1] = False
  half[:, 0, 2, 2] = True                         # one right patch, one wrong, per step
  assert pixels.patch_mask_scores(truth, truth) == pytest.approx(
      dict(iou=1.0, recall=1.0, precision=1.0, pred_fraction=2 / 16, true_fraction=2 / 16, n=2))
  w = pixels.patch_mask_scores(wrong, truth)
  assert w['iou'] == 0.0 and w['recall'] == 0.0 and w['precision'] == 0.0
  h = pixels.patch_mask_scores(half, truth)
  assert h['iou'] == pytest.approx(2 / 6) and h['recall'] == pytest.approx(0.5) and h['precision'] == pytest.approx(0.5)
  empty = pixels.patch_mask_scores(np.zeros_like(truth), np.zeros_like(truth))
  assert empty['iou'] == 0.0 and np.isnan(empty['recall'])
  with pytest.raises(ValueError, match='one shape'):
    pixels.patch_mask_scores(truth[:1], truth)


def test_paired_fid_intervals_cover_the_simulated_truth_and_reject_a_real_gap():
  """fid_interval_coverage's simulation, small: under no difference the paired interval holds 0 in
  most experiments; with a clear gap it holds the expected difference and not 0."""
  from experiments.diagnostics import fid_interval_coverage as cov
  rng = np.random.default_rng(0)
  mix = rng.normal(size=(6, 6)) / np.sqrt(6) * np.linspace(2.0, 0.1, 6)
  null = cov.coverage_row(rng, mix, 40, 0.5, 0.5, reps=12, boot=100, truth_sets=40)
  gap = cov.coverage_row(rng, mix, 40, 0.3, 1.0, reps=12, boot=100, truth_sets=40)
  assert null['covers_zero'] >= 10 and abs(null['expected_difference']) < null['sd_difference']
  assert gap['expected_difference'] < -2 * gap['sd_difference']
  assert gap['covers_expected'] >= 10 and gap['covers_zero'] == 0
  assert gap['one_set_covers'] >= 10
