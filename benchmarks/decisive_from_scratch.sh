#!/usr/bin/env bash
# Time the decisive study from nothing, in as many time-limited calls as it takes.
#   OUT=dir LIMIT=560 bash benchmarks/decisive_from_scratch.sh
# Each call continues the study in $OUT (the runner skips the rows already written) for at most
# LIMIT seconds (then SIGTERM, and SIGKILL 20 s later: rows are written atomically), appends
# its wall time to $OUT/walls.txt and prints the sum so far; the call that finishes the study
# (summary.md written, exit 0) says "complete". Start with an empty $OUT.
# A call on a fresh machine compiles again what an earlier one had compiled: the sum is what the
# study cost in those calls, an upper bound for one uninterrupted run.
set -u
OUT=$(realpath -m "${OUT:-decisive_timing}")
LIMIT=${LIMIT:-560}
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
n=$(($(cat "$OUT/walls.txt" 2>/dev/null | wc -l) + 1))
t0=$(date +%s%N)
timeout -k 20 "$LIMIT" python3 -m experiments.reproduce --preset decisive --max-models 256 \
  --out "$OUT" > "$OUT/call_$n.log" 2>&1
rc=$?
wall=$(awk -v ns=$(( $(date +%s%N) - t0 )) 'BEGIN {printf "%.1f", ns / 1e9}')
echo "call $n $(date -u +%FT%TZ) rc=$rc wall_s=$wall" >> "$OUT/walls.txt"
total=$(awk '{split($5, w, "="); s += w[2]} END {printf "%.1f", s}' "$OUT/walls.txt")
tail -n 3 "$OUT/call_$n.log"
if [ "$rc" -eq 0 ] && [ -f "$OUT/summary.md" ]; then
  echo "complete: $n call(s), ${total} s in all ($OUT/walls.txt)"
else
  echo "not complete after $n call(s), ${total} s so far (rc=$rc): run again to continue"
fi
