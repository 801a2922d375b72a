#!/usr/bin/env python3
"""Writes the corpus of broken (and two valid) checkpoints in this directory.

Needs only the Python standard library: a fake `torch` module makes pickle
name exactly the globals `torch.save` names (`torch._utils._rebuild_tensor_v2`,
`torch.FloatStorage`, ...), and the zip and legacy containers are written as
SPEC §1 describes. The network is a tiny ResNet-18 (base 1) + FPN 2 + head 2
with 2 classes, so every file is a few kilobytes.

    python3 tests/data/broken/make_corpus.py      # rewrites the files

`tests/convert.rs` has one test per file asserting the exact error kind.
"""

import collections
import io
import json
import math
import os
import pickle
import struct
import sys
import types
import zipfile

HERE = os.path.dirname(os.path.abspath(__file__))

# --------------------------------------------------------------- fake torch
torch = types.ModuleType("torch")
torch_utils = types.ModuleType("torch._utils")
torch._utils = torch_utils
sys.modules["torch"] = torch
sys.modules["torch._utils"] = torch_utils


def _rebuild_tensor_v2(*args):
    raise RuntimeError("never called")


_rebuild_tensor_v2.__module__ = "torch._utils"
torch_utils._rebuild_tensor_v2 = _rebuild_tensor_v2

STORAGE_TYPES = {}
for cls_name, fmt in [("FloatStorage", "f"), ("HalfStorage", "e"), ("LongStorage", "q")]:
    cls = type(cls_name, (), {})
    cls.__module__ = "torch"
    setattr(torch, cls_name, cls)
    STORAGE_TYPES[fmt] = cls


class Storage:
    def __init__(self, key, fmt, values, numel=None):
        self.key = str(key)
        self.fmt = fmt
        self.data = struct.pack("<%d%s" % (len(values), fmt), *values)
        self.numel = len(values) if numel is None else numel


class Tensor:
    def __init__(self, storage, shape, stride=None, offset=0):
        self.storage = storage
        self.shape = tuple(shape)
        if stride is None:
            stride, acc = [], 1
            for d in reversed(self.shape):
                stride.insert(0, acc)
                acc *= d
        self.stride = tuple(stride)
        self.offset = offset

    def __reduce__(self):
        return (
            _rebuild_tensor_v2,
            (self.storage, self.offset, self.shape, self.stride, False, collections.OrderedDict()),
        )


class Pickler(pickle.Pickler):
    legacy = False

    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            pid = ("storage", STORAGE_TYPES[obj.fmt], obj.key, "cpu", obj.numel)
            return pid + (None,) if self.legacy else pid
        return None


def dumps(obj, legacy=False):
    f = io.BytesIO()
    p = Pickler(f, protocol=2)
    p.legacy = legacy
    p.dump(obj)
    return f.getvalue()


def storages_of(obj, acc):
    if isinstance(obj, Tensor):
        acc[obj.storage.key] = obj.storage
    elif isinstance(obj, dict):
        for v in obj.values():
            storages_of(v, acc)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            storages_of(v, acc)
    return acc


def zip_bytes(obj, name="archive", pkl=None):
    f = io.BytesIO()
    with zipfile.ZipFile(f, "w", zipfile.ZIP_STORED) as z:
        z.writestr(name + "/data.pkl", dumps(obj) if pkl is None else pkl)
        z.writestr(name + "/byteorder", "little")
        for key, s in sorted(storages_of(obj, {}).items()):
            z.writestr(name + "/data/" + key, s.data)
        z.writestr(name + "/version", "3\n")
    return f.getvalue()


MAGIC = 0x1950A86A20F9469CFC6C


def legacy_bytes(obj, magic=MAGIC, counts=None):
    out = dumps(magic) + dumps(1001)
    out += dumps({"protocol_version": 1001, "little_endian": True,
                  "type_sizes": {"short": 2, "int": 4, "long": 4}})
    out += dumps(obj, legacy=True)
    st = storages_of(obj, {})
    keys = sorted(st)
    out += dumps(keys)
    for k in keys:
        s = st[k]
        n = s.numel if counts is None else counts.get(k, s.numel)
        out += struct.pack("<q", n) + s.data
    return out


