"""Per-stage parameter trees, trainable masks and loss functions (paper Sec. 3.2-3.3).

  'align'     stage 1: S (vision V, prompt encoder, alignment) and D trained on mask prediction:
              BCE + dice on the patch change targets (vision.patch_change_target); mask IoU reported.
  'diffusion' stage 2: E trained with Eq. 2's forward and backward terms (each switchable), S loaded
              from stage 1 and frozen or fine-tuned.
  'policy'    F: (x_i, x_{i+1}) -> oracle primitive, or the abstract baseline (prompt, x_i) -> primitive.
  'select'    the step selector (nn/selector.py), a head on a trained planner's S: (x_0, x_i, P) -> the
              step's sub-prompt, cross-entropy against the rollouts' sub-prompts; the rest of the tree frozen.

Every loss has the update's signature loss_fn(params, batch, rng) -> (loss, aux) with `batch` a
transition batch of cotdiff_jax.data and `params` the stage's tree (`init_params`).
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from cotdiff_jax.diffusion import losses
from cotdiff_jax.models import Prompt, pad_prompt
from cotdiff_jax.nn import policy, selector, vision

# The planner's sub-trees that make up S (and D): stage 1 trains them, stage 2 loads them. 'image_grid'
# exists only with model prompt.image_grid set.
ALIGN_PARTS = ('vision', 'image_pool', 'image_grid', 'prompt', 'align', 'mask_head')


def stage_tree(stage: str, policy_head: str = 'policy') -> str:
  """Which of models.init's trees ('planner', 'policy', 'abstract') a stage trains."""
  return 'planner' if stage in ('align', 'diffusion', 'select') else policy_head


def init_params(models, key, stage: str, policy_head: str = 'policy'):
  """Fresh parameters of the tree a stage trains (models.init of that tree only)."""
  tree = stage_tree(stage, policy_head)
  return models.init(key, trees=(tree,))[tree]


def trainable_mask(stage: str, params, freeze_align: bool = True):
  """Pytree of bools (True = trained) for optim.make_optimizer."""
  def mark(flag_of_part):
    return {k: jax.tree.map(lambda _: flag_of_part(k), v) for k, v in params.items()}
  if stage == 'align':
    return mark(lambda k: k in ALIGN_PARTS)
  if stage == 'diffusion' and freeze_align:
    return mark(lambda k: k not in ALIGN_PARTS)
  if stage == 'select':   # freeze_align=False: S's alignment module too (make_select_loss's through_align)
    return mark(lambda k: k == 'selector' or (k == 'align' and not freeze_align))
  return jax.tree.map(lambda _: True, params)


def load_align(planner_params: dict, stage1_params: dict) -> dict:
  """Planner tree with S/D replaced by stage 1's; shapes must match (else ValueError naming the leaf)."""
  out = dict(planner_params)
  for k in ALIGN_PARTS:
    if k not in planner_params and k not in stage1_params:
      continue
    if k not in planner_params:
      raise ValueError(f'stage-1 parameters have a {k!r} sub-tree this model config lacks')
    if k not in stage1_params:
      raise ValueError(f'stage-1 parameters have no {k!r} sub-tree')
    want = jax.tree_util.tree_leaves_with_path(planner_params[k])
    got = jax.tree_util.tree_leaves_with_path(stage1_params[k])
    if [p for p, _ in want] != [p for p, _ in got]:
      raise ValueError(f'stage-1 {k!r} parameters have another structure than this model config')
    for (p, a), (_, b) in zip(want, got):
      if a.shape != b.shape:
        raise ValueError(f'stage-1 parameter {k}{jax.tree_util.keystr(p)} has shape {b.shape}, '
                         f'this model config needs {a.shape}')
    out[k] = jax.tree.map(lambda a, b: jnp.asarray(b, a.dtype), planner_params[k], stage1_params[k])
  return out


def dice_loss(logits, target, eps: float = 1.0):
  """1 - soft dice per example, [B]; logits and target [B, ...] (target in [0, 1]). eps keeps an
  all-empty mask (no change) from dominating: predicting empty there costs ~0."""
  p = jax.nn.sigmoid(logits.astype(jnp.float32)).reshape(logits.shape[0], -1)
  t = target.astype(jnp.float32).reshape(target.shape[0], -1)
  inter = (p * t).sum(-1)
  return 1.0 - (2.0 * inter + eps) / (p.sum(-1) + t.sum(-1) + eps)


