#!/usr/bin/env python3
"""Alternate `bench` runs of several builds (or settings) and compare them per round.

    tools/alternate.py ROUNDS ITERS LABEL=COMMAND [LABEL=COMMAND ...]

Each COMMAND is a `bench` invocation without `--iters`, `--warmup` or `--json`
(added here: ITERS timed runs, 2 warm-up). The order alternates every round, so
slow drift of the machine hits all variants alike. Prints each round's totals
and stage medians, then per variant the median over the rounds and, against the
first variant, the median of the per-round ratios (the robust figure on these
noisy machines). Example:

    tools/alternate.py 8 10 "old=/tmp/bench_old --random-weights R50 --classes 21" \\
                            "new=target/release/examples/bench --random-weights R50 --classes 21"
"""
import json
import os
import statistics
import subprocess
import sys
import tempfile

STAGES = ["backbone_ms", "fpn_ms", "head_ms"]


def main():
    if len(sys.argv) < 4:
        sys.exit(__doc__)
    rounds, iters = int(sys.argv[1]), int(sys.argv[2])
    variants = [a.split("=", 1) for a in sys.argv[3:]]
    if any(len(v) != 2 for v in variants):
        sys.exit("each variant is LABEL=COMMAND")
    res = {label: [] for label, _ in variants}
    for r in range(rounds):
        order = variants if r % 2 == 0 else variants[::-1]
        for label, cmd in order:
            fd, path = tempfile.mkstemp(suffix=".json")
            os.close(fd)
            try:
                subprocess.run(
                    f"{cmd} --iters {iters} --warmup 2 --json {path}",
                    shell=True, stdout=subprocess.DEVNULL, check=True,
                )
                with open(path) as f:
                    res[label].append(json.load(f))
            finally:
                os.remove(path)
        print(f"round {r}: " + "  ".join(
            f"{l} {res[l][-1]['total_ms']:.1f} (" + " ".join(
                f"{s[:-3]} {res[l][-1]['stages'][s]:.1f}" for s in STAGES) + ")"
            for l, _ in variants), flush=True)
    base = res[variants[0][0]]
    for label, _ in variants:
        runs = res[label]
        line = f"{label}: median total {statistics.median(j['total_ms'] for j in runs):.1f} ms"
        line += "".join(f", {s[:-3]} {statistics.median(j['stages'][s] for j in runs):.1f}" for s in STAGES)
        line += f", peak RSS {statistics.median(j['peak_rss_mb'] for j in runs):.0f} MB"
        if runs is not base:
            ratio = lambda f: statistics.median(f(a) / f(b) for a, b in zip(runs, base))
            line += f" | per-round ratio: total {ratio(lambda j: j['total_ms']):.3f}"
            line += "".join(f", {s[:-3]} {ratio(lambda j, s=s: j['stages'][s]):.3f}" for s in STAGES)
        print(line)


if __name__ == "__main__":
    main()
