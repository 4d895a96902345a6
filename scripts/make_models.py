#!/usr/bin/env python3
"""Generate x2c's shipped untrained mapping model and the ONNX test fixtures.

Usage:
    make_models.py [--out-dir DIR] [--verify]

Writes, under DIR (default: the repository root):
    models/x2c-untrained-tiny.onnx        the shipped default (UNTRAINED random weights)
    tests/fixtures/models/*.onnx          loader test fixtures (see README.md written there)
    tests/fixtures/models/README.md

Everything is deterministic (seeded numpy RNG; the same bytes on every run). The contract each
model carries is specified in docs/model-contract.md and parsed by shared/src/contract.rs.
--verify loads every written model with onnxruntime and checks its outputs.

Needs numpy and onnx (and onnxruntime for --verify): use .x2c/venv/bin/python.
"""

import argparse
import csv
import json
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(REPO, "train"))
from x2c_train import schema  # noqa: E402  (the contract's one Python home)
CONTROLS_CSV = os.path.join(HERE, "..", "shared", "data", "controls.csv")

CONTRACT_KEY = schema.CONTRACT_KEY
NOTE_KEY = "x2c.note"
UNTRAINED_NOTE = "untrained weights: outputs carry no meaning"
PRODUCER = "x2c-make-models"
SEED = 20240601
H = W = 64
OPSET = 17
IR_VERSION = 10  # onnx>=1.16 would otherwise write an IR version too new for ORT 1.31


def load_controls(path=CONTROLS_CSV):
    """The 30 controls in canonical (alphabetical) order: list of dicts."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        out.append({
            "name": r["name"],
            "unit": r["range_unit"],
            "min": float(r["range_min"]),
            "max": float(r["range_max"]),
            "neutral": float(r["neutral"]),
            "alpha_index": int(r["alpha_index"]),
        })
    out.sort(key=lambda c: c["name"])
    if len(out) != 30:
        sys.exit(f"make_models: {path}: expected 30 controls, found {len(out)}")
    for i, c in enumerate(out):
        if c["alpha_index"] != i:
            sys.exit(f"make_models: {path}: {c['name']!r} has alpha_index {c['alpha_index']}, sorted position {i}")
        if c["unit"] not in ("unit", "rad"):
            sys.exit(f"make_models: {path}: {c['name']!r} has unit {c['unit']!r}")
        if not (c["min"] < c["max"] and c["min"] <= c["neutral"] <= c["max"]):
            sys.exit(f"make_models: {path}: {c['name']!r} has a bad range or neutral")
    return out


def contract(controls, model_id, trained=False, backbone="tiny-cnn", input_name="image"):
    """Contract JSON, built by the training package's schema (train/x2c_train/schema.py: with
    shared/src/contract.rs the one home of the contract's fields). `controls` may be a subset
    or another order: the refusal fixtures need exactly that, so it replaces the schema's."""
    c = schema.contract(model_id, trained, backbone, H, W, input_name=input_name)
    c["output"]["controls"] = [x["name"] for x in controls]
    c["output"]["units"] = [x["unit"] for x in controls]
    return json.dumps(c, separators=(",", ":"))


def base_weights(controls):
    """Random conv/gemm weights (std 0.1) and a neutral-seeking Gemm bias, canonical order."""
    rng = np.random.default_rng(SEED)
    w1 = (rng.standard_normal((8, 3, 3, 3)) * 0.1).astype(np.float32)
    b1 = (rng.standard_normal(8) * 0.1).astype(np.float32)
    w2 = (rng.standard_normal((16, 8, 3, 3)) * 0.1).astype(np.float32)
    b2 = (rng.standard_normal(16) * 0.1).astype(np.float32)
    wg = (rng.standard_normal((30, 16)) * 0.1).astype(np.float32)  # [out, in], transB=1
    pos = np.array([(c["neutral"] - c["min"]) / (c["max"] - c["min"]) for c in controls])
    pos = np.clip(pos, 0.05, 0.95)
    bg = np.log(pos / (1.0 - pos)).astype(np.float32)
    return w1, b1, w2, b2, wg, bg


def ranges(controls):
    lo = np.array([c["min"] for c in controls], dtype=np.float32)
    hi = np.array([c["max"] for c in controls], dtype=np.float32)
    return hi - lo, lo


def const(name, arr):
    return numpy_helper.from_array(np.ascontiguousarray(arr), name)


