"""The step selector: which step comes next, said as a sub-prompt, read off S's tokens.

Why: with the benchmark's privileged sub-prompts the same E and F solve 80% of L1 against CoTDiffusion's
63% (docs/results.md, session 47): what holds CoTDiffusion back is choosing the next step from the whole
prompt, not drawing or executing it. The selector makes that choice an explicit, supervised output: from
S(x_0, x_i, P), the encoded prompt and the images of the object bank it predicts the step's sub-prompt
("put {obj} into {base} .") position by position, trained on the sub-prompts the oracle's rollouts carry.
E (trained on sub-prompts) then draws the subgoal the predicted sub-prompt names. Not in the paper.

Inputs (D width; Na = S's tokens, L' = encoded prompt tokens, Kb = 1+K bank slots, Ls = sub-prompt length):
  z_align [B, Na, D], prompt [B, L', D] with mask [B, L'], bank [B, Kb, D] (one pooled V token per bank
  image) with bank_mask [B, Kb]; optionally frames = (V(x_0), V(x_i)) [B, Na, D] each (model config
  selector.frame_tokens), the patch tokens of the start and the current frame, so that the head can see
  where each bank object stands now against where it started (S's tokens are trained for what moves
  next, not for what is done).
Output: {'tokens': f32 [B, Ls, vocab] word logits (PAD where the sub-prompt has ended),
         'ref': f32 [B, Ls, Kb] pointer logits over the bank slots (read where the word is <img>),
         and with done_head (model config selector.done_head) 'done': f32 [B, Kb], the logit that the
         slot's object has already been moved in this episode (done_loss)}.
With memory (model config selector.memory) the head also takes `memory` bool [B, Kb, 2]: the bank slots
the episode's earlier sub-prompts named (subprompt_slots: channel 0 as the object to move, 1 as any other
image), added to each bank token through a learned embedding. Trained on the oracle's earlier sub-prompts
(memory_before), carried by the closed loop from the selector's own choices.
With copy_pointer (model config selector.copy_pointer) the bank-slot logits are a learned mixture, per
sub-prompt position, of the pointer over the bank tokens and a copy of one of the prompt's own image
tokens, mapped to the bank slot it shows by the prompt's img_ref (`prompt_ref` i32 [B, L], -1 at words;
the first L of the L' encoded positions are the prompt's own). Why: most sub-prompts name an object the
prompt shows, and the prompt already says which bank slot that image is; matching its pooled token
against every bank token through the fusion layers is lossy where objects look alike (the 8-task gpu
selector names manipulate_old_neighbor's first object, the prompt's first image, in 0.50 of oracle
steps, docs/training.md, session 53). 'ref' is then a log-probability over the slots.
With locate (model config selector.locate) each bank object is also found in x_0 and in x_i: its bank token,
projected, attends over each view's patch tokens of the frame (`locate_frames` = (V(x_0), V(x_i)), grid
`frame_grid` = (views, h, w)), and the expected patch row and column and the peak attention of every view
and both frames are embedded and added to the bank token (locate_features). Why: manipulate_old_neighbor's
second step names the object that stood next to the first one at x_0, a relation between positions, and
the 8-task gpu selector is at chance there (0.24 of oracle steps against 0.25 for a random one of the four
left): pooled bank tokens carry no position, and S's tokens are trained for what moves, not for where
things were.
Memory is what the done head could not learn: at tiny and at the gpu preset it did not tell which of two
like objects was already in the base (docs/results_cpu_tiny.md, session 51), which a receding-horizon
loop knows from its own earlier steps. Its cost: a step that moved the wrong object still counts as done
(the loop forgets only a choice whose step changed nothing, planner.carry_memory).
The done head is supervised progress: at tiny scale the pointer, shown the frames, still did not tell
which of two equally worded objects was already in the base (docs/training.md, session 50); its target
comes from the rollouts' moved masks, so it costs no labels. Its probability also enters the pointer,
weighted per sub-prompt position by a learned coefficient (zero at init).
A pointer, not a class per slot index: a slot index means a different object in every episode, the
bank image is what says which one it is. Each bank token also carries a learned embedding of its slot
index, because the oracle breaks ties by it (same_texture and same_shape move the lowest-index object
still to do): without it the target among equally valid objects is noise to the head.
"""
from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from cotdiff_jax.nn import layers
from cotdiff_jax.nn.prompt import IMG

