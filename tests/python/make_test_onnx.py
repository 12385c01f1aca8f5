#!/usr/bin/env python3
"""Writes small ONNX models for the tests of flexrec's ONNX plugin (replay/recon/tests/onnx.rs):
two that follow the I/O contract and compute something the test can check by hand, and one
per way of breaking the contract.

    make_test_onnx.py OUTDIR

Good models:
  centroid_points.onnx   points model, dynamic P: vertices = template + centroid of the
                         current (last) cloud
  force_robot.onnx       robot model: vertices = template + (current force, N) / 100 +
                         (current contact point) / 10, unit frame

Bad models (each is otherwise a valid identity model):
  bad_input_name.onnx    input `templat` instead of `template`
  bad_rank.onnx          `template` of rank 3
  bad_dim.onnx           `robot_history` of shape [5, 16]
  bad_dtype.onnx         `template` of float64
  no_metadata.onnx       no flexrec.* metadata
  bad_contract.onnx      flexrec.contract = 2
  bad_kind.onnx          flexrec.input_kind = lidar
  kind_mismatch.onnx     a `points` model without a `points` input
  bad_output.onnx        output `verts` instead of `vertices`
"""

import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

F = TensorProto.FLOAT


def tensor(name, shape, ty=F):
    return helper.make_tensor_value_info(name, ty, shape)


def model(nodes, inputs, outputs, meta, inits=()):
    g = helper.make_graph(nodes, "test", inputs, outputs, list(inits))
    m = helper.make_model(g, producer_name="flexrec make_test_onnx.py", opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    if meta is not None:
        helper.set_model_props(m, meta)
    return m


def meta(kind, contract="1"):
    return {"flexrec.contract": contract, "flexrec.input_kind": kind}


def const(name, value, dtype=np.int64):
    return numpy_helper.from_array(np.asarray(value, dtype=dtype), name)


def identity(inputs, kind, template="template", out="vertices", m="default"):
    return model(
        [helper.make_node("Identity", [template], [out])],
        inputs,
        [tensor(out, ["V", 3])],
        meta(kind) if m == "default" else m,
    )


def main():
    out = sys.argv[1]
    os.makedirs(out, exist_ok=True)
    robot = tensor("robot_history", [5, 17])
    points = tensor("points", [5, "P", 3])
    template = tensor("template", ["V", 3])
    models = {}

    # vertices = template + mean(points[4], axis 0)
    models["centroid_points.onnx"] = model(
        [
            helper.make_node("Gather", ["points", "four"], ["last"], axis=0),
            helper.make_node("ReduceMean", ["last"], ["centroid"], axes=[0], keepdims=1),
            helper.make_node("Add", ["template", "centroid"], ["vertices"]),
        ],
        [template, points],
        [tensor("vertices", ["V", 3])],
        meta("points"),
        [const("four", 4)],
    )
    # vertices = template + force[4] / 100 + contact_point[4] / 10
    models["force_robot.onnx"] = model(
        [
            helper.make_node("Gather", ["robot_history", "four"], ["row"], axis=0),
            helper.make_node("Slice", ["row", "f0", "f1"], ["force"]),
            helper.make_node("Slice", ["row", "c0", "c1"], ["contact"]),
            helper.make_node("Div", ["force", "hundred"], ["fs"]),
            helper.make_node("Div", ["contact", "ten"], ["cs"]),
            helper.make_node("Add", ["fs", "cs"], ["shift"]),
            helper.make_node("Add", ["template", "shift"], ["vertices"]),
        ],
        [template, robot],
        [tensor("vertices", ["V", 3])],
        meta("robot"),
        [
            const("four", 4),
            const("f0", [0]),
            const("f1", [3]),
            const("c0", [14]),
            const("c1", [17]),
            const("hundred", 100.0, np.float32),
            const("ten", 10.0, np.float32),
        ],
    )

    models["bad_input_name.onnx"] = identity([tensor("templat", ["V", 3])], "robot", template="templat")
    models["bad_rank.onnx"] = model(
        [helper.make_node("Reshape", ["template", "shape"], ["vertices"])],
        [tensor("template", ["V", 3, 1])],
        [tensor("vertices", ["V", 3])],
        meta("robot"),
        [const("shape", [-1, 3])],
    )
    models["bad_dim.onnx"] = identity([template, tensor("robot_history", [5, 16])], "robot")
    models["bad_dtype.onnx"] = model(
        [helper.make_node("Cast", ["template"], ["vertices"], to=F)],
        [tensor("template", ["V", 3], TensorProto.DOUBLE), robot],
        [tensor("vertices", ["V", 3])],
        meta("robot"),
    )
    models["no_metadata.onnx"] = identity([template, robot], "robot", m=None)
    models["bad_contract.onnx"] = identity([template, robot], "robot", m=meta("robot", contract="2"))
    models["bad_kind.onnx"] = identity([template, robot], "robot", m=meta("lidar"))
    models["kind_mismatch.onnx"] = identity([template], "points")
    models["bad_output.onnx"] = identity([template, robot], "robot", out="verts")

    for name, m in models.items():
        onnx.save(m, os.path.join(out, name))


if __name__ == "__main__":
    main()
