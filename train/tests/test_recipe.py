"""The paper's recipe pieces: schedule, head, backbones without classifier, clamped export,
contract validation, the seeded split, the source identity."""

import hashlib
import unittest

import numpy as np
import torch

from x2c_train import data, models, schema
from x2c_train.train import TrainError, cosine_with_warmup, loss_function, target_scale


class ScheduleTest(unittest.TestCase):
    def test_warmup_then_cosine_to_zero(self):
        f, warm = cosine_with_warmup(1000, 0.02)
        self.assertEqual(warm, 20)
        self.assertAlmostEqual(f(0), 1 / 20)
        self.assertAlmostEqual(f(19), 1.0)
        self.assertAlmostEqual(f(20), 1.0)
        self.assertAlmostEqual(f(510), 0.5, places=6)
        self.assertAlmostEqual(f(1000), 0.0)
        after = [f(s) for s in range(20, 1001)]
        self.assertTrue(all(a >= b for a, b in zip(after, after[1:])), "non-increasing after warm-up")
        self.assertEqual(cosine_with_warmup(10, 0.02)[1], 1, "at least one warm-up step")


class ModelTest(unittest.TestCase):
    def test_head_is_the_papers(self):
        net = models.MappingNet("shufflenet_v2_x0_5", 64)
        kinds = [type(m).__name__ for m in net.head]
        self.assertEqual(kinds, ["Linear", "ReLU", "Linear", "ReLU", "Linear"])
        dims = [(m.in_features, m.out_features) for m in net.head if isinstance(m, torch.nn.Linear)]
        self.assertEqual(dims, [(1024, 256), (256, 256), (256, 30)])
        self.assertEqual(net(torch.zeros(2, 3, 64, 64)).shape, (2, 30))

    def test_classifier_removed(self):
        for name, width in [("resnet18", 512), ("mobilenet_v3_small", 576), ("shufflenet_v2_x0_5", 1024)]:
            m, f = models.backbone(name, 64)
            self.assertEqual(f, width, name)
            self.assertFalse(any(isinstance(x, torch.nn.Linear) and x.out_features == 1000
                                 for x in m.modules()), f"{name} still has its ImageNet classifier")

    def test_init_output_starts_at_the_mean(self):
        net = models.MappingNet("shufflenet_v2_x0_5", 64)
        mean = np.linspace(0, 1, 30).astype(np.float32)
        net.init_output(mean)
        np.testing.assert_allclose(net.head[-1].bias.detach().numpy(), mean)

    def test_deployed_clamps_into_legal_range(self):
        class Wild(torch.nn.Module):
            def forward(self, x):
                return torch.full((x.shape[0], 30), 1e3) * torch.tensor([1.0, -1.0] * 15)
        c = schema.controls()
        lo = [x["min"] for x in c]
        hi = [x["max"] for x in c]
        y = models.Deployed(Wild(), lo, hi)(torch.zeros(1, 3, 8, 8))[0].numpy()
        for k, x in enumerate(c):
            self.assertEqual(y[k], np.float32(x["max"] if k % 2 == 0 else x["min"]), x["name"])

    def test_mean_image_is_subtracted_before_the_backbone(self):
        torch.manual_seed(0)
        net = models.MappingNet("resnet10", 32).eval()
        x = torch.rand(2, 3, 32, 32)
        m = torch.rand(3, 32, 32)
        plain = net(x - m)
        net.set_mean_image(m)
        torch.testing.assert_close(net(x), plain)
        self.assertFalse(torch.allclose(net(x), plain + 0.01), "the comparison can fail")

    def test_output_scale_keeps_the_mean_start_in_raw_units(self):
        net = models.MappingNet("shufflenet_v2_x0_5", 64)
        mean = np.linspace(0, 1, 30).astype(np.float32)
        scale = np.linspace(0.1, 2, 30).astype(np.float32)
        net.init_output(mean, scale)
        np.testing.assert_allclose((net.head[-1].bias * net.out_scale).detach().numpy(), mean, rtol=1e-6)
        np.testing.assert_allclose(net.out_scale.numpy(), scale)

    def test_target_scale_is_the_sd_floored_at_a_percent_of_range(self):
        y = torch.tensor([[0.0, 5.0], [2.0, 5.0]])
        np.testing.assert_allclose(target_scale(y, np.array([1.0, 3.0], dtype=np.float32)),
                                   [np.sqrt(2.0), 0.03], rtol=1e-6)

    def test_losses(self):
        err = torch.tensor([[0.005, -0.5]])
        self.assertAlmostEqual(float(loss_function("mse", 0.01)(err)), 0.5 * (0.005 ** 2 + 0.25) / 2, places=7)
        # Huber delta 0.01: quadratic inside delta, linear (delta * (|e| - delta / 2)) outside.
        self.assertAlmostEqual(float(loss_function("huber", 0.01)(err)),
                               (0.5 * 0.005 ** 2 + 0.01 * (0.5 - 0.005)) / 2, places=7)
        with self.assertRaises(TrainError):
            loss_function("cauchy", 0.01)

    def test_resnet10_family_widths_and_flattened_stages(self):
        # (name, feature width F at 64 px): the first stage's channels double per stage and
        # the 64 px input halves four times before layer1 (16 x 16) and once per later stage.
        for name, f in [("resnet10", 512), ("resnet10_w32", 256), ("resnet10_flat4", 512 * 2 * 2),
                        ("resnet10_w48_flat3", 192 * 4 * 4), ("resnet10_w16_flat1", 16 * 16 * 16)]:
            m, width = models.backbone(name, 64)
            self.assertEqual(width, f, name)
            self.assertTrue(models.is_backbone(name), name)
        convs = [x for x in models.backbone("resnet10_w48_flat3", 64)[0].modules()
                 if isinstance(x, torch.nn.Conv2d)]
        self.assertEqual(convs[0].out_channels, 48)
        self.assertEqual(max(c.out_channels for c in convs), 192, "layer4 is gone")
        for bad in ("resnet10_flat5", "resnet10_flat3_w48", "resnet10_w"):
            self.assertFalse(models.is_backbone(bad), bad)
        for bad in ("resnet10_flat5", "resnet10_w2", "resnet10_flat3_w48"):
            with self.assertRaises(models.BackboneError, msg=bad):
                models.backbone(bad, 64)

    def test_resnet10_without_torchvision_is_torchvisions_network(self):
        # The GPU machine may have torch alone: the local ResNet10 must be the same network
        # (same state dict keys and shapes, the same outputs from the same weights).
        import os
        for name in ("resnet10", "resnet10_w48_flat3", "resnet10_w16"):
            torch.manual_seed(0)
            tv = models.MappingNet(name, 64).eval()
            os.environ["X2C_TRAIN_NO_TORCHVISION"] = "1"
            try:
                self.assertIsNone(models.torchvision_or_none())
                local = models.MappingNet(name, 64).eval()
            finally:
                del os.environ["X2C_TRAIN_NO_TORCHVISION"]
            self.assertNotIn("torchvision", type(local.features).__module__)
            a, b = tv.state_dict(), local.state_dict()
            self.assertEqual({k: v.shape for k, v in a.items()}, {k: v.shape for k, v in b.items()}, name)
            x = torch.randn(2, 3, 64, 64)
            self.assertFalse(torch.equal(tv(x), local(x)), "different weights: the check can fail")
            local.load_state_dict(a)
            torch.testing.assert_close(local(x), tv(x), rtol=0, atol=0, msg=name)
        os.environ["X2C_TRAIN_NO_TORCHVISION"] = "1"
        try:
            with self.assertRaises(models.BackboneError) as e:
                models.backbone("resnet18", 64)
            self.assertIn("needs torchvision", str(e.exception))
        finally:
            del os.environ["X2C_TRAIN_NO_TORCHVISION"]

    def test_bf16_forward_hands_back_float32(self):
        from argparse import Namespace
        from x2c_train.train import forward
        torch.manual_seed(0)
        net = models.MappingNet("resnet10_w16_flat3", 32).eval()
        x = torch.rand(2, 3, 32, 32)
        plain = forward(net, x, Namespace(bf16=False, channels_last=False))
        fast = forward(net.to(memory_format=torch.channels_last), x, Namespace(bf16=True, channels_last=True))
        self.assertEqual(fast.dtype, torch.float32)
        # bf16 keeps 8 bits of mantissa: close to the float32 pass, not equal to it.
        torch.testing.assert_close(fast, plain, atol=0.05, rtol=0.05)
        self.assertFalse(torch.equal(fast, plain), "the bf16 path ran in float32")

    def test_unknown_backbone_is_refused(self):
        with self.assertRaises(models.BackboneError):
            models.backbone("alexnet9000", 64)


