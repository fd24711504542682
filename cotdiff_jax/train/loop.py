"""The one training loop of every stage.

    result = run_stage(cfg, 'align' | 'diffusion' | 'policy', resume=False)

data source -> batch sharded over a Mesh of every device -> donated jitted update -> NaN guard ->
metrics (JSONL, TensorBoard, tqdm) -> orbax checkpoint every ckpt.every steps and at the end ->
summary line naming the checkpoint. With resume=True the run continues from the latest checkpoint
in the stage's directory and, because data, noise and schedule are pure functions of (seed, step),
ends with the same parameters as an uninterrupted run. Without it, a directory that already holds
checkpoints is refused (nothing is overwritten).

Stage 2 loads S from the stage-1 checkpoint (experiments/configs/train.py diffusion.stage1_ckpt) and
refuses one whose env or S-related model config differs, naming the fields.
"""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cotdiff_jax import models as models_lib
from cotdiff_jax.nn import policy
from cotdiff_jax.train import checkpoint, guard, logging as logging_lib, optim, sharding, source as source_lib
from cotdiff_jax.train import grow, stages, state as state_lib
from envs.tabletop import config as envcfg

# What a stage-1 checkpoint must share with stage 2 for its S to be usable.
STAGE1_FIELDS = (
    'stage', 'env_config.version', 'env_config.views', 'env_config.height', 'env_config.width',
    'env_config.prompt_len', 'model_config.views', 'model_config.height', 'model_config.width',
    'model_config.prompt_len', 'model_config.vocab_size', 'model_config.token_width',
    'model_config.heads', 'model_config.vision.patch', 'model_config.vision.depth',
    'model_config.prompt', 'model_config.align', 'model_config.mask_head')
# What a checkpoint must share with the run that resumes it.
RESUME_FIELDS = ('stage', 'model_config', 'env_config_hash', 'global_batch', 'train_config.data',
                 'train_config.optim', 'train_config.seed', 'policy_head')

Hook = Callable[[int, Any], None]


@dataclasses.dataclass
class StageResult:
  state: Any
  step: int
  ckpt_dir: str
  log_dir: str
  summary: str
  last_metrics: dict
  finished: bool = True           # False when a deadline stopped it before c.steps (resume to go on)


def stage_meta(c, stage: str, model_cfg, global_batch: int, command: str | None = None, **extra) -> dict:
  return checkpoint.make_meta(
      stage, model_cfg, envcfg.env_config_dict(c.env), command=command,
      train_config=c.to_dict(), global_batch=global_batch, devices=jax.device_count(),
      tasks=source_lib.trained_tasks(c), policy_head=c.policy.head if stage == 'policy' else None, **extra)


def resolve_stage1_dir(c) -> str | None:
  """diffusion.stage1_ckpt: a path, '' (none) or 'auto' (<workdir>/align/ckpt when it has a checkpoint)."""
  p = c.diffusion.stage1_ckpt
  if p == 'auto':
    auto = os.path.join(c.workdir, 'align', 'ckpt')
    return auto if os.path.isdir(auto) and os.listdir(auto) else None
  if not p:
    return None
  if not os.path.isdir(p):
    raise FileNotFoundError(f'diffusion.stage1_ckpt={p!r}: no such checkpoint directory')
  return p


# What the weights that start a continued run (train config init_from) must share with it. The env
# config is compared without its benchmark version: weights trained on an older version may go on
# training on the current one (the notes record the version they came from); the model config without
# the fields of _without_free_model_fields.
VARIANT_FIELD = 'train_config.diffusion.variant'
INIT_FROM_FIELDS = ('stage', 'model_config', 'env_config', 'policy_head', VARIANT_FIELD)


def init_from_fields(c) -> tuple:
  """INIT_FROM_FIELDS, less the stage-2 variant when c.init_from_other_variant lets a SuSIE-style run
  start from a CoTDiffusion planner (or back): the same tree, trained on without (or with) S's inputs."""
  if c.get('init_from_other_variant'):
    return tuple(f for f in INIT_FROM_FIELDS if f != VARIANT_FIELD)
  return INIT_FROM_FIELDS


