"""The training recipe of the paper (section 3): AdamW (lr 1e-3, weight decay 0.05), cosine
schedule with 2 % linear warm-up, gradient clipping at norm 1.0, Huber loss (delta 0.01) on the
raw control values, batch 128, 100 epochs - every number a flag, those the defaults.

Two departures, off by default, for short CPU budgets (`--standardize`, `--mean-image`): the
loss measured in each control's training SD (the head then works in SDs), and the training
set's per-pixel mean image subtracted inside the network. Both are constants of the exported
graph; the contract's preprocessing is the same either way.

Images go through `preprocess.Preprocessor` (the contract's steps, the Rust regress stage's
code path) once each: held in memory when they fit (`--cache`), else decoded per step by
DataLoader workers; `--workers` processes decode either way. The run is seeded (model init,
shuffling, subsampling).
"""

import argparse
import copy
import json
import math
import multiprocessing as mp
import os
import platform
import random
import shutil
import subprocess
import sys
import time

import numpy as np
import torch
import torch.nn as nn

from . import data, export, hardware, models, preprocess, schema
from .progress import Progress, fmt_s


class TrainError(Exception):
    pass


def log(msg):
    print(f"x2c-train: {msg}", file=sys.stderr, flush=True)


def cosine_with_warmup(total_steps, warmup_fraction):
    """LambdaLR factor per completed step: linear warm-up over round(total * fraction) steps
    (at least 1), then a half cosine down to 0 at `total_steps`."""
    warm = max(1, int(round(total_steps * warmup_fraction)))

    def factor(step):
        if step < warm:
            return (step + 1) / warm
        p = min((step - warm) / max(1, total_steps - warm), 1.0)
        return 0.5 * (1.0 + math.cos(math.pi * p))
    return factor, warm


def seed_everything(seed):
    random.seed(seed)
    np.random.seed(seed % (2 ** 32))
    torch.manual_seed(seed)


def pick_device(name):
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise TrainError(f"--device {name}: this torch ({torch.__version__}) sees no CUDA device")
    return torch.device(name)


class ImageSet(torch.utils.data.Dataset):
    """Decodes and preprocesses on access (for datasets too large to hold preprocessed)."""

    def __init__(self, ds, indices, spec):
        self.ds, self.indices, self.spec = ds, list(indices), spec
        self.prep = None
        self.raw = None
        self.is_raw = data.is_raw(ds)       # read dataset.json once, not per image

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, k):
        i = self.indices[k]
        if self.is_raw:
            if self.raw is None:
                self.raw = raw_reader(self.ds, self.spec)
            raw, prep = self.raw
            x = prep.from_box_sums(raw.sums[i:i + 1], raw.box_px)[0]
        else:
            if self.prep is None:
                self.prep = preprocess.Cache(self.spec)
            x = self.prep(data.read_rgb(self.ds.path(i)))
        return torch.from_numpy(x), torch.from_numpy(self.ds.controls[i])


def raw_reader(ds, spec):
    """(the raw render's images, the Preprocessor of their source size), or a TrainError
    saying which --size/--resize the raw render needs."""
    raw = data.RawImages(ds)
    prep = preprocess.Preprocessor(raw.source[0], raw.source[1], spec)
    try:
        prep.from_box_sums(raw.sums[:0], raw.box_px)
    except ValueError as e:
        raise TrainError(f"{ds.root}: {e}") from None
    return raw, prep


_worker_prep = None


def _prep_init(spec):
    global _worker_prep
    _worker_prep = preprocess.Cache(spec)


def _prep_one(path):
    return _worker_prep(data.read_rgb(path))


