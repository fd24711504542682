"""Training config shared by the three stages (pretrain_align, finetune_diffusion, train_policy).

Presets: 'tiny' (the CPU default every command runs with; 32x64 images, minutes) and 'gpu' (one GPU,
64x128, bf16 compute, the fused stem and cuDNN attention). Pick with --config=experiments/configs/train.py:gpu, override any field with
--config.a.b=value. `validate(c)` raises ValueError naming the field and its allowed range, before any
work starts. `resolve(c)` returns the model config with the stage options copied in (the stage options
are the one place frame concat, condition dropout and the backward term are set).

Directories: <workdir>/<stage>/ckpt (orbax) and <workdir>/<stage>/logs (JSONL + TensorBoard), unless
ckpt.dir / log_dir name others. Stage names: 'align' (stage 1), 'diffusion' (stage 2), 'policy'.
"""
from __future__ import annotations

import os

import ml_collections

from cotdiff_jax.train import optim
from envs.tabletop import config as envcfg
from experiments.configs import model as model_configs

PRESETS = ('tiny', 'gpu')
STAGES = ('align', 'diffusion', 'policy', 'select')
POLICY_HEADS = ('policy', 'abstract')
SOURCES = ('auto', 'ondevice', 'dataset', 'synthetic')
# Stage-2 variants: CoTDiffusion, and the SuSIE-style baselines (the same E trained without the
# alignment module, conditioned on the task prompt or on the privileged step-wise sub-prompt).
DIFFUSION_VARIANTS = ('cotdiff', 'susie', 'susie_subprompt')
SELECT_TARGETS = ('oracle', 'any_order')   # the step selector's target (select.target)


