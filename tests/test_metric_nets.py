"""Metric nets (feature net, position probe, contrastive model), their validation and freezing, and the
report, on small synthetic keyframe chains (numpy-drawn, in the rollout's format: compiling the real
physics and renderer would cost more than this file's whole CPU budget; experiments.train_metric_nets
runs the same code on real rollouts)."""
import json
import os
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from cotdiff_jax.metrics import features as featlib
from cotdiff_jax.metrics import fid as fidlib
from cotdiff_jax.metrics import instruction as instrlib
from cotdiff_jax.metrics import probe as probelib
from cotdiff_jax.metrics import validate as val
from envs.tabletop import assets

H, W, KP, N = 32, 64, 3, 2
COLORS = np.array([t.color_a for t in assets.TEXTURES[:8]], np.uint8)


def _xy_to_pixel(xy):
  r = (xy[..., 0] - 0.25) / 0.5 * H - 0.5
  c = (xy[..., 1] + 0.5) / 1.0 * W - 0.5
  return np.round(r).astype(int), np.round(c).astype(int)


def _draw(pos, shape, texture):
  """Top view: a 5x5 glyph per object (shape picks the glyph, texture the colour); 'front': flipped."""
  top = np.full((H, W, 3), 90, np.uint8)
  ids = np.zeros((H, W), np.uint8)
  glyphs = [np.ones((5, 5), bool), np.eye(5, dtype=bool) | np.eye(5, dtype=bool)[::-1],
            np.pad(np.ones((5, 1), bool), ((0, 0), (2, 2))) | np.pad(np.ones((1, 5), bool), ((2, 2), (0, 0)))]
  r, c = _xy_to_pixel(pos)
  for k in range(pos.shape[0]):
    g = glyphs[shape[k] % 3]
    rr, cc = np.nonzero(g)
    rr, cc = np.clip(rr + r[k] - 2, 0, H - 1), np.clip(cc + c[k] - 2, 0, W - 1)
    top[rr, cc] = COLORS[texture[k]]
    ids[rr, cc] = k + 1
  front = top[::-1].copy()
  return np.stack([top, front]), np.stack([ids, ids[::-1]])


def synthetic_chains(e, seed=0):
  rng = np.random.default_rng(seed)
  pos = np.zeros((e, N + 1, KP, 3), np.float32)
  frames = np.zeros((e, N + 1, 2, H, W, 3), np.uint8)
  ids = np.zeros((e, N + 1, 2, H, W), np.uint8)
  shape = np.stack([rng.permutation(3) for _ in range(e)]).astype(np.int32)
  texture = rng.integers(0, 8, (e, KP)).astype(np.int32)
  for i in range(e):
    p = np.stack([rng.uniform(0.32, 0.68, KP), rng.uniform(-0.42, 0.42, KP)], -1)
    for t in range(N + 1):
      if t:   # one object moves per step, as an oracle's pick-place would
        p = p.copy()
        p[t - 1] = [rng.uniform(0.32, 0.68), rng.uniform(-0.42, 0.42)]
      pos[i, t, :, :2] = p
      frames[i, t], ids[i, t] = _draw(p, shape[i], texture[i])
  length = 8
  tokens = np.zeros((e, length), np.int32)
  tokens[:, 0] = 1                       # [img:scene] then two words
  tokens[:, 1:3] = rng.integers(3, 20, (e, 2))
  img_ref = np.full((e, length), -1, np.int32)
  img_ref[:, 0] = 0
  bank = np.zeros((e, 1 + KP, 2, H, W, 3), np.uint8)
  bank[:, 0] = frames[:, -1]             # the goal scene, as rearrange's prompts show it
  return {
      'frames': frames, 'frame_ids': ids, 'frame_valid': np.ones((e, N + 1), bool), 'obj_pos': pos,
      'shape': shape, 'texture': texture, 'active': np.ones((e, KP), bool), 'success': np.ones((e,), bool),
      'prompt_tokens': tokens, 'prompt_img_ref': img_ref, 'prompt_mask': tokens > 0,
      'bank_images': bank, 'bank_mask': np.ones((e, 1 + KP), bool),
  }


PRESET = dict(steps=200, feat_steps=120, probe_steps=300, clip_steps=100, batch=16, lr=3e-3, max_images=2, feat_widths=(16, 32, 32, 32), feat_dim=32, probe_width=32,
              clip_widths=(16, 16, 32, 32), clip_dim=32, held_out=0.3)


