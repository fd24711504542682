import json
import os
import subprocess
import sys
import textwrap

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cotdiff_jax.train import checkpoint, guard, optim
from cotdiff_jax.train import logging as tlog
from cotdiff_jax.train import state as st


class ToyMLP(nn.Module):
  @nn.compact
  def __call__(self, x):
    x = nn.gelu(nn.Dense(16, name='hidden')(x))
    return nn.Dense(1, name='out')(x)


MODEL = ToyMLP()


def toy_loss(params, batch, rng):
  """MSE with input noise drawn from the step's key (so resume must reproduce the rng too).

  batch['z'] = 0 makes the loss finite but its gradient NaN (0 * d sqrt(u)/du at u = 0)."""
  x = batch['x'] + 0.01 * jax.random.normal(rng, batch['x'].shape)
  pred = MODEL.apply({'params': params}, x.astype(jax.tree.leaves(params)[0].dtype))
  mse = jnp.mean((pred[:, 0].astype(jnp.float32) - batch['y']) ** 2)
  w = params['out']['kernel'].astype(jnp.float32)
  trap = 0.0 * jnp.sqrt(batch['z'] * (jnp.sum(w ** 2) + 1.0))
  return mse + trap, {'mse': mse}


def toy_batch(n=8, seed=0):
  r = np.random.default_rng(seed)
  x = r.normal(size=(n, 4)).astype(np.float32)
  return {'x': x, 'y': np.sin(x.sum(1)).astype(np.float32), 'z': np.float32(1.0)}


def toy_cfg(**kw):
  c = optim.optim_config()
  c.lr, c.warmup_steps, c.total_steps = 1e-2, 2, 50
  c.update(kw)
  return c


def fresh(cfg=None, seed=0, trainable=None):
  cfg = cfg or toy_cfg()
  tx = optim.make_optimizer(cfg, trainable)
  params = MODEL.init(jax.random.key(seed), jnp.zeros((1, 4)))['params']
  return st.make_train_state(params, tx, rng=seed), tx


def host(tree):
  return jax.tree.map(np.asarray, jax.device_get(tree))


def assert_trees_close(a, b, atol=0.0):
  for x, y in zip(jax.tree.leaves(host(a)), jax.tree.leaves(host(b)), strict=True):
    np.testing.assert_allclose(x, y, rtol=0, atol=atol)


def _batch(b):
  # z is a scalar switch, not a per-example field: give it the batch axis the sharding needs.
  return dict(b, z=np.full(b['x'].shape[0], b['z'], np.float32))


def batched_toy_loss(params, batch, rng):
  return toy_loss(params, dict(batch, z=batch['z'][0]), rng)


@pytest.fixture(scope='module')
def setup():
  state, tx = fresh()
  update = st.make_update_fn(toy_loss, tx, ema_decay=0.9, schedule=optim.make_schedule(toy_cfg()))
  return tx, update


def test_update_lowers_loss_and_reports_metrics(setup):
  _, update = setup
  state, _ = fresh()
  batch = toy_batch()
  losses = []
  for _ in range(25):
    state, m = update(state, batch)
    guard.check_finite(m, state.step)
    losses.append(float(m['loss']))
  assert losses[-1] < 0.5 * losses[0]
  assert int(state.step) == 25
  assert {'loss', 'mse', 'grad_norm', 'all_finite', 'loss_finite', 'grads_finite', 'lr'} <= set(m)
  assert bool(m['all_finite']) and float(m['grad_norm']) > 0
  # EMA trails the parameters: different from both the init and the current params.
  init, _ = fresh()
  e, p, p0 = (host(t)['out']['kernel'] for t in (state.ema_params, state.params, init.params))
  assert not np.allclose(e, p) and not np.allclose(e, p0)


def test_ema_warms_up_instead_of_keeping_the_random_init():
  """EMA step by step against a plain numpy reference with decay min(d, (1 + t) / (10 + t)).

  A fixed decay of 0.9999 would leave 0.9999^40 = 99.6% of the init after 40 steps."""
  state, tx = fresh()
  update = st.make_update_fn(toy_loss, tx, ema_decay=0.9999)
  ema = host(state.params)['out']['kernel'].astype(np.float64)
  for t in range(40):
    state, _ = update(state, toy_batch(seed=t))
    d = min(0.9999, (1 + t) / (10 + t))
    ema = d * ema + (1 - d) * host(state.params)['out']['kernel']
  np.testing.assert_allclose(host(state.ema_params)['out']['kernel'], ema, rtol=1e-5, atol=1e-6)
  init, _ = fresh()
  p0, p = host(init.params)['out']['kernel'], host(state.params)['out']['kernel']
  e = host(state.ema_params)['out']['kernel']
  assert np.abs(e - p).max() < 0.5 * np.abs(p0 - p).max()   # nearer the trained weights than the init