def get_config(preset: str = 'tiny') -> ml_collections.ConfigDict:
  if preset not in PRESETS:
    raise ValueError(f'train preset must be one of {PRESETS}, got {preset!r}')
  c = ml_collections.ConfigDict()
  c.preset = preset
  c.workdir = os.path.join('runs', preset)
  c.seed = 0
  # A checkpoint or release dir of the same stage (and model, env, variant) whose EMA weights start this
  # run: continued training with a fresh optimizer and schedule. Its steps are recorded as steps_before.
  # Give the run another data.seed, or it replays the episodes the weights were trained on.
  c.init_from = ''
  # Let init_from's weights come from another stage-2 variant (a SuSIE-style run started from a
  # CoTDiffusion planner): the tree is the same, and the manifest records the weights' variant.
  c.init_from_other_variant = False
  c.model = model_configs.model_config(preset)
  c.env = envcfg.env_config('rearrange', 'L1')
  c.env.height, c.env.width = c.model.height, c.model.width

  c.data = ml_collections.ConfigDict()
  # 'auto': the dataset dirs when given, else on-device rollouts; 'synthetic' is a moving-squares
  # stand-in with the chain format (tests, and machines where the physics cannot run).
  c.data.source = 'auto'
  c.data.tasks = ('rearrange',)
  c.data.level = 'L1'
  c.data.dirs = ()                  # experiments.generate_data output dirs (train split only)
  c.data.episodes_per_refresh = 16  # per task; refresh r uses episode indices [r*E, (r+1)*E)
  c.data.refresh_every = 200        # steps between refreshes (0 = never refresh)
  c.data.seed = 0
  c.data.shuffled_ties = False      # on-device episodes: the oracle's ties shuffled (configs/data.py says why)
  # A folder where each (task, refresh) of on-device episodes is kept once rolled out and read back
  # by later runs ('' = off): a resumed call on a warm machine skips the rollouts, and
  # experiments.cache_chains can make them beforehand. Where data is kept, not what it is, so it sits
  # outside c.data (which a resumed run must match).
  c.chain_cache = ''

  c.steps = 300
  c.per_device_batch = 16
  c.optim = optim.optim_config()
  c.optim.lr = 1e-3
  c.optim.warmup_steps = 20
  c.optim.total_steps = c.get_ref('steps')
  c.ckpt = ml_collections.ConfigDict(dict(dir='', keep=3, every=100))
  c.log_dir = ''
  c.log_every = 10

  c.align = ml_collections.ConfigDict(dict(bce_weight=1.0, dice_weight=1.0, ema_decay=0.99))
  c.diffusion = ml_collections.ConfigDict(dict(
      variant='cotdiff',            # DIFFUSION_VARIANTS; the susie ones ignore stage1_ckpt
      stage1_ckpt='auto',           # 'auto' = <workdir>/align/ckpt if it exists, '' = none
      freeze_align=True,            # keep S (vision, prompt encoder, alignment, mask head) frozen
      forward=True, backward=True,  # Eq. 2's two terms (ablations switch either off)
      frame_concat=True,
      residual=True,                # E denoises x_next - x_cond (diffusion/targets.py); needs frame_concat
      cond_dropout=ml_collections.ConfigDict(dict(frame=0.0, align=0.05, prompt=0.05, all=0.1)),
      mask_weight=0.0,              # weight of stage 1's mask loss (align's BCE + dice) while S is fine-tuned
      change_weight=0.0,            # changed pixels weigh 1 + this in Eq. 2's terms (0 = plain mean)
      ema_decay=0.99,
      grid_every=100,               # PNG grid of generated chains vs ground truth (0 = off)
      grid_episodes=2,
  ))
  # imagined: the share of F's training examples whose subgoal is the planner's teacher-forced one
  # (the dataset's planner_subgoals, experiments.imagine_subgoals) instead of the true next keyframe;
  # 0 = the paper's recipe (true keyframes only).
  c.policy = ml_collections.ConfigDict(dict(head='policy', ema_decay=0.99, imagined=0.0))
  # The step selector (stage 'select', nn/selector.py): a head on the S of the planner named by init_from
  # (a susie_subprompt planner, whose E draws the sub-prompts it predicts); ref_weight weighs the bank-slot
  # term against the word term; train_align: S's alignment module is fine-tuned with it (E of a sub-prompt
  # planner never reads S; V and the prompt encoder, which E reads, stay frozen either way). The head's
  # size is the model config's selector.depth. target: 'oracle' = the oracle's object at every step;
  # 'any_order' = in an order-free task (the task attribute) any object a later step of the episode moves
  # with the same wording is right too (selector.allowed_first_objects), so the oracle's tie-break by
  # slot index is not taught. done_weight: the weight of the done head's term (model config
  # selector.done_head; nn/selector.done_loss), which learns from the rollouts' moved masks which bank
  # objects the episode has already moved; done_balance: that term class-balanced (the done slots'
  # mean and the others' weigh the same).
  c.select = ml_collections.ConfigDict(dict(ema_decay=0.99, ref_weight=1.0, train_align=False,
                                            target='oracle', done_weight=1.0, done_balance=False))

  if preset == 'gpu':
    c.model.dtype = 'bfloat16'
    # The fused kernels: the same model and parameters, 1.34x faster an update at batch 256 on an H200
    # (docs/benchmarks.md, session 46). Training on a CPU with this preset needs attn_impl=xla.
    c.model.vision.stem_impl = 'fused'
    c.model.unet.attn_impl = 'cudnn'
    c.data.tasks = ('rearrange', 'rearrange_then_restore', 'same_texture', 'same_shape',
                    'manipulate_old_neighbor', 'pick_in_order_then_restore',
                    'sweep_without_exceeding', 'sweep_without_touching')
    c.data.episodes_per_refresh = 256
    c.data.refresh_every = 1000
    c.steps = 20_000
    c.per_device_batch = 64
    c.optim.lr = 3e-4
    c.optim.warmup_steps = 500
    c.ckpt.every = 2000
    c.log_every = 50
    c.align.ema_decay = 0.999
    c.diffusion.ema_decay = 0.9999
    c.diffusion.grid_every = 2000
    c.diffusion.grid_episodes = 4
    c.policy.ema_decay = 0.999
    c.select.ema_decay = 0.999
  return c


# experiments.train_all's stages: the three loop stages plus the baselines trained by the same loop.
PIPELINE_STAGES = ('policy', 'align', 'diffusion', 'abstract', 'susie', 'susie_subprompt', 'select')


def pipeline_stage(c, name: str, steps: int | None = None):
  """(loop stage, config) of a pipeline stage: 'abstract' is the policy stage with the abstract head,
  'susie' / 'susie_subprompt' the diffusion stage of that variant, each in <workdir>/<name>; steps (if
  given) sets the stage's step count and its schedule."""
  if name not in PIPELINE_STAGES:
    raise ValueError(f'pipeline stage must be one of {PIPELINE_STAGES}, got {name!r}')
  s = c.copy_and_resolve_references()
  if steps:
    s.steps = steps
    s.optim.total_steps = steps
  if name in ('abstract', 'susie', 'susie_subprompt'):
    s.ckpt.dir = os.path.join(c.workdir, name, 'ckpt')
    s.log_dir = os.path.join(c.workdir, name, 'logs')
  if name == 'abstract':
    s.policy.head = 'abstract'
    return 'policy', s
  if name in ('susie', 'susie_subprompt'):
    s.diffusion.variant = name
    return 'diffusion', s
  if name == 'policy':
    s.policy.head = 'policy'
  if name == 'select':
    s.diffusion.variant = 'susie_subprompt'   # the E its sub-prompts go to (validate_select)
    if not s.model.selector.depth:
      s.model.selector.depth = 2
  return name, s


