"""The LMKC baseline's input: landmarks (optionally snapped to a grid), over the image size."""

import unittest

import numpy as np

from x2c_train import lmkc


class LmkcFeaturesTest(unittest.TestCase):
    def test_snap_moves_to_the_cell_centre(self):
        # The same cases as x2c_eval::lmkc::tests::snap_moves_to_the_cell_centre.
        v = np.array([13.7, 16.0, 15.999, 0.0, 511.9], dtype=np.float32)
        np.testing.assert_array_equal(lmkc.snap(v, 8), [12.0, 20.0, 12.0, 4.0, 508.0])
        np.testing.assert_array_equal(lmkc.snap(v, 0), v)

    def test_features_normalise_after_snapping(self):
        marks = np.array([[[100.0, 50.0], [3.0, 509.0]]], dtype=np.float32)
        exact = lmkc.features(marks, (512, 256))
        np.testing.assert_allclose(exact, [[100 / 512, 50 / 256, 3 / 512, 509 / 256]], rtol=1e-6)
        grid = lmkc.features(marks, (512, 256), 8)
        np.testing.assert_allclose(grid, [[100 / 512, 52 / 256, 4 / 512, 508 / 256]], rtol=1e-6)
        self.assertEqual(marks[0, 0, 1], 50.0, "the caller's array is not modified")


if __name__ == "__main__":
    unittest.main()