def test_resume_equals_uninterrupted_run_and_metadata_round_trip(setup, tmp_path):
  _, update = setup
  batches = [toy_batch(seed=i) for i in range(6)]
  straight, _ = fresh()
  for b in batches:
    straight, _ = update(straight, b)

  meta = checkpoint.make_meta('toy_stage', {'width': 16}, env_config={'task': 'rearrange', 'h': 64},
                              command='python -m toy', note='x')
  mgr = checkpoint.open_manager(str(tmp_path / 'ckpt'), keep=2, every=100)
  s, _ = fresh()
  for b in batches[:3]:
    s, _ = update(s, b)
  assert checkpoint.save(mgr, int(s.step), s, meta, force=True)
  saved_ema = host(s.ema_params)
  del s, mgr                                    # the "interrupted process" ends here

  mgr = checkpoint.open_manager(str(tmp_path / 'ckpt'), keep=2, every=100)
  template, _ = fresh(seed=123)                 # different init: everything must come from disk
  resumed, rmeta = checkpoint.restore_latest(mgr, template)
  assert int(resumed.step) == 3
  for b in batches[3:]:
    resumed, _ = update(resumed, b)
  assert_trees_close(resumed.params, straight.params, atol=1e-6)
  assert_trees_close(resumed.ema_params, straight.ema_params, atol=1e-6)
  assert_trees_close(resumed.opt_state, straight.opt_state, atol=1e-6)

  assert rmeta['stage'] == 'toy_stage' and rmeta['step'] == 3 and rmeta['note'] == 'x'
  assert rmeta['model_config'] == {'width': 16} and rmeta['command'] == 'python -m toy'
  assert rmeta['env_config_hash'] == checkpoint.env_hash_of_dict({'task': 'rearrange', 'h': 64})
  assert 'git_commit' in rmeta
  ema, lmeta = checkpoint.load_params(str(tmp_path / 'ckpt'), which='ema')
  assert lmeta == rmeta
  assert_trees_close(ema, saved_ema)
  assert isinstance(jax.tree.leaves(ema)[0], np.ndarray)
  assert checkpoint.restore_latest(checkpoint.open_manager(str(tmp_path / 'empty')), template) is None


def test_manager_keeps_n_and_saves_every_k(setup, tmp_path):
  state, _ = fresh()
  mgr = checkpoint.open_manager(str(tmp_path / 'c'), keep=2, every=2)
  written = [checkpoint.save(mgr, i, state, {'stage': 't'}) for i in range(1, 6)]
  assert written == [False, True, False, True, False]
  assert checkpoint.save(mgr, 5, state, {'stage': 't'}, force=True)
  assert sorted(mgr.all_steps()) == [4, 5]
  params, meta = checkpoint.load_params(str(tmp_path / 'c'), which='params', step=4)
  assert meta['step'] == 4
  assert_trees_close(params, state.params)
  with pytest.raises(ValueError, match='which'):
    checkpoint.load_params(str(tmp_path / 'c'), which='adam')


@pytest.mark.parametrize('poison, culprit', [('loss', 'loss and gradients'), ('grads', 'gradients')])
def test_nan_guard_stops_without_applying_or_saving(setup, tmp_path, poison, culprit):
  _, update = setup
  mgr = checkpoint.open_manager(str(tmp_path / 'c'), keep=3, every=1)
  state, _ = fresh()
  for _ in range(2):
    state, m = update(state, toy_batch())
    guard.check_finite(m, state.step - 1)
    checkpoint.save(mgr, int(state.step), state, {'stage': 't'})
  good = host(state)
  bad = toy_batch()
  if poison == 'loss':
    bad['x'][0, 0] = np.nan
  else:
    bad['z'] = np.float32(0.0)

  def train_step(s):
    step = int(s.step)
    s, m = update(s, bad)
    guard.check_finite(m, step)            # raises before the save below
    checkpoint.save(mgr, int(s.step), s, {'stage': 't'})
    return s

  with pytest.raises(FloatingPointError, match=f'non-finite {culprit} at step 2') as err:
    train_step(state)
  assert isinstance(err.value, guard.NonFiniteError)
  assert mgr.latest_step() == 2
  restored, _ = checkpoint.restore_latest(mgr, fresh()[0])
  assert_trees_close(restored, good)
  # The update itself refused to apply the step, so the state in hand is the last good one too.
  kept, m = update(restored, bad)
  assert not bool(m['all_finite']) and int(kept.step) == 2
  assert_trees_close(kept.params, good.params)
  assert_trees_close(kept.opt_state, good.opt_state)


