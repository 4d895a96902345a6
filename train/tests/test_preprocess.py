"""The training preprocessing is the contract's: hand-computed cases (the same ones the Rust
Resampler's tests use), torch's interpolate as an independent reference, channel order."""

import unittest

import numpy as np

from x2c_train import preprocess, schema


def spec(h, w, **kw):
    s = schema.contract("t", False, "x", max(h, 8), max(w, 8))["input"]
    s.update(height=h, width=w, **kw)
    return s


class PreprocessTest(unittest.TestCase):
    def test_identity_size_is_exact_normalisation(self):
        s = spec(2, 2, mean=[0, 0, 0], std=[1, 1, 1])
        img = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [51, 102, 153]]], dtype=np.uint8)
        out = preprocess.Preprocessor(2, 2, s)(img)
        want = np.array([1, 0, 0, 0.2, 0, 1, 0, 0.4, 0, 0, 1, 0.6], dtype=np.float32).reshape(3, 2, 2)
        np.testing.assert_allclose(out, want, atol=1e-6)

    def test_downscale_by_two_averages_pairs(self):
        # 4x1 -> 2x1 with half-pixel centres samples at 0.5 and 2.5.
        s = spec(1, 2, mean=[0, 0, 0], std=[1, 1, 1], scale=1.0)
        img = np.repeat(np.array([0, 100, 200, 250], dtype=np.uint8)[None, :, None], 3, axis=2)
        out = preprocess.Preprocessor(4, 1, s)(img)
        np.testing.assert_array_equal(out[0, 0], [50.0, 225.0])

    def test_bgr_swaps_planes(self):
        s = spec(2, 2, mean=[0, 0, 0], std=[1, 1, 1], channel_order="BGR")
        img = np.zeros((2, 2, 3), dtype=np.uint8)
        img[..., 0] = 255
        out = preprocess.Preprocessor(2, 2, s)(img)
        self.assertTrue((out[:2] == 0).all() and (out[2] == 1).all())

    def test_matches_torch_interpolate(self):
        rng = np.random.default_rng(3)
        for (h, w), (dh, dw) in [((512, 512), (96, 96)), ((80, 96), (64, 64)), ((37, 53), (61, 29))]:
            img = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
            # In byte units (scale 1, no normalisation): torch derives its sampling positions
            # in a slightly different float order, so the two agree to a few thousandths of a
            # grey level; the Rust regress stage is held to the Python code at 1e-4 (train_e2e).
            s = spec(dh, dw, scale=1.0, mean=[0, 0, 0], std=[1, 1, 1])
            ours = preprocess.Preprocessor(w, h, s)(img)
            ref = preprocess.preprocess_torch(img, s)
            self.assertEqual(ours.shape, (3, dh, dw))
            np.testing.assert_allclose(ours, ref, atol=0.02, err_msg=f"{h}x{w} -> {dh}x{dw}")
            self.assertGreater(np.abs(ours - np.roll(ref, 1, axis=2)).max(), 1.0, "the test can fail")

    def test_area_averages_boxes_like_the_rust_tests(self):
        s = spec(1, 2, mean=[0, 0, 0], std=[1, 1, 1], scale=1.0, resize="area")
        row = np.array([0, 100, 200, 250, 10, 20], dtype=np.uint8)
        img = np.repeat(row[None, :, None], 3, axis=2)
        np.testing.assert_allclose(preprocess.Preprocessor(6, 1, s)(img)[0, 0], [100.0, 280 / 3], rtol=1e-6)
        s4 = dict(s, width=4)
        np.testing.assert_allclose(preprocess.Preprocessor(6, 1, s4)(img)[0, 0],
                                   np.array([50, 250, 255, 25]) / 1.5, rtol=1e-6)

    def test_area_whole_boxes_equal_the_general_matrices(self):
        rng = np.random.default_rng(5)
        img = rng.integers(0, 256, size=(128, 96, 3), dtype=np.uint8)
        s = spec(32, 24, resize="area")
        fast = preprocess.Preprocessor(96, 128, s)(img)
        m_y, m_x = preprocess.area_matrix(128, 32), preprocess.area_matrix(96, 24)
        self.assertTrue(np.allclose(m_y.sum(1), 1) and np.allclose(m_x.sum(1), 1))
        ref = np.einsum("hk,kwc,xw->chx", m_y.astype(np.float64), img.astype(np.float64),
                        m_x.astype(np.float64))
        a = np.float32(s["scale"]) / np.asarray(s["std"], dtype=np.float32)
        b = -np.asarray(s["mean"], dtype=np.float32) / np.asarray(s["std"], dtype=np.float32)
        np.testing.assert_allclose(fast, ref * a[:, None, None] + b[:, None, None], atol=1e-5)

    def test_area_integer_box_sums_equal_float32_sums_bit_for_bit(self):
        rng = np.random.default_rng(6)
        img = rng.integers(0, 256, size=(512, 512, 3), dtype=np.uint8)
        img[:8, :8] = 255  # a box at the largest sum
        s = spec(64, 64, mean=[0, 0, 0], std=[1, 1, 1], scale=1.0, resize="area")
        fast = preprocess.Preprocessor(512, 512, s)(img)
        ref = img.reshape(64, 8, 64, 8, 3).astype(np.float32).sum(axis=(1, 3), dtype=np.float32)
        np.testing.assert_array_equal(fast, (ref * np.float32(1 / 64)).transpose(2, 0, 1))
        self.assertEqual(float(fast[0, 0, 0]), 255.0)

    def test_area_sees_a_one_pixel_shift_that_bilinear_misses(self):
        a = np.zeros((2, 6, 3), dtype=np.uint8)
        a[0, 3:], a[1, 2:] = 255, 255
        kw = dict(mean=[0, 0, 0], std=[1, 1, 1], scale=1.0)
        area = preprocess.Preprocessor(6, 2, spec(2, 2, resize="area", **kw))(a)
        bil = preprocess.Preprocessor(6, 2, spec(2, 2, **kw))(a)
        self.assertAlmostEqual(float(area[0, 1, 0] - area[0, 0, 0]), 85.0, places=3)
        self.assertEqual(float(bil[0, 1, 0]), float(bil[0, 0, 0]))

    def test_rejects_other_sizes_and_types(self):
        p = preprocess.Preprocessor(4, 4, spec(2, 2))
        with self.assertRaises(ValueError):
            p(np.zeros((4, 5, 3), dtype=np.uint8))
        with self.assertRaises(ValueError):
            p(np.zeros((4, 4, 3), dtype=np.float32))


if __name__ == "__main__":
    unittest.main()
