"""Evaluation config (experiments.evaluate): presets 'tiny' (CPU default, the quickstart's models) and
'gpu' (the default planner trained by the gpu preset; evaluated on CPU or GPU).

Checkpoints: ckpt.planner / ckpt.policy / ckpt.abstract are stage checkpoint dirs ('auto' =
<workdir>/diffusion/ckpt, <workdir>/policy/ckpt, <workdir>/abstract/ckpt when they exist; '' = none,
i.e. freshly initialised weights, flagged as such in every output). With a planner checkpoint, the model
config comes from its metadata and `model` here is ignored.
"""
from __future__ import annotations

import os

import ml_collections

from envs.tabletop import config as envcfg
from experiments.configs import model as model_configs

PRESETS = ('tiny', 'gpu')
COMPUTE_DTYPES = ('auto', 'float32', 'bfloat16')


def resolve_compute_dtype(name: str, model_dtype: str, backend: str) -> str:
  """The dtype models compute in at evaluation (eval config compute_dtype)."""
  if name != 'auto':
    return name
  return 'float32' if backend == 'cpu' else model_dtype


def get_config(preset: str = 'tiny') -> ml_collections.ConfigDict:
  if preset not in PRESETS:
    raise ValueError(f'eval preset must be one of {PRESETS}, got {preset!r}')
  c = ml_collections.ConfigDict()
  c.preset = preset
  c.workdir = os.path.join('runs', preset)
  c.model = model_configs.model_config(preset)
  c.env = envcfg.env_config('rearrange', 'L1')
  c.env.height, c.env.width = c.model.height, c.model.width
  c.method = 'cotdiff'
  c.tasks = ('rearrange',)
  c.level = 'L1'
  c.episodes = 100
  c.seeds = (0, 1, 2)
  c.batch = 16
  c.views = ''                  # '' = the model's views; 'top' / 'front' / 'top,front'
  c.ckpt = ml_collections.ConfigDict(dict(planner='auto', policy='auto', abstract='auto', which='ema'))
  c.planner = ml_collections.ConfigDict(dict(
      steps=10 if preset == 'gpu' else 0,   # DDIM steps (0 = the model config's sample_steps)
      eta=-1.0,                             # < 0 = the model config's
      weights=(),                           # () = the model config's guidance weights
      # Mask gate (planner.PlannerSettings.gate; not in the paper): < 0 = off; else the subgoal keeps
      # the current frame outside the patches D gives a change probability above it, grown by
      # gate_dilate patches. cotdiff only.
      gate=-1.0,
      gate_dilate=1,
  ))
  c.records_dir = ''            # '' = no per-episode records
  c.record_images = True
  c.metric_nets = ''            # experiments.train_metric_nets dir: the probe gives generated subgoals' reach error
  c.init_seed = 0               # seed of fresh weights when a checkpoint is missing
  # Compute dtype of every model: 'auto' = float32 on a CPU (XLA's CPU bf16 matmuls are emulated: the
  # planner's prompt encoder ran 1.9x slower in bf16, docs/benchmarks.md) and the model config's on a GPU.
  c.compute_dtype = 'auto'
  # m: pick and place cells decoded together, the most likely pair at least this far apart (a no-op
  # pick-place is never demonstrated; policy.decode says why). 0 = each coordinate's own argmax, as every
  # number published before session 14 (docs/training.md) was decoded.
  c.decode_separation = 0.03
  # m: after a step that changed no pixel of any view (a stall), decode the best primitive whose pick and
  # place each lie at least this far from every one tried since the scene last changed (policy.decode);
  # 0 = off, as every number published before session 15 (docs/training.md) was decoded. Chosen on eval
  # seed 3, which no table reports: 274 of 300 oracle-subgoal episodes against 269 without.
  c.decode_retry = 0.03
  # m: on push tasks, the least distance a decoded push moves its block (policy.decode): F's pushes that
  # stop short of the block move nothing, and the oracle's always move it. 0 = off (each coordinate's
  # own argmax). -1 = 'auto', the default: by the frame the acting head was trained in
  # (cotdiff_jax.eval.AUTO_PUSH_TRAVEL): 0.012 for block-frame heads (session 18: oracle subgoals,
  # constraints 95.7 against 93.0 on seeds 0-2), off for spatula-frame heads, where 0.005 lost on seeds
  # 0-2 (529 of 600 against 540, session 16). docs/evaluation.md.
  c.decode_push_travel = -1.0
  return c


