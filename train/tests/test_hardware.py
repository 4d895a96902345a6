"""`--bf16` follows the hardware: bfloat16 where it is native, float32 with a warning elsewhere."""

import unittest

import torch

from x2c_train import hardware
from x2c_train.__main__ import main

AMD_ZEN3 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC
flags\t\t: fpu sse sse2 avx avx2 fma bmi2 sha_ni vaes
"""
INTEL_SPR = """processor\t: 0
model name\t: Intel(R) Xeon(R) Platinum 8488C
flags\t\t: fpu avx2 avx512f avx512_bf16 amx_bf16 amx_tile amx_int8
"""


class Bf16Test(unittest.TestCase):
    def test_flags_and_model_are_read_from_cpuinfo(self):
        self.assertIn("amx_bf16", hardware.cpu_flags(INTEL_SPR))
        self.assertNotIn("amx_bf16", hardware.cpu_flags(AMD_ZEN3))
        self.assertEqual(hardware.cpu_model(AMD_ZEN3), "AMD EPYC")
        self.assertEqual(hardware.cpu_flags(""), set())

    def test_native_only_with_amx_or_avx512_bf16(self):
        cpu = torch.device("cpu")
        self.assertTrue(hardware.bf16_native(cpu, INTEL_SPR))
        self.assertTrue(hardware.bf16_native(cpu, "flags : avx512f avx512_bf16\n"))
        self.assertFalse(hardware.bf16_native(cpu, AMD_ZEN3))
        self.assertFalse(hardware.bf16_native(cpu, ""), "no cpuinfo: not assumed native")

    def test_auto_falls_back_to_float32_and_says_so(self):
        self.assertEqual(hardware.resolve_bf16("auto", True), (True, None))
        use, note = hardware.resolve_bf16("auto", False)
        self.assertFalse(use)
        self.assertIn("float32", note)
        use, note = hardware.resolve_bf16("on", False)
        self.assertTrue(use, "`on` forces it")
        self.assertIn("emulated", note)
        self.assertEqual(hardware.resolve_bf16("off", True), (False, None))
        self.assertEqual(hardware.resolve_bf16(True, False)[0], True)
        self.assertEqual(hardware.resolve_bf16(False, True)[0], False)
        with self.assertRaises(ValueError):
            hardware.resolve_bf16("fast", True)

    def test_bare_flag_means_auto(self):
        # argparse's nargs="?": `--bf16` alone is auto, absent is off, a mode is that mode.
        from x2c_train import __main__ as cli
        seen = {}

        def fake_run(a):
            seen["bf16"] = a.bf16
            return 0
        real, cli.run = cli.run, fake_run
        try:
            base = ["train", "--data", "d", "--out", "o.onnx"]
            main(base + ["--bf16", "--channels-last"])
            self.assertEqual(seen["bf16"], "auto")
            main(base)
            self.assertEqual(seen["bf16"], "off")
            main(base + ["--bf16", "on"])
            self.assertEqual(seen["bf16"], "on")
            with self.assertRaises(SystemExit):
                main(base + ["--bf16", "fast"])
        finally:
            cli.run = real

    def test_bench_train_measures_every_mode(self):
        r = hardware.bench_steps("resnet10_w16_flat3", size=32, batch=4, threads=1, seconds=0.2)
        self.assertEqual([m["mode"] for m in r["modes"]], ["float32", "float32_nhwc", "bf16_nhwc"])
        for m in r["modes"]:
            self.assertGreaterEqual(m["steps"], 1)
            self.assertGreater(m["images_per_s"], 0)
        self.assertIsInstance(r["bf16_native"], bool)


if __name__ == "__main__":
    unittest.main()
