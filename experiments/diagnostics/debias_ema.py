"""Repair a release exported before the EMA warm-up fix (cotdiff_jax/train/state.py ema_decay_at).

Those runs kept a plain EMA, e <- d e + (1 - d) p, started at the initial parameters p_0, so after T
steps e_T = d^T p_0 + (1 - d^T) a_T, where a_T is the (normalised) exponential average of the trained
iterates. With d = 0.9999 and T = 6000, d^T = 0.55: the release was more than half random init and
sampled noise. The initial parameters are a pure function of the training seed, so a_T can be recovered:

    a_T = (e_T - d^T p_0) / (1 - d^T)        on the leaves the stage trained (frozen ones are left alone)

a_T still averages the whole run with weights d^(T-t), early iterates included, so it is a stand-in for
a properly warmed-up EMA, not the same thing. Releases are bf16, whose rounding the division amplifies
by 1 / (1 - d^T). The output manifest says all of this (`ema_debiased`).

  python -m experiments.diagnostics.debias_ema IN_RELEASE OUT_RELEASE [--seed 0]
"""
from __future__ import annotations

import argparse
import os

import jax
import ml_collections
import numpy as np

from cotdiff_jax import models as models_lib
from cotdiff_jax.train import release, stages


def debias(ema: dict, init: dict, trainable: dict, decay: float, steps: int) -> dict:
  """The trained leaves' EMA with the d^T share of the init removed; other leaves unchanged."""
  w = decay ** steps
  if w >= 0.999:
    raise ValueError(f'decay {decay} over {steps} steps leaves {w:.4f} of the init: nothing to recover')
  fix = lambda e, p, t: (e - w * p) / (1.0 - w) if t else e
  return jax.tree.map(lambda e, p, t: np.asarray(fix(np.asarray(e, np.float64), np.asarray(p, np.float64), t),
                                                 np.float32), ema, init, trainable)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
  ap.add_argument('src')
  ap.add_argument('dst')
  ap.add_argument('--seed', type=int, default=None, help="training seed (default: the manifest config's)")
  a = ap.parse_args(argv)
  params, man = release.load_release(a.src)
  cfg = man['config']
  stage = man['stage']
  # The abstract baseline trains in the policy stage (policy.head='abstract'), under its EMA settings.
  decay = stages.ema_decay('policy' if stage == 'abstract' else stage, ml_collections.ConfigDict(cfg))
  seed = cfg['seed'] if a.seed is None else a.seed
  model_cfg = models_lib.with_reference_kernels(ml_collections.ConfigDict(man['model_config']))
  models = models_lib.make_models(model_cfg)
  init = jax.device_get(stages.init_params(models, jax.random.key(seed), stage, man.get('policy_head') or 'policy'))
  freeze = stage == 'diffusion' and cfg['diffusion']['freeze_align'] and cfg['diffusion']['variant'] == 'cotdiff'
  trainable = stages.trainable_mask(stage, init, freeze)
  fixed = debias(params, init, trainable, decay, int(man['steps']))
  written = release.write_params(release.flatten_params(fixed), a.dst, set(man['bf16_leaves']))
  release.write_manifest(dict(man, **written, ema_debiased=dict(
      source=os.path.abspath(a.src), source_sha256=man['sha256'], decay=decay, steps=int(man['steps']),
      init_share=decay ** int(man['steps']), init_seed=seed,
      how='(ema - d^T p0) / (1 - d^T) on trained leaves; experiments/diagnostics/debias_ema.py')), a.dst)
  print(f'{a.src} -> {a.dst}: {stage}, decay {decay}, {man["steps"]} steps, init share '
        f'{decay ** int(man["steps"]):.3f} removed from {sum(jax.tree.leaves(trainable))} of '
        f'{len(jax.tree.leaves(trainable))} leaves')


if __name__ == '__main__':
  main()
