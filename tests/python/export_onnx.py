#!/usr/bin/env python3
"""Exports a flexrec reconstruction checkpoint to an ONNX model that follows flexrec's ONNX I/O
contract (documented in replay/recon/src/onnx.rs), built with onnx.helper (no PyTorch).

    export_onnx.py MODEL.safetensors OUT.onnx [--object OBJECT.safetensors]

The graph is the same computation as flexrec's fast inference path (replay/recon/src/model/
fast.rs): robot feature selection and scaling, the robot encoder and step embedding, the
attention block, the template shape code, the coupling blocks of the flow and the barycentric
carry of the full template from the decimated one.

The flow runs on a decimated template whose vertices flexrec picks with meshoptimizer for each
object. The graph cannot decimate, so a model with `decimate_to > 0` is exported for one
object: OBJECT.safetensors (written by flexrec's `PreparedObject::save_geometry`) gives the
decimated vertex subset and the barycentric carry, which become constants of the graph; the
carry offsets are computed in the graph from the `template` input, and `template` is fixed to
that object's vertex count. A model with `decimate_to = 0` flows every vertex: it is exported
without --object and runs on templates of any size.

Input kinds: `robot`, `points`, `points-sparse`, `kinect` and `robot+kinect`. The point kinds
take `points` of a fixed size P = the checkpoint's `cloud_points` (flexrec gives each cloud's
order-independent subset of P points, as its own encoder sees), and build the k-NN graph with
pairwise distances and TopK.
"""

import argparse
import json
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper
from safetensors import safe_open

CHECKPOINT_FORMAT = "flexrec-recon-model"
OBJECT_FORMAT = "flexrec-recon-object"
FORMAT_VERSION = "1"
CONTRACT_VERSION = "1"
HISTORY = 5
ROBOT_FEATURES = 17
# robot_layout in replay/recon/src/model/mod.rs
FORCE, CONTACT_FLAG, CONTACT_POINT = 0, 13, 14
# net.rs
INPUT_CLAMP = 100.0
LN_EPS = 1e-5
MASKS = [[0], [1, 2], [1], [0, 2], [2], [0, 1]]
OPSET = 17


def fail(msg):
    print(f"export_onnx.py: {msg}", file=sys.stderr)
    sys.exit(2)


def read_checkpoint(path):
    with safe_open(path, framework="numpy") as f:
        meta = f.metadata() or {}
        if meta.get("format") != CHECKPOINT_FORMAT:
            fail(f"{path}: expected a {CHECKPOINT_FORMAT} checkpoint, found format {meta.get('format')!r}")
        if meta.get("format_version") != FORMAT_VERSION:
            fail(f"{path}: expected format_version {FORMAT_VERSION}, found {meta.get('format_version')!r}")
        arch = json.loads(meta["arch"])
        params = {k[len("param."):]: f.get_tensor(k).astype(np.float32) for k in f.keys() if k.startswith("param.")}
    return arch, params


def read_object(path, arch):
    with safe_open(path, framework="numpy") as f:
        meta = f.metadata() or {}
        if meta.get("format") != OBJECT_FORMAT:
            fail(f"{path}: expected a {OBJECT_FORMAT} file, found format {meta.get('format')!r}")
        if meta.get("decimate_to") != str(arch["decimate_to"]):
            fail(
                f"{path}: written for decimate_to {meta.get('decimate_to')}, the checkpoint has "
                f"{arch['decimate_to']}: write the object file with this model"
            )
        obj = {k: f.get_tensor(k) for k in f.keys()}
        obj["name"] = meta.get("name", "")
    return obj


class Graph:
    """Nodes and constants of one ONNX graph, with generated value names."""

    def __init__(self, params):
        self.p = params
        self.nodes = []
        self.inits = []
        self.count = 0

    def fresh(self, base):
        self.count += 1
        return f"{base}_{self.count}"

    def const(self, value, base="const", dtype=np.float32):
        name = self.fresh(base)
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def ints(self, value, base="idx"):
        return self.const(value, base, np.int64)

    def op(self, op_type, inputs, base=None, out=None, **attrs):
        out = out or self.fresh(base or op_type.lower())
        self.nodes.append(helper.make_node(op_type, inputs, [out], **attrs))
        return out

    def param(self, name):
        if name not in self.p:
            fail(f"the checkpoint has no parameter {name}")
        return self.p[name]

    def linear(self, x, prefix, relu=False):
        """`x W^T + b` over the last axis of `x` (any rank)."""
        w = self.param(f"{prefix}.weight")
        y = self.op("MatMul", [x, self.const(w.T, prefix + ".wT")], prefix)
        if f"{prefix}.bias" in self.p:
            y = self.op("Add", [y, self.const(self.p[f"{prefix}.bias"], prefix + ".b")], prefix)
        return self.op("Relu", [y]) if relu else y

    def layer_norm(self, x, prefix):
        return self.op(
            "LayerNormalization",
            [x, self.const(self.param(f"{prefix}.weight")), self.const(self.param(f"{prefix}.bias"))],
            prefix,
            axis=-1,
            epsilon=LN_EPS,
        )

    def cols(self, x, start, end):
        """Columns `start..end` of a 2-D value."""
        return self.op("Slice", [x, self.ints([start]), self.ints([end]), self.ints([1])], "cols")

    def clamp(self, x):
        return self.op("Clip", [x, self.const(-INPUT_CLAMP), self.const(INPUT_CLAMP)], "clamp")


