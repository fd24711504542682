"""Benchmark configuration: one ml_collections ConfigDict per task, validated before any work starts.

The env config travels with every dataset and checkpoint (`env_config_hash`). Fields that change
episodes, images or checks are part of the hash; nothing else is stored here.
"""
from __future__ import annotations

import hashlib
import json

import ml_collections

from envs.tabletop import assets
from envs.tabletop.version import BENCHMARK_VERSION, SUPPORTED_VERSIONS

FAMILY_OF_TASK = {
    'rearrange': 'rearrange',
    'rearrange_then_restore': 'rearrange',
    'same_texture': 'reasoning',
    'same_shape': 'reasoning',
    'manipulate_old_neighbor': 'reasoning',
    'pick_in_order_then_restore': 'reasoning',
    'sweep_without_exceeding': 'constraints',
    'sweep_without_touching': 'constraints',
}
TASKS = tuple(FAMILY_OF_TASK)
# Tasks whose goal state is their start state (the objects moved go back where they were): the final
# frame shows what x_0 shows, so no image score of the final frame can measure progress towards the goal.
ENDS_AT_START = ('rearrange_then_restore', 'pick_in_order_then_restore')
FAMILIES = ('rearrange', 'reasoning', 'constraints')
VIEWS = ('top', 'front')

# Object slots per family: one compiled physics step serves every task of a family.
#   pickable: free bodies (one collision box each); fixture: kinematic, non-colliding, drawn only.
FAMILY_SLOTS = {
    'rearrange': dict(pickable=4, fixture=0),
    'reasoning': dict(pickable=6, fixture=6),
    'constraints': dict(pickable=6, fixture=2),
}
# Episode step limit (VIMA-Bench's) and the most oracle primitives an episode can need (chain length N).
STEP_LIMIT = {
    'rearrange': 7, 'rearrange_then_restore': 10, 'same_texture': 6, 'same_shape': 6,
    'manipulate_old_neighbor': 6, 'pick_in_order_then_restore': 6,
    'sweep_without_exceeding': 10, 'sweep_without_touching': 16,
}
MAX_ORACLE_STEPS = {
    'rearrange': 4, 'rearrange_then_restore': 8, 'same_texture': 2, 'same_shape': 2,
    'manipulate_old_neighbor': 2, 'pick_in_order_then_restore': 3,
    'sweep_without_exceeding': 5, 'sweep_without_touching': 9,
}
# Extra primitives an L3-combo episode appends (stack or rotate).
COMBO_EXTRA_STEPS = 1


def env_config(task: str = 'rearrange', level: str = 'L1') -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.version = BENCHMARK_VERSION
  c.task = task
  c.level = level
  c.views = VIEWS
  c.height = 64
  c.width = 128
  c.prompt_len = 32          # tokens in a prompt (words + image placeholders), padded
  c.subprompt_len = 8        # tokens per privileged step-wise sub-prompt
  c.physics = ml_collections.ConfigDict(dict(
      timestep=0.01,
      iterations=4,
      ls_iterations=6,
      pick_place_steps=100,  # physics steps per pick-place primitive (<= 150)
      push_steps=150,        # physics steps per push primitive (<= 150): carried blocks need the long settle
      settle_speed=5e-3,     # m/s: an object faster than this at a keyframe counts as unsettled
  ))
  c.placement_tries = 64     # rejection-sampling budget per object, inside the pure sampler
  return c


def validate_env_config(c: ml_collections.ConfigDict) -> None:
  """Raises ValueError naming the field and its allowed range."""
  def bad(field, value, allowed):
    raise ValueError(f'env config: {field}={value!r} is invalid; allowed: {allowed}')
  if c.version not in SUPPORTED_VERSIONS:
    bad('version', c.version, f'{SUPPORTED_VERSIONS} (older ones reproduce their published episodes)')
  if c.task not in TASKS:
    bad('task', c.task, TASKS)
  if c.level not in assets.LEVELS:
    bad('level', c.level, assets.LEVELS)
  views = tuple(c.views)
  if not views or any(v not in VIEWS for v in views) or len(set(views)) != len(views):
    bad('views', views, f'a non-empty subset of {VIEWS} without repeats')
  for f, lo, hi in (('height', 16, 512), ('width', 16, 1024)):
    v = c[f]
    if not isinstance(v, int) or not lo <= v <= hi or v % 8:
      bad(f, v, f'a multiple of 8 in [{lo}, {hi}]')
  if not 8 <= c.prompt_len <= 128:
    bad('prompt_len', c.prompt_len, '[8, 128]')
  if not 4 <= c.subprompt_len <= 32:
    bad('subprompt_len', c.subprompt_len, '[4, 32]')
  p = c.physics
  if not 0.001 <= p.timestep <= 0.02:
    bad('physics.timestep', p.timestep, '[0.001, 0.02] s')
  for f in ('pick_place_steps', 'push_steps'):
    if not 40 <= p[f] <= 150:
      bad(f'physics.{f}', p[f], '[40, 150] physics steps')
  if not 1 <= c.placement_tries <= 1024:
    bad('placement_tries', c.placement_tries, '[1, 1024]')


def family(c) -> str:
  return FAMILY_OF_TASK[c.task]


def env_config_dict(c: ml_collections.ConfigDict) -> dict:
  """The config as plain JSON-able data (tuples become lists)."""
  return json.loads(c.to_json())


def env_config_hash(c: ml_collections.ConfigDict) -> str:
  blob = json.dumps(env_config_dict(c), sort_keys=True).encode()
  return hashlib.sha256(blob).hexdigest()[:16]


def diff_env_configs(a: dict, b: dict, prefix: str = '') -> list[str]:
  """Human-readable list of fields that differ between two config dicts."""
  out = []
  for k in sorted(set(a) | set(b)):
    va, vb = a.get(k, '<missing>'), b.get(k, '<missing>')
    if isinstance(va, dict) and isinstance(vb, dict):
      out += diff_env_configs(va, vb, f'{prefix}{k}.')
    elif va != vb:
      out.append(f'{prefix}{k}: {va!r} != {vb!r}')
  return out
