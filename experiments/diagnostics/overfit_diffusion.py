"""Overfit one fixed batch of 8 transitions with the tiny diffusion planner (fresh init, no stage 1), then
sample from those same transitions: does the sampler reproduce what the model was fitted to?

  python -m experiments.diagnostics.overfit_diffusion STEPS DATASET_DIR [residual|frame] [eps|v|x0]

The third argument picks what E denoises (cotdiff_jax/diffusion/targets.py; default residual).
Prints the training loss, the sampled subgoals' MSE to the truth (in [-1, 1] units) beside the MSE of
simply copying the current frame, and the one-step x0 estimate's MSE per noise level t (fixed noise).
Results: docs/training.md."""
import sys, time
import jax, jax.numpy as jnp, numpy as np
from cotdiff_jax import models as models_lib, planner
from cotdiff_jax.train import optim, source, stages, state as state_lib
from cotdiff_jax.diffusion import schedules as sch
from cotdiff_jax.diffusion import losses, targets
from cotdiff_jax.nn import layers
from experiments.configs import train as T

steps = int(sys.argv[1]); B = 8
c = T.get_config('tiny')
c.data.source = 'dataset'; c.data.dirs = (sys.argv[2],)
c.optim.lr = 1e-3; c.optim.warmup_steps = min(50, steps // 2); c.optim.total_steps = steps; c.steps = steps
c.diffusion.stage1_ckpt = ''
c.diffusion.residual = (sys.argv[3] if len(sys.argv) > 3 else 'residual') == 'residual'
if len(sys.argv) > 4:
  c.model.diffusion.prediction = sys.argv[4]
T.validate(c, 'diffusion')
models = models_lib.make_models(T.resolve(c))
params = stages.init_params(models, jax.random.key(0), 'diffusion')
src = source.make_source(c, B)
batch = src.batch(0)
loss_fn = stages.make_loss('diffusion', models, c)
tx = optim.make_optimizer(c.optim, stages.trainable_mask('diffusion', params, True))
st = state_lib.make_train_state(params, tx, 0)
update = state_lib.make_update_fn(loss_fn, tx, 0.0)
t0 = time.time()
for i in range(steps):
  st, m = update(st, batch)
  if i % max(1, steps // 10) == 0 or i == steps - 1:
    print(i, {k: round(float(v), 4) for k, v in m.items() if 'loss' in k}, round(time.time() - t0, 1), flush=True)
p = st.params
prompt = stages.step_prompt(batch, False)
x0, xi, xn = batch['x0'], batch['xi'], batch['xnext']
keys = jax.random.split(jax.random.key(5), B)
tgt = np.asarray(layers.to_unit_range(xn)); cur = np.asarray(layers.to_unit_range(xi))
w = np.asarray(batch.get('weight', np.ones(B)))
for steps_s in (8, 50):
  st_s = planner.PlannerSettings(steps=steps_s, weights=(1.0, 1.0))
  out = np.asarray(jax.jit(lambda p: planner.sample_subgoal(models, p, x0, xi, prompt, keys, st_s))(p))
  mse = ((out - tgt) ** 2).mean(axis=(1, 2, 3, 4)); copy = ((cur - tgt) ** 2).mean(axis=(1, 2, 3, 4))
  print(f'sample_steps {steps_s}: mse to truth {mse.mean():.4f}  copy-current baseline {copy.mean():.4f}  '
        f'pixel std out {out.std():.3f} truth {tgt.std():.3f}  weight {w}', flush=True)
# one-step estimate of the next frame per timestep bucket (fixed noise)
sched = models.schedule
res = c.diffusion.residual
sig = targets.encode(xn, xi, res)
for tb in (0, 10, 30, 60, 90, 99):
  t = jnp.full((B,), tb, jnp.int32)
  eps = jax.random.normal(jax.random.key(9), tgt.shape)
  xt = sch.q_sample(sched, sig, t, eps)
  of, _ = losses.eq2_predictions(models, p, x0, xi, xn, prompt, t, xt, None)
  x0h = targets.decode(sch.to_x0_eps(sched, xt, t, of, models.cfg.diffusion.prediction)[0], xi, res)
  print(f't={tb:3d} x0-hat mse {float(((x0h - tgt) ** 2).mean()):.4f}', flush=True)