PAD = 0      # prompts.PAD; duplicated to keep nn/ free of env imports at module load (a test checks both)
NEG = -1e9   # logit of a bank slot that holds no image
MAX_SLOTS = 16   # bank slots the slot-index embedding covers (the benchmark's largest bank, reasoning's, holds 13)


class StepSelector(nn.Module):
  length: int
  vocab_size: int
  depth: int
  heads: int
  dtype: jnp.dtype = jnp.float32
  done_head: bool = False
  memory: bool = False
  copy_pointer: bool = False
  locate: bool = False
  frame_grid: tuple = ()   # (views, h, w) of V's patch tokens; needed by locate

  @nn.compact
  def __call__(self, z_align, prompt, prompt_mask, bank, bank_mask, frames=None, memory=None, prompt_ref=None,
               locate_frames=None):
    b, na, d = z_align.shape
    chex.assert_shape(prompt, (b, None, d))
    chex.assert_shape(bank, (b, None, d))
    chex.assert_shape(bank_mask, bank.shape[:2])
    queries = self.param('queries', nn.initializers.normal(0.02), (self.length, d), jnp.float32)
    seg = self.param('segment_embed', nn.initializers.normal(0.02), (4, d), jnp.float32)
    kb = bank.shape[1]
    if kb > MAX_SLOTS:
      raise ValueError(f'the bank holds {kb} slots; the step selector covers at most {MAX_SLOTS}')
    slot = self.param('slot_embed', nn.initializers.normal(0.02), (MAX_SLOTS, d), jnp.float32)[:kb]
    dt = self.dtype
    bank = bank + seg[3] + slot
    if self.memory:
      if memory is None:
        raise ValueError('this step selector reads memory (model config selector.memory): pass the bank '
                         "slots the episode's earlier sub-prompts named (memory_before / subprompt_slots)")
      chex.assert_shape(memory, (b, kb, 2))
      embed = self.param('memory_embed', nn.initializers.normal(0.02), (2, d), jnp.float32)
      bank = bank + memory.astype(jnp.float32) @ embed
    if self.locate:
      if locate_frames is None or len(self.frame_grid) != 3:
        raise ValueError('this step selector finds the bank objects in x_0 and x_i (model config '
                         'selector.locate): pass locate_frames = (V(x_0), V(x_i)) and frame_grid')
      feats = locate_features(bank, locate_frames, self.frame_grid, d)
      # zero init: a selector grown with locate starts as one without
      bank = bank + nn.Dense(d, kernel_init=nn.initializers.zeros, name='locate_embed')(feats)
    q = jnp.broadcast_to(queries + seg[0], (b, self.length, d)).astype(dt)
    x = jnp.concatenate([q, (z_align + seg[1]).astype(dt), (prompt + seg[2]).astype(dt),
                         bank.astype(dt)], 1)
    mask = jnp.concatenate([jnp.ones((b, self.length + na), bool), prompt_mask, bank_mask], 1)
    if frames is not None:
      # A parameter of its own, not two more rows of segment_embed: selectors trained without frame
      # tokens keep their parameter shapes.
      fseg = self.param('frame_segment', nn.initializers.normal(0.02), (2, d), jnp.float32)
      chex.assert_shape(frames, ((b, None, d), (b, None, d)))
      x = jnp.concatenate([x] + [(f + fseg[k]).astype(dt) for k, f in enumerate(frames)], 1)
      mask = jnp.concatenate([mask] + [jnp.ones(f.shape[:2], bool) for f in frames], 1)
    x = layers.Fusion(self.depth, self.heads, dt)(layers.zero_padding(x, mask), mask)
    nb = self.length + na + prompt.shape[1]
    qo, bo = x[:, :self.length], x[:, nb:nb + kb]
    words = nn.Dense(self.vocab_size, dtype=dt, name='word_head')(qo)
    ref = attention_logits(qo, bo, d, dt, 'ref_query', 'ref_key')
    out = {'tokens': words.astype(jnp.float32)}
    if self.done_head:
      # Two layers, not one: 'already in the base' is no linear function of a bank token's appearance.
      h = nn.gelu(nn.Dense(d, dtype=dt, name='done_hidden')(bo))
      out['done'] = nn.Dense(1, dtype=dt, name='done_head')(h)[..., 0].astype(jnp.float32)
      # Each position weighs "already done" into its pointer with a coefficient of its own: same_texture's
      # object to move is one not done yet, a restore step's one that is. Behind stop_gradient, so the
      # done head stays what its labels say.
      weight = nn.Dense(1, dtype=dt, name='done_weight', kernel_init=nn.initializers.zeros)(qo)
      ref = ref + weight.astype(jnp.float32) * jax.nn.sigmoid(jax.lax.stop_gradient(out['done']))[:, None, :]
    if self.copy_pointer:
      if prompt_ref is None:
        raise ValueError('this step selector copies prompt images (model config selector.copy_pointer): '
                         "pass the prompt's img_ref as prompt_ref")
      chex.assert_shape(prompt_ref, (b, None))
      po = x[:, self.length + na:self.length + na + prompt_ref.shape[1]]
      copy = attention_logits(qo, po, d, dt, 'copy_query', 'copy_key')
      ref = mix_copy_pointer(ref, copy, prompt_ref, prompt_mask[:, :prompt_ref.shape[1]],
                             bank_mask, nn.Dense(1, dtype=dt, name='copy_gate')(qo)[..., 0].astype(jnp.float32))
    out['ref'] = jnp.where(bank_mask[:, None, :], ref, NEG)
    return out


