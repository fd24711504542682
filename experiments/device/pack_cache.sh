# Put the persistent compile cache under $OUT in 15 MiB parts, so the next call on a FRESH machine
# (machines are often taken back between calls) can start from it: copy the parts into the git-ignored
# .jaxcache_in/ here and carry it. XLA keys the cache by device kind, so an H200 cache serves H200s only.
# usage: bash experiments/device/pack_cache.sh [MAX_PARTS]   (default 4: leaves room for other files)
MAX=${1:-4}
[ -d .jax_cache ] || { echo "pack_cache: no .jax_cache"; exit 0; }
KB=$(du -sk .jax_cache | cut -f1)
if [ "$KB" -gt $(( MAX * 15 * 1024 )) ]; then echo "pack_cache: .jax_cache is ${KB} KiB, over $MAX parts; not packed"; exit 0; fi
# Two scripts of one call may both pack: a stale part left by a longer first pack would corrupt the join.
rm -f "$OUT"/jax_cache.tar.part*
tar -cf - .jax_cache | split -b 15m -d - "$OUT/jax_cache.tar.part"
ls -la "$OUT"/jax_cache.tar.part* | awk '{print "pack_cache:", $NF, $5}'