def load_all(ds, indices, spec, desc, workers=1):
    """All images of `indices`, preprocessed, as one float32 tensor [N, 3, h, w].

    Decoding a 512 px PNG and shrinking it costs ~4 ms of one core (3.2 ms of it PIL's PNG
    decoder), minutes for a dataset, so `workers` > 1 spreads it over forked processes (each
    with its own `preprocess.Cache`); results come back in order, so the tensor is the same
    whatever the count."""
    h, w = int(spec["height"]), int(spec["width"])
    out = torch.empty((len(indices), 3, h, w), dtype=torch.float32)
    bar = Progress(len(indices), desc)
    if data.is_raw(ds):
        # A raw render: no decoding, only the box sums' scaling, vectorised in chunks of 4096
        # images on `workers` threads (numpy lets go of the GIL in these loops).
        from concurrent.futures import ThreadPoolExecutor
        raw, prep = raw_reader(ds, spec)
        idx = np.asarray(indices, dtype=np.int64)

        def chunk(k):
            part = idx[k:k + 4096]
            out[k:k + len(part)] = torch.from_numpy(prep.from_box_sums(raw.sums[part], raw.box_px))
            return len(part)
        with ThreadPoolExecutor(max(1, workers)) as pool:
            for done in pool.map(chunk, range(0, len(idx), 4096)):
                bar.update(done)
        bar.close()
        return out
    paths = [ds.path(i) for i in indices]

    def fill(tensors):
        for k, x in enumerate(tensors):
            out[k] = torch.from_numpy(x)
            bar.update(1)

    if workers > 1 and len(paths) >= 64 and "fork" in mp.get_all_start_methods():
        with mp.get_context("fork").Pool(workers, initializer=_prep_init, initargs=(spec,)) as pool:
            fill(pool.imap(_prep_one, paths, chunksize=16))
    else:
        _prep_init(spec)
        fill(map(_prep_one, paths))
    bar.close()
    return out


def subsample(indices, n, seed):
    """At most n of `indices`, chosen with `seed`, kept in dataset order."""
    if n is None or n <= 0 or n >= len(indices):
        return list(indices)
    rng = np.random.default_rng(seed)
    return sorted(rng.choice(np.asarray(indices), size=n, replace=False).tolist())


def find_x2c():
    """The x2c binary: $X2C_BIN, the repository's target/{release,debug}/x2c, or PATH."""
    cands = [os.environ.get("X2C_BIN")] + [os.path.join(schema.REPO, "target", p, "x2c")
                                           for p in ("release", "debug")]
    for c in cands:
        if c and os.path.isfile(c) and os.access(c, os.X_OK):
            return c
    return shutil.which("x2c")


def source_image_identity(arg, ds):
    """The contract's `source_image`: the identity of the robot image a warp stage must use in
    front of this model (face/src/source.rs).

    auto: for data `x2c dataset render` made in the robot look, the virtual robot's neutral
    render (what the warp stage uses by default), asked of `x2c models source-id`; otherwise
    none. x2c-robot: that identity, or an error. none: null. sha256:...: as given. Anything
    else: an image file whose identity is computed here."""
    if arg == "none":
        return None
    if arg.startswith("sha256:"):
        if len(arg) != 71:
            raise TrainError(f"--source-image {arg}: expected sha256: and 64 hex digits")
        return arg
    if arg in ("auto", "x2c-robot"):
        man = ds.manifest() or {}
        rendered_robot = man.get("generator") == "x2c dataset render" and man.get("look") == "robot"
        if arg == "auto" and not rendered_robot:
            log("source_image: none (not an x2c robot render; give --source-image IMAGE for a real robot)")
            return None
        exe = find_x2c()
        if exe is None:
            if arg == "auto":
                log("source_image: none (no x2c binary found to ask for the virtual robot's identity; set X2C_BIN)")
                return None
            raise TrainError("--source-image x2c-robot needs the x2c binary (build it, or set X2C_BIN)")
        out = subprocess.run([exe, "models", "source-id"], capture_output=True, text=True)
        ident = out.stdout.split()[0] if out.returncode == 0 and out.stdout.strip() else ""
        if not ident.startswith("sha256:"):
            raise TrainError(f"{exe} models source-id failed: {out.stderr.strip() or out.stdout.strip()}")
        return ident
    return data.source_identity(data.read_rgb(arg))


@torch.no_grad()
def predict(net, x, device, batch=256):
    net.eval()
    outs = []
    for k in range(0, len(x), batch):
        outs.append(net(x[k:k + batch].to(device)).cpu())
    return torch.cat(outs) if outs else torch.empty(0, schema.NUM_CONTROLS)


@torch.no_grad()
def predict_loader(net, loader, device):
    net.eval()
    outs = [net(xb.to(device)).cpu() for xb, _ in loader]
    return torch.cat(outs) if outs else torch.empty(0, schema.NUM_CONTROLS)


def mae_report(pred, truth, width):
    err = np.abs(np.asarray(pred, dtype=np.float64) - np.asarray(truth, dtype=np.float64))
    return {"mae": float(err.mean()), "mae_normalized": float((err / width).mean())}


def target_scale(y, width):
    """Each control's training SD, floored at 1 % of its range width (a control that never
    moves in the training data would otherwise divide by zero)."""
    sd = y.std(0) if len(y) > 1 else torch.zeros(y.shape[1])
    return torch.maximum(sd, torch.as_tensor(width) * 0.01).numpy()