def robot_tokens(g, arch):
    """`robot_history` [5, 17] to the robot tokens [5, D] (net.rs `robot_features`)."""
    rh = "robot_history"
    force = g.op("Div", [g.cols(rh, FORCE, FORCE + 3), g.const(np.float32(arch["force_scale"]))])
    flag = g.op(
        "Cast",
        [g.op("Greater", [g.cols(rh, CONTACT_FLAG, CONTACT_FLAG + 1), g.const(0.5)])],
        to=TensorProto.FLOAT,
    )
    cp = g.op("Mul", [g.cols(rh, CONTACT_POINT, CONTACT_POINT + 3), flag])
    feats = g.clamp(g.op("Concat", [force, cp, flag], axis=1))
    return g.op("Add", [g.linear(feats, "robot.enc"), g.const(g.param("robot.pos"))], "robot_tokens")


def point_tokens(g, arch):
    """`points` [5, M, 3] to the point tokens [5, D] (fast.rs `FastPointEncoder::encode`)."""
    m, k = arch["cloud_points"], arch["knn"]
    x = g.clamp("points")
    h1 = g.linear(g.linear(x, "points.enc.l1", relu=True), "points.enc.l2", relu=True)
    # The k-NN graph: squared distances, the k smallest (the point itself included).
    diff = g.op("Sub", [g.op("Unsqueeze", [x, g.ints([2])]), g.op("Unsqueeze", [x, g.ints([1])])])
    d2 = g.op("ReduceSum", [g.op("Mul", [diff, diff]), g.ints([3])], keepdims=0)
    nn = helper.make_node("TopK", [d2, g.ints([k])], [g.fresh("knn_d"), g.fresh("knn")], axis=-1, largest=0, sorted=1)
    g.nodes.append(nn)
    knn = nn.output[1]
    ch = arch["point_hidden"]
    offsets = g.ints(np.arange(HISTORY).reshape(HISTORY, 1, 1) * m)
    flat = g.op("Reshape", [h1, g.ints([HISTORY * m, ch])])
    gathered = g.op("Gather", [flat, g.op("Add", [knn, offsets])], axis=0)
    pooled = g.op("ReduceMax", [gathered], axes=[2], keepdims=0)
    h2 = g.linear(g.op("Concat", [h1, pooled], axis=2), "points.enc.l3", relu=True)
    code = g.op("ReduceMax", [h2], axes=[1], keepdims=0)
    return g.op("Add", [g.linear(code, "points.enc.l4"), g.const(g.param("points.pos"))], "point_tokens")


def attention(g, arch, q, kv, nq, nk):
    """fast.rs `FastAttention::forward`: q [nq, D], kv [nk, D] to the latent [1, D]."""
    d, heads = arch["embed"], arch["heads"]
    dh = d // heads
    qn, kvn = g.layer_norm(q, "fusion.ln_q"), g.layer_norm(kv, "fusion.ln_kv")

    def split(x, n, perm):
        return g.op("Transpose", [g.op("Reshape", [x, g.ints([n, heads, dh])])], perm=perm)

    qh = split(g.linear(qn, "fusion.wq"), nq, [1, 0, 2])
    kh = split(g.linear(kvn, "fusion.wk"), nk, [1, 2, 0])
    vh = split(g.linear(kvn, "fusion.wv"), nk, [1, 0, 2])
    scale = np.float32(1.0) / np.sqrt(np.float32(dh))
    logits = g.op("Mul", [g.op("MatMul", [qh, kh]), g.const(scale)])
    att = g.op("Softmax", [logits], axis=-1)
    o = g.op("Reshape", [g.op("Transpose", [g.op("MatMul", [att, vh])], perm=[1, 0, 2]), g.ints([nq, d])])
    x1 = g.op("Add", [q, g.linear(o, "fusion.wo")])
    f = g.linear(g.linear(g.layer_norm(x1, "fusion.ln_ff"), "fusion.ff1", relu=True), "fusion.ff2")
    x2 = g.op("Add", [x1, f])
    pooled = g.op("ReduceMean", [x2], axes=[0], keepdims=1)
    return g.layer_norm(pooled, "fusion.ln_out")