# ------------------------------------------------------- the tiny network
def expected(depth=18, base=1, width=2, feat=2, classes=2, stacked=4, outs=5):
    """Key -> shape table (an independent copy of weights::expected_tensors)."""
    t = []

    def bn(p, c):
        for s in ["weight", "bias", "running_mean", "running_var", "num_batches_tracked"]:
            t.append((p + "." + s, [] if s == "num_batches_tracked" else [c]))

    blocks = {18: [2, 2, 2, 2], 34: [3, 4, 6, 3], 50: [3, 4, 6, 3]}[depth]
    bottleneck = depth >= 50
    e = 4 if bottleneck else 1
    t.append(("backbone.conv1.weight", [base, 3, 7, 7]))
    bn("backbone.bn1", base)
    inp = base
    for i, n in enumerate(blocks):
        planes = base << i
        for j in range(n):
            p = "backbone.layer%d.%d" % (i + 1, j)
            if bottleneck:
                t.append((p + ".conv1.weight", [planes, inp, 1, 1])); bn(p + ".bn1", planes)
                t.append((p + ".conv2.weight", [planes, planes, 3, 3])); bn(p + ".bn2", planes)
                t.append((p + ".conv3.weight", [planes * 4, planes, 1, 1])); bn(p + ".bn3", planes * 4)
            else:
                t.append((p + ".conv1.weight", [planes, inp, 3, 3])); bn(p + ".bn1", planes)
                t.append((p + ".conv2.weight", [planes, planes, 3, 3])); bn(p + ".bn2", planes)
            if j == 0 and (i > 0 or inp != planes * e):
                t.append((p + ".downsample.0.weight", [planes * e, inp, 1, 1]))
                bn(p + ".downsample.1", planes * e)
            inp = planes * e
    cin = [base * 2 * e, base * 4 * e, base * 8 * e]
    for k, c in enumerate(cin):
        t.append(("neck.lateral_convs.%d.conv.weight" % k, [width, c, 1, 1]))
        t.append(("neck.lateral_convs.%d.conv.bias" % k, [width]))
    for k in range(outs):
        t.append(("neck.fpn_convs.%d.conv.weight" % k, [width, width, 3, 3]))
        t.append(("neck.fpn_convs.%d.conv.bias" % k, [width]))
    for tower in ["cls_convs", "reg_convs"]:
        for i in range(stacked):
            p = "bbox_head.%s.%d" % (tower, i)
            t.append((p + ".conv.weight", [feat, width if i == 0 else feat, 3, 3]))
            t.append((p + ".gn.weight", [feat]))
            t.append((p + ".gn.bias", [feat]))
    for name, c in [("atss_cls", classes), ("atss_reg", 4), ("atss_centerness", 1)]:
        t.append(("bbox_head.%s.weight" % name, [c, feat, 3, 3]))
        t.append(("bbox_head.%s.bias" % name, [c]))
    for l in range(outs):
        t.append(("bbox_head.scales.%d.scale" % l, []))
    return t


CONFIG_TEXT = """model = dict(
    type='RADet',
    backbone=dict(type='ResNet', depth=18, base_channels=1),
    neck=dict(type='FPN', in_channels=[1, 2, 4, 8], out_channels=2, start_level=1,
              add_extra_convs='on_output', num_outs=5),
    bbox_head=dict(type='RADetHead', num_classes=2, in_channels=2, stacked_convs=4,
                   feat_channels=2, norm_cfg=dict(type='GN', num_groups=1, requires_grad=True)))
"""


def state_dict(table=None, value=lambda name, i: ((i * 7919) % 997) / 997.0 - 0.5):
    sd = collections.OrderedDict()
    for key, (name, shape) in enumerate(table or expected()):
        n = 1
        for d in shape:
            n *= d
        if name.endswith("num_batches_tracked"):
            sd[name] = Tensor(Storage(key, "q", [1000]), shape)
        else:
            sd[name] = Tensor(Storage(key, "f", [value(name, i) for i in range(n)]), shape)
    return sd


def checkpoint(sd, classes=(1, 5)):
    return {
        "meta": {"mmdet_version": "2.11.0", "CLASSES": tuple(classes), "config": CONFIG_TEXT,
                 "iter": 10, "epoch": 1, "mmcv_version": "1.3.18"},
        "state_dict": sd,
        "optimizer": {"state": {}, "param_groups": [{"lr": 0.0004, "params": [0]}]},
    }


def write(name, data):
    with open(os.path.join(HERE, name), "wb") as f:
        f.write(data)