def test_check_compatible_names_what_differs():
  a = checkpoint.make_meta('stage1', {'width': 32, 'depth': 2}, env_config={'task': 'rearrange'})
  b = checkpoint.make_meta('stage2', {'width': 64, 'depth': 2}, env_config={'task': 'rearrange'})
  checkpoint.check_compatible(a, b, ['env_config_hash', 'model_config.depth'])
  with pytest.raises(ValueError, match=r'model_config\.width: 32 != 64'):
    checkpoint.check_compatible(a, b, ['env_config_hash', 'model_config'])
  c = checkpoint.make_meta('stage2', {'width': 32}, env_config={'task': 'same_shape'})
  with pytest.raises(ValueError) as err:
    checkpoint.check_compatible(a, c, ['env_config', 'env_config_hash'])
  assert "env_config.task: 'rearrange' != 'same_shape'" in str(err.value)
  assert 'env_config_hash' in str(err.value)


def test_optimizer_config_validation_and_frozen_subtree():
  with pytest.raises(ValueError, match='total_steps'):
    optim.make_optimizer(toy_cfg(warmup_steps=60))
  with pytest.raises(ValueError, match='lr'):
    optim.validate_optim_config(toy_cfg(lr=0.0))
  frozen = lambda p: {'hidden': jax.tree.map(lambda _: False, p['hidden']),
                      'out': jax.tree.map(lambda _: True, p['out'])}
  state, tx = fresh(trainable=frozen)
  before = host(state.params)
  update = st.make_update_fn(toy_loss, tx, compute_dtype=jnp.bfloat16)
  for _ in range(3):
    state, m = update(state, toy_batch())
  after = host(state.params)
  assert_trees_close(after['hidden'], before['hidden'])
  assert not np.allclose(after['out']['kernel'], before['out']['kernel'])
  # bf16 compute keeps fp32 master parameters.
  assert all(x.dtype == np.float32 for x in jax.tree.leaves(after))
  assert bool(m['all_finite'])


def test_metrics_writer_jsonl_tensorboard_summary_and_resume_truncation(tmp_path, capsys):
  w = tlog.MetricsWriter(str(tmp_path), total_steps=3, desc='toy', progress=False)
  for step in (1, 2, 3):
    w.write(step, {'loss': jnp.float32(1.0 / step), 'all_finite': jnp.bool_(True)})
  line = w.close(checkpoint='/ckpt/toy')
  assert '/ckpt/toy' in line and 'toy' in line and '3 steps' in capsys.readouterr().out
  rows = [json.loads(l) for l in open(tmp_path / 'metrics.jsonl')]
  assert [r['step'] for r in rows] == [1, 2, 3] and rows[1]['loss'] == pytest.approx(0.5)
  assert 'steps_per_s' in rows[1]
  assert any(f.startswith('events.out.tfevents') for f in os.listdir(tmp_path))
  w = tlog.MetricsWriter(str(tmp_path), start_step=1, desc='toy', progress=False, tensorboard=False)
  w.write(2, {'loss': 0.4})
  w.close()
  assert [json.loads(l)['step'] for l in open(tmp_path / 'metrics.jsonl')] == [1, 2]


MULTI_DEVICE_SCRIPT = textwrap.dedent('''
  import sys, jax, numpy as np
  sys.path.insert(0, sys.argv[1])
  import test_train_infra as t
  from cotdiff_jax.train import sharding, state as st
  devs = jax.devices()
  assert len(devs) == 4, devs
  assert not sharding.maybe_initialize_distributed()
  results = {}
  for n in (1, 4):
    mesh = sharding.make_mesh(devs[:n])
    s, tx = t.fresh()
    s = sharding.replicate(s, mesh)
    update = st.make_update_fn(t.batched_toy_loss, tx, ema_decay=0.9, mesh=mesh)
    # Same global batch of 8 on both meshes (per device: 8 on one, 2 on four).
    assert sharding.global_batch_size(8 // n, mesh) == 8
    for i in range(4):
      batch = sharding.shard_batch(t._batch(t.toy_batch(n=8, seed=i)), mesh)
      assert len(batch['x'].sharding.device_set) == n
      s, m = update(s, batch)
    assert len(s.params['out']['kernel'].sharding.device_set) == n
    assert s.params['out']['kernel'].sharding.is_fully_replicated
    results[n] = t.host(s)
  t.assert_trees_close(results[1], results[4], atol=1e-5)
  try:
    sharding.shard_batch(t._batch(t.toy_batch(n=6)), sharding.make_mesh(devs))
  except ValueError as e:
    assert 'does not divide' in str(e), e
  else:
    raise AssertionError('indivisible batch accepted')
  print('MULTI_DEVICE_OK')
''')


