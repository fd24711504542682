"""Instruction following (the paper's Fig. 5) with a prompt-image contrastive model trained on the benchmark.

CLIP weights cannot be downloaded, so the score comes from `PromptImageModel`, a small two-tower model
trained here on (multimodal prompt, keyframe) pairs of benchmark episodes; tables name it
CONTRASTIVE_NAME. score(image, prompt) = max(cos(image embedding, prompt embedding), 0) (CLIP-score
style; its scale cancels in the ratio), and the paper's normalized score of generation step i is

    score(generated subgoal i, prompt) / score(ground-truth final goal image, prompt).

Training pairs each prompt with its episode's final keyframe (positive) against every other episode's
final keyframe and every episode's first keyframe x_0 (negatives): the x_0 negatives teach the model
that a scene matches its instruction only once the instruction is carried out, which is what makes a
per-step curve meaningful rather than a constant.
"""
from __future__ import annotations

import functools

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from cotdiff_jax.metrics import features as featlib
from cotdiff_jax.nn import prompt as prompt_nn

CONTRASTIVE_NAME = 'benchmark-trained prompt-image contrastive model, not CLIP'
IMG_TOKEN = 1   # envs/tabletop/prompts.IMG


class ImageTower(nn.Module):
  """u8 [B, V, H, W, 3] -> f32 [B, D] (unnormalised). Also encodes the prompt's bank images."""
  widths: tuple[int, ...] = (32, 64, 128, 128)
  dim: int = 128

  @nn.compact
  def __call__(self, images):
    x = featlib.ConvTrunk(self.widths, name='trunk')(featlib.to_unit(images))
    x = x.reshape(x.shape[0], -1)             # layout matters: goals are arrangements
    return nn.Dense(self.dim, name='out')(nn.gelu(nn.Dense(self.dim, name='hidden')(x)))


class PromptTower(nn.Module):
  """Prompt arrays [B, L] and the referenced images' embeddings [B, M, D] at positions [B, M] -> [B, D]."""
  vocab_size: int
  dim: int = 128
  depth: int = 2
  heads: int = 4

  @nn.compact
  def __call__(self, tokens, mask, img_feat, img_pos, img_valid):
    chex.assert_rank([tokens, mask], 2)
    b, length = tokens.shape
    words = nn.Embed(self.vocab_size, self.dim, name='word_embed')(jnp.clip(tokens, 0, self.vocab_size - 1))
    feat = jnp.where(img_valid[..., None], img_feat, 0.0)
    x = words + jax.vmap(lambda f, p: jnp.zeros((length, self.dim)).at[p].add(f))(feat, img_pos)
    x = x + self.param('pos_embed', nn.initializers.normal(0.02), (length, self.dim))
    attn_mask = nn.make_attention_mask(mask, mask)
    for i in range(self.depth):
      h = nn.LayerNorm(name=f'ln_a{i}')(x)
      x = x + nn.MultiHeadDotProductAttention(self.heads, name=f'attn{i}')(h, h, mask=attn_mask)
      h = nn.LayerNorm(name=f'ln_m{i}')(x)
      x = x + nn.Dense(self.dim, name=f'mlp_out{i}')(nn.gelu(nn.Dense(2 * self.dim, name=f'mlp_in{i}')(h)))
    m = mask[..., None].astype(x.dtype)
    pooled = (x * m).sum(1) / jnp.maximum(m.sum(1), 1.0)
    return nn.Dense(self.dim, name='out')(nn.LayerNorm(name='ln_out')(pooled))


class PromptImageModel(nn.Module):
  """Two towers sharing one image encoder (keyframes and the prompt's images look alike)."""
  vocab_size: int
  widths: tuple[int, ...] = (32, 64, 128, 128)
  dim: int = 128
  max_images: int = 6     # prompt images encoded per prompt (the first ones, in prompt order)

  def setup(self):
    self.image = ImageTower(self.widths, self.dim)
    self.prompt = PromptTower(self.vocab_size, self.dim)
    self.log_scale = self.param('log_scale', nn.initializers.constant(np.log(10.0)), ())

  def embed_images(self, images):
    return _normalize(self.image(images))

  def embed_prompts(self, tokens, img_ref, mask, bank_images, bank_mask):
    gather = functools.partial(prompt_nn.gather_prompt_images, max_images=self.max_images)
    pos, valid, imgs = jax.vmap(gather)(tokens, img_ref, mask, bank_images, bank_mask)
    b, m = pos.shape
    feat = self.image(imgs.reshape(b * m, *imgs.shape[2:])).reshape(b, m, -1)
    return _normalize(self.prompt(tokens, mask, feat, pos, valid))

  def __call__(self, images, tokens, img_ref, mask, bank_images, bank_mask):
    return (self.embed_images(images), self.embed_prompts(tokens, img_ref, mask, bank_images, bank_mask),
            jnp.exp(self.log_scale))