@pytest.fixture(scope='module')
def frozen(tmp_path_factory):
  from experiments import train_metric_nets
  out = str(tmp_path_factory.mktemp('metric_nets'))
  table = featlib.keyframe_table(synthetic_chains(240))
  env_cfg = {'views': ['top', 'front'], 'height': H, 'width': W}
  summary = train_metric_nets.train_validate_freeze(table, env_cfg, PRESET, out, seed=0, log_every=0)
  return out, summary, table


def test_keyframe_table_rows_and_split_keep_episodes_apart():
  t = featlib.keyframe_table(synthetic_chains(6))
  assert t['images'].shape == (6 * (N + 1), 2, H, W, 3)
  assert t['shape'].shape == (6 * (N + 1), featlib.MAX_SLOTS)
  assert t['last'].sum() == 6 and (t['step'][t['last']] == N).all()
  tr, ho = featlib.split_by_episode(t, 0.5, seed=1)
  assert not set(tr['episode']) & set(ho['episode'])
  assert len(tr['episode']) + len(ho['episode']) == len(t['episode'])
  # Per-episode prompt pairs straight from the chain equal those rebuilt from the keyframe table.
  c = synthetic_chains(6)
  a, b = instrlib.episode_pairs(t), instrlib.episode_pairs_from_chain(c)
  for k in a:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  assert 'bank_images' not in featlib.keyframe_table(c, with_bank=False)


def test_fid_of_identical_feature_sets_is_about_zero():
  f = np.random.default_rng(0).normal(size=(300, 8))
  with warnings.catch_warnings():
    warnings.simplefilter('ignore')
    assert abs(fidlib.fid_from_features(f, f.copy())[0]) < 1e-6


def test_nets_train_and_pass_validation(frozen):
  out, summary, _ = frozen
  nets = summary['nets']
  for name in val.NET_NAMES:
    assert nets[name]['validation']['passed'], (name, nets[name]['validation'])
  f = nets['features']['validation']
  # At this size (n per half < 4 d) FID's finite-sample bias dominates, so validation leans on KID;
  # FID must still order the sets.
  assert not f['fid_reliable']
  assert f['fid_halves'] < min(f['fid_noised'], f['fid_shuffled'])
  assert f['kid_halves'] < 0.25 * min(f['kid_noised'], f['kid_shuffled'])
  assert nets['probe']['validation']['object_accuracy'] >= 0.9
  c = nets['contrastive']['validation']
  assert c['retrieval_top1'] > 2 * c['chance'] and c['final_over_first'] >= 0.8


def test_frozen_nets_load_with_checksum_and_refuse_tampering(frozen, tmp_path):
  out, summary, table = frozen
  bundle = val.load_metric_nets(out)
  for name in val.NET_NAMES:
    assert bundle['checksums'][name] == summary['nets'][name]['sha256']
  feats = bundle['feature_fn'](table['images'][:5])
  assert feats.shape == (5, PRESET['feat_dim']) and feats.dtype == np.float64
  # Tamper with one parameter: loading must refuse.
  import shutil
  bad = str(tmp_path / 'bad')
  shutil.copytree(out, bad)
  with np.load(os.path.join(bad, 'probe.npz')) as z:
    arrays = {k: z[k].copy() for k in z.files}
  first = sorted(arrays)[0]
  arrays[first] = arrays[first] + 1e-3
  np.savez(os.path.join(bad, 'probe.npz'), **arrays)
  with pytest.raises(ValueError, match='checksum'):
    val.load_frozen(bad, 'probe')