def mask_term(models, params, z_align, change_mask, bce_weight: float, dice_weight: float):
  """Stage 1's loss on D's patch logits: BCE + dice against the pooled change mask. Stage 2 reuses it
  when S is fine-tuned, so that S keeps what stage 1 taught it (BCE alone on masks this sparse makes D
  mark almost nothing: docs/training.md, session 29)."""
  patch = models.cfg.vision.patch
  logits = models.mask_logits(params, z_align).astype(jnp.float32)
  chex.assert_rank(logits, 4)
  bce, m = losses.mask_loss(logits, change_mask, patch)
  dice = dice_loss(logits, vision.patch_change_target(change_mask, patch)).mean()
  loss = bce_weight * bce + dice_weight * dice
  return loss, {'mask_bce': bce, 'mask_dice': dice, 'mask_iou': m['mask_iou']}


def make_align_loss(models, bce_weight: float = 1.0, dice_weight: float = 1.0):
  def loss_fn(params, batch, rng):
    del rng
    z = models.align_apply(params, batch['x0'], batch['xi'], Prompt.from_batch(batch))
    return mask_term(models, params, z, batch['change_mask'], bce_weight, dice_weight)
  return loss_fn


def step_prompt(batch: dict, subprompt: bool) -> Prompt:
  """The episode prompt, or (SuSIE with sub-prompts) the step's privileged sub-prompt padded to the
  prompt length."""
  if not subprompt:
    return Prompt.from_batch(batch)
  tokens, img_ref, mask = pad_prompt(batch['sub_tokens'], batch['sub_img_ref'], batch['sub_mask'],
                                     batch['prompt_tokens'].shape[-1])
  return Prompt(tokens=tokens, img_ref=img_ref, mask=mask, bank_images=batch['bank_images'],
                bank_mask=batch['bank_mask'])


def make_diffusion_loss(models, forward: bool = True, backward: bool = True, mask_weight: float = 0.0,
                        subprompt: bool = False, change_weight: float = 0.0,
                        mask_bce_weight: float = 1.0, mask_dice_weight: float = 1.0):
  """Eq. 2: forward E(noisy x_{i+1} | x_i, z_align^i, P, dir 0) and backward
  E(noisy x_i | x_{i+1}, z_align^i, P, dir 1), one z_align^i = S(x_0, x_i, P) for both. subprompt: P is
  the step's sub-prompt (the SuSIE-with-sub-prompts baseline). change_weight: pixels of the step's change
  mask weigh 1 + change_weight in both terms (they are a few percent of the image, and where the moved
  object lands is all that E has to learn). mask_weight > 0 adds stage 1's mask term (mask_term, with
  stage 1's BCE and dice weights) on the same z_align."""
  if not (forward or backward):
    raise ValueError('diffusion loss needs the forward or the backward term')
  sched = models.schedule

  def loss_fn(params, batch, rng):
    k_t, k_f, k_b = jax.random.split(rng, 3)
    b = batch['xi'].shape[0]
    t = jax.random.randint(k_t, (b,), 0, sched.num_steps)
    cond = models.condition(params, batch['x0'], batch['xi'], step_prompt(batch, subprompt))
    w = 1.0 + change_weight * batch['change_mask'].astype(jnp.float32) if change_weight > 0 else None
    aux, loss = {}, jnp.zeros((), jnp.float32)
    if forward:
      aux['loss_forward'] = losses.eq2_term(models, params, cond, batch['xnext'], batch['xi'], 0, t, k_f, w)
      loss = loss + aux['loss_forward']
    if backward:
      aux['loss_backward'] = losses.eq2_term(models, params, cond, batch['xi'], batch['xnext'], 1, t, k_b, w)
      loss = loss + aux['loss_backward']
    if mask_weight > 0:
      ml, m = mask_term(models, params, cond.z_align, batch['change_mask'], mask_bce_weight,
                        mask_dice_weight)
      aux.update(m)
      loss = loss + mask_weight * ml
    return loss, aux
  return loss_fn