def test_four_faked_devices_match_one_device():
  env = dict(os.environ, JAX_PLATFORMS='cpu', XLA_FLAGS='--xla_force_host_platform_device_count=4')
  out = subprocess.run([sys.executable, '-c', MULTI_DEVICE_SCRIPT, os.path.dirname(__file__)],
                       env=env, capture_output=True, text=True, timeout=300)
  assert 'MULTI_DEVICE_OK' in out.stdout, out.stdout[-2000:] + out.stderr[-4000:]


def test_debias_ema_recovers_the_average_of_the_trained_iterates():
  """experiments/diagnostics/debias_ema.py on a plain EMA started at p0: the init's d^T share is
  removed from trained leaves and frozen leaves are left alone."""
  from experiments.diagnostics.debias_ema import debias
  r = np.random.default_rng(0)
  d, steps = 0.99, 60
  p0 = {'w': r.normal(size=(3,)), 'frozen': r.normal(size=(2,))}
  e = dict(p0)
  iterates = [r.normal(size=(3,)) + 5.0 for _ in range(steps)]
  for p in iterates:
    e = {'w': d * e['w'] + (1 - d) * p, 'frozen': e['frozen']}
  weights = np.array([(1 - d) * d ** (steps - 1 - t) for t in range(steps)])
  want = (weights[:, None] * np.array(iterates)).sum(0) / weights.sum()
  got = debias(e, p0, {'w': True, 'frozen': False}, d, steps)
  np.testing.assert_allclose(got['w'], want, rtol=1e-5)
  np.testing.assert_allclose(got['frozen'], p0['frozen'], rtol=1e-6)
  with pytest.raises(ValueError, match='nothing to recover'):
    debias(e, p0, {'w': True, 'frozen': False}, 0.99999, 10)


def test_bench_profile_times_every_op_of_the_update_by_its_kind(tmp_path):
  """train.profile (bench_train --profile): every XLA op the trace times is an instruction of the compiled module, so
  each gets a kind and a scope from its HLO; a convolution and a matmul are found as such, and the
  kinds' shares of the busy time add up to one."""
  from cotdiff_jax.train import profile

  def loss(w, v, x):
    y = jax.lax.conv_general_dilated(x, w, (1, 1), 'SAME', dimension_numbers=('NHWC', 'HWIO', 'NHWC'))
    return (jax.nn.silu(y - y.mean(axis=(1, 2), keepdims=True)) @ v).sum()

  args = (jnp.ones((3, 3, 4, 8)), jnp.ones((8, 8)), jnp.ones((16, 16, 16, 4)))
  compiled = jax.jit(jax.grad(loss, argnums=(0, 1))).lower(*args).compile()

  class Update:   # the (state, batch) -> (state, metrics) call profile_update times
    def __call__(self, st, batch):
      return st, compiled(*args)

    def as_text(self):
      return compiled.as_text()

  _, prof = profile.profile_update(Update(), None, None, str(tmp_path))
  assert os.path.exists(prof['trace'])
  ops = profile.hlo_ops(compiled.as_text())
  timed = profile.trace_op_seconds(prof['trace'], ops)
  assert timed and set(timed) <= set(ops)
  assert {'convolution', 'matmul'} <= set(prof['by_kind'])
  assert all(prof['by_kind'][k]['s_per_step'] > 0 for k in ('convolution', 'matmul'))
  np.testing.assert_allclose(sum(v['share'] for v in prof['by_kind'].values()), 1.0, rtol=1e-9)
  assert prof['steps'] == profile.PROFILE_STEPS and prof['wall_s_per_step'] > 0


