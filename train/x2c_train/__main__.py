"""x2c-train command line: `python -m x2c_train {train,export,smoke,lmkc,predict,preprocess,split,bench,bench-train}`."""

import argparse
import json
import sys

from . import models, schema
from .hardware import BF16_MODES


def train_args(p, lmkc=False):
    p.add_argument("--data", required=True, help="X2C-layout dataset directory")
    p.add_argument("--out", required=True, help="ONNX file to write")
    p.add_argument("--angles", choices=("radians", "degrees"), default="radians",
                   help="unit of the gaze/head/neck values in metadata.jsonl")
    p.add_argument("--seed", type=int, default=0, help="init, shuffling and subsampling seed")
    p.add_argument("--split-seed", type=int, default=0,
                   help="80/20 split seed when the dataset has no split.json")
    p.add_argument("--max-images", type=int, default=0, help="train on at most this many (0: all)")
    p.add_argument("--val-max", type=int, default=0, help="validate on at most this many (0: all)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads (on a shared 2-core machine 2 threads ran up to 10x "
                        "slower than 1: OpenMP waits on a preempted thread)")
    p.add_argument("--model-id", default=None)
    p.add_argument("--huber-delta", type=float, default=0.01)
    p.add_argument("--weight-decay", type=float, default=0.05)
    p.add_argument("--lr", type=float, default=1e-3)