def validate_select(c, bad) -> None:
  """Stage 'select': a selector to train, on the S of trained weights, for a sub-prompt-trained E."""
  sel = c.model.get('selector') or {}
  if not sel.get('depth', 0):
    bad('model.selector.depth', sel.get('depth', 0), "[1, 4] for stage 'select' (0 = no selector to train)")
  if sel.get('length', 8) != c.env.subprompt_len:
    bad('model.selector.length', sel.get('length'), f'equal to env.subprompt_len={c.env.subprompt_len}')
  if not c.init_from:
    bad('init_from', c.init_from, "a susie_subprompt planner checkpoint or release for stage 'select' (the "
        'selector is a head on its trained S, and its E draws the predicted sub-prompts)')
  if c.diffusion.variant != 'susie_subprompt':
    bad('diffusion.variant', c.diffusion.variant, "'susie_subprompt' for stage 'select' (the E that draws "
        'the predicted sub-prompts was trained on sub-prompts)')
  if not 0 <= c.select.ref_weight <= 100:
    bad('select.ref_weight', c.select.ref_weight, '[0, 100]')
  if c.select.get('target', 'oracle') not in SELECT_TARGETS:
    bad('select.target', c.select.target, ' or '.join(map(repr, SELECT_TARGETS)))
  if not 0 <= c.select.get('done_weight', 1.0) <= 100:
    bad('select.done_weight', c.select.done_weight, '[0, 100] (used where model.selector.done_head=True)')


def validate_imagined(c, bad) -> None:
  """policy.imagined in [0, 1]; above 0 only for F's head, on datasets that hold planner subgoals."""
  share = c.policy.get('imagined', 0.0)
  if not 0.0 <= share <= 1.0:
    bad('policy.imagined', share, '[0, 1] (0 = true keyframes only)')
  if share == 0.0:
    return
  if c.policy.head != 'policy':
    bad('policy.imagined', share, "0 unless policy.head is 'policy' (the abstract baseline sees no subgoal)")
  from cotdiff_jax.train import source
  if source.source_kind(c) != 'dataset':
    bad('policy.imagined', share, "0 unless data.dirs are datasets (planner subgoals come from "
        'experiments.imagine_subgoals)')
  from cotdiff_jax.data import IMAGINED_FIELD as FIELD
  from envs import dataset
  lacking = [d for d in c.data.dirs if FIELD not in dataset.open_meta(d)['fields']]
  if lacking:
    bad('policy.imagined', share, f'0 for data.dirs without {FIELD} ({", ".join(lacking)}; write them '
        'with experiments.imagine_subgoals)')


def stage_dirs(c, stage: str) -> tuple[str, str]:
  """(checkpoint dir, log dir) of a stage."""
  root = os.path.join(c.workdir, stage)
  return (c.ckpt.dir or os.path.join(root, 'ckpt'), c.log_dir or os.path.join(root, 'logs'))


def resolve(c) -> ml_collections.ConfigDict:
  """The model config with the stage-2 options copied in."""
  m = c.model.copy_and_resolve_references()
  d = c.diffusion
  m.unet.frame_concat = bool(d.frame_concat)
  m.diffusion.residual = bool(d.residual)
  m.diffusion.bidirectional = bool(d.backward)
  m.diffusion.cond_dropout = ml_collections.ConfigDict(dict(d.cond_dropout))
  if d.variant != 'cotdiff':
    m.diffusion.cond_dropout.align = 1.0      # E never sees z_align: no alignment module
  m.views = tuple(c.env.views)
  model_configs.validate_model_config(m)
  return m