def mean_image(ds, indices, spec, seed, n=2000):
    """The per-pixel mean of (at most n of) the preprocessed training images, for
    `--mean-image` when they are not held in memory."""
    images = ImageSet(ds, subsample(indices, n, seed), spec)
    total = None
    bar = Progress(len(images), "mean image")
    for k in range(len(images)):
        x = images[k][0].double()
        total = x if total is None else total + x
        bar.update(1)
    bar.close()
    return (total / max(len(images), 1)).float()


def loss_function(kind, huber_delta):
    """err -> scalar. huber: the paper's (delta in the units err is in: raw control values, or
    SDs with --standardize); mse: half the squared error (Huber without its linear part)."""
    if kind == "huber":
        huber = nn.HuberLoss(delta=huber_delta)
        return lambda err: huber(err, torch.zeros_like(err))
    if kind == "mse":
        return lambda err: 0.5 * err.pow(2).mean()
    raise TrainError(f"unknown loss {kind!r}; choose huber or mse")


def forward(net, xb, a):
    """The training forward pass; `a.bf16` (True once `--bf16` is resolved against the hardware:
    `hardware.resolve_bf16`) runs it under bfloat16 autocast (convolutions and matrix products
    in bf16, on AMX where the CPU has it) and hands float32 back, so the loss,
    the gradients' accumulation and AdamW's state stay float32. The exported graph is float32:
    deployment runs the same weights at higher precision than training did."""
    if a.channels_last:
        xb = xb.contiguous(memory_format=torch.channels_last)
    if not a.bf16:
        return net(xb)
    with torch.autocast(xb.device.type, dtype=torch.bfloat16):
        out = net(xb)
    return out.float()


CHECKPOINT_FORMAT = "x2c-train-checkpoint-1"


def save_checkpoint(path, net, a, lo, hi, contract, training, check, history):
    """Everything `export` needs to rebuild and export the network on another machine (another
    torch: only tensors and strings, so `torch.load(weights_only=True)` reads it on torch 1.13
    and 2.x alike). Written to PATH.tmp and renamed: a run cut off while saving leaves the
    previous checkpoint whole."""
    state = {k: v.detach().to("cpu").contiguous() for k, v in net.state_dict().items()}
    ck = {
        "format": CHECKPOINT_FORMAT,
        "backbone": a.backbone, "size": int(a.size),
        "state_dict": state,
        "lo": torch.as_tensor(lo), "hi": torch.as_tensor(hi),
        "contract": json.dumps(contract), "training": json.dumps(training),
        "history": json.dumps(history),
        "check": torch.as_tensor(np.ascontiguousarray(check)),
    }
    tmp = path + ".tmp"
    torch.save(ck, tmp)
    os.replace(tmp, path)


def load_checkpoint(path):
    """A checkpoint `save_checkpoint` wrote, or a TrainError."""
    kwargs = {"map_location": "cpu"}
    if "weights_only" in __import__("inspect").signature(torch.load).parameters:
        kwargs["weights_only"] = True   # tensors and plain containers only: no code runs
    try:
        ck = torch.load(path, **kwargs)
    except Exception as e:  # a truncated or foreign file: one line
        raise TrainError(f"{path}: not a readable checkpoint: {e}") from None
    if not isinstance(ck, dict) or ck.get("format") != CHECKPOINT_FORMAT:
        raise TrainError(f"{path}: not an x2c-train checkpoint (format {CHECKPOINT_FORMAT})")
    return ck


def export_checkpoint(path, out):
    """Rebuilds the network of a checkpoint, exports it with its contract, checks onnxruntime
    against torch on the checkpoint's own images. Returns the report."""
    ck = load_checkpoint(path)
    net = models.MappingNet(ck["backbone"], ck["size"])
    net.load_state_dict(ck["state_dict"])
    net.eval()
    deployed = models.Deployed(net, ck["lo"].numpy(), ck["hi"].numpy()).eval()
    contract, training = json.loads(ck["contract"]), json.loads(ck["training"])
    training["exported_by"] = {"torch": torch.__version__, "python": platform.python_version(),
                               "from_checkpoint": os.path.basename(path)}
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    diff = export.export_mapping(deployed, contract, training, out, ck["check"].numpy())
    if diff > 1e-4:
        raise TrainError(f"{out}: onnxruntime and torch disagree by {diff:.3g} on the same input")
    log(f"wrote {out} from {path} ({os.path.getsize(out) / 1e6:.1f} MB); onnxruntime vs torch "
        f"max |diff| {diff:.2g}")
    return {"model": os.path.abspath(out), "model_id": contract["model_id"],
            "ort_vs_torch_max_abs": diff, "training": training,
            "history": json.loads(ck["history"])}


