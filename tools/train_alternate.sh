#!/bin/bash
# Alternates PyTorch's training step (../shared/bench/train_torch.py) with one
# or more builds of `train --bench`, all on the small preset, batch 8, 320x320,
# 5 timed iterations after 2 warm-up ones; prints one line per round.
#
#   tools/train_alternate.sh ROUNDS LABEL=TRAIN_BINARY [LABEL=TRAIN_BINARY ...]
#
# Odd rounds run PyTorch first, even rounds last: on a shared VM the first
# process of a pair can be up to 10% faster or slower for identical work.
# PyTorch: median s/iter and peak RSS (MB); ours: median s/iter, forward,
# backward, optimiser (s) and peak RSS (MB).
set -euo pipefail
rounds=$1; shift
args=(--preset small --batch 8 --size 320x320 --iters 5 --warmup 2)
torch() {
  python3 ../shared/bench/train_torch.py "${args[@]}" 2>/dev/null | tail -1 |
    python3 -c 'import json,sys; d=json.load(sys.stdin); print(round(d["median_s"],3), round(d["peak_rss_mb"]))'
}
ours() {
  "$1" --bench "${args[@]}" 2>/dev/null |
    python3 -c 'import json,sys; d=json.load(sys.stdin); s=d["stage_s"]; print(round(d["median_s"],3), round(s["forward"],3), round(s["backward"],3), round(s["optimizer"],3), round(d["peak_rss_mb"]))'
}
for r in $(seq 1 "$rounds"); do
  [ $((r % 2)) -eq 1 ] && t=$(torch)
  line=""
  for v in "$@"; do
    line+=" | ${v%%=*} $(ours "${v#*=}")"
  done
  [ $((r % 2)) -eq 0 ] && t=$(torch) && order="last" || order="first"
  echo "round $r | torch $t ($order)$line"
done