def patch_centres(h: int, w: int):
  """f32 [h*w, 2]: each patch's (row, col) centre in [-1, 1], in V's row-major token order."""
  r = (jnp.arange(h, dtype=jnp.float32) + 0.5) / h * 2 - 1
  c = (jnp.arange(w, dtype=jnp.float32) + 0.5) / w * 2 - 1
  return jnp.stack(jnp.meshgrid(r, c, indexing='ij'), -1).reshape(h * w, 2)


def soft_locations(query, keys, grid):
  """f32 [B, Kb, views, 3]: where each query (f32 [B, Kb, D]) looks in each view of a frame (keys f32
  [B, views*h*w, D], grid (views, h, w)): the attention-weighted (row, col) patch centre and the peak
  attention weight, the softmax taken over each view's patches alone."""
  nv, h, w = grid
  b, kb, d = query.shape
  chex.assert_shape(keys, (b, nv * h * w, d))
  att = jnp.einsum('bkd,bnd->bkn', query, keys).astype(jnp.float32) / jnp.sqrt(float(d))
  att = jax.nn.softmax(att.reshape(b, kb, nv, h * w), -1)
  where = att @ patch_centres(h, w)                                       # [B, Kb, views, 2]
  return jnp.concatenate([where, att.max(-1, keepdims=True)], -1)


def locate_features(bank, frames, grid, d: int):
  """f32 [B, Kb, 2*views*3]: soft_locations of every bank token in x_0 and in x_i, flattened. Called inside
  StepSelector's compact scope, so 'locate_query' and 'locate_key' (shared by both frames) are its."""
  q = nn.Dense(d, name='locate_query')(bank.astype(jnp.float32))
  key = nn.Dense(d, name='locate_key')
  b, kb = bank.shape[:2]
  found = [soft_locations(q, key(f.astype(jnp.float32)), grid).reshape(b, kb, -1) for f in frames]
  return jnp.concatenate(found, -1)