def last_token(g, tokens):
    return g.op("Slice", [tokens, g.ints([HISTORY - 1]), g.ints([HISTORY]), g.ints([0])], "last")


def build(arch, params, obj):
    kind = arch["input_kind"]
    g = Graph(params)
    inputs = []
    if obj is None:
        v_dim = "V"
    else:
        v_dim = int(obj["carry_index"].shape[0])
    inputs.append(helper.make_tensor_value_info("template", TensorProto.FLOAT, [v_dim, 3]))
    if kind in ("robot", "robot+kinect"):
        inputs.append(helper.make_tensor_value_info("robot_history", TensorProto.FLOAT, [HISTORY, ROBOT_FEATURES]))
    if kind != "robot":
        inputs.append(
            helper.make_tensor_value_info("points", TensorProto.FLOAT, [HISTORY, arch["cloud_points"], 3])
        )

    # The per-frame latent.
    if kind == "robot":
        t = robot_tokens(g, arch)
        latent = attention(g, arch, last_token(g, t), t, 1, HISTORY)
    elif kind == "robot+kinect":
        latent = attention(g, arch, robot_tokens(g, arch), point_tokens(g, arch), HISTORY, HISTORY)
    else:
        t = point_tokens(g, arch)
        latent = attention(g, arch, last_token(g, t), t, 1, HISTORY)

    # The shape code of the (decimated) template.
    dec = "template" if obj is None else g.op("Gather", ["template", g.ints(obj["subset"], "subset")], "dec", axis=0)
    h = g.linear(g.linear(dec, "shape.l1", relu=True), "shape.l2", relu=True)
    code = g.linear(g.op("ReduceMax", [h], axes=[0], keepdims=1), "shape.l3")
    cond = g.op("Concat", [latent, code], "cond", axis=1)

    # The flow.
    y = dec
    for blk in range(arch["flow_blocks"]):
        a = MASKS[blk % len(MASKS)]
        b = [j for j in range(3) if j not in a]
        nb = len(b)
        pre = f"flow.{blk}"
        bias = g.linear(cond, f"{pre}.wc")
        xa = g.op("Gather", [y, g.ints(a)], axis=1)
        hid = g.op("Relu", [g.op("Add", [g.linear(xa, f"{pre}.wx"), bias])])
        hid = g.linear(hid, f"{pre}.l2", relu=True)
        st = g.linear(hid, f"{pre}.l3")
        s = g.op("Tanh", [g.cols(st, 0, nb)])
        tr = g.cols(st, nb, 2 * nb)
        xb = g.op("Add", [g.op("Mul", [g.op("Gather", [y, g.ints(b)], axis=1), g.op("Exp", [s])]), tr])
        cols = [g.cols(xb, b.index(j), b.index(j) + 1) if j in b else g.cols(y, j, j + 1) for j in range(3)]
        y = g.op("Concat", cols, f"{pre}.out", axis=1)

    # The carry of the full vertices.
    if obj is None:
        g.op("Identity", [y], out="vertices")
    else:
        idx = g.ints(obj["carry_index"], "carry_index")
        w = g.const(obj["carry_weight"].astype(np.float32)[:, :, None], "carry_weight")

        def combine(points):
            return g.op("ReduceSum", [g.op("Mul", [g.op("Gather", [points, idx], axis=0), w]), g.ints([1])], keepdims=0)

        offset = g.op("Sub", ["template", combine(dec)], "carry_offset")
        g.op("Add", [combine(y), offset], out="vertices")

    outputs = [helper.make_tensor_value_info("vertices", TensorProto.FLOAT, [v_dim, 3])]
    graph = helper.make_graph(g.nodes, f"flexrec_{kind}", inputs, outputs, g.inits)
    model = helper.make_model(
        graph,
        producer_name="flexrec tests/python/export_onnx.py",
        opset_imports=[helper.make_opsetid("", OPSET)],
    )
    model.ir_version = 8
    meta = {"flexrec.contract": CONTRACT_VERSION, "flexrec.input_kind": kind}
    if obj is not None:
        meta["flexrec.object"] = obj["name"]
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model, full_check=True)
    return model


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", help="a flexrec checkpoint (.safetensors)")
    ap.add_argument("out", help="the ONNX file to write")
    ap.add_argument("--object", help="the object geometry file (PreparedObject::save_geometry)")
    args = ap.parse_args()
    arch, params = read_checkpoint(args.model)
    obj = None
    if args.object:
        obj = read_object(args.object, arch)
    elif arch["decimate_to"] != 0:
        fail(
            f"{args.model} flows a template decimated to about {arch['decimate_to']} vertices; "
            "export it for one object with --object OBJECT.safetensors (PreparedObject::save_geometry)"
        )
    onnx.save(build(arch, params, obj), args.out)


if __name__ == "__main__":
    main()
