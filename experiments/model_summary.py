"""Parameter counts and forward FLOPs per module.

  python -m experiments.model_summary [--preset tiny|gpu|default] [--batch 1]

FLOPs are model FLOPs of each module's apply at the given batch size: its matrix products and
convolutions, counted from the jaxpr (cotdiff_jax/train/flops.py, as bench_train's MFU), so the same on
every backend. Parameters are shapes only (jax.eval_shape), so nothing is initialised or run.
"""
from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from cotdiff_jax import models as models_lib
from cotdiff_jax.diffusion import guidance
from cotdiff_jax.nn import layers
from cotdiff_jax.train.flops import model_flops
from experiments.configs.model import PRESETS, model_config


def summary_rows(cfg, batch: int = 1):
  m = models_lib.make_models(cfg)
  params = jax.eval_shape(m.init, jax.random.PRNGKey(0))
  pp = params['planner']
  img, prompt = m.dummy_inputs(batch)
  v, h, w = len(cfg.views), cfg.height, cfg.width
  x_t = jax.ShapeDtypeStruct((batch, v, h, w, 3), jnp.float32)
  t = jax.ShapeDtypeStruct((batch,), jnp.int32)
  cond = jax.eval_shape(m.condition, pp, img, img, prompt)
  k1 = len(cfg.diffusion.guidance_levels)

  def guided_unet(p, x, tt, c):
    fn = guidance.guided(m.denoiser(p, c, img), guidance.drop_patterns(cfg.diffusion.guidance_levels),
                         jnp.asarray(cfg.diffusion.guidance_weights, jnp.float32))
    return fn(x, tt)

  rows = [
      ('V (vision encoder, one frame)', pp['vision'],
       model_flops(lambda p, x: m.planner.apply({'params': p}, x, method=lambda s, x: s.vision(x)), pp, img)),
      ('prompt encoder (incl. V on its images)', {'p': pp['prompt'], 'i': pp['image_pool']},
       model_flops(m.encode_prompt, pp, prompt)),
      ('S (alignment, incl. V on x0 and xi)', pp['align'],
       model_flops(lambda p, c: m._apply(p, img, img, c.prompt_tokens, c.prompt_mask,
                                            method=models_lib.Planner.align_tokens), pp, cond)),
      ('D (mask head)', pp['mask_head'], model_flops(m.mask_logits, pp, cond.z_align)),
      ('E (UNet, one forward)', pp['unet'],
       model_flops(lambda p, x, tt, c: m.unet_cond(p, x, tt, img, c, 0), pp, x_t, t, cond)),
      (f'E guided ({k1} passes in one call)', {}, model_flops(guided_unet, pp, x_t, t, cond)),
      ('F (goal policy)', params['policy'], model_flops(m.policy_apply, params['policy'], img, img)),
      ('abstract planner (baseline)', params['abstract'],
       model_flops(m.abstract_apply, params['abstract'], img, prompt)),
  ]
  totals = {k: layers.num_params(p) for k, p in params.items()}
  return rows, totals


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument('--preset', default='gpu', choices=PRESETS)
  ap.add_argument('--batch', type=int, default=1)
  args = ap.parse_args(argv)
  cfg = model_config(args.preset)
  rows, totals = summary_rows(cfg, args.batch)
  print(f'preset {cfg.preset}: {cfg.height}x{cfg.width} x {len(cfg.views)} views, dtype {cfg.dtype}, '
        f'batch {args.batch}; model FLOPs (matrix products and convolutions, from the jaxpr)')
  print(f'{"module":44s} {"params":>10s} {"GFLOP/fwd":>10s}')
  for name, p, flops in rows:
    n = layers.num_params(p) if p else 0
    print(f'{name:44s} {n:10,d} {flops / 1e9:10.3f}')
  for k, n in totals.items():
    print(f'total {k:38s} {n:10,d}   train state ~{16 * n / 2**20:.1f} MB (16 B/param)')
  steps = cfg.diffusion.sample_steps
  guided = rows[5][2]
  print(f'one {steps}-step guided DDIM plan, batch 16: ~{16 * steps * guided / 1e9:.1f} GFLOP')


if __name__ == '__main__':
  main()
