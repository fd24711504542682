# sourced by every device call: wheels of the packages the GPU image lacks, compile cache in the tree
# Once per machine: scripts of one call started together (training beside evaluation) must not install
# under each other, so the check and the install hold one lock; the others wait, then find it done.
exec 9>/tmp/cotdiff_setup.lock; flock 9
if [ ! -f /tmp/site/.installed ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site .whlgpu/*.whl || exit 1
  touch /tmp/site/.installed
fi
flock -u 9
export PYTHONPATH=/tmp/site:$PWD
export JAX_COMPILATION_CACHE_DIR=$PWD/.jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2
# MEMFRAC=0.45 lets two processes share the card (the models are small and latency-bound).
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEMFRAC:-0.85}
# XLA's log noise (absl lines, constant-folding alarms) out of a log: xla_quiet FILE, or in a pipe.
xla_quiet() { grep -v -E "^[IWE][0-9]{4} |onstant folding|^ *%|^$|This isn|If you|it/s\]|s/it\]" "$@"; }
# A compile cache brought back by pack_cache.sh and carried as .jaxcache_in/ (fresh machines only).
if [ -d .jaxcache_in ] && [ ! -d .jax_cache ]; then
  cat .jaxcache_in/jax_cache.tar.part* | tar -xf - && echo "setup: compile cache restored ($(du -sh .jax_cache | cut -f1))"
fi