def _variant_of(meta: dict) -> str | None:
  return ((meta.get('train_config') or {}).get('diffusion') or {}).get('variant')


def _env_without_version(meta: dict) -> dict:
  env = dict(meta.get('env_config') or {})
  env.pop('version', None)
  return dict(meta, env_config=env)


def _without_free_model_fields(meta: dict, other_variant: bool = False) -> dict:
  """meta without the model fields a continued run may change, since the weights' shapes do not depend
  on them: the compute dtype (a bf16 GPU run goes on in fp32 on a CPU), vision.stem_impl and
  unet.attn_impl (how V's stem and E's attention run, not what they compute), the heads' push_target (what
  the push targets mean: a spatula-frame release may go on with block-frame targets) and
  unet.start_concat_words (which episodes show E x_0: a gate on an input, not a parameter); with
  other_variant (init_from_other_variant) also diffusion.cond_dropout, which the stage-2 variant sets
  (the SuSIE ones drop 'align' in every example). Keys added
  since the weights were saved are filled in with what their absence means (models.ABSENT_MEANS)."""
  model = models_lib.fill_absent(meta.get('model_config') or {})
  model.pop('dtype', None)
  for dotted in models_lib.REFERENCE_KERNELS:
    part, key = dotted.split('.')
    if isinstance(model.get(part), dict):
      model[part].pop(key, None)
  if isinstance(model.get('unet'), dict):
    model['unet'].pop('start_concat_words', None)
  for head in ('policy', 'abstract'):
    if isinstance(model.get(head), dict):
      model[head].pop('push_target', None)
  if other_variant and isinstance(model.get('diffusion'), dict):
    model['diffusion'].pop('cond_dropout', None)
  return dict(meta, model_config=model)


def _as_selector_start(old: dict, want: dict):
  """A 'select' run starts from a stage-2 planner (or a 'select' one) and adds its selector: compared
  as that stage, without the selector's config."""
  if want.get('stage') != 'select':
    return old, want
  drop = lambda m: {k: v for k, v in (m.get('model_config') or {}).items() if k != 'selector'}
  stage = old.get('stage') if old.get('stage') in ('diffusion', 'select') else 'diffusion'
  return dict(old, model_config=drop(old)), dict(want, stage=stage, model_config=drop(want))


def _selector_config(meta: dict) -> dict:
  """A run's model config selector section, keys absent from older configs filled as they mean."""
  return dict(models_lib.fill_absent(meta.get('model_config') or {}).get('selector') or {})


