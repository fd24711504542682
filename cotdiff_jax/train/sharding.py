"""Data parallelism: one 'data' mesh axis over every visible device, batch split along its first
axis, parameters replicated. The config names the per-device batch (weak scaling); the global batch
is per_device x number of devices. Multi-host: call maybe_initialize_distributed() first thing.
"""
from __future__ import annotations

import os
from typing import Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA = 'data'
_initialized = False


def maybe_initialize_distributed() -> bool:
  """Starts jax.distributed when this process is one of several; a no-op on one host.

  Several processes are recognised from JAX's own variables (JAX_COORDINATOR_ADDRESS with
  JAX_NUM_PROCESSES and JAX_PROCESS_ID) or a multi-task SLURM / Open MPI launch, whose
  settings jax.distributed detects itself. Must run before any other JAX call. Returns whether
  distributed mode is on.
  """
  global _initialized
  if _initialized:
    return True
  env = os.environ
  if env.get('JAX_COORDINATOR_ADDRESS'):
    jax.distributed.initialize(coordinator_address=env['JAX_COORDINATOR_ADDRESS'],
                               num_processes=int(env['JAX_NUM_PROCESSES']),
                               process_id=int(env['JAX_PROCESS_ID']))
  elif int(env.get('SLURM_NTASKS', '1')) > 1 or int(env.get('OMPI_COMM_WORLD_SIZE', '1')) > 1:
    jax.distributed.initialize()
  else:
    return False
  _initialized = True
  return True


def make_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
  devices = list(jax.devices() if devices is None else devices)
  return Mesh(np.asarray(devices), (DATA,))


def global_batch_size(per_device: int, mesh: Mesh) -> int:
  if per_device < 1:
    raise ValueError(f'per-device batch must be >= 1, got {per_device}')
  return per_device * mesh.size


def batch_sharding(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P(DATA))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def _check_divisible(batch, n: int, what: str) -> None:
  for path, x in jax.tree_util.tree_leaves_with_path(batch):
    lead = np.shape(x)[0] if np.ndim(x) else None
    if lead is None or lead % n:
      raise ValueError(
          f'batch leaf {jax.tree_util.keystr(path)} has leading size {lead}, which does not divide '
          f'over {n} {what}; set the per-device batch so that global = per_device x {n}')


def shard_batch(batch, mesh: Mesh):
  """Places a host batch on the mesh, split along the first axis.

  One process: `batch` is the global batch. Several processes: `batch` is this process's slice and
  the global batch is assembled from every process's slice (jax.make_array_from_process_local_data).
  """
  sharding = batch_sharding(mesh)
  if jax.process_count() == 1:
    _check_divisible(batch, mesh.size, 'devices')
    return jax.device_put(batch, sharding)
  local = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
  _check_divisible(batch, local, 'local devices')
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)),
                      batch)


def replicate(tree, mesh: Mesh):
  """Parameters and optimizer state: one full copy on every device of the mesh."""
  return jax.device_put(tree, replicated(mesh))
