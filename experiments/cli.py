"""The one config system every command shares.

Each command has a ConfigDict file in experiments/configs/ with named presets; the user picks one with
`--config=experiments/configs/FILE.py:PRESET` (default: the CPU-sized 'tiny' preset) and overrides any
field with `--config.a.b=value` (ml_collections config_flags). Plain flags (--task, --episodes, --seed,
--out, --json, ...) cover the common choices and are copied into the config before validation.
"""
from __future__ import annotations

import json
import os
import sys

from absl import flags
from ml_collections import config_flags

CONFIG_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'configs')


def define_config(name: str, preset: str = 'tiny'):
  """Defines --config with the given file's preset as default; returns the flag holder.

  A command run from the shell defines --config once. The tests import several commands into one
  process (an xdist worker), each defining it with its own file; absl would refuse the second
  definition (DuplicateFlagError, depending on which tests share a worker), so the latest one replaces it."""
  if 'config' in flags.FLAGS:
    delattr(flags.FLAGS, 'config')
  return config_flags.DEFINE_config_file(
      'config', os.path.join(CONFIG_DIR, f'{name}.py') + f':{preset}',
      f'ConfigDict file and preset (experiments/configs/{name}.py:tiny|gpu); override fields with '
      '--config.x=y', lock_config=False)


def apply_plain_flags(cfg, values: dict):
  """Copy plain flags that the user set into config fields: values maps a dotted path to the flag's
  value (None = not set, left alone). Keyed by path, not by value: two flags set to the same number
  (--episodes 16 --batch 16) must both apply."""
  for path, flag_value in values.items():
    if flag_value is None:
      continue
    node = cfg
    *parents, leaf = path.split('.')
    for p in parents:
      node = node[p]
    node[leaf] = flag_value
  return cfg


def git_commit() -> str:
  """The commit of the code this process runs, as read at the start of the command: version.git_commit
  reads git once per process, and this module's import (every command's first) makes that read, so a
  long run that writes its JSON after a later commit does not name that one."""
  from envs.tabletop import version
  return version.git_commit(short=True) or 'unknown'


git_commit()


def command_line() -> str:
  return ' '.join(['python -m ' + os.path.basename(sys.argv[0]).removesuffix('.py')] + sys.argv[1:])


def device_description() -> str:
  import jax
  d = jax.devices()
  kinds = sorted({x.device_kind for x in d})
  return f'{len(d)} x {"/".join(kinds)} ({jax.default_backend()})'


def software_versions() -> dict:
  """Python and the package versions a result depends on (envs.tabletop.version.SOFTWARE)."""
  from envs.tabletop import version
  return version.software_versions()


def provenance() -> dict:
  """The header every result JSON starts with: what ran, from which commit, where, under which software."""
  return {'command': command_line(), 'git_commit': git_commit(), 'device': device_description(),
          'software': software_versions()}