def _normalize(x):
  return x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-6)


def episode_pairs(table: dict) -> dict:
  """Keyframe table -> one row per episode: first (x_0), final keyframe, prompt arrays."""
  eps, first_row = np.unique(table['episode'], return_index=True)
  last_rows = np.array([np.nonzero((table['episode'] == e) & table['last'])[0][0] for e in eps])
  out = {k: table[k][first_row] for k in ('prompt_tokens', 'prompt_img_ref', 'prompt_mask',
                                          'bank_images', 'bank_mask')}
  out['bank_images'] = featlib._pad_axis(out['bank_images'], 1 + featlib.MAX_SLOTS, 1)
  out['bank_mask'] = featlib._pad_axis(out['bank_mask'], 1 + featlib.MAX_SLOTS, 1, False)
  out['first'] = table['images'][first_row]
  out['final'] = table['images'][last_rows]
  out['episode'] = eps
  return out


def episode_pairs_from_chain(chain: dict, only_success: bool = True, episode_offset: int = 0) -> dict:
  """As episode_pairs, straight from a rollout chain (no per-keyframe copies of the prompt images)."""
  c = {k: np.asarray(v) for k, v in chain.items()}
  keep = np.nonzero(c['success'] if only_success else np.ones_like(c['success']))[0]
  last = np.maximum(c['frame_valid'].sum(1) - 1, 0)
  nb = 1 + featlib.MAX_SLOTS
  return {
      'prompt_tokens': c['prompt_tokens'][keep], 'prompt_img_ref': c['prompt_img_ref'][keep],
      'prompt_mask': c['prompt_mask'][keep],
      'bank_images': featlib._pad_axis(c['bank_images'], nb, 1)[keep],
      'bank_mask': featlib._pad_axis(c['bank_mask'], nb, 1, False)[keep],
      'first': c['frames'][keep, 0], 'final': c['frames'][keep, last[keep]],
      'episode': (keep + episode_offset).astype(np.int32),
  }


def _prompt_args(batch):
  return (batch['prompt_tokens'], batch['prompt_img_ref'], batch['prompt_mask'], batch['bank_images'],
          batch['bank_mask'])


def contrastive_loss(net: PromptImageModel, params, batch):
  """Symmetric InfoNCE; prompts also see every episode's x_0 as a negative (see module doc)."""
  e = batch['final'].shape[0]
  images = jnp.concatenate([batch['final'], batch['first']], 0)
  img, prm, scale = net.apply({'params': params}, images, *_prompt_args(batch))
  final, first = img[:e], img[e:]
  logits_p = scale * prm @ jnp.concatenate([final, first], 0).T      # [E, 2E]
  logits_i = scale * final @ prm.T                                     # [E, E]
  labels = jnp.arange(e)
  ce = lambda lg: -jnp.mean(jnp.take_along_axis(jax.nn.log_softmax(lg, -1), labels[:, None], 1))
  loss = 0.5 * (ce(logits_p) + ce(logits_i))
  acc = jnp.mean(jnp.argmax(logits_p, -1) == labels)
  return loss, {'infonce': loss, 'top1': acc, 'scale': scale}