def backbone_name(name):
    if not models.is_backbone(name):
        raise argparse.ArgumentTypeError(models.unknown_backbone(name))
    return name


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m x2c_train", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    t = sub.add_parser("train", help="train the mapping network and export it (and LMKC)")
    train_args(t)
    t.add_argument("--backbone", default="resnet18", type=backbone_name,
                   help=f"{', '.join(models.BACKBONES)}, or resnet10_wW_flatK (W channels in the "
                        "first stage, only the first K stages, flattened)")
    t.add_argument("--bf16", nargs="?", const="auto", default="off", choices=BF16_MODES,
                   help="run the forward pass under bfloat16 autocast (weights, loss and optimiser "
                        "stay float32; the export is float32). `--bf16` alone is `auto`: bfloat16 "
                        "where the device computes it natively (AMX, AVX-512 BF16, a CUDA GPU "
                        "that has it; 1.5x the images/s on this project's AMX CPU), float32 with "
                        "a warning elsewhere (emulated it ran 8.9x slower). `on` forces it")
    t.add_argument("--channels-last", action="store_true",
                   help="NHWC memory layout for the network and its batches (faster with --bf16)")
    t.add_argument("--weights", default=None, help="local torchvision state dict for the backbone")
    t.add_argument("--size", type=int, default=224, help="input height = width, pixels")
    t.add_argument("--resize", choices=schema.RESIZES, default="bilinear",
                   help="how frames are shrunk to --size (the contract's input.resize): bilinear "
                        "(the paper's code) or area (box mean: keeps small shifts visible)")
    t.add_argument("--loss", choices=("huber", "mse"), default="huber",
                   help="huber (the paper's, --huber-delta) or mse (half the squared error)")
    t.add_argument("--standardize", action="store_true",
                   help="measure the loss in each control's training SD instead of raw units")
    t.add_argument("--mean-image", action="store_true",
                   help="subtract the training set's per-pixel mean image inside the network")
    t.add_argument("--epochs", type=int, default=100)
    t.add_argument("--batch", type=int, default=128)
    t.add_argument("--warmup", type=float, default=0.02, help="warm-up fraction of all steps")
    t.add_argument("--clip", type=float, default=1.0, help="gradient norm clip")
    t.add_argument("--val-every", type=int, default=1, help="validate every N epochs (and the last)")
    t.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ...")
    t.add_argument("--cache", choices=("auto", "yes", "no"), default="auto",
                   help="hold the preprocessed images in memory (auto: if under --cache-gb)")
    t.add_argument("--cache-gb", type=float, default=8.0)
    t.add_argument("--workers", type=int, default=2,
                   help="decoding processes: preprocessing into the cache, or DataLoader workers without it")
    t.add_argument("--source-image", default="auto",
                   help="auto | none | x2c-robot | IMAGE | sha256:... (the contract's source_image)")
    t.add_argument("--lmkc", dest="lmkc", action="store_true", default=True,
                   help="also train the LMKC baseline to OUT's stem + .lmkc.onnx (default)")
    t.add_argument("--no-lmkc", dest="lmkc", action="store_false")
    t.add_argument("--lmkc-epochs", type=int, default=200)
    t.add_argument("--lmkc-lr", type=float, default=1e-3,
                   help="the LMKC's learning rate (it keeps the paper's Huber 0.01 and weight "
                        "decay 0.05 whatever --lr, --loss, --huber-delta, --weight-decay say)")
    t.add_argument("--report", default=None, help="JSON report (default OUT's stem + .train.json)")
    t.add_argument("--time-budget-s", type=float, default=0.0,
                   help="choose --epochs to fit this many seconds from the start (timed on a few "
                        "real steps after preprocessing; the schedule then runs whole); 0: off")
    t.add_argument("--stop-after-s", type=float, default=0.0,
                   help="hard stop: this many seconds after the start, end the current step and "
                        "export the network as it is (the report says stopped_early); 0: off")
    t.add_argument("--checkpoint", default=None,
                   help="write a checkpoint here every --checkpoint-every-s and at the end "
                        "(`export` turns one into the ONNX file, on any machine)")
    t.add_argument("--checkpoint-every-s", type=float, default=60.0)

    ex = sub.add_parser("export", help="export a --checkpoint to ONNX with its contract "
                                       "(onnxruntime checked against torch)")
    ex.add_argument("--checkpoint", required=True)
    ex.add_argument("--out", required=True)

    sm = sub.add_parser("smoke", help="what this machine offers a training run (packages, "
                                      "device, bfloat16, a timed matmul); exit 3 if it cannot run")
    sm.add_argument("--device", default="cuda")
    sm.add_argument("--scratch", default="/tmp", help="where the run writes its data (free disk)")
    sm.add_argument("--seconds", type=float, default=2.0)

    lm = sub.add_parser("lmkc", help="train the LMKC landmark baseline and export it")
    train_args(lm)
    lm.add_argument("--epochs", type=int, default=200)
    lm.add_argument("--batch", type=int, default=256)
    lm.add_argument("--hidden", type=int, default=128)
    lm.add_argument("--quantize-px", type=int, default=0, metavar="Q",
                    help="snap each landmark to the centre of its Q x Q pixel cell (a detector's "
                         "resolution; 8 = the 64 px grid of a 512 px image); 0: exact")

    pr = sub.add_parser("predict", help="controls of images through an exported model (onnxruntime)")
    pr.add_argument("--model", required=True)
    pr.add_argument("images", nargs="+")

    pp = sub.add_parser("preprocess", help="write an image's model input as raw float32 (NCHW)")
    pp.add_argument("--model", required=True)
    pp.add_argument("--image", required=True)
    pp.add_argument("--out", required=True)

    sp = sub.add_parser("split", help="print the seeded 80/20 split of N records as JSON")
    sp.add_argument("--n", type=int, required=True)
    sp.add_argument("--seed", type=int, default=0)

    b = sub.add_parser("bench", help="per-frame preprocess + inference time in onnxruntime-python")
    b.add_argument("--model", required=True)
    b.add_argument("--list", required=True, help="file with one image path per line")
    b.add_argument("--repeats", type=int, default=1)
    b.add_argument("--threads", type=int, default=1)

    bt = sub.add_parser("bench-train", help="training images/s of a backbone on this machine: "
                                            "float32, float32 NHWC, bfloat16 NHWC")
    bt.add_argument("--backbone", default="resnet10_w48_flat3", type=backbone_name)
    bt.add_argument("--size", type=int, default=64)
    bt.add_argument("--batch", type=int, default=64)
    bt.add_argument("--threads", type=int, default=2)
    bt.add_argument("--seconds", type=float, default=8.0, help="measuring time per mode")

    a = ap.parse_args(argv)
    try:
        return run(a)
    except Exception as e:  # one line for a user, not a traceback
        from . import data, infer, train
        known = (train.TrainError, data.DatasetError, schema.SchemaError, models.BackboneError,
                 infer.ModelError)
        if isinstance(e, known):
            print(f"x2c-train: error: {e}", file=sys.stderr)
            return 2
        raise


