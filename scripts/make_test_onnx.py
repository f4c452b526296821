#!/usr/bin/env python3
"""Writes the small ONNX models the pointmap tests run (tests/it/dust3r.rs), into OUTDIR.

Every model computes an analytic function of its input pixels, so a test can predict its
output exactly. The test images encode their own input-pixel coordinates:

    channel 0 = u / W_in,  channel 1 = v / H_in,  channel 2 = kappa (one constant per view)

(u, v) is the input-image pixel (pixel centre of the top-left pixel at (0, 0)). The source
normalises x -> (x - 0.5) / 0.5 before the network; the models undo that, so a wrong
normalisation, resize or crop shows up as wrong coordinates.

The scene: the world plane z_w = D seen by camera v with rotation R_v = Ry(theta_scale * kappa_v)
and centre c_v = (baseline * kappa_v, 0, 0) (world-from-camera p_w = R_v p_v + c_v), intrinsics
K_in = (fx, fy, cx, cy) of the input image. For the pixel (u, v) of view v, with
r = ((u - cx) / fx, (v - cy) / fy, 1):

    Z_v = D / (cos(theta_v) - sin(theta_v) r_x),   X_v = Z_v r            (in camera v)

As DUSt3R: pts3d1 = view 1's points in camera 1, pts3d2 = view 2's points in camera 1, both
[1, H, W, 3]; conf_i = 1 + exp(gamma kappa_1 + u_i / W_in), [1, H, W] (the view fed as img1
sets the confidence of both outputs, so the run whose first image has the larger kappa wins
the reference choice).

Models written:
  dust3r_single.onnx      img1, img2 -> pts3d1, conf1, pts3d2, conf2 (dynamic H, W)
  dust3r_encoder.onnx     img, true_shape -> feat (= img), pos (= true_shape)
  dust3r_decoder.onnx     feat1, feat2, pos1, pos2, true_shape1, true_shape2 -> the four outputs;
                          the confidences are multiplied by exp(-|pos_i - (H, W)|_1 -
                          |true_shape_i - (H, W)|_1), so a wrong true_shape is visible
  dust3r_wrong_names.onnx the single graph with inputs named x1, x2
  dust3r_bad_rank.onnx    the single graph whose pts3d1 is declared [1, H, W] (rank 3)
  dust3r_half_res.onnx    the single graph whose outputs are at half resolution (only the run
                          can tell: the declared shapes are dynamic)

Usage: make_test_onnx.py OUTDIR [--fx F --fy F --cx F --cy F --width W --height H
                                  --depth D --baseline B --theta-scale T --gamma G]
Needs the `onnx` package (scripts/test installs it into .venv). IR 8 / opset 17: ONNX Runtime
1.31 rejects the IR 14 / opset 28 that onnx 1.23 writes by default.
"""

import argparse
import os

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 17
IR_VERSION = 8


class Graph:
    """A tiny builder: unique names, constants, nodes."""

    def __init__(self, prefix=""):
        self.nodes = []
        self.inits = []
        self.n = 0
        self.prefix = prefix

    def name(self, hint):
        self.n += 1
        return f"{self.prefix}{hint}_{self.n}"

    def const(self, value, dtype=np.float32):
        name = self.name("c")
        self.inits.append(numpy_helper.from_array(np.array(value, dtype=dtype), name))
        return name

    def op(self, op_type, inputs, out=None, **attrs):
        out = out or self.name(op_type.lower())
        self.nodes.append(helper.make_node(op_type, inputs, [out], **attrs))
        return out

    def scalar_op(self, op_type, x, value):
        return self.op(op_type, [x, self.const(value)])


def channel(g, img, c):
    """Channel c of a [1, 3, H, W] image, de-normalised to [0, 1]: [1, 1, H, W]."""
    s = g.op("Slice", [img, g.const([c], np.int64), g.const([c + 1], np.int64), g.const([1], np.int64)])
    return g.scalar_op("Add", g.scalar_op("Mul", s, 0.5), 0.5)