def write_json(path: str, obj) -> None:
  """Through a temporary file and a rename: a run killed mid-write (a device call's timeout) leaves the
  previous file whole."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  tmp = path + '.tmp'
  with open(tmp, 'w') as f:
    json.dump(obj, f, indent=1, sort_keys=True)
  os.replace(tmp, path)


def check_features_out(path: str | None) -> None:
  """--features_out of experiments.fidelity and diagnostics.fid_floor: unset, or a .npz path."""
  if path and not path.endswith('.npz'):
    from absl import app
    raise app.UsageError(f'--features_out must end in .npz, got {path!r}')


def write_fid_outputs(out: dict, feature_sets: dict, features_out: str | None, json_path: str | None) -> None:
  """A FID command's results: `out` (with its rows) to json_path, and with features_out each pair's
  features (cotdiff_jax/metrics/fid.save_features), whose meta is `out` less its rows."""
  out = json.loads(json.dumps(out, default=float))
  if features_out:
    from cotdiff_jax.metrics import fid
    fid.save_features(features_out, feature_sets, {k: v for k, v in out.items() if k != 'rows'})
    print(f'wrote {features_out}')
  if json_path:
    write_json(json_path, out)
    print(f'wrote {json_path}')


def run(main) -> None:
  """absl's app.run, with the INFO chatter of the libraries under us (orbax logs every checkpoint save and
  load in a dozen lines) hidden unless the user asks for it with -v/--verbosity."""
  from absl import app, logging

  def quiet_main(argv):
    if not flags.FLAGS['verbosity'].present:
      logging.set_verbosity(logging.WARNING)
    return main(argv)

  app.run(quiet_main)


class OracleDiagnosticFlags:
  """The flags every offline diagnostic over oracle episodes shares (experiments/diagnostics): --task,
  --episodes, --seed and --split (which oracle episodes), --ckpt_dir, --json; each attribute a FlagHolder."""

  def __init__(self, task: str, ckpt_help: str, episodes: int = 50,
               episodes_help: str = 'oracle episodes per task (one batch)'):
    # Registered as the calling module's own flags, so that its --help lists them (absl names the main
    # module by sys.argv[0]).
    name = sys._getframe(1).f_globals['__name__']
    mod = {'module_name': sys.argv[0] if name == '__main__' else name}
    self.task = flags.DEFINE_string('task', task, "task, comma list, family or 'all'", **mod)
    self.episodes = flags.DEFINE_integer('episodes', episodes, episodes_help, **mod)
    self.seed = flags.DEFINE_integer('seed', 7, 'seed stream of --split', **mod)
    self.split = flags.DEFINE_enum('split', 'eval', ['eval', 'train'],
                                   'which split the oracle episodes come from', **mod)
    self.ckpt_dir = flags.DEFINE_string('ckpt_dir', None, ckpt_help, **mod)
    self.json = flags.DEFINE_string('json', None, 'write the rows here', **mod)

  def config(self, c):
    """diagnostic_config of these flags' values."""
    return diagnostic_config(c, self.task.value, self.episodes.value, self.ckpt_dir.value)

  def oracle_chain(self, c, task: str) -> dict:
    """oracle_chains of `task` in its eval env, from these flags' --split and --seed."""
    from experiments.configs import eval as eval_configs
    env = eval_configs.make_eval_env(c, task, c.level)
    return oracle_chains(c, env, task, self.split.value, self.seed.value)

  def write_rows(self, c, rows: list, prov: dict, **extra) -> None:
    """The rows as JSON at --json (when given), with provenance, the episodes and the planner's origin.
    Called after every task: a run cut off (a device call's time limit) keeps the tasks it finished,
    and 'complete' says whether every task of --task has its row."""
    if not self.json.value:
      return
    complete = len(rows) == len(c.tasks)
    write_json(self.json.value, {**provenance(), 'split': self.split.value, 'seed': self.seed.value,
                                 'episodes_per_task': c.episodes, 'planner': prov['planner'], **extra,
                                 'complete': complete, 'rows': rows})
    if complete:
      print(f'wrote {self.json.value}')


def diagnostic_config(c, task: str, episodes: int, ckpt_dir):
  """The eval config of an offline diagnostic (experiments/diagnostics): one batch of `episodes` oracle
  episodes per task of the --task spec, checkpoints from ckpt_dir; validated before any work."""
  from cotdiff_jax import eval as evallib
  from experiments.configs import eval as eval_configs
  apply_plain_flags(c, {'episodes': episodes, 'batch': episodes, 'workdir': ckpt_dir})
  c.tasks = evallib.parse_tasks(task)
  eval_configs.validate(c)
  return c


def oracle_chains(c, env, task: str, split: str, seed: int) -> dict:
  """Host copies of c.episodes oracle rollouts (episodes 0.. of `split`, seed stream `seed`) in env."""
  import jax
  from envs import rollout
  keys = rollout.episode_keys(task, c.level, split, seed, 0, c.episodes)
  return jax.device_get(rollout.make_rollout_fn(env)(keys))


def load_trained(c, trees):
  """evallib.load_everything for the commands whose output means nothing without trained models (the
  offline diagnostics, fidelity, imagined subgoals): fresh weights are refused, naming each missing tree
  and where it was looked for."""
  from absl import app

  from cotdiff_jax import eval as evallib
  models, params, prov = evallib.load_everything(c, trees)
  missing = [f"{w} (in {c.ckpt[w] if c.ckpt[w] != 'auto' else c.workdir!r})" for w in trees
             if prov[w]['source'] == 'fresh']
  if missing:
    raise app.UsageError(f"no checkpoint or release of {', '.join(missing)}: --ckpt_dir takes a training "
                         'workdir or a release dir')
  return models, params, prov


def stage_command(stage: str):
  """The main() of a training-stage command (flags: --config, --config.x=y, --resume)."""
  config = define_config('train')
  resume = flags.DEFINE_bool('resume', False, 'continue from the latest checkpoint of this stage')

  def main(argv):
    del argv
    from cotdiff_jax.train import sharding
    sharding.maybe_initialize_distributed()        # before any other JAX call
    from cotdiff_jax.train import loop
    c = config.value
    hooks = loop.grid_hooks(c) if stage == 'diffusion' else None
    loop.run_stage(c, stage, resume=resume.value, command=command_line(), make_hooks=hooks)

  return main
