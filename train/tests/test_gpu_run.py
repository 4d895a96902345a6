"""What the GPU run relies on (train/gpu_run.sh): raw renders read without decoding, bit for bit
the PNG path's tensor; the time budget; the hard stop; checkpoints that `export` turns into the
same model on another torch."""

import argparse
import json
import os
import tempfile
import unittest

import numpy as np
import torch

from x2c_train import data, preprocess, schema
from x2c_train import __main__ as cli
from x2c_train.train import TrainError, export_checkpoint, load_all, load_checkpoint

SRC, SIDE = 48, 12          # 48 px renders in 4 x 4 boxes -> 12 x 12


def spec(size, resize="area"):
    return schema.contract("t", False, "x", size, size, resize=resize)["input"]


def images(n, seed=3):
    rng = np.random.default_rng(seed)
    # Smooth-ish faces are not needed: random bytes exercise every sum.
    return rng.integers(0, 256, (n, SRC, SRC, 3), dtype=np.uint8)


def box_sums(rgb):
    """What `x2c dataset render --raw` writes (dataset/src/make.rs, box_sums), in numpy."""
    k = SRC // SIDE
    return rgb.reshape(len(rgb), SIDE, k, SIDE, k, 3).astype(np.uint32).sum(axis=(2, 4)).astype("<u2")


def controls(n):
    rng = np.random.default_rng(9)
    c = schema.controls()
    lo = np.array([x["min"] for x in c]); hi = np.array([x["max"] for x in c])
    return (lo + (hi - lo) * rng.random((n, 30))).astype(np.float32)


def write_png_set(d, rgb, ctrl):
    from PIL import Image
    os.makedirs(os.path.join(d, "images0"))
    with open(os.path.join(d, "metadata.jsonl"), "w") as meta:
        for i, im in enumerate(rgb):
            name = f"images0/{i:06d}.png"
            Image.fromarray(im).save(os.path.join(d, name))
            meta.write(json.dumps({"file_name": name, "ctrl_value": ctrl[i].tolist()}) + "\n")


def write_raw_set(d, rgb, ctrl, box=None):
    os.makedirs(d)
    with open(os.path.join(d, "metadata.jsonl"), "w") as meta:
        for i in range(len(rgb)):
            meta.write(json.dumps({"file_name": f"images.raw/{i:06d}", "ctrl_value": ctrl[i].tolist()}) + "\n")
    box_sums(rgb).tofile(os.path.join(d, "images.raw"))
    k = SRC // SIDE
    with open(os.path.join(d, "dataset.json"), "w") as f:
        json.dump({"generator": "test", "width": SRC, "height": SRC,
                   "raw": {"file": "images.raw", "width": SIDE, "height": SIDE,
                           "box_px": box or [k, k], "dtype": "u16le box sums", "layout": "HWC"}}, f)


class RawTest(unittest.TestCase):
    def test_box_sums_give_the_png_tensor_bit_for_bit(self):
        rgb = images(70)
        with tempfile.TemporaryDirectory() as t:
            png, raw = os.path.join(t, "png"), os.path.join(t, "raw")
            write_png_set(png, rgb, controls(70))
            write_raw_set(raw, rgb, controls(70))
            dp, dr = data.open_dataset(png), data.open_dataset(raw)
            self.assertTrue(data.is_raw(dr) and not data.is_raw(dp))
            idx = [0, 5, 69, 33]
            a = load_all(dp, idx, spec(SIDE), "png", workers=1)
            b = load_all(dr, idx, spec(SIDE), "raw")
            self.assertEqual(tuple(b.shape), (4, 3, SIDE, SIDE))
            self.assertTrue(torch.equal(a, b), f"max |diff| {float((a - b).abs().max())}")
            # The comparison can fail: one box sum off by one changes the tensor.
            bad = box_sums(rgb)
            bad[5, 3, 4, 1] += 1
            bad.tofile(os.path.join(raw, "images.raw"))
            c = load_all(data.open_dataset(raw), idx, spec(SIDE), "raw")
            self.assertFalse(torch.equal(a, c))

    def test_a_raw_render_refuses_another_size_or_resize_and_a_short_file(self):
        rgb = images(8)
        with tempfile.TemporaryDirectory() as t:
            raw = os.path.join(t, "raw")
            write_raw_set(raw, rgb, controls(8))
            ds = data.open_dataset(raw)
            for s in (spec(SIDE * 2), spec(SIDE, resize="bilinear")):
                with self.assertRaises(TrainError) as e:
                    load_all(ds, [0, 1], s, "raw")
                self.assertIn(f"--size {SIDE} --resize area", str(e.exception))
            with open(os.path.join(raw, "images.raw"), "r+b") as f:
                f.truncate(100)
            with self.assertRaises(data.DatasetError) as e:
                load_all(ds, [0], spec(SIDE), "raw")
            self.assertIn("did not finish", str(e.exception))

    def test_from_box_sums_equals_the_preprocessor_at_the_defaults_size(self):
        rng = np.random.default_rng(1)
        rgb = rng.integers(0, 256, (512, 512, 3), dtype=np.uint8)
        p = preprocess.Preprocessor(512, 512, spec(64))
        sums = rgb.reshape(64, 8, 64, 8, 3).astype(np.uint32).sum(axis=(1, 3)).astype(np.uint16)
        np.testing.assert_array_equal(p.from_box_sums(sums[None], (8, 8))[0], p(rgb))