def view(g, img, p):
    """Decoded pixel coordinates, kappa, cos/sin and the camera-frame point of a view."""
    u = g.scalar_op("Mul", channel(g, img, 0), p.width)
    v = g.scalar_op("Mul", channel(g, img, 1), p.height)
    kappa = g.op("ReduceMean", [channel(g, img, 2)], axes=[1, 2, 3], keepdims=1)
    theta = g.scalar_op("Mul", kappa, p.theta_scale)
    c, s = g.op("Cos", [theta]), g.op("Sin", [theta])
    rx = g.scalar_op("Div", g.scalar_op("Sub", u, p.cx), p.fx)
    ry = g.scalar_op("Div", g.scalar_op("Sub", v, p.cy), p.fy)
    denom = g.op("Sub", [c, g.op("Mul", [s, rx])])
    z = g.op("Div", [g.const(p.depth), denom])
    x, y = g.op("Mul", [rx, z]), g.op("Mul", [ry, z])
    return dict(u=u, kappa=kappa, c=c, s=s, x=x, y=y, z=z)


def nhwc(g, xyz, out):
    cat = g.op("Concat", list(xyz), axis=1)
    return g.op("Transpose", [cat], out=out, perm=[0, 2, 3, 1])


def confidence(g, v1, u, p, extra_log=None, out=None):
    """1 + exp(gamma kappa_1 + u / W_in (+ extra_log)), squeezed to [1, H, W]."""
    arg = g.op("Add", [g.scalar_op("Mul", v1["kappa"], p.gamma), g.scalar_op("Div", u, p.width)])
    if extra_log is not None:
        arg = g.op("Add", [arg, extra_log])
    conf = g.scalar_op("Add", g.op("Exp", [arg]), 1.0)
    return g.op("Squeeze", [conf, g.const([1], np.int64)], out=out)


def pointmaps(g, img1, img2, p, extra1=None, extra2=None, half=False, rank3_pts=False):
    """The four DUSt3R outputs of the analytic scene (module docstring)."""
    if half:
        # Average-pool by 2: the outputs come out at half resolution.
        img1 = g.op("AveragePool", [img1], kernel_shape=[2, 2], strides=[2, 2])
        img2 = g.op("AveragePool", [img2], kernel_shape=[2, 2], strides=[2, 2])
    v1, v2 = view(g, img1, p), view(g, img2, p)
    if rank3_pts:
        # [1, H, W, 3] -> [1, H, 3 W]: a pointmap of the wrong rank.
        full = nhwc(g, (v1["x"], v1["y"], v1["z"]), g.name("pts3d1_full"))
        g.op("Reshape", [full, g.const([0, 0, -1], np.int64)], out="pts3d1")
    else:
        nhwc(g, (v1["x"], v1["y"], v1["z"]), "pts3d1")
    confidence(g, v1, v1["u"], p, extra1, out="conf1")
    # View 2's points: camera 2 -> world -> camera 1.
    xw = g.op("Add", [g.op("Add", [g.op("Mul", [v2["c"], v2["x"]]), g.op("Mul", [v2["s"], v2["z"]])]),
                      g.scalar_op("Mul", v2["kappa"], p.baseline)])
    zw = g.op("Sub", [g.op("Mul", [v2["c"], v2["z"]]), g.op("Mul", [v2["s"], v2["x"]])])
    xr = g.op("Sub", [xw, g.scalar_op("Mul", v1["kappa"], p.baseline)])
    x1 = g.op("Sub", [g.op("Mul", [v1["c"], xr]), g.op("Mul", [v1["s"], zw])])
    z1 = g.op("Add", [g.op("Mul", [v1["s"], xr]), g.op("Mul", [v1["c"], zw])])
    nhwc(g, (x1, v2["y"], z1), "pts3d2")
    confidence(g, v1, v2["u"], p, extra2, out="conf2")


def image_input(name):
    return helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, 3, "H", "W"])


