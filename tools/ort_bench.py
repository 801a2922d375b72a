#!/usr/bin/env python3
"""Same-machine ONNX Runtime reference for the RADet R50 network.

Builds ResNet-50 + FPN + RADet head as an ONNX graph with random weights,
using only the ``onnx`` helper API (no torch), and times it with
onnxruntime on 2 intra-op threads with all graph optimisations, so that our
``bench`` example can be compared with ORT in one run on the same noisy VM
instead of against a figure from another day.

The graph follows /work/shared/SPEC.md section 2 and counts exactly the conv
shapes of ``benches/conv_bench.rs::r50_shapes`` (120.96 GFLOP at 640x480).
BatchNorm is folded into conv biases (ORT fuses Conv+BN at ENABLE_ALL
anyway). GroupNorm is composed from Reshape/InstanceNormalization/Mul/Add at
opset 17 (what torch.onnx exports at that opset); at opset >= 21 the native
GroupNormalization op is used instead.

    pip install --user onnx onnxruntime
    python3 tools/ort_bench.py --size 640x480 --iters 10 --json ort.json
"""

import argparse
import json
import multiprocessing
import os
import resource
import statistics
import sys
import tempfile
import time

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

FLOAT = TensorProto.FLOAT


def down(x, s):
    """Output size of a conv with pad k//2 (and of a 1x1 conv): ceil(x / s)."""
    return (x - 1) // s + 1


class Graph:
    """Accumulates nodes and random initializers; counts conv FLOP by part."""

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)
        self.nodes = []
        self.inits = []
        self.n = 0
        self.flop = {}  # part -> FLOP (1 multiply-add = 2 FLOP)
        self.convs = 0
        self.gn_consts = None  # shared constants of the composed GroupNorm

    def name(self, base):
        self.n += 1
        return f"{base}_{self.n}"

    def const(self, name, arr):
        self.inits.append(numpy_helper.from_array(np.asarray(arr), name))
        return name

    def node(self, op, inputs, base, **attrs):
        out = self.name(base)
        self.nodes.append(helper.make_node(op, inputs, [out], name=out, **attrs))
        return out

    def conv_weights(self, name, ci, co, k, bias_std=0.05):
        # He-normal, so activations stay O(1)-ish through 50+ layers and no
        # denormals or infs distort the timing.
        std = np.sqrt(2.0 / (ci * k * k))
        w = self.rng.standard_normal((co, ci, k, k), dtype=np.float32) * np.float32(std)
        b = self.rng.standard_normal(co, dtype=np.float32) * np.float32(bias_std)
        return self.const(name + ".weight", w), self.const(name + ".bias", b)

    def conv(self, x, hw, wb, ci, co, k, stride, part, base, bias=True):
        """Conv with pad k//2; `wb` from conv_weights (shared weights allowed).

        Returns (output name, (ho, wo)) and adds 2*ci*co*k*k*ho*wo to `part`.
        """
        p = k // 2
        h, w = hw
        ho, wo = (h + 2 * p - k) // stride + 1, (w + 2 * p - k) // stride + 1
        inputs = [x, wb[0]] + ([wb[1]] if bias else [])
        y = self.node(
            "Conv",
            inputs,
            base,
            kernel_shape=[k, k],
            strides=[stride, stride],
            pads=[p, p, p, p],
        )
        self.flop[part] = self.flop.get(part, 0) + 2 * ci * co * k * k * ho * wo
        self.convs += 1
        return y, (ho, wo)

    def relu(self, x):
        return self.node("Relu", [x], "relu")


