#!/usr/bin/env python3
"""Summarise a tools/sample.sh log: medians, the share of samples at or under a
target, and how the totals follow the probe's FMA throughput and bandwidth.

    tools/sample_summary.py LOG [TARGET_MS=450]
"""
import statistics
import sys


def corr(a, b):
    ma, mb = statistics.fmean(a), statistics.fmean(b)
    sa = sum((x - ma) ** 2 for x in a) ** 0.5
    sb = sum((y - mb) ** 2 for y in b) ** 0.5
    return sum((x - ma) * (y - mb) for x, y in zip(a, b)) / (sa * sb) if sa and sb else float("nan")


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    target = float(sys.argv[2]) if len(sys.argv) > 2 else 450.0
    rows = []
    for line in open(sys.argv[1]):
        f = line.rstrip("\n").split("\t")
        if len(f) < 5:
            continue
        try:
            nums = [float(x) for x in f[1:5]]
        except ValueError:
            continue
        probe = [float(x) if x not in ("-", "") else None for x in (f[5:9] + ["-"] * 4)[:4]]
        rows.append((f[0], nums, probe))
    if not rows:
        sys.exit("no samples")
    tot = [r[1][0] for r in rows]
    print(f"{len(rows)} samples, {rows[0][0]}-{rows[-1][0]}")
    for i, name in enumerate(["total", "backbone", "fpn", "head"]):
        v = [r[1][i] for r in rows]
        print(f"  {name:9} median {statistics.median(v):6.1f} ms  (min {min(v):.1f}, max {max(v):.1f})")
    under = sum(t <= target for t in tot)
    print(f"  {under} of {len(rows)} at or under {target:.0f} ms")
    fma = [(r[1][0], min(r[2][0], r[2][2])) for r in rows if r[2][0] is not None and r[2][2] is not None]
    bw = [(r[1][0], min(r[2][1], r[2][3])) for r in rows if r[2][1] is not None and r[2][3] is not None]
    if len(fma) >= 3:
        print(f"  total vs the lower FMA probe: r = {corr(*zip(*fma)):+.2f}; "
              f"vs the lower bandwidth probe: r = {corr(*zip(*bw)):+.2f}")


if __name__ == "__main__":
    main()