class ContractTest(unittest.TestCase):
    def test_contract_validates_and_lists_canonical_controls(self):
        c = schema.contract("m", True, "resnet18", 224, 224, "sha256:ab", None)
        self.assertIs(schema.validate_contract(c), c)
        self.assertEqual(c["output"]["controls"], sorted(c["output"]["controls"]))
        self.assertEqual(c["output"]["units"][schema.names().index("Head Yaw")], "rad")

    def test_bad_contracts_are_refused(self):
        c = schema.contract("m", True, "x", 64, 64)
        c["output"]["controls"] = c["output"]["controls"][:29]
        with self.assertRaises(schema.SchemaError):
            schema.validate_contract(c)
        c = schema.contract("m", True, "x", 64, 64)
        c["output"]["units"][schema.names().index("Head Yaw")] = "deg"
        with self.assertRaises(schema.SchemaError):
            schema.validate_contract(c)
        c = schema.contract("m", True, "x", 64, 64)
        c["epochs"] = 3
        with self.assertRaises(schema.SchemaError):
            schema.validate_contract(c)
        self.assertEqual(schema.validate_contract(schema.contract("m", True, "x", 64, 64, resize="area"))
                         ["input"]["resize"], "area")
        c = schema.contract("m", True, "x", 64, 64, resize="cubic")
        with self.assertRaises(schema.SchemaError):
            schema.validate_contract(c)
        # The source framing: absent (= whole) or one of the warp stage's three.
        self.assertNotIn("source_framing", schema.contract("m", True, "x", 64, 64))
        c = schema.contract("m", True, "x", 64, 64, source_framing="paste-back")
        self.assertEqual(schema.validate_contract(c)["source_framing"], "paste-back")
        c = schema.contract("m", True, "x", 64, 64, source_framing="zoomed")
        with self.assertRaises(schema.SchemaError):
            schema.validate_contract(c)


class SplitAndIdentityTest(unittest.TestCase):
    def test_splitmix_reference_values(self):
        # SplitMix64 from seed 0: the published first outputs.
        r = data.SplitMix64(0)
        self.assertEqual(r.next_u64(), 0xE220A8397B1DCDAF)
        self.assertEqual(r.next_u64(), 0x6E789E6AA1B965F4)

    def test_split_is_seeded_disjoint_80_20(self):
        s = data.make_split(101, 5)
        self.assertEqual(len(s["test"]), 20)
        self.assertEqual(sorted(s["train"] + s["test"]), list(range(101)))
        self.assertEqual(s, data.make_split(101, 5))
        self.assertNotEqual(s["test"], data.make_split(101, 6)["test"])

    def test_source_identity_formula(self):
        rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
        want = hashlib.sha256(b"x2c-source-rgb8\0" + (3).to_bytes(4, "little")
                              + (2).to_bytes(4, "little") + rgb.tobytes()).hexdigest()
        self.assertEqual(data.source_identity(rgb), "sha256:" + want)


if __name__ == "__main__":
    unittest.main()