def make_score_fn(net: PromptImageModel, params, batch_size: int = 32):
  """(images u8 [N, V, H, W, 3], prompt arrays with leading N) -> score f64 [N] = max(cos, 0)."""
  def one(images, tokens, img_ref, mask, bank_images, bank_mask):
    img, prm, _ = net.apply({'params': params}, images, tokens, img_ref, mask, bank_images, bank_mask)
    return jnp.maximum(jnp.sum(img * prm, -1), 0.0)
  apply = jax.jit(one)

  def score(images, tokens, img_ref, mask, bank_images, bank_mask):
    arrays = [np.asarray(a) for a in (images, tokens, img_ref, mask, bank_images, bank_mask)]
    # Bank slots are padded to the widest family so that one compiled function serves every task.
    arrays[4] = featlib._pad_axis(arrays[4], 1 + featlib.MAX_SLOTS, 1)
    arrays[5] = featlib._pad_axis(arrays[5], 1 + featlib.MAX_SLOTS, 1, False)
    return featlib.batched_apply(apply, arrays, batch_size).astype(np.float64)

  return score


def make_embed_fns(net: PromptImageModel, params, batch_size: int = 32):
  """(image embed fn, prompt embed fn), numpy in, unit vectors f64 [N, D] out: for all-pairs scores."""
  img = jax.jit(lambda im: net.apply({'params': params}, im, method=PromptImageModel.embed_images))
  prm = jax.jit(lambda *a: net.apply({'params': params}, *a, method=PromptImageModel.embed_prompts))

  def embed_images(images):
    return featlib.batched_apply(img, [np.asarray(images)], batch_size).astype(np.float64)

  def embed_prompts(tokens, img_ref, mask, bank_images, bank_mask):
    arrays = [np.asarray(a) for a in (tokens, img_ref, mask, bank_images, bank_mask)]
    return featlib.batched_apply(prm, arrays, batch_size).astype(np.float64)

  return embed_images, embed_prompts


def normalized_scores(score_fn, generated, final_gt, prompt: dict, eps: float = 1e-6) -> dict:
  """The paper's per-step curve for E episodes.

  generated u8 [E, N, V, H, W, 3] (subgoal i of each episode), final_gt u8 [E, V, H, W, 3], prompt:
  prompt_tokens/prompt_img_ref/prompt_mask/bank_images/bank_mask with leading E; an optional
  `valid` bool [E, N] marks generated steps that exist. Returns per-episode-step ratios [E, N] (NaN
  where invalid or the ground truth scores 0), their mean / std / count per step, the raw scores
  (`score` [E, N], NaN where not counted; `gt_score` [E]) and per step the ratio of the mean scores
  (`ratio_of_means`): the curve to plot, since a cosine score of the final image can come near 0 in a
  single episode and then that episode's ratio dominates a mean of ratios.
  """
  gen = np.asarray(generated)
  e, n = gen.shape[:2]
  valid = np.asarray(prompt.get('valid', np.ones((e, n), bool)))
  rep = lambda a: np.repeat(np.asarray(a), n, axis=0)
  args = [prompt[k] for k in ('prompt_tokens', 'prompt_img_ref', 'prompt_mask', 'bank_images', 'bank_mask')]
  s_gen = score_fn(gen.reshape(e * n, *gen.shape[2:]), *[rep(a) for a in args]).reshape(e, n)
  s_gt = score_fn(np.asarray(final_gt), *args)
  ok = valid & (s_gt[:, None] > eps)
  ratio = np.where(ok, s_gen / np.maximum(s_gt[:, None], eps), np.nan)
  count = ok.sum(0)
  with np.errstate(invalid='ignore'):
    mean = np.where(count > 0, np.nansum(ratio, 0) / np.maximum(count, 1), np.nan)
    std = np.array([np.nanstd(ratio[:, i]) if count[i] else np.nan for i in range(n)])
  score = np.where(ok, s_gen, np.nan)
  return dict(ratio=ratio, mean=mean, std=std, count=count, gt_score=s_gt, score=score,
              ratio_of_means=ratio_of_mean_scores(score, s_gt))


def ratio_of_mean_scores(score, gt_score) -> np.ndarray:
  """f [N]: per step, the summed scores of the counted subgoals (score [E, N], NaN = not counted)
  over the summed final-image scores (gt_score [E]) of the same episodes; NaN where none counts."""
  score = np.asarray(score, np.float64)
  counted = np.isfinite(score)
  num = np.where(counted, score, 0.0).sum(0)
  den = np.where(counted, np.asarray(gt_score, np.float64)[:, None], 0.0).sum(0)
  # A step no episode counts has den 0, so den > 0 alone marks the steps with a ratio.
  return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
