#!/bin/bash
# Sample the machine's phases: every INTERVAL seconds, one BENCH run of ITERS
# timed iterations (R50, 21 classes, 640x480), unless other heavy work runs or
# the file PAUSE exists. Appends a line per sample to LOG:
#   time  total_ms  backbone_ms  fpn_ms  head_ms  fma_before  bw_before  fma_after  bw_after
# (fma in GFLOP/s and bw in GB/s of one core, from tools/probe.c, if PROBE is set).
#
#   tools/sample.sh BENCH LOG [INTERVAL=120] [ITERS=30]
#   PROBE=/tmp/probe PAUSE=/tmp/sample.pause tools/sample.sh target/release/examples/bench /tmp/log.tsv
#
# The median of the totals over an hour or more is the "typical phase" figure
# of docs/benchmarks.md; stop it with kill.
bench=${1:?bench binary}
log=${2:?log file}
interval=${3:-120}
iters=${4:-30}
pause=${PAUSE:-/tmp/sample.pause}
json=$(mktemp --suffix .json)
trap 'rm -f "$json"' EXIT
trap 'exit 143' TERM INT
# Any benchmark counts, including the copies of old builds (`/tmp/bench_old`).
heavy() {
    ps -eo comm= | grep -cE '^(rustc|cargo|cc1|ld|python3|.*bench.*|detect|bop|rustdoc|clippy-driver)$'
}
probe() { [ -n "$PROBE" ] && "$PROBE" || printf -- '-\t-'; }
while true; do
    if [ ! -e "$pause" ] && [ "$(heavy)" -eq 0 ]; then
        t=$(date +%H:%M:%S)
        before=$(probe)
        "$bench" --random-weights R50 --classes 21 --iters "$iters" --json "$json" >/dev/null 2>&1
        after=$(probe)
        stages=$(python3 -c "import json,sys; d=json.load(open(sys.argv[1])); s=d['stages']; print(d['total_ms'], s['backbone_ms'], s['fpn_ms'], s['head_ms'], sep='\t')" "$json")
        printf '%s\t%s\t%s\t%s\n' "$t" "$stages" "$before" "$after" >>"$log"
    fi
    sleep "$interval"
done