def validate(c, stage: str | None = None) -> None:
  """Raises ValueError naming the field and its allowed range."""
  def bad(field, value, allowed):
    raise ValueError(f'train config: {field}={value!r} is invalid; allowed: {allowed}')

  if stage is not None and stage not in STAGES:
    bad('stage', stage, STAGES)
  envcfg.validate_env_config(c.env)
  for f in ('height', 'width', 'prompt_len'):
    if c.model[f] != c.env[f]:
      bad(f'model.{f}', c.model[f], f'equal to env.{f}={c.env[f]} (the images the data is made with)')
  if tuple(c.model.views) != tuple(c.env.views):
    bad('model.views', tuple(c.model.views), f'equal to env.views={tuple(c.env.views)}')
  model_configs.validate_model_config(c.model)
  d = c.data
  if d.source not in SOURCES:
    bad('data.source', d.source, SOURCES)
  if not d.tasks or any(t not in envcfg.TASKS for t in d.tasks):
    bad('data.tasks', tuple(d.tasks), f'a non-empty tuple of {envcfg.TASKS}')
  if d.source == 'dataset' and not d.dirs:
    bad('data.dirs', tuple(d.dirs), "at least one dataset dir when data.source='dataset'")
  if not 1 <= d.episodes_per_refresh <= 1 << 16:
    bad('data.episodes_per_refresh', d.episodes_per_refresh, '[1, 65536]')
  if d.refresh_every < 0:
    bad('data.refresh_every', d.refresh_every, '>= 0 (0 = never refresh)')
  if not isinstance(d.get('shuffled_ties', False), bool):
    bad('data.shuffled_ties', d.shuffled_ties, 'True or False (on-device episodes only)')
  if not isinstance(c.get('chain_cache', ''), str):
    bad('chain_cache', c.chain_cache, "a folder path, or '' for none")
  if not isinstance(c.steps, int) or c.steps < 1:
    bad('steps', c.steps, 'an integer >= 1')
  if not isinstance(c.per_device_batch, int) or not 1 <= c.per_device_batch <= 4096:
    bad('per_device_batch', c.per_device_batch, 'an integer in [1, 4096]')
  optim.validate_optim_config(c.optim)
  if c.init_from and not os.path.isdir(c.init_from):
    bad('init_from', c.init_from, "'' or an existing checkpoint / release directory")
  if c.get('init_from_other_variant') and not c.init_from:
    bad('init_from_other_variant', True, 'False unless init_from names the weights to start from')
  if c.ckpt.keep < 1:
    bad('ckpt.keep', c.ckpt.keep, '>= 1')
  if c.ckpt.every < 1:
    bad('ckpt.every', c.ckpt.every, '>= 1')
  if c.log_every < 1:
    bad('log_every', c.log_every, '>= 1')
  for f in ('bce_weight', 'dice_weight'):
    if c.align[f] < 0:
      bad(f'align.{f}', c.align[f], '>= 0')
  if c.align.bce_weight + c.align.dice_weight <= 0:
    bad('align.bce_weight', c.align.bce_weight, 'bce_weight + dice_weight > 0')
  s2 = c.diffusion
  if s2.variant not in DIFFUSION_VARIANTS:
    bad('diffusion.variant', s2.variant, DIFFUSION_VARIANTS)
  if not (s2.forward or s2.backward):
    bad('diffusion.forward', s2.forward, 'forward or backward (or both) on')
  if s2.freeze_align and s2.mask_weight > 0:
    bad('diffusion.mask_weight', s2.mask_weight, '0 while diffusion.freeze_align is True')
  if s2.mask_weight < 0:
    bad('diffusion.mask_weight', s2.mask_weight, '>= 0')
  if not 0 <= s2.get('change_weight', 0.0) <= 1000:
    bad('diffusion.change_weight', s2.change_weight, '[0, 1000] (0 = every pixel weighs the same)')
  for k, v in s2.cond_dropout.items():
    if k not in model_configs.CONDITIONS + ('all',) or not 0.0 <= v <= 1.0:
      bad(f'diffusion.cond_dropout.{k}', v, f'keys in {model_configs.CONDITIONS + ("all",)}, values in [0, 1]')
  if s2.grid_every < 0:
    bad('diffusion.grid_every', s2.grid_every, '>= 0 (0 = off)')
  if not 1 <= s2.grid_episodes <= 16:
    bad('diffusion.grid_episodes', s2.grid_episodes, '[1, 16]')
  if c.policy.head not in POLICY_HEADS:
    bad('policy.head', c.policy.head, POLICY_HEADS)
  validate_imagined(c, bad)
  if stage == 'select':
    validate_select(c, bad)
  for sec in ('align', 'diffusion', 'policy', 'select'):
    if not 0.0 <= c[sec].ema_decay < 1.0:
      bad(f'{sec}.ema_decay', c[sec].ema_decay, '[0, 1)')
  resolve(c)