def load_init_from(c, params, meta: dict):
  """(params, notes): the stage's tree replaced by the EMA weights of c.init_from, cast to the dtypes of
  the fresh tree (a bf16 release continues in fp32)."""
  from cotdiff_jax.train import release
  loaded, old = release.load_weights(c.init_from, 'ema')
  want = dict(meta)
  if old.get('train_config') is None:
    want = {k: v for k, v in want.items() if k != 'train_config'}
  # Switches that add only inert parts (grow.GROWABLE) may be turned on: the weights then grow into them.
  switches = grow.grown_switches(old.get('model_config') or {}, want.get('model_config') or {})
  old_cmp = dict(old, model_config=grow.without_grown(old.get('model_config') or {}, switches))
  want_cmp = dict(want, model_config=grow.without_grown(want.get('model_config') or {}, switches))
  other = bool(c.get('init_from_other_variant'))
  old_cmp, want_cmp = _as_selector_start(old_cmp, want_cmp)
  free = lambda m: _without_free_model_fields(_env_without_version(m), other)
  checkpoint.check_compatible(free(old_cmp), free(want_cmp), init_from_fields(c))
  old_sel, want_sel = _selector_config(old), _selector_config(want)
  fresh_head = want.get('stage') == 'select' and 'selector' in loaded and old_sel != want_sel
  if want.get('stage') == 'select' and ('selector' not in loaded or fresh_head):
    # A new head on trained weights; also where init_from's own head was built otherwise (other
    # selector switches), since its parameters would not fit the one asked for.
    loaded = dict(loaded, selector=jax.device_get(params['selector']))
  if switches:
    params = jax.tree.map(jnp.asarray, grow.grow_params(params, loaded, want['model_config'], switches))
  else:
    if jax.tree.structure(loaded) != jax.tree.structure(params):
      raise ValueError(f'init_from={c.init_from!r}: its parameter tree differs from this stage\'s')
    params = jax.tree.map(lambda fresh, w: jnp.asarray(w, fresh.dtype).reshape(fresh.shape), params, loaded)
  before = int(old.get('steps_before') or 0) + int(old.get('step') or 0)
  notes = dict(init_from=os.path.abspath(c.init_from), init_from_step=old.get('step'),
               init_from_sha256=old.get('release_sha256'), steps_before=before)
  if switches:
    notes['init_from_grown'] = list(switches)
  if fresh_head:
    notes['init_from_selector_replaced'] = old_sel
    print(f'[select] init_from {c.init_from}: its step selector was built with {old_sel}, this '
          f'run asks for {want_sel}: a fresh head on its other weights', flush=True)
  # Examples, not steps, say how much data the weights saw: the run continued may use another batch.
  examples = release.examples_seen_by(old)
  if examples is not None:
    notes['examples_before'] = examples
  for k in ('stage1_ckpt', 'stage1_step'):
    if old.get(k) is not None:
      notes[k] = old[k]
  head = want.get('policy_head')
  if head in ('policy', 'abstract'):
    target = lambda m: policy.push_target_of((m.get('model_config') or {}).get(head) or {})
    if target(old) != target(want):
      notes['init_from_push_target'] = target(old)
  if _variant_of(old) != _variant_of(want):   # only reachable with init_from_other_variant
    notes['init_from_variant'] = _variant_of(old)
  old_version = (old.get('env_config') or {}).get('version')
  if old_version != (want.get('env_config') or {}).get('version'):
    notes['init_from_benchmark_version'] = old_version
  return params, notes


def init_stage_params(c, stage: str, models, model_cfg, meta: dict):
  """(params, trainable mask, notes) of a fresh run."""
  params = stages.init_params(models, jax.random.key(c.seed), stage, c.policy.head)
  notes = {}
  freeze = False
  cotdiff_stage2 = stage == 'diffusion' and c.diffusion.variant == 'cotdiff'
  if c.get('init_from'):
    params, notes = load_init_from(c, params, meta)
    freeze = cotdiff_stage2 and bool(c.diffusion.freeze_align)
    print(f'[{stage}] init_from {c.init_from}: {notes["steps_before"]} steps before this run', flush=True)
    # A stage-1 checkpoint named explicitly replaces the released S: E continues, S is the new one
    # ('auto' does not, so that a workdir's own stage 1 never silently overrides init_from).
    if cotdiff_stage2 and c.diffusion.stage1_ckpt not in ('', 'auto'):
      params, s1_notes = load_stage1(resolve_stage1_dir(c), params, meta)
      notes.update(s1_notes, stage1_over_init_from=True)
  elif stage == 'diffusion' and c.diffusion.variant != 'cotdiff':
    print(f'[diffusion] variant {c.diffusion.variant}: no alignment module (z_align always dropped), '
          'no stage-1 checkpoint', flush=True)
  elif stage == 'diffusion':
    s1 = resolve_stage1_dir(c)
    if s1 is None:
      print('[diffusion] no stage-1 checkpoint (run experiments.pretrain_align first, or set '
            '--config.diffusion.stage1_ckpt); S starts from random init and is trained', flush=True)
    else:
      params, notes = load_stage1(s1, params, meta)
      freeze = bool(c.diffusion.freeze_align)
  if stage == 'select':
    freeze = not c.select.get('train_align', False)
  return params, stages.trainable_mask(stage, params, freeze), notes


def load_stage1(s1: str, params, meta: dict):
  """(params, notes): S and D of params replaced by the EMA weights of the stage-1 checkpoint s1, after
  checking that it was trained with this run's env and S config."""
  s1_params, s1_meta = checkpoint.load_params(s1, which='ema')
  checkpoint.check_compatible(s1_meta, dict(meta, stage='align'), STAGE1_FIELDS)
  print(f'[diffusion] S from stage-1 checkpoint {s1} (step {s1_meta.get("step")})', flush=True)
  return stages.load_align(params, s1_params), dict(stage1_ckpt=os.path.abspath(s1),
                                                    stage1_step=s1_meta.get('step'))