def make_select_loss(models, ref_weight: float = 1.0, through_align: bool = False,
                     target: str = 'oracle', done_weight: float = 1.0, done_balance: bool = False):
  """The step selector against the step's sub-prompt (selector.selector_loss), from S(x_0, x_i, P);
  through_align: the gradient reaches S's alignment module (which trainable_mask then trains);
  target 'any_order': the object to move may be any of the batch's sub_allowed (the train config's
  select.target); where the selector has a done head, plus done_weight x its term against the batch's
  sub_done (selector.done_loss, class-balanced with done_balance). A selector with memory reads the
  batch's sub_memory: the oracle's earlier sub-prompts (teacher forcing)."""
  if target not in ('oracle', 'any_order'):
    raise ValueError(f"select target must be 'oracle' or 'any_order', got {target!r}")
  def loss_fn(params, batch, rng):
    del rng
    logits = models.select_logits(params, batch['x0'], batch['xi'], Prompt.from_batch(batch),
                                  through_align=through_align, memory=batch.get('sub_memory'))
    loss, aux = selector.selector_loss(logits, batch['sub_tokens'], batch['sub_img_ref'], batch['sub_mask'],
                                       ref_weight, batch['sub_allowed'] if target == 'any_order' else None)
    if 'done' in logits:
      done, m = selector.done_loss(logits['done'], batch['sub_done'], batch['bank_mask'], done_balance)
      loss, aux = loss + done_weight * done, {**aux, **m, 'loss_done': done}
    return loss, aux
  return loss_fn


def policy_subgoal(batch: dict, rng, imagined: float):
  """F's subgoal per example: the planner's (batch['ximag']) with probability `imagined`, else the true
  x_{i+1}. Why: in the closed loop F acts on the planner's subgoals, which at small scale are blurred
  and misplaced versions of the keyframes F was trained on (docs/training.md, session 26)."""
  if imagined <= 0.0:
    return batch['xnext']
  if 'ximag' not in batch:
    raise ValueError('policy.imagined > 0 needs chains with planner subgoals (experiments.imagine_subgoals)')
  pick = jax.random.bernoulli(rng, imagined, (batch['xnext'].shape[0],))
  return jnp.where(pick[:, None, None, None, None], batch['ximag'], batch['xnext'])


def make_policy_loss(models, head: str = 'policy', imagined: float = 0.0):
  """Imitation of the oracle primitive: 'policy' F(x_i, x_{i+1}) (x_{i+1} the planner's for a share
  `imagined` of the examples, policy_subgoal); 'abstract' (prompt, x_i)."""
  if head not in ('policy', 'abstract'):
    raise ValueError(f"policy head must be 'policy' or 'abstract', got {head!r}")

  def loss_fn(params, batch, rng):
    if head == 'policy':
      logits = models.policy_apply(params, batch['xi'], policy_subgoal(batch, rng, imagined))
    else:
      logits = models.abstract_apply(params, batch['xi'], Prompt.from_batch(batch))
    logits = jax.tree.map(lambda x: x.astype(jnp.float32), logits)
    action = batch['action']
    if models.push_target(head) == 'block':
      action = jnp.where(batch['push'][:, None], policy.push_to_block_frame(action), action)
    loss, m = models.policy_loss(logits, action, batch['yaw_symmetry'])
    err = jnp.abs(models.decode(logits) - action)   # in the frame trained on
    aux = dict(m)
    aux.update(pos_err=jnp.mean(err[:, jnp.array([0, 1, 3, 4])]))
    return loss, aux
  return loss_fn


def make_loss(stage: str, models, c):
  """The stage's loss from the train config c (experiments/configs/train.py)."""
  if stage == 'align':
    return make_align_loss(models, c.align.bce_weight, c.align.dice_weight)
  if stage == 'diffusion':
    return make_diffusion_loss(models, c.diffusion.forward, c.diffusion.backward, c.diffusion.mask_weight,
                               subprompt=c.diffusion.variant == 'susie_subprompt',
                               change_weight=float(c.diffusion.get('change_weight', 0.0)),
                               mask_bce_weight=c.align.bce_weight, mask_dice_weight=c.align.dice_weight)
  if stage == 'policy':
    return make_policy_loss(models, c.policy.head, float(c.policy.get('imagined', 0.0)))
  if stage == 'select':
    return make_select_loss(models, float(c.select.ref_weight), bool(c.select.get('train_align', False)),
                            str(c.select.get('target', 'oracle')), float(c.select.get('done_weight', 1.0)),
                            bool(c.select.get('done_balance', False)))
  raise ValueError(f"stage must be 'align', 'diffusion', 'policy' or 'select', got {stage!r}")


def ema_decay(stage: str, c) -> float:
  return float(c[stage].ema_decay)