def make_eval_env(c, task: str, level: str):
  """The env of (task, level) with the eval config's image size and views (which match the model's)."""
  from envs.tabletop import env as envlib
  e = envcfg.env_config(task, level)
  for k in ('version', 'height', 'width', 'prompt_len', 'subprompt_len', 'placement_tries'):
    e[k] = c.env[k]
  e.views = tuple(c.model.views)
  e.physics = ml_collections.ConfigDict(c.env.physics.to_dict())
  return envlib.make_env(task, level, e)


def validate(c) -> None:
  from cotdiff_jax import planner as planner_lib

  def bad(field, value, allowed):
    raise ValueError(f'eval config: {field}={value!r} is invalid; allowed: {allowed}')
  if c.method not in planner_lib.METHODS:
    bad('method', c.method, planner_lib.METHODS)
  if not c.tasks or any(t not in envcfg.TASKS for t in c.tasks):
    bad('tasks', tuple(c.tasks), envcfg.TASKS)
  from envs.tabletop import assets
  if c.level not in assets.LEVELS:
    bad('level', c.level, assets.LEVELS)
  from envs.tabletop.tasks import registry
  at_level = registry.tasks_at_level(c.level)
  if any(t not in at_level for t in c.tasks):
    bad('tasks', tuple(c.tasks), f'tasks that exist at {c.level}: {at_level} '
        f'(e.g. --task family:rearrange,reasoning)')
  if c.episodes < 1:
    bad('episodes', c.episodes, '>= 1')
  if not c.seeds:
    bad('seeds', tuple(c.seeds), 'at least one evaluation seed')
  if not 1 <= c.batch <= 4096:
    bad('batch', c.batch, '[1, 4096]')
  if c.ckpt.which not in ('ema', 'params'):
    bad('ckpt.which', c.ckpt.which, "'ema' or 'params'")
  for which in ('planner', 'policy', 'abstract'):
    # A mistyped path would otherwise end in the loader's FileNotFoundError traceback, after start-up.
    if c.ckpt[which] not in ('auto', '') and not os.path.isdir(c.ckpt[which]):
      bad(f'ckpt.{which}', c.ckpt[which], "an existing stage checkpoint dir (<workdir>/<stage>/ckpt) or "
          "release dir, 'auto' or '' (none)")
  if c.compute_dtype not in COMPUTE_DTYPES:
    bad('compute_dtype', c.compute_dtype, COMPUTE_DTYPES)
  if c.planner.steps < 0:
    bad('planner.steps', c.planner.steps, '>= 0 (0 = the model config)')
  if c.planner.gate >= 0:
    if not planner_lib.gate_in_range(c.planner.gate):
      bad('planner.gate', c.planner.gate, '< 0 (off) or [0, 1): a probability threshold')
    if c.method != 'cotdiff':
      bad('planner.gate', c.planner.gate, f'< 0 (off) for method {c.method!r}: the gate reads the '
          'alignment module, which only cotdiff runs')
  if not 0 <= c.decode_separation <= 0.2:
    bad('decode_separation', c.decode_separation, '[0, 0.2] m (0 = per-coordinate argmax)')
  if not 0 <= c.decode_retry <= 0.2:
    bad('decode_retry', c.decode_retry, '[0, 0.2] m (0 = no retry after a stall)')
  if not (c.decode_push_travel == -1 or 0 <= c.decode_push_travel <= 0.1):
    bad('decode_push_travel', c.decode_push_travel,
        '-1 (auto: by the head\'s push frame) or [0, 0.1] m (0 = per-coordinate argmax on push tasks)')
  if not 0 <= c.planner.gate_dilate <= 4:
    bad('planner.gate_dilate', c.planner.gate_dilate, '[0, 4] patches')
  envcfg.validate_env_config(c.env)
  model_configs.validate_model_config(c.model)
