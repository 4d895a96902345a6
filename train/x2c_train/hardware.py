"""What this machine trains fast: native bfloat16 detection, and a training-step probe.

Why it exists: `--bf16` autocast ran 1.5x the images/s of float32 on the Intel CPU with AMX that
trained the shipped default, and 8.9x *fewer* on an AMD EPYC (Zen 3: AVX2, no AVX-512) where
oneDNN emulates bfloat16 (18 vs 160 images/s, BENCHMARKS.md "Training throughput by CPU"). The
README's command must not turn a 30-minute run into an 18-hour one on the wrong CPU, so `--bf16`
(mode `auto`) uses bfloat16 only where the hardware has it, says so when it does not, and the
report records what ran. `--bf16 on` forces it (the tests exercise the path on any CPU).
"""

import time

import torch

#: /proc/cpuinfo flags of x86 units that compute bfloat16 products natively (Intel AMX since
#: Sapphire Rapids; AVX-512 BF16 on Cooper Lake and Zen 4). Other CPUs are treated as emulating:
#: this project has measured no other and does not guess.
NATIVE_BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})

BF16_MODES = ("auto", "on", "off")


def cpu_flags(cpuinfo_text):
    """The set of feature flags in a /proc/cpuinfo text (x86 `flags`, aarch64 `Features`)."""
    flags = set()
    for line in cpuinfo_text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() in ("flags", "Features"):
            flags.update(value.split())
    return flags


def cpu_model(cpuinfo_text):
    for line in cpuinfo_text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() == "model name":
            return value.strip()
    return None


def read_cpuinfo(path="/proc/cpuinfo"):
    """The text of /proc/cpuinfo, or "" where there is none (macOS, Windows)."""
    try:
        with open(path) as f:
            return f.read()
    except OSError:
        return ""


def bf16_native(device, cpuinfo_text=None):
    """Whether `device` runs bfloat16 autocast in hardware: on CUDA, what torch reports; on a
    CPU, whether /proc/cpuinfo lists one of NATIVE_BF16_FLAGS."""
    if device.type == "cuda":
        check = getattr(torch.cuda, "is_bf16_supported", None)
        return bool(check()) if check else False
    if device.type != "cpu":
        return False
    text = read_cpuinfo() if cpuinfo_text is None else cpuinfo_text
    return bool(cpu_flags(text) & NATIVE_BF16_FLAGS)


def bf16_mode(mode):
    """A `--bf16` mode by name; booleans (older callers, the tests) are taken as on/off."""
    if mode is True:
        return "on"
    if mode is False or mode is None:
        return "off"
    return mode


def resolve_bf16(mode, native):
    """(use bfloat16?, a line for the log or None) for a `--bf16` mode on hardware that does
    (`native`) or does not compute it natively."""
    mode = bf16_mode(mode)
    if mode not in BF16_MODES:
        raise ValueError(f"--bf16 {mode!r}: choose one of {', '.join(BF16_MODES)}")
    if mode == "off":
        return False, None
    if native:
        return True, None
    if mode == "on":
        return True, ("--bf16 on: this device has no native bfloat16 (no AMX or AVX-512 BF16): "
                      "autocast is emulated, measured 8.9x slower than float32 on an AMD EPYC")
    return False, ("--bf16: this device has no native bfloat16 (no AMX or AVX-512 BF16), where "
                   "autocast is emulated and measured 8.9x slower than float32: training in "
                   "float32 instead (`--bf16 on` forces it)")


def bench_steps(backbone, size=64, batch=64, threads=2, seconds=8.0, seed=0):
    """Training images/s of `backbone` (forward, loss, backward, AdamW step on random batches)
    in float32 NCHW, float32 NHWC and bfloat16-autocast NHWC, measured one after another in one
    process; with the CPU's model and whether it computes bfloat16 natively."""
    from argparse import Namespace

    from .models import MappingNet
    from .train import forward

    torch.set_num_threads(threads)
    text = read_cpuinfo()
    rows = []
    for name, bf16, cl in (("float32", False, False), ("float32_nhwc", False, True),
                           ("bf16_nhwc", True, True)):
        torch.manual_seed(seed)
        net = MappingNet(backbone, size).train()
        if cl:
            net.to(memory_format=torch.channels_last)
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
        x, y = torch.rand(batch, 3, size, size), torch.randn(batch, 30)
        a = Namespace(bf16=bf16, channels_last=cl)

        def step():
            opt.zero_grad(set_to_none=True)
            loss = 0.5 * (forward(net, x, a) - y).pow(2).mean()
            loss.backward()
            opt.step()

        for _ in range(2):  # oneDNN picks and caches its kernels on the first calls
            step()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            step()
            n += 1
        dt = time.perf_counter() - t0
        rows.append({"mode": name, "steps": n, "seconds": round(dt, 2),
                     "images_per_s": round(n * batch / dt, 1)})
    return {"backbone": backbone, "size": size, "batch": batch, "threads": threads,
            "cpu": cpu_model(text), "bf16_native": bf16_native(torch.device("cpu"), text),
            "torch": torch.__version__, "modes": rows}
