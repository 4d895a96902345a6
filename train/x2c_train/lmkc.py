"""LMKC, the landmark baseline (the paper's Table 2): a small MLP from the renderer's 2D
landmarks to the 30 controls, trained on the same train split as the mapping network.

Input: the K landmarks of an image (landmarks.jsonl, pixels) divided by the image's width (x)
and height (y), flattened [x0, y0, x1, y1, ...] -> float32 [N, 2K]. The graph standardises them
with the training mean/std, runs Linear(2K,H)-ReLU-Linear(H,H)-ReLU-Linear(H,30) and clamps each
control into its legal range. Exported as ONNX with an `x2c.lmkc` metadata JSON that `x2c eval`
checks (landmark names, normalisation, output controls and units) before it runs it.

`--quantize-px Q` (`input.quantize_px`, 0 = exact) snaps every landmark to the centre of its Q x Q
pixel cell before normalising, in training and in `x2c eval` alike: the renderer's landmarks are
exact, a detector's are not, and Q = 8 on a 512 px image is the 64 px grid the shipped model sees.
"""

import json
import math
import os
import time

import numpy as np
import torch
import torch.nn as nn

from . import data, export, schema
from .progress import Progress
from .train import TrainError, cosine_with_warmup, log, seed_everything, subsample

LMKC_VERSION = 1
NORMALIZATION = "xy_over_image_size"


class LandmarkNet(nn.Module):
    def __init__(self, k2, hidden, mu, sd, lo, hi, mean_out):
        super().__init__()
        self.register_buffer("mu", torch.as_tensor(mu, dtype=torch.float32).view(1, -1))
        self.register_buffer("sd", torch.as_tensor(sd, dtype=torch.float32).view(1, -1))
        self.register_buffer("lo", torch.as_tensor(lo, dtype=torch.float32).view(1, -1))
        self.register_buffer("hi", torch.as_tensor(hi, dtype=torch.float32).view(1, -1))
        self.mlp = nn.Sequential(nn.Linear(k2, hidden), nn.ReLU(), nn.Linear(hidden, hidden),
                                 nn.ReLU(), nn.Linear(hidden, schema.NUM_CONTROLS))
        with torch.no_grad():
            self.mlp[-1].bias.copy_(torch.as_tensor(mean_out, dtype=torch.float32))

    def raw(self, x):
        return self.mlp((x - self.mu) / self.sd)

    def forward(self, landmarks):
        return torch.max(torch.min(self.raw(landmarks), self.hi), self.lo)


def image_size(ds):
    """(width, height) of the dataset's images: dataset.json, else the first image."""
    man = ds.manifest() or {}
    if "width" in man and "height" in man:
        return int(man["width"]), int(man["height"])
    rgb = data.read_rgb(ds.path(0))
    return rgb.shape[1], rgb.shape[0]


def snap(marks, q):
    """Each coordinate (pixels, float32) moved to the centre of its q-pixel cell; q = 0: as is.
    float32 throughout, in the order `x2c_eval::lmkc::snap` computes it."""
    x = marks.astype(np.float32).copy()
    if q:
        qf = np.float32(q)
        x = (np.floor(x / qf) + np.float32(0.5)) * qf
    return x


def features(marks, size, quantize_px=0):
    w, h = size
    x = snap(marks, quantize_px)
    x[:, :, 0] /= w
    x[:, :, 1] /= h
    return x.reshape(len(x), -1)


def train_lmkc(a):
    started = time.time()
    torch.set_num_threads(a.threads)
    seed_everything(a.seed)
    ds = data.open_dataset(a.data, a.angles)
    man = ds.manifest() or {}
    names = man.get("landmarks")
    marks = data.read_landmarks(ds)
    if not names or len(names) != marks.shape[1]:
        raise TrainError(f"{a.data}: dataset.json must list the {marks.shape[1]} landmark names")
    split = data.load_split(ds, a.split_seed)
    tr = subsample(split["train"], a.max_images, a.seed)
    va = subsample(split["test"], a.val_max, a.seed + 1)
    q = a.quantize_px
    if q < 0:
        raise TrainError(f"--quantize-px {q}: expected 0 (exact) or a cell size in pixels")
    x_all = features(marks, image_size(ds), q)
    x, y = torch.from_numpy(x_all[tr]), torch.from_numpy(ds.controls[tr])
    ctrl = schema.controls()
    lo = np.array([c["min"] for c in ctrl], dtype=np.float32)
    hi = np.array([c["max"] for c in ctrl], dtype=np.float32)
    mu = x.mean(0).numpy()
    sd = np.maximum(x.std(0).numpy(), 1e-6)
    net = LandmarkNet(x.shape[1], a.hidden, mu, sd, lo, hi, y.mean(0).numpy())
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=a.weight_decay)
    spe = math.ceil(len(tr) / a.batch)
    factor, _ = cosine_with_warmup(spe * a.epochs, 0.02)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    loss_fn = nn.HuberLoss(delta=a.huber_delta)
    gen = torch.Generator().manual_seed(a.seed)
    bar = Progress(a.epochs, "lmkc")
    for _ in range(a.epochs):
        net.train()
        perm = torch.randperm(len(tr), generator=gen)
        tot = 0.0
        for k in range(0, len(tr), a.batch):
            b = perm[k:k + a.batch]
            opt.zero_grad(set_to_none=True)
            loss = loss_fn(net.raw(x[b]), y[b])
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            sched.step()
            tot += float(loss) * len(b)
        bar.update(1, f"loss {tot / len(tr):.5f}")
    net.eval()
    with torch.no_grad():
        pv = net(torch.from_numpy(x_all[va])).numpy() if va else np.zeros((0, 30), np.float32)
    err = np.abs(pv - ds.controls[va]) if va else np.zeros((1, 30))
    val = {"val_mae": float(err.mean()), "val_mae_normalized": float((err / (hi - lo)).mean())}
    bar.close(f"val MAE {val['val_mae']:.4f}")
    meta = {
        "lmkc_version": LMKC_VERSION,
        "model_id": a.model_id or f"x2c-lmkc-{ds.metadata_sha256[:8]}",
        "training_data_hash": ds.hash,
        "input": {"name": "landmarks", "landmarks": list(names), "normalization": NORMALIZATION,
                  "quantize_px": q},
        "output": {"name": "controls", "controls": schema.names(), "units": schema.units()},
        "hidden": a.hidden, "epochs": a.epochs, "train": len(tr), "seed": a.seed, **val,
    }
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    export.torch_export(net, torch.zeros(1, x.shape[1]), a.out, "landmarks", "controls")
    export.add_metadata(a.out, {schema.LMKC_KEY: json.dumps(meta)},
                        doc="x2c LMKC baseline: 2D landmarks -> 30 controls")
    diff = export.check_with_ort(a.out, net, x_all[va[:8] if va else tr[:8]], "landmarks")
    if diff > 1e-4:
        raise TrainError(f"{a.out}: onnxruntime and torch disagree by {diff:.3g}")
    log(f"wrote {a.out} (LMKC, {len(tr)} training samples, val MAE {val['val_mae']:.4f}, "
        f"{time.time() - started:.0f} s)")
    return {"lmkc": os.path.abspath(a.out), **meta}