def tiny_cnn_graph(w1, b1, w2, b2, wg, bg, span, lo, input_name="image"):
    """Conv-Relu-Conv-Relu-GAP-Flatten-Gemm-Sigmoid-Mul(span)-Add(lo); K = len(bg)."""
    k = int(bg.shape[0])
    inits = [const("conv1.w", w1), const("conv1.b", b1), const("conv2.w", w2), const("conv2.b", b2),
             const("fc.w", wg), const("fc.b", bg), const("range.span", span), const("range.min", lo)]
    conv = dict(kernel_shape=[3, 3], strides=[2, 2], pads=[1, 1, 1, 1])
    nodes = [
        helper.make_node("Conv", [input_name, "conv1.w", "conv1.b"], ["c1"], name="conv1", **conv),
        helper.make_node("Relu", ["c1"], ["r1"], name="relu1"),
        helper.make_node("Conv", ["r1", "conv2.w", "conv2.b"], ["c2"], name="conv2", **conv),
        helper.make_node("Relu", ["c2"], ["r2"], name="relu2"),
        helper.make_node("GlobalAveragePool", ["r2"], ["gap"], name="gap"),
        helper.make_node("Flatten", ["gap"], ["feat"], name="flatten", axis=1),
        helper.make_node("Gemm", ["feat", "fc.w", "fc.b"], ["logits"], name="fc", transB=1),
        helper.make_node("Sigmoid", ["logits"], ["pos"], name="sigmoid"),
        helper.make_node("Mul", ["pos", "range.span"], ["scaled"], name="scale"),
        helper.make_node("Add", ["scaled", "range.min"], ["controls"], name="offset"),
    ]
    return nodes, inits, k


def constant_neutral_graph(controls, input_name="image"):
    """controls = ReduceMean(GAP(image)) * 0 + neutral: the neutral pose for any finite input."""
    neutral = np.array([c["neutral"] for c in controls], dtype=np.float32)
    inits = [const("zero", np.zeros(1, dtype=np.float32)), const("neutral", neutral)]
    nodes = [
        helper.make_node("GlobalAveragePool", [input_name], ["gap"], name="gap"),
        helper.make_node("Flatten", ["gap"], ["feat"], name="flatten", axis=1),
        helper.make_node("ReduceMean", ["feat"], ["m"], name="mean", axes=[1], keepdims=1),
        helper.make_node("Mul", ["m", "zero"], ["z"], name="times_zero"),
        helper.make_node("Add", ["z", "neutral"], ["controls"], name="plus_neutral"),
    ]
    return nodes, inits, len(controls)