def backbone(g, x, hw):
    """ResNet-50, pytorch style (stride on the 3x3), BN folded. Returns C3..C5."""
    part = "backbone"
    x, hw = g.conv(x, hw, g.conv_weights("backbone.conv1", 3, 64, 7), 3, 64, 7, 2, part, "stem")
    x = g.relu(x)
    x = g.node("MaxPool", [x], "maxpool", kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1])
    hw = (down(hw[0], 2), down(hw[1], 2))
    cin = 64
    outs = []
    for i, (blocks, width) in enumerate([(3, 64), (4, 128), (6, 256), (3, 512)]):
        for b in range(blocks):
            s = 2 if (b == 0 and i > 0) else 1
            pre = f"backbone.layer{i + 1}.{b}"
            y, _ = g.conv(x, hw, g.conv_weights(pre + ".conv1", cin, width, 1), cin, width, 1, 1, part, "c1")
            y = g.relu(y)
            y, ohw = g.conv(y, hw, g.conv_weights(pre + ".conv2", width, width, 3), width, width, 3, s, part, "c2")
            y = g.relu(y)
            y, _ = g.conv(y, ohw, g.conv_weights(pre + ".conv3", width, 4 * width, 1), width, 4 * width, 1, 1, part, "c3")
            if b == 0:
                idn, _ = g.conv(
                    x, hw, g.conv_weights(pre + ".downsample.0", cin, 4 * width, 1), cin, 4 * width, 1, s, part, "ds"
                )
            else:
                idn = x
            x = g.relu(g.node("Add", [y, idn], "add"))
            cin, hw = 4 * width, ohw
        if i >= 1:
            outs.append((x, cin, hw))
    return outs


def fpn(g, cs, width=256):
    """FPN, start_level 1, add_extra_convs 'on_output', 5 outputs, no ReLU
    before the extra convs. Returns [(P, hw)] for P3..P7."""
    part = "fpn"
    lats = []
    for j, (c, ci, hw) in enumerate(cs):
        wb = g.conv_weights(f"neck.lateral_convs.{j}.conv", ci, width, 1)
        lats.append(list(g.conv(c, hw, wb, ci, width, 1, 1, part, f"lat{j}")))
    for i in (2, 1):
        # PyTorch 'nearest': src = floor(dst * in / out) == asymmetric + floor.
        lo_hw = lats[i - 1][1]
        sizes = g.const(g.name("sizes"), np.array([1, width, lo_hw[0], lo_hw[1]], dtype=np.int64))
        up = g.node(
            "Resize",
            [lats[i][0], "", "", sizes],
            "up",
            mode="nearest",
            coordinate_transformation_mode="asymmetric",
            nearest_mode="floor",
        )
        lats[i - 1][0] = g.node("Add", [lats[i - 1][0], up], "td")
    ps = []
    for j, (l, hw) in enumerate(lats):
        wb = g.conv_weights(f"neck.fpn_convs.{j}.conv", width, width, 3)
        ps.append(g.conv(l, hw, wb, width, width, 3, 1, part, f"fpn{j}"))
    for j in (3, 4):
        x, hw = ps[-1]
        wb = g.conv_weights(f"neck.fpn_convs.{j}.conv", width, width, 3)
        ps.append(g.conv(x, hw, wb, width, width, 3, 2, part, f"fpn{j}"))
    return ps


def group_norm(g, x, hw, c, groups, gamma, beta, opset):
    """GroupNorm(groups, eps 1e-5) with per-channel affine."""
    if opset >= 21:
        return g.node("GroupNormalization", [x, gamma, beta], "gn", epsilon=1e-5, num_groups=groups)
    # torch.onnx's opset-17 decomposition: per-group InstanceNorm on a reshape.
    if g.gn_consts is None:
        g.gn_consts = (
            g.const("gn.shape_g", np.array([1, groups, -1], dtype=np.int64)),
            g.const("gn.ones", np.ones(groups, dtype=np.float32)),
            g.const("gn.zeros", np.zeros(groups, dtype=np.float32)),
        )
    shape_g, ones, zeros = g.gn_consts
    shape_x = g.const(g.name("gn.shape_x"), np.array([1, c, hw[0], hw[1]], dtype=np.int64))
    y = g.node("Reshape", [x, shape_g], "gn_r")
    y = g.node("InstanceNormalization", [y, ones, zeros], "gn_in", epsilon=1e-5)
    y = g.node("Reshape", [y, shape_x], "gn_rb")
    y = g.node("Mul", [y, gamma], "gn_mul")
    return g.node("Add", [y, beta], "gn_add")


