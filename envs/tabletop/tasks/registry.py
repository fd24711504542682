"""Task registry: get_task(name, level) for every task in config.TASKS.

Each family module exposes its task objects; the reasoning and constraints modules are imported only
when one of their tasks is asked for, so the rearrange family works on its own. A family module may
expose `TASKS` (name -> task object or zero-argument class) or module-level task objects / classes
with a matching `name`.
"""
from __future__ import annotations

import importlib

from envs.tabletop import assets, config

_MODULE_OF_FAMILY = {
    'rearrange': 'envs.tabletop.tasks.rearrange',
    'reasoning': 'envs.tabletop.tasks.reasoning',
    'constraints': 'envs.tabletop.tasks.constraints',
}


def task_names() -> tuple[str, ...]:
  return config.TASKS


def _task_name(obj):
  try:
    return getattr(obj, 'name', None)
  except Exception:  # a property on a class that needs an instance
    return None


def _lookup(module, name: str):
  table = getattr(module, 'TASKS', None)
  if isinstance(table, dict) and name in table:
    found = table[name]
  else:
    found = None
    for attr in vars(module).values():
      if not attr.__class__.__module__.startswith('envs.') and not isinstance(attr, type):
        continue
      if _task_name(attr) == name:
        found = attr
        break
  if found is None:
    raise LookupError(f'{module.__name__} defines no task named {name!r}')
  return found() if isinstance(found, type) else found


def tasks_at_level(level: str) -> tuple:
  """The tasks that exist at `level`: all of them, except at L3-combo (combo.supports decides)."""
  if level != 'L3-combo':
    return tuple(config.TASKS)
  from envs.tabletop.tasks import combo
  return tuple(t for t in config.TASKS if combo.supports(get_task(t)))


def get_task(name: str, level: str = 'L1'):
  """The task object for `name` at `level` (wrapped in combo.Combo at level 'L3-combo')."""
  if name not in config.TASKS:
    raise ValueError(f'unknown task {name!r}; tasks: {config.TASKS}')
  if level not in assets.LEVELS:
    raise ValueError(f'unknown level {level!r}; levels: {assets.LEVELS}')
  module = importlib.import_module(_MODULE_OF_FAMILY[config.FAMILY_OF_TASK[name]])
  task = _lookup(module, name)
  if task.name != name or task.family != config.FAMILY_OF_TASK[name]:
    raise LookupError(f'{module.__name__}: task {name!r} reports name {task.name!r}, family {task.family!r}')
  if level == 'L3-combo':
    from envs.tabletop.tasks import combo
    return combo.Combo(task)
  return task