def train_step(net, opt, xb, yb, a, loss_fn, device):
    """One optimiser step on a batch (the run's and the calibration's); the loss, on the device."""
    xb, yb = xb.to(device, non_blocking=True), yb.to(device, non_blocking=True)
    opt.zero_grad(set_to_none=True)
    err = forward(net, xb, a) - yb
    loss = loss_fn(err / net.out_scale if a.standardize else err)
    loss.backward()
    nn.utils.clip_grad_norm_(net.parameters(), a.clip)
    opt.step()
    return loss


def calibrate_epochs(net, opt_factory, batches, a, device, budget_s, steps_per_epoch, n, val=None):
    """How many whole epochs fit `budget_s` of training: times a few real steps (after 3 of
    warm-up, which on a GPU includes cuDNN's autotuning) and, with `val` (a function that runs
    one validation pass), a validation every `--val-every` epochs; then puts the network back as
    it was, so the run itself starts from the same initial weights. At least 1."""
    saved = copy.deepcopy(net.state_dict())
    net.train()
    opt = opt_factory()
    loss_fn = loss_function(a.loss, a.huber_delta)
    timed, t0 = 0, None
    for k, (xb, yb) in enumerate(batches):
        if k == 3:
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.time()
        float(train_step(net, opt, xb, yb, a, loss_fn, device))   # float(): waits for the step
        timed += k >= 3
        if k >= 3 + 12:
            break
    if device.type == "cuda":
        torch.cuda.synchronize()
    step_s = (time.time() - t0) / max(timed, 1) if t0 else float("inf")
    val_s = 0.0
    if val is not None:
        t1 = time.time()
        val()
        val_s = time.time() - t1
    net.load_state_dict(saved)
    epoch_s = step_s * steps_per_epoch + val_s / max(a.val_every, 1)
    epochs = max(1, int(budget_s / epoch_s))
    log(f"time budget {budget_s:.0f} s: {1 / step_s:.1f} steps/s ({a.batch / step_s:.0f} images/s), "
        f"validation {val_s:.2f} s every {a.val_every} epochs -> {epochs} epochs of "
        f"{steps_per_epoch} steps ({n} images)")
    return epochs


def training_record(a, ds, train_idx, val_idx, bf16_mode, bf16_native, warm, total, device,
                    seconds, history, steps_done, stopped_early):
    """The contract's `training` entry: how this model was made."""
    return {
        "x2c_train": __import__("x2c_train").__version__,
        "data": os.path.abspath(a.data),
        "training_data_hash": ds.hash,
        "split": {"source": "split.json" if os.path.exists(os.path.join(a.data, data.SPLIT)) else f"seed {a.split_seed}",
                  "train": len(train_idx), "val": len(val_idx)},
        "backbone": a.backbone, "image_size": a.size, "resize": a.resize, "epochs": a.epochs, "batch": a.batch,
        "lr": a.lr, "weight_decay": a.weight_decay, "warmup_fraction": a.warmup,
        "warmup_steps": warm, "steps": total, "steps_done": steps_done, "stopped_early": stopped_early,
        "time_budget_s": getattr(a, "time_budget_s", 0) or None,
        "grad_clip": a.clip, "loss": a.loss, "huber_delta": a.huber_delta,
        "standardize": a.standardize, "mean_image": a.mean_image,
        "bf16": a.bf16, "bf16_mode": bf16_mode, "bf16_native": bf16_native, "channels_last": a.channels_last,
        "seed": a.seed, "weights": os.path.basename(a.weights) if a.weights else None,
        "device": str(device), "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
        "threads": torch.get_num_threads(), "torch": torch.__version__,
        "python": platform.python_version(), "seconds": round(seconds, 1),
        "final": history[-1] if history else None,
    }