def head(g, ps, classes, opset, width=256, stacked=4, groups=32):
    """ATSS-style head shared over the levels. Returns output names."""
    part = "head"
    towers = {}
    for t in ("cls", "reg"):
        layers = []
        for i in range(stacked):
            pre = f"bbox_head.{t}_convs.{i}"
            wb = g.conv_weights(pre + ".conv", width, width, 3)
            if opset >= 21:
                gshape = (width,)
            else:
                gshape = (width, 1, 1)
            gamma = g.const(pre + ".gn.weight", (1 + 0.1 * g.rng.standard_normal(gshape)).astype(np.float32))
            beta = g.const(pre + ".gn.bias", (0.1 * g.rng.standard_normal(gshape)).astype(np.float32))
            layers.append((wb, gamma, beta))
        towers[t] = layers
    w_cls = g.conv_weights("bbox_head.atss_cls", width, classes, 3)
    w_reg = g.conv_weights("bbox_head.atss_reg", width, 4, 3)
    w_iou = g.conv_weights("bbox_head.atss_centerness", width, 1, 3)
    outs = []
    for lvl, (p, hw) in enumerate(ps):
        feats = {}
        for t, layers in towers.items():
            x = p
            for i, (wb, gamma, beta) in enumerate(layers):
                x, _ = g.conv(x, hw, wb, width, width, 3, 1, part, f"P{lvl + 3}_{t}{i}", bias=False)
                x = g.relu(group_norm(g, x, hw, width, groups, gamma, beta, opset))
            feats[t] = x
        cls, _ = g.conv(feats["cls"], hw, w_cls, width, classes, 3, 1, part, f"P{lvl + 3}_cls")
        reg, _ = g.conv(feats["reg"], hw, w_reg, width, 4, 3, 1, part, f"P{lvl + 3}_reg")
        scale = g.const(f"bbox_head.scales.{lvl}.scale", np.array(1.0, dtype=np.float32))
        reg = g.relu(g.node("Mul", [reg, scale], f"P{lvl + 3}_scale"))
        iou, _ = g.conv(feats["reg"], hw, w_iou, width, 1, 3, 1, part, f"P{lvl + 3}_iou")
        outs += [(cls, classes, hw), (reg, 4, hw), (iou, 1, hw)]
    return outs


def build(h, w, classes, opset, part="all", seed=0):
    """The ONNX model for `part` ('all', 'backbone', 'fpn', 'head') at h x w.

    Sub-graphs take the previous part's outputs as graph inputs, so each part
    can be timed alone like the stages of our `bench`. FLOP of every part is
    always counted (the whole network is built), then unused nodes are pruned.
    """
    g = Graph(seed)
    inputs = [helper.make_tensor_value_info("image", FLOAT, [1, 3, h, w])]
    cs = backbone(g, "image", (h, w))
    ps = fpn(g, cs)
    outs = head(g, ps, classes, opset)
    flop = dict(g.flop)
    convs = g.convs
    if part == "all":
        outputs = [helper.make_tensor_value_info(n, FLOAT, [1, c, hw[0], hw[1]]) for n, c, hw in outs]
    elif part == "backbone":
        outputs = [helper.make_tensor_value_info(n, FLOAT, [1, c, hw[0], hw[1]]) for n, c, hw in cs]
    elif part == "fpn":
        inputs = [helper.make_tensor_value_info(n, FLOAT, [1, c, hw[0], hw[1]]) for n, c, hw in cs]
        outputs = [helper.make_tensor_value_info(n, FLOAT, [1, 256, hw[0], hw[1]]) for n, hw in ps]
    elif part == "head":
        inputs = [helper.make_tensor_value_info(n, FLOAT, [1, 256, hw[0], hw[1]]) for n, hw in ps]
        outputs = [helper.make_tensor_value_info(n, FLOAT, [1, c, hw[0], hw[1]]) for n, c, hw in outs]
    else:
        raise ValueError(f"unknown part {part!r}")
    nodes, inits = prune(g.nodes, g.inits, [o.name for o in outputs], {i.name for i in inputs})
    graph = helper.make_graph(nodes, f"radet_r50_{part}", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="ort_bench")
    model.ir_version = min(model.ir_version, 10)  # what onnxruntime accepts
    return model, flop, convs


