#!/usr/bin/env bash
# Replicate runs of one experiment: N separate processes with the same datasets, seeds and
# settings, each later run compared with the first by seed (python -m experiments.rerun).
#   OUT=dir N=3 bash benchmarks/replicates.sh EXPERIMENT [flags of python -m experiments.EXPERIMENT]
# e.g. OUT=rep N=3 bash benchmarks/replicates.sh qbchain_clean --preset decisive --max-models 256
# Run i writes OUT/run<i>/ (its log OUT/run<i>.log, its wall time appended to OUT/walls.txt); a
# run whose results file exists is skipped, so a stopped series continues where it was. All runs
# share OUT/datasets (made by the first run, or copied in beforehand). OUT/run1_vs_run<i>.md and
# .json hold the comparisons. On a CPU the runs repeat bit for bit; on a GPU they differ unless
# --deterministic is among the flags (docs/results/rerun/).
set -u
if [ $# -lt 1 ]; then
  echo "usage: OUT=dir N=3 bash benchmarks/replicates.sh EXPERIMENT [experiment flags]" >&2
  exit 2
fi
exp=$1
shift
case " $* " in
  *" --out "*|*" --out="*)
    echo "replicates.sh: --out is set by the script (OUT=dir), not a flag" >&2
    exit 2 ;;
esac
OUT=$(realpath -m "${OUT:-replicates}")
N=${N:-3}
if ! [[ "$N" =~ ^[0-9]+$ ]] || [ "$N" -lt 2 ]; then
  echo "replicates.sh: N must be an integer of at least 2, got '$N'" >&2
  exit 2
fi
cd "$(dirname "$0")/.."
if [ ! -f "experiments/$exp.py" ]; then
  echo "replicates.sh: unknown experiment '$exp' (a module of experiments/)" >&2
  exit 2
fi
mkdir -p "$OUT/datasets"
for i in $(seq 1 "$N"); do
  d="$OUT/run$i"
  if [ -f "$d/$exp.json" ]; then
    echo "run $i: complete, skipped"
    continue
  fi
  mkdir -p "$d"
  # One dataset for every run: the runs differ only in the process that computes them.
  [ -e "$d/datasets" ] || ln -s ../datasets "$d/datasets"
  t0=$(date +%s%N)
  python3 -m "experiments.$exp" "$@" --out "$d" > "$OUT/run$i.log" 2>&1
  rc=$?
  wall=$(awk -v ns=$(( $(date +%s%N) - t0 )) 'BEGIN {printf "%.1f", ns / 1e9}')
  echo "run $i $(date -u +%FT%TZ) rc=$rc wall_s=$wall" | tee -a "$OUT/walls.txt"
  if [ "$rc" -ne 0 ]; then
    tail -n 3 "$OUT/run$i.log"
    echo "run $i failed (rc=$rc): run again to continue" >&2
    exit "$rc"
  fi
done
for i in $(seq 2 "$N"); do
  python3 -m experiments.rerun "$OUT/run1" "$OUT/run$i" --experiment "$exp" \
    --out "$OUT/run1_vs_run$i.json" > "$OUT/run1_vs_run$i.md" || exit $?
  echo "run 1 against run $i: $OUT/run1_vs_run$i.md"
done