def test_training_a_subset_keeps_the_other_frozen_nets_and_refuses_another_env(frozen, tmp_path):
  import shutil
  from experiments import train_metric_nets
  out, summary, table = frozen
  part = str(tmp_path / 'part')
  shutil.copytree(out, part)
  before = {n: open(os.path.join(part, f'{n}.npz'), 'rb').read() for n in ('features', 'contrastive')}
  # A kept net that failed validation does not stop the run; it stays failed and fails the summary.
  meta_path = os.path.join(part, 'contrastive.json')
  meta = json.load(open(meta_path))
  meta['validation'] = dict(meta['validation'], passed=False)
  json.dump(meta, open(meta_path, 'w'))
  env_cfg = {'views': ['top', 'front'], 'height': H, 'width': W}
  quick = dict(PRESET, probe_steps=20)
  got = train_metric_nets.train_validate_freeze(table, env_cfg, quick, part, seed=0, log_every=0, nets=('probe',))
  for n in ('features', 'contrastive'):   # untouched, and reported with their recorded checksums
    assert open(os.path.join(part, f'{n}.npz'), 'rb').read() == before[n]
    assert got['nets'][n]['sha256'] == summary['nets'][n]['sha256'] and got['nets'][n]['kept']
  assert not got['nets']['contrastive']['validation']['passed'] and not got['passed']
  with pytest.raises(ValueError, match='did not pass'):
    val.load_frozen(part, 'contrastive')
  assert got['nets']['probe']['sha256'] != summary['nets']['probe']['sha256']   # 20 steps, not 300
  assert json.load(open(os.path.join(part, 'index.json')))['nets']['probe']['sha256'] == got['nets']['probe']['sha256']
  with pytest.raises(ValueError, match='env config'):
    train_metric_nets.train_validate_freeze(table, dict(env_cfg, width=2 * W), quick, part, seed=0,
                                            log_every=0, nets=('probe',))
  with pytest.raises(FileNotFoundError):
    train_metric_nets.train_validate_freeze(table, env_cfg, quick, str(tmp_path / 'empty'), seed=0,
                                            log_every=0, nets=('probe',))
  assert train_metric_nets.parse_nets('all') == val.NET_NAMES
  with pytest.raises(ValueError, match='allowed'):
    train_metric_nets.parse_nets('probe,clip')


def test_state_grounded_score_tells_right_from_wrong_subgoals(frozen):
  out, _, table = frozen
  bundle = val.load_metric_nets(out)
  chains = synthetic_chains(8, seed=123)    # unseen scenes
  t = featlib.keyframe_table(chains)
  valid = t['pickable'][:, :KP]
  good = probelib.state_grounded_score(bundle['decode_fn'], t['images'], t['shape'], t['texture'],
                                       t['pos'], valid)
  # The same images judged against another episode's positions: almost never a match.
  wrong = np.roll(t['pos'], 3 * (N + 1), axis=0)
  bad = probelib.state_grounded_score(bundle['decode_fn'], t['images'], t['shape'], t['texture'],
                                      wrong, valid)
  assert good['score'] >= 0.6 and bad['score'] <= 0.2, (good['score'], bad['score'])


def test_lookalike_objects_are_matched_to_the_reference_as_a_group():
  # A heatmap with two peaks (cells (2, 3) and (6, 10) of 8 x 16): two look-alike objects share it.
  logits = np.full((8, 16), -10.0, np.float32)
  logits[2, 3], logits[6, 10] = 5.0, 4.0
  peaks = np.asarray(probelib.decode_peaks(jnp.asarray(logits), 3))
  single = np.asarray(probelib.decode_xy(jnp.asarray(logits)))
  np.testing.assert_allclose(peaks[0], single, atol=1e-6)          # the strongest peak is decode_xy's
  assert np.linalg.norm(peaks[1] - peaks[0]) > 0.2                  # the second is the other object
  # Objects 0 and 1 look alike (slot order says nothing), object 2 looks different.
  ref = np.array([[peaks[1], peaks[0], [0.6, 0.0]]])               # the reference lists them swapped
  xy = np.array([[peaks[0], peaks[0], [0.7, 0.0]]])                 # each query's own peak
  cand = np.stack([peaks, peaks, np.tile([[0.7, 0.0]], (3, 1))])[None]
  shape, texture = np.array([[1, 1, 1]]), np.array([[2, 2, 3]])
  valid = np.ones((1, 3), bool)
  got = probelib.assign_lookalikes(xy, cand, shape, texture, ref, valid)
  np.testing.assert_allclose(got[0, :2], ref[0, :2], atol=1e-6)    # the group matches, as a set
  np.testing.assert_allclose(got[0, 2], [0.7, 0.0])                 # a unique look keeps its decode
  alone = probelib.assign_lookalikes(xy, cand, shape, texture, ref, np.array([[True, False, True]]))
  np.testing.assert_allclose(alone, xy)                              # one valid member: no group
  assert probelib.subgoal_match(got, ref, valid, tol=0.05).tolist() == [False]   # object 2 is 0.1 off
  assert probelib.subgoal_match(got[:, :2], ref[:, :2], valid[:, :2]).tolist() == [True]