def attention_logits(queries, keys, d: int, dtype, query_name: str, key_name: str):
  """f32 [B, Lq, Lk]: scaled dot products of projected queries [B, Lq, D] and keys [B, Lk, D] (the
  pointer over the bank tokens, the copy over the prompt's). Called inside StepSelector's compact scope,
  so the two Dense layers, named as given, are the selector's."""
  q = nn.Dense(d, dtype=dtype, name=query_name)(queries)
  k = nn.Dense(d, dtype=dtype, name=key_name)(keys)
  return jnp.einsum('bld,bkd->blk', q, k).astype(jnp.float32) / jnp.sqrt(float(d))


def slot_log_probs_from_prompt(copy, prompt_ref, prompt_mask, bank_mask):
  """f32 [B, Ls, Kb]: log p(slot) of copying a prompt image (copy f32 [B, Ls, L] logits over prompt
  positions; prompt_ref i32 [B, L] the bank slot each position shows, -1 at words): a slot's mass is that
  of every prompt position showing it. NEG where no valid prompt image shows the slot."""
  kb = bank_mask.shape[1]
  shows = ((prompt_ref[..., None] == jnp.arange(kb)) & prompt_mask[..., None]
           & bank_mask[:, None, :])                                          # [B, L, Kb]
  logp = jax.nn.log_softmax(jnp.where(shows.any(-1)[:, None, :], copy, NEG), -1)   # over prompt images
  per_slot = jax.nn.logsumexp(logp[..., None] + jnp.where(shows, 0.0, NEG)[:, None], axis=2)
  return jnp.where(shows.any(1)[:, None, :], per_slot, NEG)


def mix_copy_pointer(ref, copy, prompt_ref, prompt_mask, bank_mask, gate):
  """log( sigmoid(gate) p_copy + (1 - sigmoid(gate)) p_pointer ) [B, Ls, Kb]: ref the pointer's logits
  over the bank, copy the logits over prompt positions, gate f32 [B, Ls]. A prompt without images copies
  nothing: the pointer alone."""
  log_pointer = jax.nn.log_softmax(jnp.where(bank_mask[:, None, :], ref, NEG), -1)
  log_copy = slot_log_probs_from_prompt(copy, prompt_ref, prompt_mask, bank_mask)
  has = (log_copy > 0.5 * NEG).any(-1, keepdims=True)
  g = gate[..., None]
  mixed = jnp.logaddexp(jax.nn.log_sigmoid(g) + log_copy, jax.nn.log_sigmoid(-g) + log_pointer)
  return jnp.where(has, mixed, log_pointer)


def done_loss(done_logits, done, bank_mask, balance: bool = False):
  """(loss, metrics): binary cross-entropy of the done head (done_logits f32 [B, Kb]) against `done`
  (bool [B, Kb], data.moved_before) over the object slots of the bank (bank_mask, slot 0 the goal scene
  excluded); balance: the mean of the done slots' and the other slots' means instead (about one slot
  in ten is done). metrics: done_acc over those slots, done_recall over the slots already done (most
  slots are not, so the accuracy alone would flatter a head that never says done)."""
  chex.assert_equal_shape([done_logits, done, bank_mask])
  use = bank_mask & (jnp.arange(done.shape[1]) > 0)[None]
  bce = optax.sigmoid_binary_cross_entropy(done_logits, done.astype(jnp.float32))
  n = jnp.maximum(use.sum(), 1)
  ok = (done_logits > 0) == done
  pos, neg = use & done, use & ~done
  n_pos = jnp.maximum(pos.sum(), 1)
  metrics = {'done_acc': jnp.sum(ok & use) / n, 'done_recall': jnp.sum(ok & pos) / n_pos}
  if not balance:
    return jnp.sum(jnp.where(use, bce, 0.0)) / n, metrics
  mean_neg = jnp.sum(jnp.where(neg, bce, 0.0)) / jnp.maximum(neg.sum(), 1)
  mean_pos = jnp.sum(jnp.where(pos, bce, 0.0)) / n_pos
  return jnp.where(pos.any(), 0.5 * (mean_pos + mean_neg), mean_neg), metrics


