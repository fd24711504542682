"""experiments.generate_data: which episodes to generate and how to batch them."""
import ml_collections

from envs.tabletop import config as envcfg


def get_config(preset: str = 'tiny') -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.task = 'rearrange'
  c.level = 'L1'
  c.split = 'train'
  c.seed = 0
  c.env = envcfg.env_config(c.task, c.level)
  if preset == 'tiny':
    c.episodes = 32
    c.batch_size = 16
  elif preset == 'gpu':
    c.episodes = 4096
    c.batch_size = 512
  else:
    raise ValueError(f"preset must be 'tiny' or 'gpu', got {preset!r}")
  c.shard_size = c.get_ref('batch_size') * 1
  # The oracle breaks ties between equally valid objects of an order-free task (same_texture, same_shape)
  # in a random order per episode (envs.rollout.shuffle_ties), not by slot: training data for a step
  # selector's set-valued target. Recorded in meta.json as oracle_ties='shuffled'; never an eval split.
  c.shuffled_ties = False
  return c


def validate(c) -> None:
  if c.task not in envcfg.TASKS:
    raise ValueError(f'task={c.task!r} is invalid; allowed: {envcfg.TASKS}')
  if c.split not in ('train', 'eval'):
    raise ValueError(f"split={c.split!r} is invalid; allowed: ('train', 'eval')")
  if not isinstance(c.episodes, int) or c.episodes < 1:
    raise ValueError(f'episodes={c.episodes!r} is invalid; allowed: an integer >= 1')
  if not isinstance(c.batch_size, int) or c.batch_size < 1:
    raise ValueError(f'batch_size={c.batch_size!r} is invalid; allowed: an integer >= 1')
  if c.shard_size % c.batch_size:
    raise ValueError(f'shard_size={c.shard_size} is invalid; allowed: a multiple of batch_size={c.batch_size}')
  if not isinstance(c.get('shuffled_ties', False), bool):
    raise ValueError(f'shuffled_ties={c.shuffled_ties!r} is invalid; allowed: True or False')
  if c.get('shuffled_ties', False) and c.split != 'train':
    raise ValueError(f"shuffled_ties=True is invalid with split={c.split!r}; allowed: split='train' (the "
                     "benchmark's episodes break ties by slot)")
  if not isinstance(c.seed, int) or c.seed < 0:
    raise ValueError(f'seed={c.seed!r} is invalid; allowed: an integer >= 0')
  c.env.task, c.env.level = c.task, c.level
  envcfg.validate_env_config(c.env)