def run_stage(c, stage: str, *, resume: bool = False, source=None, stop_at: int | None = None,
              command: str | None = None, progress: bool = True, hooks: Sequence[Hook] = (),
              make_hooks: Callable | None = None, deadline: float | None = None) -> StageResult:
  """Trains one stage to c.steps (or stops after step `stop_at`, unsaved, to simulate a crash).

  deadline: a time.time() after which the run saves a checkpoint at the current step and returns
  with finished=False; `resume=True` later continues it exactly (machines lent for minutes at a time).

  source: a data source (source.py) to use instead of the configured one. make_hooks(models, source,
  log_dir) -> hooks, for hooks that need the models (the stage-2 PNG grid).
  """
  from experiments.configs import train as train_cfg
  train_cfg.validate(c, stage)
  model_cfg = train_cfg.resolve(c)
  from experiments.configs import model as model_configs
  model_configs.validate_for_backend(model_cfg, jax.default_backend())
  ckpt_dir, log_dir = train_cfg.stage_dirs(c, stage)
  mesh = sharding.make_mesh()
  gb = sharding.global_batch_size(c.per_device_batch, mesh)
  models = models_lib.make_models(model_cfg)
  meta = stage_meta(c, stage, model_cfg, gb, command)

  mgr = checkpoint.open_manager(ckpt_dir, keep=c.ckpt.keep, every=c.ckpt.every)
  has_ckpt = mgr.latest_step() is not None
  if has_ckpt and not resume:
    raise FileExistsError(f'{ckpt_dir} already holds checkpoints (latest step {mgr.latest_step()}); '
                          'pass --resume to continue it, or choose another --config.workdir')
  params, trainable, notes = init_stage_params(c, stage, models, model_cfg, meta)
  meta.update(notes)
  optimizer = optim.make_optimizer(c.optim, trainable)
  state = sharding.replicate(state_lib.make_train_state(params, optimizer, c.seed), mesh)
  if has_ckpt:
    state, old_meta = checkpoint.restore_latest(mgr, state)
    checkpoint.check_compatible(old_meta, meta, RESUME_FIELDS)
    for k in ('stage1_ckpt', 'stage1_step', 'init_from', 'init_from_step', 'init_from_sha256', 'steps_before',
              'examples_before', 'init_from_benchmark_version', 'init_from_grown', 'init_from_variant',
              'stage1_over_init_from'):
      if k in old_meta:
        meta[k] = old_meta[k]
  elif resume:
    print(f'[{stage}] --resume: no checkpoint in {ckpt_dir}, starting from step 0', flush=True)
  start = int(jax.device_get(state.step))

  if source is None:
    source = source_lib.make_source(c, gb)
  hooks = list(hooks) + (list(make_hooks(models, source, log_dir)) if make_hooks else [])
  compute = jnp.bfloat16 if model_cfg.dtype == 'bfloat16' else jnp.float32
  update = state_lib.make_update_fn(stages.make_loss(stage, models, c), optimizer,
                                    stages.ema_decay(stage, c), compute, optim.make_schedule(c.optim), mesh,
                                    trainable=trainable)
  end = c.steps if stop_at is None else min(c.steps, stop_at)
  writer = logging_lib.MetricsWriter(log_dir, total_steps=c.steps, start_step=start, desc=stage,
                                     progress=progress)
  pending: list = []
  metrics: dict = {}
  last_saved = start if has_ckpt else None
  try:
    for step in range(start, end):
      batch = sharding.shard_batch(source.batch(step), mesh)
      state, metrics = update(state, batch)
      pending.append((step, metrics))
      done = step + 1
      out_of_time = deadline is not None and time.time() > deadline and done < end
      saving = done % c.ckpt.every == 0 or done == c.steps or out_of_time
      if saving or done % c.log_every == 0 or done == end:
        # The guard must run before any save, so a bad step never reaches the disk.
        for s, m in pending:
          guard.check_finite(m, s)
        pending = []
        writer.write(done, metrics)
      if saving:
        checkpoint.save(mgr, done, state, meta, force=True)
        last_saved = done
      for h in hooks:
        h(done, state)
      if out_of_time:
        print(f'[{stage}] deadline reached at step {done}/{c.steps}: saved; --resume continues',
              flush=True)
        break
  finally:
    mgr.wait_until_finished()
  step = int(jax.device_get(state.step))
  where = f'{os.path.abspath(ckpt_dir)}/{last_saved}' if last_saved is not None else None
  summary = writer.close(checkpoint=where, step=step)
  mgr.close()
  return StageResult(state=state, step=step, ckpt_dir=ckpt_dir, log_dir=log_dir, summary=summary,
                     last_metrics=dict(writer.last), finished=step >= c.steps)


