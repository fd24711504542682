"""The receding-horizon closed loop: at every step a subgoal image, then a primitive, then an env step.

    loop = make_closed_loop(env, models, method, PlannerSettings(steps=10))
    states = loop.reset(keys)                                   # keys [B] = env.episode_key(...)
    context = loop.prepare(params, states, x0)                  # V(x_0), encoded prompt: once per episode
    plan = loop.plan(params, states, x0, step_keys, context)    # one plan step for the whole batch
    context = plan.get('context', context)                      # what a method carries to the next step
    states = loop.step(states, plan['action'])

Methods (the rows of the paper's Tables 1-2):
  cotdiff          subgoal = E(x_0, x_i, P) sampled by guided DDIM (alignment S on), action = F(x_i, subgoal)
  abstract         VIMA-style baseline: action = A(x_i, P); no subgoal image
  susie            the same diffusion model with the alignment tokens dropped at every guidance level (the
                   condition-dropout branch the model was trained with), conditioned on frame + prompt only
  susie_subprompt  susie, prompted with the task's privileged step-wise sub-prompt of the current state
  susie_subprompt_plan  the same planner prompted with the sub-prompts decomposed in advance: the oracle's
                   own episode from the reset state, one sub-prompt per step, the k-th at the env's k-th
                   step (the last one after the oracle is done), so no feedback from what really happened;
                   the paper's "SuSIE + sub-prompts" setting, where susie_subprompt's re-planning also says
                   how to recover
  select_subprompt the sub-prompt planner prompted with the sub-prompt its step selector predicts from
                   S(x_0, x_i, P) (nn/selector.py): no privileged input, the step chosen from the prompt and
                   the frames and then drawn; not in the paper. A selector with memory also reads the bank
                   slots its own earlier sub-prompts named (those of steps that changed the frame), which
                   plan() carries in the context it returns
  oracle_subgoal   the oracle re-plans from the current state, the env simulates that primitive from a copy
                   of the state, and its rendered result is the subgoal; F still sees images only

Everything here is batched over episodes (the env is vmapped, the models take [B, ...]) and jitted; the
plan and the env step are separate compiled functions so the planner's latency per plan step can be timed.
Sampling noise is drawn per episode from its own key, so an episode's outcome does not depend on which
other episodes share its batch (exactly so at eta = 0, the default).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from cotdiff_jax import models as models_lib
from cotdiff_jax.diffusion import guidance, samplers, targets
from cotdiff_jax.nn import layers, selector as selector_lib
from envs import rollout

METHODS = ('cotdiff', 'abstract', 'susie', 'susie_subprompt', 'susie_subprompt_plan', 'select_subprompt',
           'oracle_subgoal')
GENERATIVE = ('cotdiff', 'susie', 'susie_subprompt', 'susie_subprompt_plan', 'select_subprompt')
# The methods with a planner of their own and the train_all stage that makes it (used when the folder
# has one).
PLANNER_STAGE = {'susie': 'susie', 'susie_subprompt': 'susie_subprompt', 'susie_subprompt_plan': 'susie_subprompt',
                 'select_subprompt': 'select'}
# The methods that condition E on a sub-prompt: those whose planner's E was trained on sub-prompts (a
# 'select' planner is a susie_subprompt one with a step selector added).
SUBPROMPT_METHODS = tuple(m for m, stage in PLANNER_STAGE.items() if stage in ('susie_subprompt', 'select'))
# Parameter trees each method needs out of {'planner', 'policy', 'abstract'}.
NEEDS = {'cotdiff': ('planner', 'policy'), 'abstract': ('abstract',), 'susie': ('planner', 'policy'),
         'susie_subprompt': ('planner', 'policy'), 'susie_subprompt_plan': ('planner', 'policy'),
         'select_subprompt': ('planner', 'policy'),
         'oracle_subgoal': ('policy',)}
_ALIGN = guidance.COND_NAMES.index('align')
# A step "changed nothing" (a stall) when at most STALL_PIXELS pixels, over all views, moved by more than
# STALL_LEVEL in some channel: a block pushed 5 mm shifts about 20 pixels at 64 x 128, settling none.
STALL_LEVEL = 16
STALL_PIXELS = 4


def stalled(obs_before, obs_after):
  """bool [B]: the step left every view as it was (u8 [B, V, H, W, 3] each; numpy or jax arrays)."""
  xp = jnp if isinstance(obs_after, jax.Array) or isinstance(obs_before, jax.Array) else np
  diff = xp.abs(obs_after.astype(xp.int16) - obs_before.astype(xp.int16)).max(-1) > STALL_LEVEL
  return diff.reshape(diff.shape[0], -1).sum(-1) <= STALL_PIXELS


def carry_memory(context: models_lib.EpisodeContext, obs):
  """A memory selector's context for this plan step: what the previous step named (memory_pending)
  counts as named only if that step changed the frame (memory_frame against obs). Why: a stalled step's
  object is still to do, and the selector should name it again; a step that moved the wrong object
  still counts, since the frames alone do not say which one moved."""
  changed = ~stalled(context.memory_frame, obs)
  return context.replace(memory=context.memory | (context.memory_pending & changed[:, None, None]))


@dataclasses.dataclass(frozen=True)
class PlannerSettings:
  """Sampler settings; None = the model config's value.

  gate: None = off; else the subgoal keeps the current frame wherever the mask predictor D (on S's
  tokens) gives a patch a change probability at or below `gate`, after growing D's patches by
  `gate_dilate` patches each way. Not in the paper: a test-time remedy for a planner that draws objects
  on pixels the step leaves alone (docs/training.md, session 11). CoTDiffusion only (it needs S)."""
  steps: int | None = None
  eta: float | None = None
  weights: tuple | None = None
  levels: tuple | None = None
  gate: float | None = None
  gate_dilate: int = 1

  def resolve(self, model_cfg) -> 'PlannerSettings':
    d = model_cfg.diffusion
    levels = self.levels if self.levels is not None else d.guidance_levels
    weights = self.weights if self.weights is not None else d.guidance_weights
    return PlannerSettings(steps=int(self.steps or d.sample_steps),
                           eta=float(d.eta if self.eta is None else self.eta),
                           weights=tuple(float(w) for w in weights),
                           levels=tuple(tuple(l) for l in levels),
                           gate=None if self.gate is None else float(self.gate),
                           gate_dilate=int(self.gate_dilate))


def guidance_patterns(levels, use_align: bool) -> np.ndarray:
  """bool [K+1, 3]; without alignment, the align condition is dropped at every level (SuSIE-style)."""
  pat = guidance.drop_patterns(levels)
  if not use_align:
    pat[:, _ALIGN] = True
  return pat


def gate_in_range(gate: float) -> bool:
  """Whether `gate` is a mask-gate threshold: a probability in [0, 1) (at 1 nothing could be drawn)."""
  return 0 <= gate < 1


def gate_mask(models, planner_params, z_align, image_shape, threshold: float, dilate: int):
  """bool [B, V, H, W]: the pixels of the patches D calls changed (probability > threshold), each grown
  by `dilate` patches (a square window), at image size (H, W) = image_shape."""
  prob = jax.nn.sigmoid(models.mask_logits(planner_params, z_align))      # [B, V, h, w]
  hit = (prob > threshold).astype(jnp.float32)
  if dilate:
    win = 2 * dilate + 1
    hit = jax.lax.reduce_window(hit, 0.0, jax.lax.max, (1, 1, win, win), (1, 1, 1, 1), 'SAME')
  (h, w), (big_h, big_w) = hit.shape[-2:], image_shape
  if big_h % h or big_w % w:
    raise ValueError(f'mask grid {(h, w)} does not tile the image {(big_h, big_w)}')
  hit = jnp.repeat(jnp.repeat(hit, big_h // h, axis=2), big_w // w, axis=3)
  return hit > 0.5


def sample_subgoal(models, planner_params, x0, xi, prompt, keys, settings: PlannerSettings,
                   use_align: bool = True, context: models_lib.EpisodeContext | None = None):
  """f32 [B, V, H, W, 3] in [-1, 1]: guided DDIM from per-episode noise (keys [B]).

  context: models.episode_context(planner_params, x0, prompt), computed once per episode (the closed
  loop); the sample is the same as without it. Without alignment (SuSIE-style) S is not run at all."""
  s = settings.resolve(models.cfg)
  if s.gate is not None and not use_align:
    raise ValueError('PlannerSettings.gate needs the alignment module (method cotdiff)')
  chex.assert_equal_shape([x0, xi])
  chex.assert_axis_dimension(keys, 0, xi.shape[0])
  if use_align:
    cond = models.condition(planner_params, x0, xi, prompt, context)
  else:
    cond = models.condition_without_align(planner_params, xi, prompt, context)
  patterns, weights = guidance_patterns(s.levels, use_align), np.asarray(s.weights, np.float32)
  if np.all(weights == 1.0):
    # All weights 1: the guided sum telescopes to the conditional pass alone, so run only that one.
    patterns, weights = patterns[-1:], weights[:0]
  model_fn = guidance.guided(models.denoiser(planner_params, cond, xi, 0), patterns,
                             jnp.asarray(weights, jnp.float32))
  x_T = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 0), xi.shape[1:], jnp.float32))(keys)
  out = samplers.ddim_sample(model_fn, models.schedule, x_T, jax.random.fold_in(keys[0], 1), s.steps,
                             s.eta, models.cfg.diffusion.prediction, models.cfg.diffusion.clip_x0)
  gen = targets.decode(out, xi, targets.is_residual(models.cfg.diffusion))
  if s.gate is None:
    return gen
  keep = gate_mask(models, planner_params, cond.z_align, xi.shape[2:4], s.gate, s.gate_dilate)
  return jnp.where(keep[..., None], gen, layers.to_unit_range(xi))


def episode_prompt(states, tokens=None, img_ref=None, mask=None) -> models_lib.Prompt:
  spec = states.spec
  return models_lib.Prompt(
      tokens=spec.prompt_tokens if tokens is None else tokens,
      img_ref=spec.prompt_img_ref if img_ref is None else img_ref,
      mask=spec.prompt_mask if mask is None else mask,
      bank_images=states.bank_images, bank_mask=states.bank_mask)


@functools.lru_cache(maxsize=None)
def _env_fns(env):
  """Compiled batched reset / step / object positions / oracle action, shared by every loop of an env
  (a sweep over sampler settings then compiles the physics once)."""
  reset = jax.jit(jax.vmap(env.reset))
  step = jax.jit(jax.vmap(env.step))
  obj_pos = jax.jit(lambda states: jax.vmap(env.obj_state)(states).pos)
  oracle = jax.jit(jax.vmap(lambda s: env.task.oracle(s.spec, env.obj_state(s), s.progress)))
  milestones = jax.jit(jax.vmap(env.milestones))
  return reset, step, obj_pos, oracle, milestones


@dataclasses.dataclass(frozen=True, eq=False)
class ClosedLoop:
  env: Any
  models: Any
  method: str
  settings: PlannerSettings
  separation: float = 0.0      # m: policy.decode's pick-place separation (0 = per-coordinate argmax)
  push_travel: float = 0.0     # m: on push tasks, the least travel of the pushed block (policy.decode)
  retry_radius: float = 0.0    # m: policy.decode's retry after a stall (0 = off; run_batch keeps the
                               # tried primitives, `avoid`)

  # ---- compiled pieces ----
  @property
  def reset(self):
    return _env_fns(self.env)[0]

  @property
  def step(self):
    return _env_fns(self.env)[1]

  @property
  def obj_pos(self):
    return _env_fns(self.env)[2]

  @property
  def _oracle_action(self):
    return _env_fns(self.env)[3]

  @property
  def milestones(self):
    """states -> (reached i32 [B], total i32 [B]): the task's sub-goals met (TabletopEnv.milestones)."""
    return _env_fns(self.env)[4]

  @functools.cached_property
  def _act(self):
    return jax.jit(self._act_fn)

  @property
  def uses_context(self) -> bool:
    """Whether plan() takes an episode context: the methods that sample from one fixed (x_0, prompt)."""
    return self.method in ('cotdiff', 'susie')

  @functools.cached_property
  def _prepare(self):
    return jax.jit(lambda pp, states, x0: self.models.episode_context(pp, x0, episode_prompt(states)))

  @functools.cached_property
  def _prepare_select(self):
    return jax.jit(lambda pp, states, x0: self.models.selector_context(pp, x0, episode_prompt(states)))

  @functools.cached_property
  def _plan_subprompts(self):
    return jax.jit(jax.vmap(functools.partial(rollout.planned_subprompts, self.env)))

  def step_subprompt(self, states, context=None):
    """(tokens, img_ref, mask) [B, L]: the sub-prompt E reads at this step. susie_subprompt: the task's,
    re-planned from the state at hand; susie_subprompt_plan: row `env steps taken` of the decomposition
    made at reset, which is prepare()'s output (context)."""
    if self.method == 'susie_subprompt_plan':
      if context is None:   # made from this state instead, it would be a re-plan under another name
        raise ValueError("susie_subprompt_plan needs prepare()'s context: its sub-prompts are decomposed "
                         'at reset')
      return planned_step(context, states.info['steps'])
    env = self.env
    obj = jax.vmap(env.obj_state)(states)
    return jax.vmap(lambda sp, o, pr: env.task.subprompt(sp, o, pr, env.cfg.subprompt_len))(
        states.spec, obj, states.progress)

  def prepare(self, params, states, x0):
    """The episode context of a freshly reset batch (None for methods that have none): V(x_0) and the
    encoded prompt, which every plan step of the episode would otherwise recompute; for
    susie_subprompt_plan, the sub-prompts decomposed in advance ([B, N, L] each); for select_subprompt,
    the step selector's (Models.selector_context: E itself is prompted anew at every step)."""
    if self.method == 'susie_subprompt_plan':
      return self._plan_subprompts(states)
    if self.method == 'select_subprompt':
      return self._prepare_select(params['planner'], states, x0)
    if not self.uses_context:
      return None
    return self._prepare(params['planner'], states, x0)

  def plan(self, params, states, x0, keys, context=None, avoid=None):
    """One plan step for the batch -> {'action' f32 [B, 6], 'subgoal' u8 [B, V, H, W, 3],
    'target_pos' f32 [B, Kp, 3] and 'oracle_action' f32 [B, 6] (oracle_subgoal only), 'has_target',
    'subprompt' (tokens, img_ref, mask) [B, Ls] each for the sub-prompt methods (the one E was shown),
    and 'context' where the method carries state from step to step: the context to pass next time
    (select_subprompt with a memory selector: this step's sub-prompt, which joins its memory at the next
    step if this one changed the frame, carry_memory)}.

    context: prepare()'s output for this batch, or None (then recomputed here; same result), or the
    'context' an earlier plan() returned; a memory selector needs it.
    avoid: policy.decode's tried primitives (pick_xy [B, M, 2], place_xy [B, M, 2], mask [B, M]) or None;
    used only when retry_radius > 0.
    oracle_subgoal simulates the oracle's primitive with the same compiled env step the loop uses
    (one physics compile, not two); the other methods are one jitted call."""
    avoid = avoid if self.retry_radius > 0 else None
    if self.method != 'oracle_subgoal':
      return self._act(params, states, x0, keys, None, context, avoid)
    oracle_action = self._oracle_action(states)
    sim = self.step(states, oracle_action)
    out = self._act(params, states, x0, keys, sim.obs['rgb'], None, avoid)
    return dict(out, target_pos=self.obj_pos(sim), oracle_action=oracle_action, has_target=True)

  def _decode(self, logits, avoid, head: str):
    if self.env.task.primitive == 'push':
      return self.models.decode(logits, self.push_travel, avoid, self.retry_radius,
                                self.models.push_target(head))
    return self.models.decode(logits, self.separation, avoid, self.retry_radius)

  def _act_fn(self, params, states, x0, keys, subgoal, context, avoid=None):
    env, m, method = self.env, self.models, self.method
    obs = states.obs['rgb']
    b = obs.shape[0]
    target = jnp.zeros((b, env.num_pickable, 3), jnp.float32)
    if method == 'abstract':
      logits = m.abstract_apply(params['abstract'], obs, episode_prompt(states))
      action = self._decode(logits, avoid, 'abstract')
      return {'action': action, 'subgoal': jnp.zeros_like(obs), 'target_pos': target, 'has_target': False}
    carried = {}
    if subgoal is None:
      if method in SUBPROMPT_METHODS:
        remembers = method == 'select_subprompt' and context is not None and context.memory is not None
        if remembers:
          context = carry_memory(context, obs)
        sub = (m.select_subprompt(params['planner'], x0, obs, episode_prompt(states), context)
               if method == 'select_subprompt' else self.step_subprompt(states, context))
        if remembers:   # what it names now joins its memory once this step has changed the frame
          named = selector_lib.subprompt_slots(*sub, context.memory.shape[1])
          carried = {'context': context.replace(memory_pending=named, memory_frame=obs)}
        prompt = episode_prompt(states, *models_lib.pad_prompt(*sub, states.spec.prompt_tokens.shape[-1]))
      else:
        prompt = episode_prompt(states)
      gen = sample_subgoal(m, params['planner'], x0, obs, prompt, keys, self.settings,
                           use_align=(method == 'cotdiff'),
                           context=context if self.uses_context else None)
      subgoal = models_lib.to_uint8(gen)
    action = self._decode(m.policy_apply(params['policy'], obs, subgoal), avoid, 'policy')
    if method in SUBPROMPT_METHODS:
      carried['subprompt'] = sub   # what E was told: the records keep it
    return {'action': action, 'subgoal': subgoal, 'target_pos': target, 'has_target': False, **carried}