def run(a):
    import os
    if a.cmd == "train":
        from .train import train
        from .lmkc import train_lmkc
        rep = train(a)
        stem = os.path.splitext(a.out)[0]
        if a.lmkc:
            from .data import open_dataset
            if os.path.exists(os.path.join(a.data, "landmarks.jsonl")):
                la = argparse.Namespace(**vars(a))
                la.out, la.epochs, la.batch, la.hidden = stem + ".lmkc.onnx", a.lmkc_epochs, 256, 128
                # The baseline keeps its own recipe: the mapping network's options must not
                # weaken (or strengthen) what it is compared against.
                la.lr, la.huber_delta, la.weight_decay = a.lmkc_lr, 0.01, 0.05
                la.model_id, la.quantize_px = None, 0
                rep["lmkc"] = train_lmkc(la)
            else:
                print("x2c-train: no landmarks.jsonl: LMKC not trained", file=sys.stderr)
        report = a.report or stem + ".train.json"
        with open(report, "w") as f:
            json.dump(rep, f, indent=1)
        print(json.dumps({"model": rep["model"], "model_id": rep["model_id"],
                          "final": rep["training"]["final"], "seconds": rep["training"]["seconds"],
                          "lmkc": rep.get("lmkc", {}).get("lmkc"), "report": report}))
    elif a.cmd == "export":
        from .train import export_checkpoint
        rep = export_checkpoint(a.checkpoint, a.out)
        print(json.dumps({"model": rep["model"], "model_id": rep["model_id"],
                          "ort_vs_torch_max_abs": rep["ort_vs_torch_max_abs"],
                          "steps_done": rep["training"].get("steps_done"),
                          "final": rep["training"].get("final")}))
    elif a.cmd == "smoke":
        from .smoke import smoke
        rep = smoke(a.device, a.scratch, a.seconds)
        print(json.dumps(rep))
        if rep["missing"]:
            print(f"x2c-train: error: this machine cannot run the training: missing "
                  f"{', '.join(rep['missing'])}", file=sys.stderr)
            return 3
    elif a.cmd == "lmkc":
        from .lmkc import train_lmkc
        print(json.dumps(train_lmkc(a)))
    elif a.cmd == "predict":
        from .data import read_rgb
        from .infer import OrtModel
        m = OrtModel(a.model)
        for p in a.images:
            print(json.dumps({"image": p, "controls": [float(v) for v in m(read_rgb(p))]}))
    elif a.cmd == "preprocess":
        from .data import read_rgb
        from .infer import OrtModel
        m = OrtModel(a.model)
        m.tensor(read_rgb(a.image)).astype("<f4").tofile(a.out)
    elif a.cmd == "split":
        from .data import make_split
        print(json.dumps(make_split(a.n, a.seed)))
    elif a.cmd == "bench":
        from .infer import bench
        with open(a.list) as f:
            images = [l.strip() for l in f if l.strip()]
        print(json.dumps(bench(a.model, images, a.repeats, a.threads)))
    elif a.cmd == "bench-train":
        from .hardware import bench_steps
        print(json.dumps(bench_steps(a.backbone, a.size, a.batch, a.threads, a.seconds)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