def prune(nodes, inits, outputs, inputs):
    """Keep only the nodes needed for `outputs`, stopping at `inputs`."""
    by_out = {n.output[0]: n for n in nodes}
    need, stack = set(), list(outputs)
    keep = set()
    while stack:
        t = stack.pop()
        if t in need or t in inputs:
            continue
        need.add(t)
        n = by_out.get(t)
        if n is not None:
            keep.add(id(n))
            stack.extend(i for i in n.input if i)
    return [n for n in nodes if id(n) in keep], [i for i in inits if i.name in need]


def graph_conv_flop(model):
    """Conv FLOP recomputed from the ONNX graph itself via shape inference
    (independent of the builder's own bookkeeping): 2*Co*Ci/g*kh*kw*Ho*Wo.

    onnx's shape inference does not see through the function op
    GroupNormalization (opset >= 21), so shapes it leaves unknown are
    propagated here: shape-preserving ops copy input 0, Conv applies its
    kernel/stride/pads attributes.
    """
    m = onnx.shape_inference.infer_shapes(model)
    shapes = {}
    for vi in list(m.graph.value_info) + list(m.graph.output) + list(m.graph.input):
        dims = [d.dim_value for d in vi.type.tensor_type.shape.dim]
        if dims and all(dims):
            shapes[vi.name] = dims
    winit = {i.name: list(i.dims) for i in m.graph.initializer}
    total = 0
    for n in m.graph.node:  # topologically sorted
        out = n.output[0]
        if n.op_type == "Conv":
            co, cig, kh, kw = winit[n.input[1]]
            if out not in shapes:
                at = {a.name: list(a.ints) for a in n.attribute}
                _, _, h, w = shapes[n.input[0]]
                (sh, sw), p = at["strides"], at["pads"]
                shapes[out] = [1, co, (h + p[0] + p[2] - kh) // sh + 1, (w + p[1] + p[3] - kw) // sw + 1]
            _, _, ho, wo = shapes[out]
            total += 2 * co * cig * kh * kw * ho * wo
        elif out not in shapes and n.op_type in ("GroupNormalization", "Relu", "Add", "Mul"):
            shapes[out] = shapes[n.input[0]]
    return total


def build_and_save(h, w, classes, opset, part, seed, path):
    """Child process: build, check, save; returns (FLOP by part, convs, FLOP
    recomputed from the graph by shape inference or None for sub-graphs)."""
    model, flop, convs = build(h, w, classes, opset, part, seed)
    onnx.checker.check_model(model)
    check = graph_conv_flop(model) if part == "all" else None
    onnx.save(model, path)
    return flop, convs, check


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="640x480", help="input WxH (default 640x480)")
    ap.add_argument("--classes", type=int, default=21)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2, help="intra_op_num_threads")
    ap.add_argument("--opset", type=int, default=17, help="17: composed GroupNorm; >=21: native GroupNormalization")
    ap.add_argument("--part", default="all", choices=["all", "backbone", "fpn", "head"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--save", help="also write the .onnx model here")
    ap.add_argument("--json", help="write the figures as JSON here")
    ap.add_argument("--quiet", action="store_true", help="only the summary line")
    a = ap.parse_args()
    try:
        w, h = (int(v) for v in a.size.lower().split("x"))
    except ValueError:
        sys.exit(f"--size {a.size!r}: expected WxH, e.g. 640x480")
    if w < 1 or h < 1 or a.iters < 1 or a.warmup < 0:
        sys.exit("--size, --iters must be positive, --warmup non-negative")

    # Build and serialise the graph in a forked child, so that this process's
    # peak RSS is Python + onnxruntime only (building the protobuf holds the
    # ~129 MB of weights several times over).
    tmpdir = tempfile.mkdtemp(prefix="ort_bench_")
    path = a.save or os.path.join(tmpdir, "radet_r50.onnx")
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(1) as pool:
        flop, convs, check = pool.apply(build_and_save, (h, w, a.classes, a.opset, a.part, a.seed, path))
    total = sum(flop.values())
    if check is not None and check != total:
        sys.exit(f"FLOP mismatch: builder {total} vs graph shape inference {check}")
    part_flop = total if a.part == "all" else flop[a.part]

    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    t0 = time.perf_counter()
    sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    session_s = time.perf_counter() - t0
    if not a.save:
        os.remove(path)
    os.rmdir(tmpdir)

    rng = np.random.default_rng(a.seed + 1)
    feeds = {
        i.name: rng.standard_normal([d if d else 1 for d in i.shape], dtype=np.float32) for i in sess.get_inputs()
    }
    times = []
    first_s = None
    for it in range(a.warmup + a.iters):
        t0 = time.perf_counter()
        outs = sess.run(None, feeds)
        dt = time.perf_counter() - t0
        if first_s is None:
            first_s = dt
        if it >= a.warmup:
            times.append(dt)
    finite = all(np.isfinite(o).all() for o in outs)
    absmax = max(float(np.abs(o).max()) for o in outs)
    med, mn = statistics.median(times), min(times)
    gfs = part_flop / med * 1e-9
    res = {
        "runtime": "onnxruntime",
        "onnxruntime_version": ort.__version__,
        "onnx_version": onnx.__version__,
        "opset": a.opset,
        "part": a.part,
        "size": f"{w}x{h}",
        "classes": a.classes,
        "threads": a.threads,
        "iters": a.iters,
        "warmup": a.warmup,
        "median_ms": med * 1e3,
        "min_ms": mn * 1e3,
        "times_ms": [t * 1e3 for t in times],
        "first_call_ms": first_s * 1e3,
        "session_s": session_s,
        "gflop": part_flop * 1e-9,
        "gflop_by_part": {k: v * 1e-9 for k, v in flop.items()},
        "gflop_per_s": gfs,
        "convs": convs,
        "peak_rss_mb": peak_rss_mb(),
        "outputs_finite": finite,
    }
    if not a.quiet:
        print(
            f"onnxruntime {ort.__version__} (onnx {onnx.__version__}, opset {a.opset}), {a.threads} intra-op threads, "
            f"ORT_ENABLE_ALL; part {a.part} at {w}x{h}, {a.classes} classes"
        )
        print(
            "conv GFLOP: total {:.2f} (backbone {:.2f}, fpn {:.2f}, head {:.2f}), {} conv applications{}".format(
                total * 1e-9,
                flop["backbone"] * 1e-9,
                flop["fpn"] * 1e-9,
                flop["head"] * 1e-9,
                convs,
                "; shape-inference check equal" if a.part == "all" else "",
            )
        )
        print(
            f"session {session_s:.2f} s, first call {first_s * 1e3:.0f} ms; outputs finite: {finite}, |max| {absmax:.3g}"
        )
    print(
        f"ort {a.part} {w}x{h}: median {med * 1e3:.1f} ms, min {mn * 1e3:.1f} ms over {a.iters} "
        f"(warm-up {a.warmup}), {gfs:.0f} GFLOP/s, peak RSS {res['peak_rss_mb']:.0f} MB"
    )
    if not finite:
        sys.exit("non-finite outputs: random weights blew up, timings are not meaningful")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