def test_normalized_instruction_score_rises_to_one_along_the_gt_chain(frozen):
  out, _, _ = frozen
  bundle = val.load_metric_nets(out)
  c = synthetic_chains(8, seed=321)
  prompt = {k: c[k] for k in ('prompt_tokens', 'prompt_img_ref', 'prompt_mask', 'bank_images', 'bank_mask')}
  # "Generated" = the ground-truth chain x_0 .. x_N itself: the final step must score exactly 1.
  res = instrlib.normalized_scores(bundle['score_fn'], c['frames'], c['frames'][:, -1], prompt)
  assert res['ratio'].shape == (8, N + 1)
  np.testing.assert_allclose(res['mean'][-1], 1.0, atol=1e-5)
  assert res['mean'][0] < res['mean'][-1] - 0.2
  np.testing.assert_allclose(res['ratio_of_means'][-1], 1.0, atol=1e-5)
  assert res['ratio_of_means'][0] < res['ratio_of_means'][-1] - 0.2


def test_ratio_of_mean_scores_is_robust_to_a_final_image_scored_near_zero():
  # Episode 1 has one step, and its final image scores 0.002: its own ratio at step 1 is 100.
  score = np.array([[0.2, 0.5], [0.2, np.nan]])
  gt = np.array([0.5, 0.002])
  np.testing.assert_allclose(instrlib.ratio_of_mean_scores(score, gt), [0.4 / 0.502, 1.0])
  assert np.nanmean(score / gt[:, None], 0)[0] > 50     # what a mean of ratios would plot
  assert np.isnan(instrlib.ratio_of_mean_scores(np.full((2, 1), np.nan), gt)).all()


def test_params_checksum_is_order_independent_and_sensitive():
  a = {'b': {'w': np.ones((2, 2), np.float32)}, 'a': np.zeros(3, np.float32)}
  b = {'a': np.zeros(3, np.float32), 'b': {'w': np.ones((2, 2), np.float32)}}
  assert val.params_checksum(a) == val.params_checksum(b)
  b['b']['w'] = b['b']['w'].astype(np.float64)
  assert val.params_checksum(a) != val.params_checksum(b)


def test_inception_loader_refuses_missing_file_and_never_downloads(tmp_path):
  with pytest.raises(FileNotFoundError, match='Nothing is downloaded'):
    featlib.load_inception_npz(str(tmp_path / 'absent.npz'))
  np.savez(tmp_path / 'wrong.npz', x=np.zeros(2))
  with pytest.raises(ValueError, match='Inception'):
    featlib.load_inception_npz(str(tmp_path / 'wrong.npz'))


def _records(method, chains, noise=0, seed=0):
  e = chains['frames'].shape[0]
  rng = np.random.default_rng(seed)
  sub = chains['frames'][:, 1:].astype(np.int32)
  if noise:
    sub = np.clip(sub + rng.normal(0, noise, sub.shape), 0, 255)
  return {
      'episode_index': np.arange(e, dtype=np.int32),
      **{k: chains[k] for k in ('prompt_tokens', 'prompt_img_ref', 'prompt_mask', 'bank_images', 'bank_mask',
                                 'shape', 'texture', 'obj_pos')},
      'observations': chains['frames'], 'subgoals': sub.astype(np.uint8),
      'actions': np.zeros((e, N, 6), np.float32), 'valid': np.ones((e, N), bool),
      'clipped': np.zeros((e, N), bool), 'refused': np.zeros((e, N), bool),
      'reach_error': np.full((e, N), np.nan, np.float32), 'success': np.ones((e,), bool),
      'failure': np.zeros((e,), np.int32), 'steps': np.full((e,), N, np.int32), 'active': chains['active'],
  }


def _eval_json(method, level, overall):
  fam = {f: dict(mean=overall, std=0.05, episodes=12, successes=6, wilson_low=0.2, wilson_high=0.8,
                 clipped_fraction=0.0, reach_error=None) for f in ('rearrange', 'reasoning', 'constraints', 'overall')}
  return dict(method=method, level=level, views=['top', 'front'], eval_seeds=[0, 1, 2], tasks=['rearrange'],
              models={'planner': {'params': 1000, 'step': 10, 'source': 'runs/x'}}, summary={'families': fam, 'tasks': {}},
              command='synthetic', git_commit='none')