def decode_subprompt(logits: dict):
  """(tokens, img_ref, mask) i32/i32/bool [B, Ls]: the most likely word at each position, cut at the first
  PAD (a sub-prompt has no gaps), and for each <img> the most likely bank slot (-1 elsewhere)."""
  tokens = jnp.argmax(logits['tokens'], -1).astype(jnp.int32)
  mask = jnp.cumsum(tokens == PAD, axis=-1) == 0
  tokens = jnp.where(mask, tokens, PAD)
  ref = jnp.where(tokens == IMG, jnp.argmax(logits['ref'], -1), -1).astype(jnp.int32)
  return tokens, ref, mask


def selector_loss(logits: dict, tokens, img_ref, mask, ref_weight: float = 1.0, allowed=None):
  """(loss, metrics) against the rollouts' sub-prompts (tokens / img_ref / mask [B, Ls]): cross-entropy of
  the word at every position (PAD after the end), plus ref_weight x that of the bank slot at each <img>.
  allowed (bool [B, Kb], optional): the bank slots the first image token (the object to move) may name,
  as allowed_first_objects gives; there the term is minus the log of their summed probability, so that
  the head is not taught the oracle's tie-break between equally valid objects. With each row one-hot at
  the target's slot it is the plain cross-entropy.
  metrics: word_acc (positions), ref_acc (<img> positions) and exact (whole sub-prompts right, which is
  what E is shown), all against the oracle's choice; with `allowed` also exact_set (right_up_to_order)."""
  b, ls = tokens.shape
  chex.assert_shape(logits['tokens'], (b, ls, None))
  chex.assert_shape(logits['ref'], (b, ls, None))
  target = jnp.where(mask, tokens, PAD)
  word_ce = optax.softmax_cross_entropy_with_integer_labels(logits['tokens'], target)
  is_ref = mask & (tokens == IMG)
  ref_target = jnp.clip(img_ref, 0, logits['ref'].shape[-1] - 1)
  ref_ce = optax.softmax_cross_entropy_with_integer_labels(logits['ref'], ref_target)
  if allowed is not None:
    chex.assert_shape(allowed, (b, logits['ref'].shape[-1]))
    first = jnp.arange(ls)[None] == jnp.argmax(is_ref, -1)[:, None]
    ref = logits['ref']
    set_ce = (jax.nn.logsumexp(ref, -1)
              - jax.nn.logsumexp(jnp.where(allowed[:, None, :], ref, NEG), -1))
    ref_ce = jnp.where(first & allowed.any(-1)[:, None], set_ce, ref_ce)
  n_ref = jnp.maximum(is_ref.sum(), 1)
  loss = word_ce.mean() + ref_weight * jnp.sum(jnp.where(is_ref, ref_ce, 0.0)) / n_ref
  pred = decode_subprompt(logits)
  pred_tok, pred_ref, _ = pred
  word_ok = pred_tok == target
  ref_ok = pred_ref == jnp.where(is_ref, img_ref, -1)
  metrics = {'word_acc': word_ok.mean(), 'ref_acc': jnp.sum(ref_ok & is_ref) / n_ref,
             'exact': jnp.mean(jnp.all(word_ok & ref_ok, axis=-1))}
  if allowed is not None:
    metrics['exact_set'] = jnp.mean(right_up_to_order(pred, (tokens, img_ref, mask), allowed))
  return loss, jax.tree.map(lambda x: x.astype(jnp.float32), metrics)


def first_image_slot(tokens, img_ref, mask):
  """i32 [...]: the bank slot of each sub-prompt's first image token (the object it moves in every
  template of the benchmark), -1 where it has none. tokens / img_ref / mask [..., Ls]."""
  is_ref = mask & (tokens == IMG)
  first = jnp.argmax(is_ref, -1)
  slot = jnp.take_along_axis(img_ref, first[..., None], -1)[..., 0]
  return jnp.where(is_ref.any(-1), slot, -1).astype(jnp.int32)