def train_args(data_dir, out, **kw):
    argv = ["train", "--data", data_dir, "--out", out, "--backbone", "resnet10_w8_flat2",
            "--size", str(SIDE), "--resize", "area", "--batch", "8", "--no-lmkc",
            "--source-image", "none", "--workers", "1", "--mean-image", "--standardize"]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return argv


class BudgetAndCheckpointTest(unittest.TestCase):
    def run_train(self, t, **kw):
        raw = os.path.join(t, "raw")
        if not os.path.exists(raw):
            write_raw_set(raw, images(60), controls(60))
        out = os.path.join(t, "m.onnx")
        self.assertEqual(cli.main(train_args(raw, out, **kw)), 0)
        with open(os.path.join(t, "m.train.json")) as f:
            return json.load(f), out

    def test_checkpoint_exports_the_same_model(self):
        import onnxruntime as ort
        with tempfile.TemporaryDirectory() as t:
            ck = os.path.join(t, "ck.pt")
            rep, out = self.run_train(t, epochs=2, checkpoint=ck, checkpoint_every_s=0)
            self.assertEqual(rep["training"]["steps_done"], rep["training"]["steps"])
            self.assertFalse(rep["training"]["stopped_early"])
            again = os.path.join(t, "again.onnx")
            r2 = export_checkpoint(ck, again)
            self.assertLess(r2["ort_vs_torch_max_abs"], 1e-4)
            x = np.random.default_rng(2).standard_normal((3, 3, SIDE, SIDE)).astype(np.float32)
            run = lambda p: ort.InferenceSession(p, providers=["CPUExecutionProvider"]).run(None, {schema.contract("t", False, "x", 1, 1)["input"]["name"]: x})[0]
            np.testing.assert_array_equal(run(out), run(again))
            self.assertEqual(r2["training"]["exported_by"]["from_checkpoint"], "ck.pt")
            with open(os.path.join(t, "junk.pt"), "wb") as f:
                f.write(b"not a checkpoint")
            with self.assertRaises(TrainError):
                load_checkpoint(os.path.join(t, "junk.pt"))

    def test_time_budget_picks_the_epochs_and_the_hard_stop_cuts_them(self):
        with tempfile.TemporaryDirectory() as t:
            rep, _ = self.run_train(t, epochs=1000, time_budget_s=2)
            tr = rep["training"]
            self.assertLess(tr["epochs"], 1000, "the budget chose the epochs")
            self.assertGreaterEqual(tr["epochs"], 1)
            self.assertEqual(tr["time_budget_s"], 2)
            rep, _ = self.run_train(t, epochs=1000, stop_after_s=1)
            tr = rep["training"]
            self.assertTrue(tr["stopped_early"])
            self.assertLess(tr["steps_done"], tr["steps"])
            self.assertIn("val_mae", rep["history"][-1], "a cut-off run still validates")


if __name__ == "__main__":
    unittest.main()
