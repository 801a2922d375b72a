#!/usr/bin/env bash
# ONNX Runtime vs our `bench` on the R50 RADet network, interleaved in one run
# on the same machine. Per round prints both medians and the ratio
# ours/ORT, then the median ratio over the rounds.
#
#   tools/side_by_side.sh [-r ROUNDS] [-b BENCH] [-s WxH] [-i ITERS] [-c CLASSES] [-o DIR]
#
#   -r  rounds (default 3); the order alternates (ORT first in odd rounds,
#       ours first in even ones) so slow drift of the machine hits both alike
#   -b  path of our bench binary (default target/release/examples/bench; build
#       it with `cargo build --release --example bench`). If it is missing,
#       only ORT runs, and the script says so.
#   -s  input size WxH (default 640x480); -i timed iterations (default 10,
#       warm-up 2 for both); -c classes (default 21)
#   -o  keep the per-round JSON files in DIR (default: a temp dir, removed)
#
# Ours is timed as `detect` end to end (total_ms: preprocess + network +
# postprocess); "net" is its backbone+fpn+head stage medians, the like-for-like
# figure against ORT, which times the network only.
set -euo pipefail

here=$(cd "$(dirname "$0")" && pwd)
rounds=3 bench=target/release/examples/bench size=640x480 iters=10 classes=21 out=""
while getopts "r:b:s:i:c:o:h" opt; do
    case $opt in
        r) rounds=$OPTARG ;;
        b) bench=$OPTARG ;;
        s) size=$OPTARG ;;
        i) iters=$OPTARG ;;
        c) classes=$OPTARG ;;
        o) out=$OPTARG ;;
        *) sed -n '2,19p' "$0"; exit 2 ;;
    esac
done
if [[ -n $out ]]; then
    mkdir -p "$out"
else
    out=$(mktemp -d)
    trap 'rm -rf "$out"' EXIT
fi
have_ours=1
if [[ ! -x $bench ]]; then
    have_ours=0
    echo "NOTE: our bench binary '$bench' is missing: timing ORT only" \
        "(build it with: cargo build --release --example bench)" >&2
fi

echo "$(date -u '+%F %T UTC'); $(uptime | sed 's/.*load/load/'); size $size, $iters iters, $rounds rounds"

run_ort() {
    python3 "$here/ort_bench.py" --size "$size" --classes "$classes" --iters "$iters" --warmup 2 \
        --quiet --json "$out/ort_$1.json" >/dev/null
}
run_ours() {
    "$bench" --random-weights R50 --classes "$classes" --size "$size" --iters "$iters" --warmup 2 \
        --json "$out/ours_$1.json" >/dev/null
}

printf '%-5s %10s %10s %10s %9s %9s\n' round "ORT ms" "ours ms" "ours net" "total/ORT" "net/ORT"
for ((r = 1; r <= rounds; r++)); do
    if ((have_ours && r % 2 == 0)); then
        run_ours "$r"; run_ort "$r"
    else
        run_ort "$r"; ((have_ours)) && run_ours "$r"
    fi
    python3 - "$out" "$r" "$have_ours" <<'EOF'
import json, sys
out, r, have = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
ort = json.load(open(f"{out}/ort_{r}.json"))["median_ms"]
if have:
    o = json.load(open(f"{out}/ours_{r}.json"))
    net = sum(o["stages"][k] for k in ("backbone_ms", "fpn_ms", "head_ms"))
    print(f"{r:<5} {ort:10.1f} {o['total_ms']:10.1f} {net:10.1f} {o['total_ms'] / ort:9.3f} {net / ort:9.3f}")
else:
    print(f"{r:<5} {ort:10.1f} {'-':>10} {'-':>10} {'-':>9} {'-':>9}")
EOF
done

python3 - "$out" "$rounds" "$have_ours" <<'EOF'
import json, statistics, sys
out, n, have = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "1"
ort = [json.load(open(f"{out}/ort_{r}.json")) for r in range(1, n + 1)]
med = lambda xs: statistics.median(xs)
line = f"median over {n} rounds: ORT {med([j['median_ms'] for j in ort]):.1f} ms" \
       f" (peak RSS {max(j['peak_rss_mb'] for j in ort):.0f} MB)"
if have:
    ours = [json.load(open(f"{out}/ours_{r}.json")) for r in range(1, n + 1)]
    net = [sum(o["stages"][k] for k in ("backbone_ms", "fpn_ms", "head_ms")) for o in ours]
    tot = [o["total_ms"] for o in ours]
    line += f"; ours {med(tot):.1f} ms, net {med(net):.1f} ms" \
            f" (peak RSS {max(o.get('peak_rss_mb', float('nan')) for o in ours):.0f} MB)"
    print(line)
    print(f"median ratio ours/ORT: total {med([t / j['median_ms'] for t, j in zip(tot, ort)]):.3f},"
          f" net {med([t / j['median_ms'] for t, j in zip(net, ort)]):.3f}")
else:
    print(line + "; ours: not run (binary missing)")
EOF
