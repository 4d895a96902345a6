"""What `train` feeds the network: the in-memory cache that several processes fill."""

import json
import os
import tempfile
import unittest

import numpy as np
import torch

from x2c_train import data, schema
from x2c_train.train import load_all


def make_dataset(d, n, size=24):
    """n random RGB PNGs (each different) and their metadata."""
    from PIL import Image
    rng = np.random.default_rng(7)
    os.makedirs(os.path.join(d, "images0"))
    with open(os.path.join(d, "metadata.jsonl"), "w") as meta:
        for i in range(n):
            name = f"images0/{i:06d}.png"
            Image.fromarray(rng.integers(0, 256, (size, size, 3), dtype=np.uint8)).save(os.path.join(d, name))
            meta.write(json.dumps({"file_name": name, "ctrl_value": [0.5] * 30}) + "\n")
    return data.open_dataset(d)


def spec(size):
    return schema.contract("t", False, "x", size, size, resize="area")["input"]


class LoadTest(unittest.TestCase):
    def test_workers_give_the_same_tensor_in_order(self):
        with tempfile.TemporaryDirectory() as d:
            ds = make_dataset(d, 80)
            idx = list(range(3, 80))
            one = load_all(ds, idx, spec(8), "t", workers=1)
            two = load_all(ds, idx, spec(8), "t", workers=2)
            self.assertEqual(tuple(one.shape), (77, 3, 8, 8))
            self.assertTrue(torch.equal(one, two), "forked workers changed or reordered the cache")
            self.assertFalse(torch.equal(one[0], one[1]), "the images differ, so order is tested")


if __name__ == "__main__":
    unittest.main()
