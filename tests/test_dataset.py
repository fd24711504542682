import json
import os

import numpy as np
import pytest

from envs import dataset
from envs.tabletop import config as envcfg


def _batch(n, seed=0):
  rng = np.random.default_rng(seed)
  return {
      'frames': rng.integers(0, 255, (n, 3, 2, 8, 16, 3), dtype=np.uint8),
      'actions': rng.normal(size=(n, 2, 6)).astype(np.float32),
      'success': rng.random(n) > 0.5,
  }


def _writer(tmp_path, episodes=5, shard=2, cfg=None):
  cfg = cfg or envcfg.env_config('rearrange')
  return dataset.Writer(str(tmp_path), dataset.make_meta(cfg, 'train', 0, episodes, shard)), cfg


def test_round_trip(tmp_path):
  w, cfg = _writer(tmp_path)
  parts = [_batch(2, 0), _batch(2, 1), _batch(1, 2)]
  for i, p in enumerate(parts):
    w.write_shard(i, p)
  meta, arrays = dataset.load(str(tmp_path), expect_env_config=cfg)
  assert meta['episodes'] == 5
  for k in parts[0]:
    np.testing.assert_array_equal(arrays[k], np.concatenate([p[k] for p in parts]))
    assert arrays[k].dtype == parts[0][k].dtype


def test_resume_skips_done_shards_and_refuses_other_requests(tmp_path):
  w, cfg = _writer(tmp_path)
  w.write_shard(0, _batch(2))
  w2, _ = _writer(tmp_path)
  assert w2.done_shards() == [0]
  with pytest.raises(dataset.DatasetError, match='episodes'):
    _writer(tmp_path, episodes=7)
  other = envcfg.env_config('rearrange')
  other.height = 32
  with pytest.raises(dataset.DatasetError, match='env_hash'):
    _writer(tmp_path, cfg=other)
  # Other package versions give other physics: no shards of two versions in one dataset.
  assert w.meta['software']['mujoco'] and w.meta['software']['jax']
  elsewhere = dict(dataset.make_meta(cfg, 'train', 0, 5, 2))
  elsewhere['software'] = dict(elsewhere['software'], mujoco='0.0.1')
  with pytest.raises(dataset.DatasetError, match="software.*'0.0.1'"):
    dataset.Writer(str(tmp_path), elsewhere)


def test_reader_refuses_env_config_mismatch_naming_field(tmp_path):
  w, cfg = _writer(tmp_path, episodes=2)
  w.write_shard(0, _batch(2))
  other = envcfg.env_config('rearrange')
  other.width = 64
  with pytest.raises(dataset.DatasetError, match='width'):
    dataset.load(str(tmp_path), expect_env_config=other)


def test_reader_validates_version_dtype_and_shape(tmp_path):
  w, cfg = _writer(tmp_path, episodes=2)
  w.write_shard(0, _batch(2))
  bad = _batch(2)
  bad['actions'] = bad['actions'].astype(np.float64)
  np.savez_compressed(os.path.join(tmp_path, dataset.shard_name(0)), **bad)
  with pytest.raises(dataset.DatasetError, match=r"shard_00000.npz: field 'actions' has dtype float64"):
    dataset.load(str(tmp_path))
  bad = _batch(2)
  bad['frames'] = bad['frames'][:, :2]
  np.savez_compressed(os.path.join(tmp_path, dataset.shard_name(0)), **bad)
  with pytest.raises(dataset.DatasetError, match="field 'frames' has per-episode shape"):
    dataset.load(str(tmp_path))
  meta_path = os.path.join(tmp_path, dataset.META)
  meta = json.load(open(meta_path))
  meta['format_version'] = 99
  json.dump(meta, open(meta_path, 'w'))
  with pytest.raises(dataset.DatasetError, match='format_version'):
    dataset.load(str(tmp_path))


def test_missing_shard_is_reported(tmp_path):
  w, cfg = _writer(tmp_path, episodes=4)
  w.write_shard(0, _batch(2))
  with pytest.raises(dataset.DatasetError, match='shard_00001.npz missing'):
    dataset.load(str(tmp_path))


def test_shard_written_atomically_leaves_no_partial_file(tmp_path):
  w, cfg = _writer(tmp_path, episodes=2)

  class Boom:
    def __array__(self, *a, **k):
      raise RuntimeError('interrupted')

  with pytest.raises(RuntimeError):
    w.write_shard(0, {'frames': Boom()})
  assert not os.path.exists(os.path.join(tmp_path, dataset.shard_name(0)))
  assert not [f for f in os.listdir(tmp_path) if f.startswith('.tmp_')]