def pointmap_outputs(rank3_pts=False, dims=("H", "W")):
    h, w = dims
    pts_shape = [1, h, "w3"] if rank3_pts else [1, h, w, 3]
    return [
        helper.make_tensor_value_info("pts3d1", TensorProto.FLOAT, pts_shape),
        helper.make_tensor_value_info("conf1", TensorProto.FLOAT, [1, h, w]),
        helper.make_tensor_value_info("pts3d2", TensorProto.FLOAT, [1, h, w, 3]),
        helper.make_tensor_value_info("conf2", TensorProto.FLOAT, [1, h, w]),
    ]


def save(graph, path):
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    onnx.checker.check_model(model)
    onnx.save(model, path)


def single(p, path, names=("img1", "img2"), rank3_pts=False, half=False):
    g = Graph()
    pointmaps(g, names[0], names[1], p, half=half, rank3_pts=rank3_pts)
    dims = ("h2", "w2") if half else ("H", "W")
    graph = helper.make_graph(g.nodes, "dust3r_analytic", [image_input(n) for n in names],
                              pointmap_outputs(rank3_pts, dims), g.inits)
    save(graph, path)


def encoder(path):
    g = Graph()
    g.op("Mul", ["img", g.const(1.0)], out="feat")
    g.op("Add", ["true_shape", g.const([[0, 0]], np.int64)], out="pos")
    graph = helper.make_graph(
        g.nodes, "dust3r_analytic_encoder",
        [image_input("img"), helper.make_tensor_value_info("true_shape", TensorProto.INT64, [1, 2])],
        [helper.make_tensor_value_info("feat", TensorProto.FLOAT, [1, 3, "H", "W"]),
         helper.make_tensor_value_info("pos", TensorProto.INT64, [1, 2])],
        g.inits)
    save(graph, path)


def shape_penalty(g, feat, pos, true_shape):
    """-(|pos - (H, W)|_1 + |true_shape - (H, W)|_1) as a float [1, 1, 1, 1]."""
    hw = g.op("Slice", [g.op("Shape", [feat]), g.const([2], np.int64), g.const([4], np.int64)])
    hw = g.op("Unsqueeze", [hw, g.const([0], np.int64)])
    d = g.op("Add", [g.op("Abs", [g.op("Sub", [pos, hw])]), g.op("Abs", [g.op("Sub", [true_shape, hw])])])
    d = g.op("Cast", [g.op("ReduceSum", [d, g.const([0, 1], np.int64)], keepdims=0)], to=TensorProto.FLOAT)
    return g.op("Reshape", [g.op("Neg", [d]), g.const([1, 1, 1, 1], np.int64)])


def decoder(p, path):
    g = Graph()
    e1 = shape_penalty(g, "feat1", "pos1", "true_shape1")
    e2 = shape_penalty(g, "feat2", "pos2", "true_shape2")
    pointmaps(g, "feat1", "feat2", p, extra1=e1, extra2=e2)
    ints = [helper.make_tensor_value_info(n, TensorProto.INT64, [1, 2])
            for n in ("pos1", "pos2", "true_shape1", "true_shape2")]
    graph = helper.make_graph(g.nodes, "dust3r_analytic_decoder",
                              [image_input("feat1"), image_input("feat2")] + ints,
                              pointmap_outputs(), g.inits)
    save(graph, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("outdir")
    for name, default in [("fx", 300.0), ("fy", 300.0), ("cx", 199.5), ("cy", 149.5),
                          ("width", 400.0), ("height", 300.0), ("depth", 5.0),
                          ("baseline", 0.5), ("theta-scale", 0.1), ("gamma", 2.0)]:
        ap.add_argument(f"--{name}", type=float, default=default)
    p = ap.parse_args()
    os.makedirs(p.outdir, exist_ok=True)
    out = lambda n: os.path.join(p.outdir, n)
    single(p, out("dust3r_single.onnx"))
    encoder(out("dust3r_encoder.onnx"))
    decoder(p, out("dust3r_decoder.onnx"))
    single(p, out("dust3r_wrong_names.onnx"), names=("x1", "x2"))
    single(p, out("dust3r_bad_rank.onnx"), rank3_pts=True)
    single(p, out("dust3r_half_res.onnx"), half=True)


if __name__ == "__main__":
    main()