def subprompt_slots(tokens, img_ref, mask, kb: int):
  """bool [..., kb, 2]: the bank slots a sub-prompt names (tokens / img_ref / mask [..., Ls]): channel 0 the
  object to move (its first image token), channel 1 any of its other images (a base, a destination)."""
  is_ref = mask & (tokens == IMG)
  first = is_ref & (jnp.arange(tokens.shape[-1]) == jnp.argmax(is_ref, -1)[..., None])
  names = img_ref[..., None] == jnp.arange(kb)                              # [..., Ls, kb]
  return jnp.stack([jnp.any(first[..., None] & names, -2), jnp.any((is_ref & ~first)[..., None] & names, -2)], -1)


def memory_before(tokens, img_ref, mask, valid, step, kb: int):
  """bool [B, kb, 2]: the selector's memory at step `step` (i32 [B]) taught from the episode's own
  sub-prompts (tokens / img_ref / mask [B, N, Ls], valid bool [B, N]): the slots subprompt_slots names in
  any valid step before it. The closed loop builds the same from the selector's own choices, one step at
  a time (ClosedLoop.plan)."""
  b, n, _ = tokens.shape
  chex.assert_shape(valid, (b, n))
  before = valid & (jnp.arange(n)[None] < step[:, None])
  return jnp.any(before[..., None, None] & subprompt_slots(tokens, img_ref, mask, kb), 1)


def right_up_to_order(pred, target, allowed):
  """bool [B]: the predicted sub-prompt is the target's but for its first image token (the object to
  move), which may be any bank slot `allowed` marks (bool [B, Kb]). pred / target: (tokens, img_ref,
  mask) [B, Ls] each, as decode_subprompt gives. With `allowed` the objects the oracle's episode moves
  from this step on, this is the accuracy a target indifferent to the oracle's tie-break would score
  (an upper bound where the order matters, as in pick_in_order_then_restore)."""
  p_tok, p_ref, _ = pred
  tokens, img_ref, mask = target
  is_ref = mask & (tokens == IMG)
  pos = jnp.argmax(is_ref, -1)[:, None]                         # the first image token
  first = jnp.arange(tokens.shape[-1])[None] == pos
  rest_ok = jnp.where(is_ref & ~first, p_ref == img_ref, True)
  p_slot = jnp.take_along_axis(p_ref, pos, -1)[:, 0]
  first_ok = jnp.take_along_axis(allowed, jnp.clip(p_slot, 0)[:, None], -1)[:, 0] & (p_slot >= 0)
  first_ok = jnp.where(first_image_slot(tokens, img_ref, mask) >= 0, first_ok, True)
  return jnp.all(p_tok == jnp.where(mask, tokens, PAD), -1) & jnp.all(rest_ok, -1) & first_ok


def allowed_first_objects(tokens, img_ref, mask, valid, step, order_free, kb: int):
  """bool [B, kb]: the bank slots that step `step`'s sub-prompt may name as the object to move. Always
  its own first image slot; where order_free (bool [B], the task's attribute), also that of every later
  valid step whose sub-prompt is the same but for that slot (same_texture: "put {obj} into {base} ."
  for each object still to do). tokens / img_ref / mask [B, N, Ls]: the episode's sub-prompts (step
  axis N); valid bool [B, N]; step i32 [B]; kb: the bank's slot count (bank_mask's width). A step
  without an image token allows nothing."""
  b, n, ls = tokens.shape
  chex.assert_shape((img_ref, mask), (b, n, ls))
  chex.assert_shape(valid, (b, n))
  pick = lambda a: jnp.take_along_axis(a, step[:, None, None], 1)          # [B, 1, Ls]
  cur_tok, cur_ref, cur_mask = pick(tokens), pick(img_ref), pick(mask)
  cur_is_ref = cur_mask & (cur_tok == IMG)
  first = (jnp.arange(ls) == jnp.argmax(cur_is_ref, -1)[..., None]) & cur_is_ref
  same = jnp.all((tokens == cur_tok) & (mask == cur_mask) & ((img_ref == cur_ref) | first), -1)
  j = jnp.arange(n)[None]
  use = valid & same & jnp.where(order_free[:, None], j >= step[:, None], j == step[:, None])
  slots = first_image_slot(tokens, img_ref, mask)                          # [B, N]
  return jnp.any(use[..., None] & (slots[..., None] == jnp.arange(kb)), 1)
