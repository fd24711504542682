"""Schedules, forward process, samplers and guidance (pure math: no networks, fast)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cotdiff_jax.diffusion import guidance, samplers, schedules as sch


def test_linear_schedule_closed_form():
  s = sch.linear_schedule(1000)
  betas = np.linspace(1e-4, 0.02, 1000)
  np.testing.assert_allclose(s.betas, betas, rtol=1e-6)
  np.testing.assert_allclose(s.alphas_cumprod, np.cumprod(1 - betas), rtol=1e-5)
  # Fewer steps keep the same overall noise range.
  s100 = sch.linear_schedule(100)
  np.testing.assert_allclose(np.asarray(s100.betas)[[0, -1]], [1e-3, 0.2], rtol=1e-6)


def test_cosine_schedule_closed_form():
  T, s = 200, 0.008
  sc = sch.cosine_schedule(T)
  f = lambda t: math.cos((t / T + s) / (1 + s) * math.pi / 2) ** 2
  want = np.array([f(t + 1) / f(0) for t in range(T)])
  clipped = np.asarray(sc.betas) >= 0.999 - 1e-6
  assert clipped.sum() <= 1 and not clipped[:-1].any()  # only the last beta may hit the cap
  np.testing.assert_allclose(np.asarray(sc.alphas_cumprod)[~clipped], want[~clipped], rtol=1e-5, atol=1e-7)
  assert np.all(np.diff(np.asarray(sc.alphas_cumprod)) < 0)


def test_q_sample_statistics():
  sc = sch.cosine_schedule(100)
  n = 20000
  x0 = jnp.full((n, 1), 0.7)
  t = jnp.full((n,), 40, jnp.int32)
  eps = jax.random.normal(jax.random.PRNGKey(0), (n, 1))
  xt = sch.q_sample(sc, x0, t, eps)
  a = float(sc.alphas_cumprod[40])
  assert abs(float(xt.mean()) - math.sqrt(a) * 0.7) < 4 * math.sqrt(1 - a) / math.sqrt(n)
  assert abs(float(xt.std()) - math.sqrt(1 - a)) < 0.02


@pytest.mark.parametrize('prediction', ['eps', 'v', 'x0'])
def test_prediction_round_trip(prediction):
  sc = sch.linear_schedule(50)
  k1, k2 = jax.random.split(jax.random.PRNGKey(1))
  x0 = jax.random.uniform(k1, (4, 3), minval=-1, maxval=1)
  eps = jax.random.normal(k2, (4, 3))
  t = jnp.array([0, 10, 30, 49])
  xt = sch.q_sample(sc, x0, t, eps)
  x0h, epsh = sch.to_x0_eps(sc, xt, t, sch.target(sc, x0, t, eps, prediction), prediction)
  np.testing.assert_allclose(x0h, x0, atol=2e-4)
  np.testing.assert_allclose(epsh, eps, atol=2e-4)


def _oracle(sc, x0, prediction):
  """A denoiser that knows x0: returns the exact noise (or v) of its input."""
  def fn(x_t, t):
    eps = sch.eps_from_x0(sc, x_t, t, x0)
    return sch.target(sc, x0, t, eps, prediction)
  return fn


@pytest.mark.parametrize('prediction', ['eps', 'v', 'x0'])
def test_ddim_recovers_x0_with_true_noise(prediction):
  sc = sch.cosine_schedule(100)
  x0 = jax.random.uniform(jax.random.PRNGKey(2), (3, 2, 4, 8, 3), minval=-1, maxval=1)
  x_T = jax.random.normal(jax.random.PRNGKey(3), x0.shape)
  run = jax.jit(lambda k: samplers.ddim_sample(_oracle(sc, x0, prediction), sc, x_T, k, 10, 0.0, prediction))
  out = run(jax.random.PRNGKey(4))
  np.testing.assert_allclose(out, x0, atol=1e-5)


def test_ddim_eta_and_ddpm_use_keys_and_end_at_x0():
  sc = sch.linear_schedule(50)
  x0 = jnp.linspace(-0.9, 0.9, 24).reshape(2, 12)
  x_T = jax.random.normal(jax.random.PRNGKey(5), x0.shape)
  oracle = _oracle(sc, x0, 'eps')
  final_a = samplers.ddim_sample(oracle, sc, x_T, jax.random.PRNGKey(6), 8, 1.0)
  np.testing.assert_allclose(final_a, x0, atol=1e-5)
  # A model that ignores x_t: different keys give different trajectories when eta > 0.
  mean_model = lambda x, t: jnp.zeros_like(x)
  a = samplers.ddim_sample(mean_model, sc, x_T, jax.random.PRNGKey(7), 8, 1.0, return_x0s=True)[1]
  b = samplers.ddim_sample(mean_model, sc, x_T, jax.random.PRNGKey(8), 8, 1.0, return_x0s=True)[1]
  assert float(jnp.abs(a[-1] - b[-1]).max()) > 1e-3
  np.testing.assert_allclose(samplers.ddpm_sample(oracle, sc, x_T, jax.random.PRNGKey(9)), x0, atol=1e-5)


def test_x0_clipping_happens_in_pixel_space():
  sc = sch.linear_schedule(50)
  x_T = jnp.full((1, 4), 3.0)
  far = lambda x, t: jnp.full_like(x, -30.0)  # eps that implies |x0| >> 1
  out = samplers.ddim_sample(far, sc, x_T, jax.random.PRNGKey(0), 5, 0.0, clip=True)
  assert float(jnp.abs(out).max()) <= 1.0 + 1e-6
  raw = samplers.ddim_sample(far, sc, x_T, jax.random.PRNGKey(0), 5, 0.0, clip=False)
  assert float(jnp.abs(raw).max()) > 1.5


def test_timesteps():
  ts, prev = samplers.timesteps(100, 10)
  assert ts[0] == 99 and ts[-1] == 0 and prev[-1] == -1
  assert np.all(np.diff(ts) < 0) and np.array_equal(prev[:-1], ts[1:])
  with pytest.raises(ValueError):
    samplers.timesteps(10, 11)


def _linear_model(x, t, drop):
  """Output depends on which conditions are dropped, so guidance arithmetic is visible."""
  code = drop.astype(jnp.float32) @ jnp.array([0.25, 0.5, 1.0])
  return x + code.reshape((-1,) + (1,) * (x.ndim - 1))


def test_guidance_weight_one_is_conditional_and_formula():
  x = jax.random.normal(jax.random.PRNGKey(0), (3, 5))
  t = jnp.zeros((3,), jnp.int32)
  pats = guidance.drop_patterns([('frame', 'align', 'prompt'), ('align', 'prompt'), ()])
  cond = _linear_model(x, t, jnp.zeros((3, 3), bool))
  np.testing.assert_allclose(guidance.guided(_linear_model, pats, [1.0, 1.0])(x, t), cond, atol=1e-5)
  # e0 = x + 1.75, e1 = x + 1.5, e2 = x: out = e0 + 2 (e1 - e0) + 3 (e2 - e1) = x + 1.75 - 0.5 - 4.5.
  out = guidance.guided(_linear_model, pats, [2.0, 3.0])(x, t)
  np.testing.assert_allclose(out, x + 1.75 - 0.5 - 4.5, atol=1e-5)
  one_way = guidance.drop_patterns([('align', 'prompt'), ()])
  np.testing.assert_allclose(guidance.guided(_linear_model, one_way, [1.0])(x, t), cond, atol=1e-5)
  with pytest.raises(ValueError):
    guidance.drop_patterns([(), ('align',)])


def test_sample_cond_drop_rates():
  drop = guidance.sample_cond_drop(jax.random.PRNGKey(0), 20000, {'frame': 0.0, 'align': 0.3, 'all': 0.1})
  rate = np.asarray(drop).mean(0)
  assert abs(rate[0] - 0.1) < 0.015 and abs(rate[1] - (1 - 0.7 * 0.9)) < 0.015 and abs(rate[2] - 0.1) < 0.015


def test_residual_target_round_trip_and_zero_where_nothing_moves():
  from cotdiff_jax.diffusion import targets
  rng = np.random.default_rng(0)
  cur = rng.integers(0, 256, (2, 1, 4, 6, 3), dtype=np.uint8)
  nxt = cur.copy()
  nxt[:, :, 1:3, 2:4] = rng.integers(0, 256, (2, 1, 2, 2, 3), dtype=np.uint8)  # one "object" moved
  sig = np.asarray(targets.encode(nxt, cur, True))
  assert sig.min() >= -1.0 and sig.max() <= 1.0
  moved = np.zeros(cur.shape, bool)
  moved[:, :, 1:3, 2:4] = True
  assert np.all(sig[~moved] == 0.0) and np.abs(sig[moved]).max() > 0.0
  back = np.asarray(targets.decode(jnp.asarray(sig), cur, True))
  np.testing.assert_allclose(back, nxt / 127.5 - 1.0, atol=1e-6)
  # decode keeps the image range whatever the sampler produced; the frame mode is the identity
  assert np.abs(np.asarray(targets.decode(jnp.full(cur.shape, 0.9), cur, True))).max() <= 1.0
  np.testing.assert_array_equal(np.asarray(targets.encode(nxt, cur, False)), nxt / np.float32(127.5) - 1.0)
  assert targets.is_residual({'residual': True}) and not targets.is_residual({})


def test_residual_planner_with_an_oracle_denoiser_returns_the_true_next_frame():
  """The sampler on the residual signal plus decode: an exact predictor of r gives x_{i+1} back."""
  from cotdiff_jax.diffusion import targets
  sc = sch.cosine_schedule(100)
  rng = np.random.default_rng(1)
  cur = jnp.asarray(rng.integers(0, 256, (2, 1, 8, 8, 3), dtype=np.uint8))
  nxt = cur.at[:, :, :3].set(200)
  r = targets.encode(nxt, cur, True)
  out = samplers.ddim_sample(_oracle(sc, r, 'v'), sc, jax.random.normal(jax.random.PRNGKey(0), r.shape),
                             jax.random.PRNGKey(1), 10, 0.0, 'v')
  np.testing.assert_allclose(np.asarray(targets.decode(out, cur, True)), np.asarray(nxt) / 127.5 - 1.0,
                             atol=1e-3)


def test_residual_needs_frame_concat():
  from experiments.configs import model as model_configs
  cfg = model_configs.model_config('tiny')
  cfg.unet.frame_concat = False
  with pytest.raises(ValueError, match='diffusion.residual'):
    model_configs.validate_model_config(cfg)
  cfg.diffusion.residual = False
  model_configs.validate_model_config(cfg)


def test_weighted_mse_weighs_pixels_and_ignores_scale():
  from cotdiff_jax.diffusion import losses
  key = jax.random.PRNGKey(0)
  pred = jax.random.normal(key, (2, 2, 4, 8, 3))
  target = jnp.zeros_like(pred)
  plain = losses.weighted_mse(pred, target)
  np.testing.assert_allclose(plain, jnp.mean(pred ** 2), rtol=1e-6)
  np.testing.assert_allclose(losses.weighted_mse(pred, target, 3.0 * jnp.ones((2, 2, 4, 8))), plain, rtol=1e-6)
  # Weight only on one pixel: the loss is that pixel's error alone.
  only = jnp.zeros((2, 2, 4, 8)).at[1, 0, 2, 5].set(1.0)
  np.testing.assert_allclose(losses.weighted_mse(pred, target, only), jnp.mean(pred[1, 0, 2, 5] ** 2), rtol=1e-6)
  # 1 + lambda on a changed pixel pulls the loss towards that pixel's error.
  w = 1.0 + 50.0 * only
  got = float(losses.weighted_mse(pred, target, w))
  lo, hi = sorted([float(plain), float(jnp.mean(pred[1, 0, 2, 5] ** 2))])
  assert lo < got < hi