def test_report_renders_tables_and_figures_from_saved_records(frozen, tmp_path):
  from cotdiff_jax.eval import records
  from experiments import report
  out, summary, _ = frozen
  chains = synthetic_chains(6, seed=77)
  rec_dir, eval_dir = tmp_path / 'records', tmp_path / 'evals'
  eval_dir.mkdir()
  for method, noise in (('oracle_subgoal', 0), ('cotdiff', 30)):
    for level in ('L1', 'L2'):
      meta = dict(method=method, task='rearrange', level=level, split='eval', seed=0)
      records.save_records(str(rec_dir), records.record_name(method, 'rearrange', level, 0),
                           _records(method, chains, noise), meta)
    for level, v in (('L1', 0.5), ('L2', 0.4)):
      with open(eval_dir / f'{method}_{level}.json', 'w') as f:
        json.dump(_eval_json(method, level, v), f)
  md = str(tmp_path / 'results.md')
  rc = report.main(['--evals', str(eval_dir), '--records', str(rec_dir), '--metric_nets', out,
                    '--out', md, '--fig_dir', str(tmp_path / 'img')])
  assert rc == 0
  text = open(md).read()
  assert 'CoTDiffusion (paper) | - | - | 59.0 | 51.7 | 83.1 | 64.6' in text
  assert 'VIMA (paper) | - | - | 43.1 | 38.2 | 67.2 | 49.5' in text
  assert featlib.FEATURE_NAME in text and instrlib.CONTRASTIVE_NAME in text
  assert summary['nets']['features']['sha256'][:16] in text
  assert '| cotdiff | rearrange |' in text and '50.0 ± 5.0' in text and 'planner: 10' in text
  assert '| cotdiff | rearrange | L1 |' in text and '| cotdiff | rearrange | L2 |' in text  # levels not pooled
  assert '| cotdiff L2 | ' in text
  # The oracle's own keyframes as the reference: its last keyframe is the final goal image, so its
  # instruction-following ratio there is exactly 1, and the probe's score of it is a number, not n/a.
  ref = [l for l in text.splitlines() if l.startswith(f'| {report.GT_ROW} |')]
  assert len(ref) == 3 and ref[-1].endswith(f'1.000 (n={chains["frames"].shape[0]}) |')
  assert ref[0].startswith(f'| {report.GT_ROW} | rearrange | L1 | - | - | - | ') and 'n/a' not in ref[0]
  for fig in ('fig4_chains_cotdiff.png', 'fig5_instruction_following.png', 'fig6_generalization.png'):
    with open(tmp_path / 'img' / fig, 'rb') as f:
      assert f.read(8) == b'\x89PNG\r\n\x1a\n'


def test_report_with_a_net_that_did_not_pass_gives_the_other_metrics_and_names_it(frozen, tmp_path):
  import shutil
  from cotdiff_jax.eval import records
  from experiments import report
  out, summary, _ = frozen
  part = str(tmp_path / 'nets')
  shutil.copytree(out, part)
  with open(os.path.join(part, 'probe.json')) as f:
    meta = json.load(f)
  meta['validation']['passed'] = False          # as train_metric_nets writes a probe that failed
  with open(os.path.join(part, 'probe.json'), 'w') as f:
    json.dump(meta, f)
  with pytest.raises(ValueError):
    val.load_metric_nets(part)                  # evaluation's reach error needs all three: strict
  bundle = val.load_metric_nets(part, partial=True)
  assert bundle['decode_fn'] is None and bundle['feature_fn'] is not None and bundle['score_fn'] is not None
  assert set(bundle['unavailable']) == {'probe'}
  chains = synthetic_chains(6, seed=77)
  rec_dir = tmp_path / 'records'
  for method, noise in (('oracle_subgoal', 0), ('cotdiff', 30)):
    meta = dict(method=method, task='rearrange', level='L1', split='eval', seed=0)
    records.save_records(str(rec_dir), records.record_name(method, 'rearrange', 'L1', 0),
                         _records(method, chains, noise), meta)
  md = str(tmp_path / 'results.md')
  (tmp_path / 'no_evals').mkdir()
  assert report.main(['--evals', str(tmp_path / 'no_evals'), '--records', str(rec_dir), '--metric_nets', part,
                      '--out', md, '--fig_dir', str(tmp_path / 'img')]) == 0
  text = open(md).read()
  row = [l for l in text.splitlines() if l.startswith('| cotdiff | rearrange | L1 |')]
  assert len(row) == 1 and row[0].endswith('| n/a (no validated probe) | n/a |') and 'n/a (no validated feature' not in row[0]
  assert not any(l.startswith(f'| {report.GT_ROW} | rearrange |') for l in text.splitlines())   # no probe row
  assert '**not used** (so no state-grounded score and reach error)' in text
  assert summary['nets']['contrastive']['sha256'][:16] in text and summary['nets']['probe']['sha256'][:16] not in text
  assert '## Instruction following per generation step (Fig. 5)' in text
  with pytest.raises(ValueError, match='no metric net'):
    val.load_metric_nets(str(tmp_path / 'img'), partial=True)


