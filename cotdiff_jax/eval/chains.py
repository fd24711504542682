"""Subgoal chains generated over oracle episodes, for image fidelity (the paper's Table 3).

Two ways to run the planner E over an oracle chain x_0..x_N (issue 5):
  teacher_forced  subgoal k = E(x_0, x_k, P): every step starts from the true previous keyframe
  autoregressive  subgoal k = E(x_0, x^_k, P), x^_0 = x_0: the whole chain from x_0, each step from the
                  planner's own previous subgoal (what an open-loop robot would get)
Generated subgoal k is compared with the true keyframe x_{k+1} wherever the oracle made step k.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from cotdiff_jax import models as models_lib
from cotdiff_jax import planner as planner_lib

MODES = ('teacher_forced', 'autoregressive')


def make_generator(models, settings: planner_lib.PlannerSettings | None = None, use_align: bool = True):
  """generate(planner_params, chain, keys, mode) -> u8 [B, N, V, H, W, 3]: subgoal k for each of the
  chain's N steps (keys [B], one per episode; step k samples with fold_in(key, k), so both modes draw the
  same noise). Steps the oracle did not make are generated too (`pairs` masks them out). The sampler is
  compiled once per generator and chain shape, however many batches and modes it serves."""
  settings = settings or planner_lib.PlannerSettings()

  context = jax.jit(models.episode_context)

  @jax.jit
  def sample(pp, x0, cond, ctx, keys):
    gen = planner_lib.sample_subgoal(models, pp, x0, cond, None, keys, settings, use_align=use_align,
                                     context=ctx)
    return models_lib.to_uint8(gen)

  def generate(planner_params, chain: dict, keys, mode: str) -> np.ndarray:
    if mode not in MODES:
      raise ValueError(f'mode must be one of {MODES}, got {mode!r}')
    frames = np.asarray(chain['frames'])
    prompt = models_lib.Prompt.from_batch(chain)
    x0 = jnp.asarray(frames[:, 0])
    ctx = context(planner_params, x0, prompt)   # x_0 and the prompt are the whole chain's
    cond, out = x0, []
    for k in range(frames.shape[1] - 1):
      if mode == 'teacher_forced':
        cond = jnp.asarray(frames[:, k])
      step_keys = jax.vmap(lambda key: jax.random.fold_in(key, k))(keys)
      cond = sample(planner_params, x0, cond, ctx, step_keys)
      out.append(np.asarray(cond))
    return np.stack(out, 1)
  return generate


def sampler_keys(seed: int, start: int, n: int):
  """Sampler keys [n] of eval episodes start..start+n-1: fold_in(key(seed), episode index), so every
  tool that generates chains draws the same noise for the same episode."""
  return jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(np.arange(start, start + n))


def pairs(generated: np.ndarray, chain: dict) -> tuple[np.ndarray, np.ndarray]:
  """(generated, true) keyframes of the steps the oracle made: u8 [M, V, H, W, 3] each."""
  valid = np.asarray(chain['frame_valid'])[:, 1:].astype(bool)
  return generated[valid], np.asarray(chain['frames'])[:, 1:][valid]


def imagined_shard(generate, planner_params, arrays: dict, first_episode: int, seed: int) -> np.ndarray:
  """u8 [E, N, V, H, W, 3]: the teacher-forced subgoal of every step of one dataset shard (episodes
  first_episode.. of its dataset; sampler keys as `sampler_keys(seed, first_episode, E)`), zeros past
  the last step any episode of the shard made, which training never samples
  (experiments.imagine_subgoals)."""
  valid = np.asarray(arrays['action_valid']).astype(bool)
  e, n = valid.shape
  last = int(valid.any(0).nonzero()[0].max()) + 1 if valid.any() else 0
  out = np.zeros((e, n) + arrays['frames'].shape[2:], np.uint8)
  if last:
    chain = dict(arrays, frames=arrays['frames'][:, :last + 1])
    out[:, :last] = generate(planner_params, chain, sampler_keys(seed, first_episode, e), 'teacher_forced')
  return out


def endpoint_errors(action, oracle) -> tuple[np.ndarray, np.ndarray]:
  """(start, end) xy distances f32 [M] of primitives f32 [M, 6] to the oracle's (pick / push start,
  place / push end; yaws ignored)."""
  action, oracle = np.asarray(action), np.asarray(oracle)
  return (np.linalg.norm(action[:, 0:2] - oracle[:, 0:2], axis=-1),
          np.linalg.norm(action[:, 3:5] - oracle[:, 3:5], axis=-1))


def endpoint_summary(action, oracle, tol: float) -> dict:
  """Median start and end distances and the share of primitives with both within tol (m)."""
  start, end = endpoint_errors(action, oracle)
  return dict(start_median=float(np.median(start)), end_median=float(np.median(end)),
              both_within_tol=float(np.mean((start <= tol) & (end <= tol))), n=int(start.size))