def build(nodes, inits, k, graph_name, contract_json, note, input_name="image"):
    x = helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["N", 3, H, W])
    y = helper.make_tensor_value_info("controls", TensorProto.FLOAT, ["N", k])
    g = helper.make_graph(nodes, graph_name, [x], [y], initializer=inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = IR_VERSION
    m.producer_name = PRODUCER
    m.producer_version = "1"
    m.model_version = 1
    m.doc_string = "x2c mapping network: RGB image -> 30 robot control values (see docs/model-contract.md)"
    props = {}
    if contract_json is not None:
        props[CONTRACT_KEY] = contract_json
    if note is not None:
        props[NOTE_KEY] = note
    helper.set_model_props(m, props)
    onnx.checker.check_model(m, full_check=True)
    return m


def make_all(controls):
    """{relative path: ModelProto}"""
    w1, b1, w2, b2, wg, bg = base_weights(controls)
    span, lo = ranges(controls)
    fx = "tests/fixtures/models/"
    out = {}

    def tiny(ctrls_idx, cj, name, input_name="image", note=UNTRAINED_NOTE):
        i = np.array(ctrls_idx)
        nodes, inits, k = tiny_cnn_graph(w1, b1, w2, b2, wg[i], bg[i], span[i], lo[i], input_name)
        return build(nodes, inits, k, name, cj, note, input_name)

    all30 = list(range(30))
    out["models/x2c-untrained-tiny.onnx"] = tiny(
        all30, contract(controls, "x2c-untrained-tiny-v0"), "x2c_untrained_tiny")

    out[fx + "no-contract.onnx"] = tiny(all30, None, "no_contract")

    nw = [i for i, c in enumerate(controls) if c["name"] == "Nose Wrinkle"][0]
    keep29 = [i for i in all30 if i != nw]
    out[fx + "wrong-controls.onnx"] = tiny(
        keep29, contract([controls[i] for i in keep29], "x2c-wrong-controls-test"), "wrong_controls")

    # Contract is a valid 30-control one; the graph only produces 29 (last control dropped).
    out[fx + "wrong-shape.onnx"] = tiny(
        all30[:29], contract(controls, "x2c-wrong-shape-test"), "wrong_shape")

    # Contract says "image"; the graph's input is "pixels".
    out[fx + "wrong-input-name.onnx"] = tiny(
        all30, contract(controls, "x2c-wrong-input-name-test"), "wrong_input_name", input_name="pixels")

    # Same network as the default with its output axis reversed: mapped back to canonical order
    # its outputs equal the default model's.
    rev = all30[::-1]
    out[fx + "permuted.onnx"] = tiny(
        rev, contract([controls[i] for i in rev], "x2c-permuted-test"), "permuted")

    nodes, inits, k = constant_neutral_graph(controls)
    out[fx + "constant-neutral.onnx"] = build(
        nodes, inits, k, "constant_neutral", contract(controls, "x2c-constant-neutral"),
        "constant output: the neutral pose for any input")
    return out


FIXTURES_README = """\
# ONNX model fixtures

Generated by `scripts/make_models.py` (deterministic: a seeded numpy RNG, so the same bytes on
every run); do not edit by hand. Regenerate from the repository root with

    .x2c/venv/bin/python scripts/make_models.py --verify

which also rewrites the shipped default `models/x2c-untrained-tiny.onnx`. The contract they carry
is specified in `docs/model-contract.md`. All take `image` float32 [N,3,64,64] (NCHW, RGB) unless
noted; weights are random and untrained.

| file | what it is | what the loader must do |
|---|---|---|
| `no-contract.onnx` | tiny CNN, no `x2c.contract` metadata | refuse: contract missing |
| `wrong-controls.onnx` | contract and output list 29 controls ("Nose Wrinkle" dropped), output [N,29] | refuse: 30 controls expected, 29 found |
| `wrong-shape.onnx` | valid 30-control contract, graph output [N,29] | refuse: output shape [N,30] expected, [N,29] found |
| `wrong-input-name.onnx` | contract input `image`, graph input `pixels` | refuse: input tensor `image` not in the model |
| `permuted.onnx` | contract lists controls in reverse alphabetical order; output axis reversed to match (the default model's network, reversed) | load; outputs map back to canonical order, each in its legal range |
| `constant-neutral.onnx` | output is exactly the neutral pose for any input, canonical order; model_id `x2c-constant-neutral` | load; the actuator receives the neutral values |
"""


def verify(paths, controls):
    import onnxruntime as ort

    lo = np.array([c["min"] for c in controls], dtype=np.float32)
    hi = np.array([c["max"] for c in controls], dtype=np.float32)
    neutral = np.array([c["neutral"] for c in controls], dtype=np.float32)
    rng = np.random.default_rng(1)
    # A random image batch, normalised as the contract says (x/255 - mean) / std.
    img = rng.integers(0, 256, size=(2, 3, H, W)).astype(np.float32) / 255.0
    mean = np.array([0.4885, 0.4294, 0.3233], dtype=np.float32).reshape(1, 3, 1, 1)
    std = np.array([0.1382, 0.1195, 0.1087], dtype=np.float32).reshape(1, 3, 1, 1)
    x = ((img - mean) / std).astype(np.float32)
    extreme = (rng.standard_normal((2, 3, H, W)) * 1e3).astype(np.float32)
    ok = True
    results = {}
    for rel, path in paths.items():
        sess = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        meta = sess.get_modelmeta().custom_metadata_map
        i, o = sess.get_inputs()[0], sess.get_outputs()[0]
        y = sess.run(None, {i.name: x})[0]
        results[rel] = y
        cj = meta.get(CONTRACT_KEY)
        cinfo = "no contract" if cj is None else (
            f"model_id={json.loads(cj)['model_id']} K={len(json.loads(cj)['output']['controls'])}")
        print(f"{rel}: {os.path.getsize(path)} B, in {i.name}{i.shape} out {o.name}{o.shape} "
              f"-> {list(y.shape)}; {cinfo}")
    d = results["models/x2c-untrained-tiny.onnx"]
    sess = ort.InferenceSession(paths["models/x2c-untrained-tiny.onnx"], providers=["CPUExecutionProvider"])
    dx = sess.run(None, {"image": extreme})[0]
    for name, y in (("random", d), ("extreme", dx)):
        inside = bool(np.all((y >= lo) & (y <= hi)))
        ok &= inside
        print(f"  default [{name} input]: all outputs in legal range: {inside}; "
              f"max |out - neutral| = {np.abs(y - neutral).max():.4f}")
    p = results["tests/fixtures/models/permuted.onnx"]
    same = bool(np.allclose(p[:, ::-1], d, atol=1e-6))
    ok &= same
    print(f"  permuted reversed == default: {same}; in legal range (declared order): "
          f"{bool(np.all((p >= lo[::-1]) & (p <= hi[::-1])))}")
    cn = results["tests/fixtures/models/constant-neutral.onnx"]
    err = float(np.abs(cn - neutral).max())
    ok &= err <= 1e-5
    print(f"  constant-neutral max |out - neutral| = {err:.3g} (<= 1e-5: {err <= 1e-5})")
    big = max(os.path.getsize(p) for p in paths.values())
    ok &= big < 100_000
    print(f"  largest file {big} B (< 100 KB: {big < 100_000})")
    print("verify: OK" if ok else "verify: FAILED")
    return ok


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out-dir", default=REPO,
                    help="root under which models/ and tests/fixtures/models/ are written (default: the repo)")
    ap.add_argument("--verify", action="store_true", help="run every written model with onnxruntime")
    args = ap.parse_args()
    controls = load_controls()
    written = {}
    for rel, model in make_all(controls).items():
        path = os.path.join(args.out_dir, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        onnx.save(model, path)
        written[rel] = path
        print(f"wrote {path}")
    readme = os.path.join(args.out_dir, "tests", "fixtures", "models", "README.md")
    with open(readme, "w") as f:
        f.write(FIXTURES_README)
    print(f"wrote {readme}")
    if args.verify and not verify(written, controls):
        sys.exit(1)


if __name__ == "__main__":
    main()
