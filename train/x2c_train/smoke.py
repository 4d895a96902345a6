"""`python -m x2c_train smoke`: what a machine offers a training run, in a few seconds, before
any long step starts (train/gpu_run.sh runs it first, under a 30 s limit): the Python packages
and their versions, the device and whether it computes bfloat16, a timed matrix product on it,
cores, memory and free disk. Exits non-zero, naming what is missing, when the run cannot work
there: a missing package (torchvision is needed only where `models` cannot build a backbone
without it), no CUDA device when one was asked for."""

import importlib
import os
import platform
import shutil
import time


def version(name):
    try:
        return getattr(importlib.import_module(name), "__version__", "?")
    except Exception as e:  # ImportError, or a broken install
        return None if isinstance(e, ImportError) else f"broken: {e}"


def meminfo_gb(path="/proc/meminfo"):
    try:
        with open(path) as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return round(int(line.split()[1]) / 1e6, 1)
    except OSError:
        pass
    return None


def smoke(device="cuda", scratch="/tmp", seconds=2.0):
    """The report (a dict); `missing` lists what stops a run."""
    import torch
    rep = {"python": platform.python_version(), "torch": torch.__version__,
           "numpy": version("numpy"), "onnx": version("onnx"), "onnxruntime": version("onnxruntime"),
           "torchvision": version("torchvision"), "cores": os.cpu_count(),
           "mem_available_gb": meminfo_gb(), "missing": []}
    try:
        rep["scratch_free_gb"] = round(shutil.disk_usage(scratch).free / 1e9, 1)
    except OSError:
        rep["scratch_free_gb"] = None
    for need in ("numpy", "onnx", "onnxruntime"):
        if rep[need] is None or str(rep[need]).startswith("broken"):
            rep["missing"].append(need)
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            rep["missing"].append(f"a CUDA device (torch {torch.__version__} sees none)")
            return rep
        dev = torch.device(device)
        rep["device_name"] = torch.cuda.get_device_name(dev)
        rep["cuda"] = torch.version.cuda
        rep["bf16"] = bool(torch.cuda.is_bf16_supported())
        free, total = torch.cuda.mem_get_info(dev)
        rep["gpu_mem_free_gb"] = round(free / 1e9, 1)
        rep["gpu_mem_total_gb"] = round(total / 1e9, 1)
        dtype = torch.bfloat16 if rep["bf16"] else torch.float32
    else:
        dev, dtype = torch.device("cpu"), torch.float32
        rep["device_name"] = platform.processor() or platform.machine()
        rep["bf16"] = None
    n = 2048 if dev.type == "cuda" else 256
    a = torch.randn(n, n, device=dev, dtype=dtype)
    b = torch.randn(n, n, device=dev, dtype=dtype)
    k, t0 = 0, time.time()
    while time.time() - t0 < seconds:
        (a @ b).sum().item()        # .item() waits for the device
        k += 1
    rep["matmul"] = {"n": n, "dtype": str(dtype).replace("torch.", ""),
                     "gflops": round(2 * n ** 3 * k / (time.time() - t0) / 1e9, 1)}
    return rep
