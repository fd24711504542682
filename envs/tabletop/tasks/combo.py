"""L3-combo: the paper's zero-shot combinatorial level, as a wrapper around a pick-place task.

`Combo(task)` samples the base task with L1 shapes and pairings and appends one instruction to its
prompt (prompts.append): "then stack {a} on {b} ." or "then rotate {a} by {word:angle} degrees ."
(p = 0.5 each; positive angles turn counter-clockwise seen from above, i.e. +yaw). Angles are the
vocabulary's multiples of 15 degrees (15..180). The rotated object is one whose symmetry lets the turn
be seen: the angle must stay at least 30 degrees away from every multiple of the shape's symmetry
period (twice the 15-degree tolerance, so an unturned object never passes); round shapes are never
rotated. Stacking needs two active pickables. A base episode that allows neither (rearrange with a
single round object) is redrawn from the next of BASE_TRIES keys; the draws used are counted in
sampling_tries and running out sets sampling_failed (never a silent retry).

Progress = the base task's progress words, then COMBO_WORDS more: [base done, yaw of a, x of a, y of a]
(the last three are float32 bit patterns of a's pose when the base task was first done). So a Combo's
progress is longer than base.PROGRESS_SIZE; the env takes its shape from init_progress.

Check: until the base task succeeds, the base check decides (its failures end the episode). The step
the base succeeds is recorded with a's pose; from then on only leaving the workspace fails, and
success needs: stack -> a's xy within 0.05 m of b's and a's bottom PICKABLE_HEIGHT (+-0.01 m) above
b's; rotate -> a's yaw within 15 degrees of (its yaw when the base was done + angle) modulo its
symmetry (base.yaw_error), and a within 0.05 m of where it was then.

Oracle: the base oracle until the base is done, then one primitive: stack a on b (a turned to b's yaw
modulo 90 degrees so the proxy boxes line up), or turn a in place by the smallest turn that reaches the
goal yaw modulo its symmetry.

The sweep tasks (push primitive) have no L3-combo: `supports` says which tasks have one, and Combo
raises ValueError for the others.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from envs.tabletop import assets, config, prompts
from envs.tabletop.tasks import base
from envs.tabletop.tasks.rearrange import Uniforms, categorical, min_turn

COMBO_WORDS = 4
STACK, ROTATE = 0, 1
STACK_XY_TOL = 0.05
STACK_Z_TOL = 0.01
ROTATE_YAW_TOL = np.deg2rad(15.0)
ROTATE_XY_TOL = 0.05
MIN_VISIBLE_TURN = np.deg2rad(30.0)
ANGLES_DEG = np.arange(15, 181, 15)
BASE_TRIES = 4

PROMPT_TEMPLATES = ('then stack {a} on {b} .', 'then rotate {a} by {word:angle} degrees .')
SUBPROMPT_TEMPLATES = ('stack {a} on {b} .', 'rotate {a} by {word:angle} degrees .')


def visible_angles() -> np.ndarray:
  """bool [max symmetry order + 1, len(ANGLES_DEG)]: turns a shape of that order visibly shows."""
  orders = np.arange(int(assets.SYMMETRY_ORDER.max()) + 1)[:, None]
  a = np.deg2rad(ANGLES_DEG)[None, :]
  period = 2 * np.pi / np.maximum(orders, 1)
  r = np.mod(a, period)
  residual = np.minimum(r, period - r)
  return (orders > 0) & (residual >= MIN_VISIBLE_TURN - 1e-6)


_VISIBLE = visible_angles()


def _f32_bits(x):
  return jax.lax.bitcast_convert_type(jnp.asarray(x, jnp.float32), jnp.int32)


def _bits_f32(x):
  return jax.lax.bitcast_convert_type(x, jnp.float32)


def supports(task) -> bool:
  """Whether `task` (an L1 task object) has an L3-combo: pick-place tasks outside the constraints
  family, whose goals an appended stack or rotate would contradict."""
  return getattr(task, 'primitive', None) == 'pick_place' and task.family != 'constraints'


@dataclasses.dataclass(frozen=True)
class Combo:
  base: Any

  def __post_init__(self):
    if not supports(self.base):
      raise ValueError(f'L3-combo exists only for pick-place tasks (rearrange and reasoning families); '
                       f'{self.base.name!r} ({self.base.family}, {self.base.primitive}) has none')

  @property
  def name(self) -> str:
    return self.base.name

  @property
  def family(self) -> str:
    return self.base.family

  @property
  def primitive(self) -> str:
    return self.base.primitive

  @property
  def order_free(self) -> bool:
    return self.base.order_free   # the appended step is worded otherwise than the base's

  @property
  def level(self) -> str:
    return 'L3-combo'

  @property
  def max_oracle_steps(self) -> int:
    return config.MAX_ORACLE_STEPS[self.name] + config.COMBO_EXTRA_STEPS

  @property
  def num_pickable(self) -> int:
    return config.FAMILY_SLOTS[self.family]['pickable']

  # ---- sampling -------------------------------------------------------------------------------
  def sample(self, key, level: str, cfg) -> base.EpisodeSpec:
    if level not in ('L1', 'L3-combo'):
      raise ValueError(f'Combo samples level L3-combo (base at L1 shapes), got {level!r}')
    kp = self.num_pickable
    keys = jax.random.split(key, BASE_TRIES + 1)
    sample_base = lambda k: self.base.sample(k, 'L1', cfg)

    def options(spec):
      active = spec.active[:kp]
      order = jnp.asarray(assets.SYMMETRY_ORDER)[spec.shape[:kp]]
      visible = jnp.asarray(_VISIBLE)[order] & active[:, None]         # [Kp, angles]
      return active, visible, active.sum() >= 2, visible.any()

    # Redraw the base (fixed budget, a rolled loop: one compile of the base sampler) until it allows
    # an appended instruction.
    def feasible(spec):
      _, _, can_stack, can_rotate = options(spec)
      return can_stack | can_rotate

    def body(carry):
      t, _, _, used = carry
      spec = sample_base(keys[t])
      return t + 1, spec, feasible(spec), used + spec.sampling_tries

    empty = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(sample_base, keys[0]))
    _, spec, ok, tries_used = jax.lax.while_loop(
        lambda c: (c[0] < BASE_TRIES) & ~c[2], body, (jnp.int32(0), empty, jnp.bool_(False), jnp.int32(0)))
    active, visible, can_stack, can_rotate = options(spec)

    r = Uniforms(keys[BASE_TRIES], 1 + 3 * kp + len(ANGLES_DEG))
    coin = r.take() < 0.5
    kind = jnp.where(coin, jnp.where(can_stack, STACK, ROTATE), jnp.where(can_rotate, ROTATE, STACK))
    a_stack = categorical(r.gumbel(kp), active)
    b_stack = categorical(r.gumbel(kp), active & (jnp.arange(kp) != a_stack))
    a_rot = categorical(r.gumbel(kp), visible.any(-1))
    angle_idx = categorical(r.gumbel(len(ANGLES_DEG)), visible[a_rot])
    is_stack = kind == STACK
    a = jnp.where(is_stack, a_stack, a_rot).astype(jnp.int32)
    b = jnp.where(is_stack, b_stack, a_rot).astype(jnp.int32)
    angle_word = jnp.asarray(prompts.word_ids([str(d) for d in ANGLES_DEG]))[angle_idx]
    angle = jnp.deg2rad(jnp.asarray(ANGLES_DEG, jnp.float32))[angle_idx]

    length = spec.prompt_tokens.shape[0]
    extra = self._extra_prompt(PROMPT_TEMPLATES, length, kind, a, b, angle_word)
    first = (spec.prompt_tokens, spec.prompt_img_ref, spec.prompt_mask)
    tokens, img_ref, mask = prompts.append(first, extra)
    overflow = jnp.sum(spec.prompt_mask) + jnp.sum(extra[2]) > length

    goal = dict(spec.goal, combo_kind=kind.astype(jnp.int32), combo_a=a, combo_b=b,
                combo_angle=angle, combo_angle_word=angle_word.astype(jnp.int32))
    return spec.replace(
        prompt_tokens=tokens, prompt_img_ref=img_ref, prompt_mask=mask, goal=goal,
        sampling_failed=spec.sampling_failed | ~ok | overflow,
        sampling_tries=tries_used.astype(jnp.int32))

  def _extra_prompt(self, templates, length, kind, a, b, angle_word):
    stack = prompts.build(templates[STACK], length, images={'a': 1 + a, 'b': 1 + b})
    rotate = prompts.build(templates[ROTATE], length, images={'a': 1 + a}, words={'angle': angle_word})
    return prompts.select([stack, rotate], kind)

  # ---- progress ---------------------------------------------------------------------------------
  def init_progress(self, spec) -> jax.Array:
    return jnp.concatenate([self.base.init_progress(spec), jnp.zeros((COMBO_WORDS,), jnp.int32)])

  def _split(self, progress):
    nb = progress.shape[0] - COMBO_WORDS
    extra = progress[nb:]
    snap = dict(done=extra[0] == 1, yaw=_bits_f32(extra[1]), xy=_bits_f32(extra[2:4]))
    return progress[:nb], snap

  def milestones(self, spec, progress):
    # the base task's, then the appended instruction (met only by success); the base's progress
    # words freeze when it is done, so its count stays whole from then on
    bp, _ = self._split(progress)
    reached, total = self.base.milestones(spec, bp)
    return reached, total + 1

  # ---- checks -----------------------------------------------------------------------------------
  def monitor(self, spec, pos, quat) -> jax.Array:
    return self.base.monitor(spec, pos, quat)

  def extra_done(self, spec, obj, snap_yaw, snap_xy):
    """Whether the appended instruction holds in `obj`, given a's pose when the base was done."""
    g = spec.goal
    a, b = g['combo_a'], g['combo_b']
    pa, pb = obj.pos[a], obj.pos[b]
    stacked = ((jnp.linalg.norm(pa[:2] - pb[:2]) <= STACK_XY_TOL) &
               (jnp.abs(pa[2] - pb[2] - assets.PICKABLE_HEIGHT) <= STACK_Z_TOL))
    order = jnp.asarray(assets.SYMMETRY_ORDER)[spec.shape[a]]
    turned = ((base.yaw_error(obj.yaw[a], snap_yaw + g['combo_angle'], order) <= ROTATE_YAW_TOL) &
              (jnp.linalg.norm(pa[:2] - snap_xy) <= ROTATE_XY_TOL))
    return jnp.where(g['combo_kind'] == STACK, stacked, turned)

  def check(self, spec, obj, progress, flags):
    chex.assert_shape(flags, (base.NUM_MONITOR,))
    bp, snap = self._split(progress)
    was_done = snap['done']
    b_success, b_failure, bp_new = self.base.check(spec, obj, bp, flags)
    done_now = ~was_done & b_success & (b_failure == 0)
    a = spec.goal['combo_a']
    snap_yaw = jnp.where(done_now, obj.yaw[a], snap['yaw'])
    snap_xy = jnp.where(done_now, obj.pos[a, :2], snap['xy'])
    done = was_done | done_now
    out = jnp.where(flags[0], base.FAILURE_INDEX['out_of_workspace'], 0)
    failure = jnp.where(was_done, out, b_failure).astype(jnp.int32)
    success = done & (failure == 0) & self.extra_done(spec, obj, snap_yaw, snap_xy)
    extra = jnp.concatenate([done.astype(jnp.int32)[None], _f32_bits(snap_yaw)[None], _f32_bits(snap_xy)])
    new_progress = jnp.concatenate([jnp.where(was_done, bp, bp_new), extra])
    return success, failure, new_progress

  # ---- oracle -----------------------------------------------------------------------------------
  def extra_action(self, spec, obj, snap_yaw, snap_xy):
    g = spec.goal
    a, b = g['combo_a'], g['combo_b']
    order = jnp.asarray(assets.SYMMETRY_ORDER)[spec.shape[a]]
    # Stack: line a's proxy box up with b's (boxes repeat every 90 degrees).
    stack_turn = min_turn(obj.yaw[a], obj.yaw[b], 4)
    rotate_turn = min_turn(obj.yaw[a], snap_yaw + g['combo_angle'], order)
    is_stack = g['combo_kind'] == STACK
    dest = jnp.where(is_stack, obj.pos[b, :2], snap_xy)
    turn = base.wrap_angle(jnp.where(is_stack, stack_turn, rotate_turn))
    return jnp.stack([obj.pos[a, 0], obj.pos[a, 1], 0.0, dest[0], dest[1], turn]).astype(jnp.float32)

  def oracle(self, spec, obj, progress) -> jax.Array:
    bp, snap = self._split(progress)
    return jnp.where(snap['done'], self.extra_action(spec, obj, snap['yaw'], snap['xy']),
                     self.base.oracle(spec, obj, bp))

  def subprompt(self, spec, obj, progress, length: int):
    bp, snap = self._split(progress)
    g = spec.goal
    extra = self._extra_prompt(SUBPROMPT_TEMPLATES, length, g['combo_kind'], g['combo_a'], g['combo_b'],
                               g['combo_angle_word'])
    first = self.base.subprompt(spec, obj, bp, length)
    return tuple(jnp.where(snap['done'], e, f) for e, f in zip(extra, first))
