"""Multimodal prompts as fixed-shape arrays.

A prompt is a sequence of L tokens. Each token is either a word (an id from `vocab.txt`) or an image
placeholder (id IMG) that points into the episode's image bank:

  tokens   int32 [L]   word ids; PAD (0) after the end, IMG (1) for images
  img_ref  int32 [L]   bank index for IMG tokens, -1 elsewhere
  mask     bool  [L]   True for real tokens (words and images)

The image bank of an episode is `bank_images uint8 [1 + K, V, H, W, 3]`: index 0 is the goal-scene
image (tasks that show one; else unused), index 1 + k is the single-object crop of slot k.

Templates are static strings; `{name}` marks an image placeholder filled with a (traced) bank index,
`{word:name}` a word chosen at run time (a traced word id). Punctuation is tokenised as words.
"""
from __future__ import annotations

import functools
import os
import re

import jax.numpy as jnp
import numpy as np

PAD, IMG, UNK = 0, 1, 2
SCENE_BANK_INDEX = 0
_VOCAB_FILE = os.path.join(os.path.dirname(__file__), 'vocab.txt')
_TOKEN_RE = re.compile(r'\{word:(\w+)\}|\{(\w+)\}|[A-Za-z0-9_\-]+|[.,]')


@functools.lru_cache(maxsize=None)
def vocabulary() -> tuple[str, ...]:
  with open(_VOCAB_FILE) as f:
    words = tuple(w.strip() for w in f if w.strip())
  if words[:3] != ('<pad>', '<img>', '<unk>'):
    raise ValueError(f'{_VOCAB_FILE}: must start with <pad>, <img>, <unk>')
  if len(set(words)) != len(words):
    raise ValueError(f'{_VOCAB_FILE}: duplicate words')
  return words


@functools.lru_cache(maxsize=None)
def _word_index() -> dict[str, int]:
  return {w: i for i, w in enumerate(vocabulary())}


def vocab_size() -> int:
  return len(vocabulary())


def word_id(word: str) -> int:
  """Static id of a word; a word missing from vocab.txt is an error (not silently <unk>)."""
  try:
    return _word_index()[word.lower()]
  except KeyError:
    raise KeyError(f'word {word!r} is not in {_VOCAB_FILE}; add it there') from None


def word_ids(words) -> np.ndarray:
  return np.array([word_id(w) for w in words], np.int32)


def _parse(template: str):
  parts = []
  for m in _TOKEN_RE.finditer(template):
    if m.group(1):
      parts.append(('word', m.group(1)))
    elif m.group(2):
      parts.append(('img', m.group(2)))
    else:
      parts.append(('lit', m.group(0).lower()))
  return parts


def template_words(template: str) -> list[str]:
  """The literal words of a template (for building and checking the vocabulary)."""
  return [v for k, v in _parse(template) if k == 'lit']


def build(template: str, length: int, images: dict | None = None, words: dict | None = None):
  """Fixed-shape prompt arrays from a static template and traced fillers.

  images: name -> bank index (int or traced int32 scalar); words: name -> word id (traced ok).
  Returns (tokens, img_ref, mask), each of shape [length].
  """
  images, words = images or {}, words or {}
  parts = _parse(template)
  if len(parts) > length:
    raise ValueError(f'template needs {len(parts)} tokens, prompt length is {length}: {template!r}')
  tok, ref = [], []
  for kind, v in parts:
    if kind == 'lit':
      tok.append(jnp.int32(word_id(v))); ref.append(jnp.int32(-1))
    elif kind == 'word':
      tok.append(jnp.asarray(words[v], jnp.int32)); ref.append(jnp.int32(-1))
    else:
      tok.append(jnp.int32(IMG)); ref.append(jnp.asarray(images[v], jnp.int32))
  n = len(parts)
  pad = length - n
  tokens = jnp.concatenate([jnp.stack(tok), jnp.full((pad,), PAD, jnp.int32)])
  img_ref = jnp.concatenate([jnp.stack(ref), jnp.full((pad,), -1, jnp.int32)])
  mask = jnp.arange(length) < n
  return tokens, img_ref, mask


def select(cases, index):
  """Pick one of several prompts (each a (tokens, img_ref, mask) triple) by a traced index."""
  stacked = [jnp.stack(x) for x in zip(*cases)]
  return tuple(a[index] for a in stacked)


def append(first, second):
  """Concatenate two prompts of the same length (the second's real tokens follow the first's)."""
  t1, r1, m1 = first
  t2, r2, m2 = second
  length = t1.shape[0]
  n1 = jnp.sum(m1)
  idx = jnp.arange(length)
  src = jnp.clip(idx - n1, 0, length - 1)
  use2 = (idx >= n1) & m2[src]
  tokens = jnp.where(m1, t1, jnp.where(use2, t2[src], PAD))
  img_ref = jnp.where(m1, r1, jnp.where(use2, r2[src], -1))
  return tokens, img_ref, m1 | use2


def to_string(tokens, img_ref, mask, bank_labels=None) -> str:
  """Readable form for logs and figures, e.g. 'put [img:obj2] into [img:obj5] .'"""
  vocab = vocabulary()
  out = []
  for t, r, m in zip(np.asarray(tokens), np.asarray(img_ref), np.asarray(mask)):
    if not m:
      continue
    if t == IMG:
      r = int(r)
      label = bank_labels[r] if bank_labels is not None else ('scene' if r == SCENE_BANK_INDEX else f'obj{r - 1}')
      out.append(f'[img:{label}]')
    else:
      out.append(vocab[int(t)])
  s = ' '.join(out).replace(' .', '.').replace(' ,', ',')
  return s[:1].upper() + s[1:]