# ------------------------------------------------------------------------- stage-2 PNG grid

def chain_grid(models, params, chains: dict, key, episodes: int, use_align: bool = True) -> np.ndarray:
  """u8 image: per episode a ground-truth row x_0..x_N and a generated row x_0, x^_1..x^_N, where
  x^_{i+1} is sampled from (x_0, x^_i, prompt): the chain the planner would imagine (eval.chains'
  autoregressive mode, the same sampler as the closed loop). Views are stacked vertically inside a
  cell; invalid steps are grey. use_align=False for the SuSIE variants, which train without S."""
  ch = jax.device_get({k: chains[k][:episodes] for k in
                       ('frames', 'action_valid', 'prompt_tokens', 'prompt_img_ref', 'prompt_mask',
                        'bank_images', 'bank_mask')})
  frames = ch['frames']                                  # [G, N+1, V, H, W, 3]
  generate = _generator(models, use_align)
  keys = jax.random.split(key, frames.shape[0])
  gen = np.concatenate([frames[:, :1], generate(jax.device_get(params), ch, keys, 'autoregressive')], 1)
  valid = np.concatenate([np.ones((frames.shape[0], 1), bool), ch['action_valid']], 1)
  grey = np.full_like(frames, 128)
  gt = np.where(valid[..., None, None, None, None], frames, grey)
  gen = np.where(valid[..., None, None, None, None], gen, grey)
  rows = np.stack([gt, gen], 1).reshape((-1,) + frames.shape[1:])   # [2G, N+1, V, H, W, 3]
  r, cols, v, h, w, _ = rows.shape
  cells = np.pad(rows.reshape(r, cols, v * h, w, 3), ((0, 0), (0, 0), (1, 1), (1, 1), (0, 0)),
                 constant_values=255)
  return cells.transpose(0, 2, 1, 3, 4).reshape(r * (v * h + 2), cols * (w + 2), 3)


_GENERATORS: dict = {}


def _generator(models, use_align: bool):
  """One compiled chain generator per (models, use_align), reused by every grid of a run."""
  k = (id(models), use_align)
  if k not in _GENERATORS:
    from cotdiff_jax.eval import chains as chains_lib
    _GENERATORS[k] = (models, chains_lib.make_generator(models, use_align=use_align))
  return _GENERATORS[k][1]


def grid_hooks(c):
  """make_hooks for run_stage: every diffusion.grid_every steps (and at the end) a PNG
  <log_dir>/grids/step_XXXXXXX.png of chains from the EMA parameters (render.write_png, no cv2)."""
  every = c.diffusion.grid_every
  episodes = c.diffusion.grid_episodes

  def make(models, source, log_dir):
    if every <= 0:
      return []
    out_dir = os.path.join(log_dir, 'grids')

    def hook(step, state):
      if step % every and step != c.steps:
        return
      from envs.tabletop import render
      chains = source.current_chains(0)
      img = chain_grid(models, state.ema_params, chains, jax.random.key(c.seed + step), episodes,
                       use_align=c.diffusion.variant == 'cotdiff')
      os.makedirs(out_dir, exist_ok=True)
      render.write_png(os.path.join(out_dir, f'step_{step:07d}.png'), img)
    return [hook]
  return make