def patch_tensor(sd, name, **kw):
    t = sd[name]
    sd[name] = Tensor(kw.get("storage", t.storage), kw.get("shape", t.shape),
                      kw.get("stride", t.stride), kw.get("offset", t.offset))


def safetensors_bytes(table, metadata, header_len_delta=0):
    header = {"__metadata__": metadata}
    data = b""
    for name, shape in table:
        if name.endswith("num_batches_tracked"):
            continue
        n = 1
        for d in shape:
            n *= d
        header[name] = {"dtype": "F32", "shape": shape, "data_offsets": [len(data), len(data) + 4 * n]}
        data += struct.pack("<%df" % n, *([0.25] * n))
    h = json.dumps(header).encode()
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h) + header_len_delta) + h + data


def our_config(classes):
    """The JSON our converter stores for the tiny network (serde defaults fill the rest)."""
    return json.dumps({
        "backbone": {"depth": 18, "base_channels": 1},
        "neck": {"in_channels": [2, 4, 8], "out_channels": 2, "num_outs": 5},
        "head": {"num_classes": len(classes), "in_channels": 2, "feat_channels": 2,
                 "stacked_convs": 4, "gn_groups": 1},
        "classes": classes,
    })


def main():
    valid = checkpoint(state_dict())
    zip_ok = zip_bytes(valid)
    legacy_ok = legacy_bytes(valid)
    write("valid-tiny.zip.pth", zip_ok)
    write("valid-tiny.legacy.pth", legacy_ok)

    write("truncated.zip.pth", zip_ok[: len(zip_ok) * 2 // 3])
    write("truncated.legacy.pth", legacy_ok[: len(legacy_ok) * 2 // 3])
    write("wrong-magic.legacy.pth", legacy_bytes(valid, magic=0x1950A86A20F9469CFC6D))
    write("not-a-checkpoint.pth", b"# a Python file, not a checkpoint\nimport torch\n")
    write("empty.pth", b"")
    f = io.BytesIO()
    with zipfile.ZipFile(f, "w") as z:
        z.writestr("readme.txt", "just a zip")
    write("zip-without-pickle.zip.pth", f.getvalue())

    # Pickle-level attacks, in a well-formed zip.
    write("unknown-opcode.zip.pth", zip_bytes({}, pkl=b"\x80\x02}q\x00(X\x01\x00\x00\x00a\xffu."))
    write("forbidden-global.zip.pth",
          zip_bytes({}, pkl=b"\x80\x02cos\nsystem\nq\x00X\x0a\x00\x00\x00echo pwnedq\x01\x85q\x02Rq\x03."))
    write("forbidden-stack-global.zip.pth",
          zip_bytes({}, pkl=b"\x80\x04\x8c\x08builtins\x8c\x04eval\x93\x8c\x041+1\x85R."))
    # Forbidden global deep inside an otherwise valid legacy checkpoint.
    obj = legacy_bytes(checkpoint(state_dict()))
    write("forbidden-global.legacy.pth", obj.replace(b"ccollections\nOrderedDict\n", b"cposix\nsystem\n", 1))
    laughs = b"\x80\x02]q\x00" + b"".join(bytes([0x68, i, 0x68, i, 0x86, 0x71, i + 1]) for i in range(60)) + b"."
    write("billion-laughs.zip.pth", zip_bytes({}, pkl=laughs))
    write("deep-nesting.zip.pth", zip_bytes({}, pkl=b"\x80\x02" + b"]" * 5000 + b"a" * 4999 + b"."))
    # DUP + APPEND: each APPEND modifies a list that is also on the stack, so
    # n appends would hold lists of 1..n items (quadratic memory) if the copies
    # were free (found by reading the unpickler while fuzzing: 60 KB -> 1 GB).
    bomb = b"\x80\x02]" + b"2K\x01a" * 5000 + b"."
    write("dup-append-bomb.zip.pth", zip_bytes({}, pkl=bomb))
    # The legacy form: the bomb is the protocol-version pickle after the magic.
    write("dup-append-bomb.legacy.pth", dumps(MAGIC) + bomb)

    # Tensor layouts.
    sd = state_dict()
    patch_tensor(sd, "backbone.layer4.0.conv1.weight", stride=(1, 8, 96, 32))
    write("non-contiguous.zip.pth", zip_bytes(checkpoint(sd)))
    sd = state_dict()
    patch_tensor(sd, "backbone.layer4.0.conv1.weight", stride=(0, 9, 3, 1))
    write("overlapping.zip.pth", zip_bytes(checkpoint(sd)))
    sd = state_dict()
    patch_tensor(sd, "backbone.layer4.0.conv1.weight", stride=(36, 9, 3, -1))
    write("negative-stride.zip.pth", zip_bytes(checkpoint(sd)))
    sd = state_dict()
    patch_tensor(sd, "neck.fpn_convs.0.conv.bias", shape=(2 ** 62, 2 ** 62), stride=(2 ** 62, 1))
    write("shape-overflow.zip.pth", zip_bytes(checkpoint(sd)))
    sd = state_dict()
    patch_tensor(sd, "neck.fpn_convs.0.conv.bias", offset=1)
    write("storage-short.zip.pth", zip_bytes(checkpoint(sd)))
    sd = state_dict()
    s = sd["neck.fpn_convs.0.conv.bias"].storage
    s.numel = 10 ** 12
    write("huge-storage.zip.pth", zip_bytes(checkpoint(sd)))
    sd = state_dict()
    sd["neck.fpn_convs.0.conv.bias"].storage.numel = 10 ** 12
    write("huge-storage.legacy.pth", legacy_bytes(checkpoint(sd)))

    # Zip-level damage.
    z = bytearray(zip_ok)
    # Central entry of the last storage: declare a 4 GiB - 1 size.
    i = z.rfind(b"archive/data/")
    c = z.rfind(b"PK\x01\x02", 0, i)
    z[c + 20:c + 28] = struct.pack("<II", 0xFFFFFFF0, 0xFFFFFFF0)
    write("zip-entry-beyond-file.zip.pth", bytes(z))
    z = bytearray(zip_ok)
    j = z.find(b"archive/data/0")
    z[j + len(b"archive/data/0") + 8] ^= 0x55  # a data byte of storage 0
    write("crc-mismatch.zip.pth", bytes(z))

    # Values and architecture.
    def bad_values(name, i):
        if name == "backbone.layer1.0.conv1.weight" and i == 0:
            return float("nan")
        if name == "bbox_head.atss_cls.bias" and i == 1:
            return float("inf")
        return 0.125
    write("nonfinite.zip.pth", zip_bytes(checkpoint(state_dict(value=bad_values))))
    table = [(n, s) for n, s in expected() if n != "neck.fpn_convs.1.conv.bias"]
    table = [(n, [5, 2, 3, 3] if n == "bbox_head.atss_reg.weight" else s) for n, s in table]
    table.append(("bbox_head.extra_conv.weight", [2, 2, 1, 1]))
    write("wrong-shapes.zip.pth", zip_bytes(checkpoint(state_dict(table))))
    # A torchvision ResNet-18 classifier: no `backbone.` prefix, an `fc` layer.
    tv = [(n[len("backbone."):], s) for n, s in expected() if n.startswith("backbone.")]
    tv += [("fc.weight", [10, 8]), ("fc.bias", [10])]
    write("other-arch.zip.pth", zip_bytes(state_dict(tv)))
    # A RetinaNet-style head on the same backbone and neck.
    rn = [(n.replace("atss_cls", "retina_cls").replace("atss_reg", "retina_reg"), s)
          for n, s in expected() if "centerness" not in n]
    write("other-arch-retinanet.zip.pth", zip_bytes(checkpoint(state_dict(rn))))

    # Safetensors.
    t = expected()
    ok_meta = {"radet.config": our_config(["a", "b"]), "radet.format": "1"}
    write("wrong-header-length.safetensors", safetensors_bytes(t, ok_meta, header_len_delta=10 ** 9))
    write("not-our-metadata.safetensors", safetensors_bytes(t, {"format": "pt"}))
    write("garbled-metadata.safetensors", safetensors_bytes(t, {"radet.config": "{not json", "radet.format": "1"}))
    write("invalid-config.safetensors",
          safetensors_bytes(t, {"radet.config": our_config(["a", "b"]).replace('"depth": 18', '"depth": 42'),
                                "radet.format": "1"}))
    write("class-count.safetensors",
          safetensors_bytes(t, {"radet.config": our_config(["a", "b", "c"]), "radet.format": "1"}))
    write("valid-tiny.safetensors", safetensors_bytes(t, ok_meta))
    b = bytearray(safetensors_bytes(t, ok_meta))
    write("truncated.safetensors", bytes(b[: len(b) - 4]))


if __name__ == "__main__":
    main()
