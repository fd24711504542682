"""Where a gpu-preset plan step's time goes on this machine (batch 16): S (prompt encoding and alignment),
F, one UNet pass, and S per plan step once V(x_0) and the prompt are encoded once per episode; weights of releases/gpu_h100 (costs do not depend on the weights).

  python -m experiments.diagnostics.plan_step_profile [float32|bfloat16]   (default: the release's dtype)
Results: docs/benchmarks.md."""
import time, jax, jax.numpy as jnp
from cotdiff_jax import eval as evallib, models as models_lib
from experiments.configs import eval as E
c = E.get_config('gpu'); c.workdir = 'releases/gpu_h100'
for w in ('planner', 'policy'): c.ckpt[w] = 'auto'
models, params, prov = evallib.load_everything(c, ('planner', 'policy'))
import sys
if len(sys.argv) > 1:
  cfg = models.cfg.copy_and_resolve_references(); cfg.dtype = sys.argv[1]
  models = models_lib.make_models(cfg)
print('dtype', models.cfg.dtype)
B = 16
img, prompt = models.dummy_inputs(B)
img = jax.random.randint(jax.random.PRNGKey(0), img.shape, 0, 255).astype(jnp.uint8)
pp, fp = params['planner'], params['policy']
cond = jax.jit(lambda p, a, b, pr: models.condition(p, a, b, pr))
pol = jax.jit(lambda p, a, b: models.policy_apply(p, a, b))
cnd = cond(pp, img, img, prompt)
def unet(p, x, cf, cn):
  return models.unet_cond(p, x, jnp.full((B,), 500), cf, cn, 0)
un = jax.jit(unet)
x = jnp.zeros(img.shape, jnp.float32)
from cotdiff_jax.models import Planner
enc = jax.jit(lambda p, pr: models.encode_prompt(p, pr))
ptok, pmask = enc(pp, prompt)
al = jax.jit(lambda p, a, b, t, m: models._apply(p, a, b, t, m, method=Planner.align_tokens))
ctx = jax.jit(models.episode_context)(pp, img, prompt)
cond_ctx = jax.jit(lambda p, b, cx: models.condition(p, None, b, None, cx))
parts = [('S (condition)', lambda: cond(pp, img, img, prompt)),
         ('S per plan step from the episode context', lambda: cond_ctx(pp, img, ctx)), ('F (policy)', lambda: pol(fp, img, img)),
         ('E (one UNet pass)', lambda: un(pp, x, img, cnd)), ('encode_prompt', lambda: enc(pp, prompt)),
         ('align_tokens', lambda: al(pp, img, img, ptok, pmask))]
for name, f in parts:
  jax.block_until_ready(f())
  t = time.perf_counter(); n = 3
  for _ in range(n): jax.block_until_ready(f())
  print(f'{name}: {(time.perf_counter() - t) / n:.3f} s at batch {B}', flush=True)
print(jax.tree.map(lambda a: a.shape, prompt))