def train(a):
    """Runs one training; `a` holds the CLI's options (see __main__). Returns the report."""
    started = time.time()
    torch.set_num_threads(a.threads)
    seed_everything(a.seed)
    device = pick_device(a.device)
    bf16_mode, bf16_native = hardware.bf16_mode(a.bf16), hardware.bf16_native(device)
    try:
        use_bf16, note = hardware.resolve_bf16(bf16_mode, bf16_native)
    except ValueError as e:
        raise TrainError(str(e)) from None
    if note:
        log(note)
    a = argparse.Namespace(**{**vars(a), "bf16": use_bf16})  # forward() reads a bool
    ds = data.open_dataset(a.data, a.angles)
    if len(ds) == 0:
        raise TrainError(f"{a.data}: the dataset holds no records")
    split = data.load_split(ds, a.split_seed)
    train_idx = subsample(split["train"], a.max_images, a.seed)
    val_idx = subsample(split["test"], a.val_max, a.seed + 1)
    if not train_idx:
        raise TrainError(f"{a.data}: the train split is empty")
    ctrl = schema.controls()
    lo = np.array([c["min"] for c in ctrl], dtype=np.float32)
    hi = np.array([c["max"] for c in ctrl], dtype=np.float32)
    width = hi - lo
    source_image = source_image_identity(a.source_image, ds)
    model_id = a.model_id or f"x2c-{a.backbone}-{a.size}px-{ds.metadata_sha256[:8]}"
    contract = schema.contract(model_id, trained=a.epochs > 0, backbone=a.backbone,
                               height=a.size, width=a.size, training_data_hash=ds.hash,
                               source_image=source_image, channel_order="RGB",
                               resize=a.resize)
    spec = contract["input"]
    log(f"{a.data}: {len(ds)} records, training on {len(train_idx)}, validating on {len(val_idx)}; "
        f"{a.backbone} at {a.size}x{a.size}, {a.epochs} epochs of batch {a.batch} on {device} "
        f"({torch.get_num_threads()} threads, {'bfloat16 autocast' if a.bf16 else 'float32'}), "
        f"torch {torch.__version__}")

    y_train = torch.from_numpy(ds.controls[train_idx])
    y_val = ds.controls[val_idx]
    h, w = a.size, a.size
    est_gb = (len(train_idx) + len(val_idx)) * 3 * h * w * 4 / 1e9
    cache = a.cache == "yes" or (a.cache == "auto" and est_gb <= a.cache_gb)
    gen = torch.Generator().manual_seed(a.seed)
    if cache:
        log(f"preprocessing once into memory ({est_gb:.2f} GB)")
        x_train = load_all(ds, train_idx, spec, "preprocess train", a.workers)
        x_val = load_all(ds, val_idx, spec, "preprocess val  ", a.workers) if val_idx else None
        loader = None
    else:
        log(f"decoding per step ({est_gb:.1f} GB would not fit --cache-gb {a.cache_gb}); {a.workers} workers")
        loader = torch.utils.data.DataLoader(ImageSet(ds, train_idx, spec), batch_size=a.batch,
                                             shuffle=True, num_workers=a.workers, generator=gen,
                                             drop_last=False)
        val_loader = torch.utils.data.DataLoader(ImageSet(ds, val_idx, spec), batch_size=256,
                                                 num_workers=a.workers) if val_idx else None

    net = models.MappingNet(a.backbone, a.size, weights_file=a.weights)
    net.init_output(y_train.mean(0).numpy(),
                    target_scale(y_train, width) if a.standardize else None)
    if a.mean_image:
        net.set_mean_image(x_train.mean(0) if cache else mean_image(ds, train_idx, spec, a.seed))
    net.to(device)
    if a.channels_last:
        net.to(memory_format=torch.channels_last)
    if cache and device.type == "cuda":
        # The whole cached set on the GPU when it takes under half its free memory: each step's
        # batch is then gathered there, not on the CPU and copied over.
        free, _ = torch.cuda.mem_get_info(device)
        need = x_train.numel() * x_train.element_size()
        if need < free // 2:
            x_train, y_train = x_train.to(device), y_train.to(device)
            log(f"training set held on {device}: {need / 1e9:.1f} GB of {free / 1e9:.1f} GB free")
    steps_per_epoch = math.ceil(len(train_idx) / a.batch)
    n = len(train_idx)

    def epoch_batches(g):
        """One epoch's batches, shuffled with generator `g`."""
        if cache:
            perm = torch.randperm(n, generator=g).to(x_train.device)
            return ((x_train[perm[k:k + a.batch]], y_train[perm[k:k + a.batch]])
                    for k in range(0, n, a.batch))
        return iter(loader)

    def validate():
        return predict(net, x_val, device) if cache else predict_loader(net, val_loader, device)

    def new_optimizer():
        return torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=a.weight_decay)

    if getattr(a, "time_budget_s", 0):
        budget = a.time_budget_s - (time.time() - started)
        # Its own shuffle, so the calibration leaves the run's generator as it was.
        epochs = calibrate_epochs(
            net, new_optimizer, epoch_batches(torch.Generator().manual_seed(a.seed + 7)), a,
            device, budget, steps_per_epoch, n, validate if val_idx else None)
        a = argparse.Namespace(**{**vars(a), "epochs": epochs})
    opt = new_optimizer()
    total = steps_per_epoch * a.epochs
    factor, warm = cosine_with_warmup(max(total, 1), a.warmup)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
    loss_fn = loss_function(a.loss, a.huber_delta)
    history = []
    if cache:
        check = (x_val if x_val is not None and len(x_val) >= 2 else x_train)[:4].numpy()
    else:
        check = np.stack([ImageSet(ds, (val_idx or train_idx)[:4], spec)[k][0].numpy()
                          for k in range(min(4, len(val_idx or train_idx)))])
    stop_at = started + a.stop_after_s if getattr(a, "stop_after_s", 0) else None
    checkpoint = getattr(a, "checkpoint", None)
    every_s = getattr(a, "checkpoint_every_s", 60.0)
    last_ck = time.time()
    steps_done, stopped_early = 0, False

    def record():
        return training_record(a, ds, train_idx, val_idx, bf16_mode, bf16_native, warm, total,
                               device, time.time() - started, history, steps_done, stopped_early)

    def save():
        save_checkpoint(checkpoint, net, a, lo, hi, contract, record(), check, history)
        log(f"checkpoint {checkpoint}: step {steps_done} of {total}")

    for epoch in range(1, a.epochs + 1):
        if stopped_early:
            break
        net.train()
        t0 = time.time()
        bar = Progress(steps_per_epoch, f"epoch {epoch}/{a.epochs}")
        # The loss is summed on the device and read back only every 50 steps: reading it each
        # step makes a GPU wait for every step before queueing the next.
        loss_acc, seen = torch.zeros((), device=device), 0
        for xb, yb in epoch_batches(gen):
            loss = train_step(net, opt, xb, yb, a, loss_fn, device)
            sched.step()
            loss_acc += loss.detach() * len(xb)
            seen += len(xb)
            steps_done += 1
            if device.type == "cpu" or steps_done % 50 == 0:
                bar.update(1, f"loss {float(loss_acc) / seen:.5f} lr {sched.get_last_lr()[0]:.2e}")
            else:
                bar.update(1)
            if checkpoint and time.time() - last_ck >= every_s:
                save()
                last_ck = time.time()
            if stop_at is not None and time.time() >= stop_at:
                log(f"--stop-after-s {a.stop_after_s}: stopping at step {steps_done} of {total}; "
                    "exporting the network as it is")
                stopped_early = True
                break
        loss_sum = float(loss_acc)
        row = {"epoch": epoch, "train_loss": loss_sum / max(seen, 1), "seconds": time.time() - t0,
               "images_per_s": seen / max(time.time() - t0, 1e-9)}
        if val_idx and (epoch % a.val_every == 0 or epoch == a.epochs or stopped_early):
            pv = np.clip(validate().numpy(), lo, hi)
            row.update({f"val_{k}": v for k, v in mae_report(pv, y_val, width).items()})
        bar.close(f"loss {row['train_loss']:.5f}, {row['images_per_s']:.0f} images/s" + (
            f" val MAE {row['val_mae']:.4f} (normalised {row['val_mae_normalized']:.4f})" if "val_mae" in row else ""))
        history.append(row)

    if checkpoint:
        save()
    net.cpu().eval()
    deployed = models.Deployed(net, lo, hi).eval()
    training = record()
    train_s = training["seconds"]
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    diff = export.export_mapping(deployed, contract, training, a.out, check)
    if diff > 1e-4:
        raise TrainError(f"{a.out}: onnxruntime and torch disagree by {diff:.3g} on the same input")
    report = {"model": os.path.abspath(a.out), "model_id": model_id, "contract": contract,
              "training": training, "history": history, "ort_vs_torch_max_abs": diff,
              "bytes": os.path.getsize(a.out)}
    log(f"wrote {a.out} ({report['bytes'] / 1e6:.1f} MB, model_id {model_id}); "
        f"onnxruntime vs torch max |diff| {diff:.2g}; {fmt_s(train_s)} in all")
    return report