def planned_step(planned, steps):
  """(tokens, img_ref, mask) [B, L]: row `steps` of each episode's sub-prompts decomposed in advance
  (planned: [B, N, L] each; steps i32 [B], the env steps taken), the last non-empty row once steps passes
  the oracle's episode."""
  tokens, img_ref, mask = planned
  n = mask.shape[1]
  filled = mask.any(-1)                                                        # [B, N]
  last = jnp.max(jnp.where(filled, jnp.arange(n)[None], 0), axis=1)
  k = jnp.minimum(steps.astype(jnp.int32), last)
  take = lambda x: jnp.take_along_axis(x, k[:, None, None], axis=1)[:, 0]
  return take(tokens), take(img_ref), take(mask)


def make_closed_loop(env, models, method: str = 'cotdiff', settings: PlannerSettings | None = None,
                     separation: float = 0.0, retry_radius: float = 0.0,
                     push_travel: float = 0.0) -> ClosedLoop:
  if method not in METHODS:
    raise ValueError(f'method must be one of {METHODS}, got {method!r}')
  c, e = models.cfg, env.cfg
  for f in ('height', 'width', 'prompt_len'):
    if c[f] != e[f]:
      raise ValueError(f'model config {f}={c[f]} differs from the env config {f}={e[f]}')
  if tuple(c.views) != tuple(e.views):
    raise ValueError(f'model views {tuple(c.views)} differ from the env views {tuple(e.views)}: the view '
                     'restriction must apply to planner and policy alike')
  return ClosedLoop(env=env, models=models, method=method, settings=settings or PlannerSettings(),
                    separation=float(separation), retry_radius=float(retry_radius),
                    push_travel=float(push_travel))


def reach_error(pos_before, pos_after, target_pos, active):
  """f32 [B]: xy distance (m) between where objects ended and where the subgoal shows them, averaged over
  the objects the subgoal moves (all active objects when it moves none)."""
  moved = active & (jnp.linalg.norm(target_pos - pos_before, axis=-1) > rollout.MOVED_DIST)
  sel = jnp.where(moved.any(-1, keepdims=True), moved, active)
  d = jnp.linalg.norm((pos_after - target_pos)[..., :2], axis=-1)
  return jnp.sum(jnp.where(sel, d, 0.0), -1) / jnp.maximum(sel.sum(-1), 1)