def test_saved_rollout_keyframes_are_reused_only_under_the_same_key(tmp_path):
  from experiments import train_metric_nets as tmn
  chains = synthetic_chains(6, seed=3)
  table = featlib.keyframe_table(chains, with_bank=False)
  pairs = instrlib.episode_pairs_from_chain(chains)
  env_cfg = {'views': ['top', 'front'], 'height': H, 'width': W}
  key = tmn.data_key(('rearrange', 'same_shape'), 6, 7, None, None)
  path = tmn.data_cache_path(str(tmp_path), key)
  assert tmn.load_data_cache(path, key) is None          # nothing saved yet
  tmn.save_data_cache(path, key, table, pairs, env_cfg)
  got_table, got_pairs, got_cfg = tmn.load_data_cache(path, key)
  assert got_cfg == env_cfg and set(got_table) == set(table) and set(got_pairs) == set(pairs)
  for k in table:
    np.testing.assert_array_equal(got_table[k], table[k])
    assert got_table[k].dtype == table[k].dtype
  for k in pairs:
    np.testing.assert_array_equal(got_pairs[k], pairs[k])
  other = tmn.data_key(('rearrange', 'same_shape'), 6, 8, None, None)   # another seed stream
  assert tmn.data_cache_path(str(tmp_path), other) != path
  assert tmn.load_data_cache(path, other) is None         # a file under another key is never taken
  assert os.listdir(tmp_path) == [os.path.basename(path)]  # no temporary left behind


def test_state_grounded_score_counts_only_steps_taken_from_the_oracle_runs_state(frozen):
  from experiments import report
  out, _, _ = frozen
  nets = val.load_metric_nets(out, partial=True)
  chains = synthetic_chains(6, seed=77)
  gt = _records('oracle_subgoal', chains)
  same = _records('cotdiff', chains)                    # the oracle's own subgoals from its own states
  off = _records('cotdiff', chains)
  off['obj_pos'] = off['obj_pos'].copy()
  off['obj_pos'][:3, 1:, 0, 0] += 0.2                   # episodes 0-2 leave the oracle's path after step 0
  assert report.on_oracle_path(same, gt).all()
  path = report.on_oracle_path(off, gt)
  assert path[:3, 0].all() and not path[:3, 1:].any() and path[3:].all()
  inactive = dict(off, active=off['active'].copy())
  inactive['active'][:3, 0] = False                     # a slot not in use cannot leave the path
  assert report.on_oracle_path(inactive, gt).all()
  for arrays, n in ((same, 6 * N), (off, 6 * N - 3 * (N - 1))):
    recs = {('oracle_subgoal', 'rearrange', 'L1', 0): (gt, {}), ('cotdiff', 'rearrange', 'L1', 0): (arrays, {})}
    rows, _ = report.image_metrics(recs, nets)
    row, = [r for r in rows if r['method'] == 'cotdiff']
    ref, = [r for r in rows if r['method'] == report.GT_ROW]
    assert row['grounded_n'] == n and ref['grounded_n'] == 6 * N   # the reference row keeps every step
    # Objects placed counts every valid object of the same subgoals: at least one per subgoal.
    assert row['objects_n'] >= row['grounded_n'] and 0.0 <= row['objects'] <= 1.0
    if row['grounded'] == 1.0:
      assert row['objects'] == 1.0