def test_bench_profile_reads_kernels_inside_cuda_graphs_as_their_hlo_ops(tmp_path):
  """On a GPU, XLA runs fusions inside command buffers (CUDA graphs): a kernel's hlo_op is then
  'command_buffer_N' and its name the fusion's, '.' written '_'. trace_op_seconds maps it back to the
  HLO instruction, keeps a library kernel under its own name, counts device kernels only (not the host
  thunks that launched them), and profile_summary gives each its kind and model scope."""
  import gzip
  from cotdiff_jax.train import profile
  hlo = textwrap.dedent('''\
      %fused_add (p0: f32[8]) -> f32[8] {
        %p0 = f32[8]{0} parameter(0)
        ROOT %add.1 = f32[8]{0} add(%p0, %p0)
      }
      ENTRY %main (a: f32[8]) -> f32[8] {
        %a = f32[8]{0} parameter(0)
        %loop_add_fusion.1 = f32[8]{0} fusion(%a), kind=kLoop, calls=%fused_add, metadata={op_name="jit(update)/jvp(Planner.denoise)/unet/mid_0/add"}
        ROOT %custom-call.3 = f32[8]{0} custom-call(%loop_add_fusion.1), custom_call_target="__cublas$gemm"
      }
      ''')
  ops = profile.hlo_ops(hlo)
  assert ops['loop_add_fusion.1'] == ('elementwise fusion', 'denoise/unet/mid_0')
  assert ops['custom-call.3'][0] == 'matmul'
  meta = [{'ph': 'M', 'name': 'process_name', 'pid': 1, 'args': {'name': '/device:GPU:0'}},
          {'ph': 'M', 'name': 'process_name', 'pid': 7, 'args': {'name': '/host:CPU'}}]
  kernel = lambda name, op, dur, pid=1: {'ph': 'X', 'pid': pid, 'name': name, 'dur': dur, 'args': {'hlo_op': op}}
  events = meta + [kernel('loop_add_fusion_1', 'command_buffer_4', 30.0),
                   kernel('loop_add_fusion_1', 'command_buffer_4', 10.0),
                   kernel('nvjet_sm90_tst_128x96', 'command_buffer_4', 20.0),
                   kernel('custom-call.3', 'custom-call.3', 40.0),
                   kernel('thunk', 'command_buffer_4', 500.0, pid=7)]
  path = tmp_path / 'trace.json.gz'
  with gzip.open(path, 'wt') as f:
    json.dump({'traceEvents': events}, f)
  sec = profile.trace_op_seconds(str(path), ops)
  assert sec.keys() == {'loop_add_fusion.1', 'kernel:nvjet_sm90_tst_128x96', 'custom-call.3'}
  np.testing.assert_allclose(sec['loop_add_fusion.1'], 40e-6)
  prof = profile.profile_summary(sec, ops, steps=2, wall_s=200e-6)
  np.testing.assert_allclose(prof['busy_fraction'], 0.5)
  np.testing.assert_allclose(prof['by_kind']['matmul']['s_per_step'], 30e-6)
  assert set(prof['by_scope']) == {'denoise/unet/mid_0', 'library kernel', 'other'}


def test_frozen_leaves_skip_their_backward_pass_and_the_new_state_is_unchanged():
  # trainable= puts frozen leaves behind stop_gradient: the trained leaves must move exactly as in the
  # update that computes every gradient, the frozen ones not at all, and the compiled update must do
  # fewer FLOPs (the backward pass into the frozen first layer is gone).
  mask = {'hidden': {'kernel': False, 'bias': False}, 'out': {'kernel': True, 'bias': True}}
  state, tx = fresh(trainable=mask)
  full = st.make_update_fn(toy_loss, tx, ema_decay=0.9, jit=False)
  skip = st.make_update_fn(toy_loss, tx, ema_decay=0.9, jit=False, trainable=mask)
  a, b = state, jax.tree.map(jnp.copy, state)
  for t in range(5):
    a, ma = jax.jit(full)(a, toy_batch(seed=t))
    b, mb = jax.jit(skip)(b, toy_batch(seed=t))
  assert_trees_close(a.params, b.params, atol=1e-6)
  assert_trees_close(b.params['hidden'], state.params['hidden'])
  assert not np.allclose(host(b.params['out']['kernel']), host(state.params['out']['kernel']))
  np.testing.assert_allclose(float(ma['loss']), float(mb['loss']), rtol=1e-6)

  def flops(fn):
    cost = jax.jit(fn).lower(state, toy_batch()).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return cost['flops']
  assert flops(skip) < flops(full)
