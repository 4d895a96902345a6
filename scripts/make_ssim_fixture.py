#!/usr/bin/env python3
"""Makes tests/fixtures/ssim: image pairs and scikit-image's SSIM of each, the reference that
x2c's SSIM (dataset/src/ssim.rs) is tested against (dataset/tests/it/ssim.rs).

SSIM is computed exactly as x2c specifies it:
    structural_similarity(Ya, Yb, gaussian_weights=True, sigma=1.5,
                          use_sample_covariance=False, data_range=255)
on luma Y = 0.299 R + 0.587 G + 0.114 B (float64) of 8-bit RGB PNGs.

Inputs: two faces rendered by x2c's virtual robot (committed; made once, with an earlier
version of the renderer, by
    cargo run -p x2c-sim --example pose -- tests/fixtures/ssim/face_a.png robot
    cargo run -p x2c-sim --example pose -- tests/fixtures/ssim/face_b.png robot \
        "Jaw Pitch=0.55" "Lip Corner Raise Left=0.8" "Gaze Target Phi=0.6"
) and a procedural 192x160 texture made here from a fixed seed. Perturbed versions are
written next to them as PNG (lossless, so the tested bytes are the ones scikit-image saw).

Needs numpy, scikit-image (pip install scikit-image into .x2c/venv; the product never needs
it). --bench also times scikit-image on a 512x512 pair for BENCHMARKS.md.
"""
import argparse
import json
import pathlib
import time

import numpy as np
import skimage
from skimage.io import imread, imsave
from skimage.metrics import structural_similarity

OUT = pathlib.Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "ssim"


def luma(rgb):
    rgb = rgb.astype(np.float64)
    return 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]


def ssim(a, b):
    return float(structural_similarity(luma(a), luma(b), gaussian_weights=True, sigma=1.5,
                                       use_sample_covariance=False, data_range=255))


def texture(rng, h=160, w=192):
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    r = 120 + 80 * np.sin(x / 17.0) * np.cos(y / 23.0)
    g = 90 + 0.6 * x + 20 * np.sin((x + y) / 9.0)
    b = 200 - 0.7 * y
    img = np.stack([r, g, b], axis=-1)
    for _ in range(6):
        cy, cx, rad = rng.uniform(0, h), rng.uniform(0, w), rng.uniform(8, 40)
        m = (y - cy) ** 2 + (x - cx) ** 2 < rad ** 2
        img[m] = rng.uniform(0, 255, size=3)
    img += rng.normal(0, 6, size=img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def perturb(rng, img):
    f = img.astype(np.float64)
    q = lambda a: np.clip(np.round(a), 0, 255).astype(np.uint8)
    k = np.ones(3) / 3
    blur = np.apply_along_axis(lambda v: np.convolve(v, k, mode="same"), 0, f)
    blur = np.apply_along_axis(lambda v: np.convolve(v, k, mode="same"), 1, blur)
    return {
        "noise2": q(f + rng.normal(0, 2, f.shape)),
        "noise12": q(f + rng.normal(0, 12, f.shape)),
        "bright": q(f + 14),
        "contrast": q((f - 128) * 0.85 + 128),
        "shift1": np.roll(img, 1, axis=1),
        "blur3": q(blur),
        "posterize": (img // 16 * 16).astype(np.uint8),
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bench", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(20240611)
    pairs = []
    tex = texture(rng)
    imsave(OUT / "tex.png", tex, check_contrast=False)
    for name, img in perturb(rng, tex).items():
        imsave(OUT / f"tex_{name}.png", img, check_contrast=False)
    other = texture(np.random.default_rng(7))
    imsave(OUT / "tex_other.png", other, check_contrast=False)
    face_a = imread(OUT / "face_a.png")[..., :3]
    face_b = imread(OUT / "face_b.png")[..., :3]
    f = face_a.astype(np.float64)
    imsave(OUT / "face_a_noise3.png", np.clip(np.round(f + rng.normal(0, 3, f.shape)), 0, 255)
           .astype(np.uint8), check_contrast=False)

    names = ["tex.png"] + [f"tex_{n}.png" for n in perturb(rng, tex)] + ["tex_other.png"]
    for n in names[1:]:
        pairs.append(("tex.png", n))
    pairs.append(("tex.png", "tex.png"))
    pairs += [("face_a.png", "face_b.png"), ("face_a.png", "face_a_noise3.png"),
              ("face_a.png", "face_a.png")]
    out = []
    for a, b in pairs:
        ia, ib = imread(OUT / a)[..., :3], imread(OUT / b)[..., :3]
        out.append({"a": a, "b": b, "ssim": ssim(ia, ib)})
        print(f"{a:>16} {b:>22} {out[-1]['ssim']:.6f}")
    doc = {
        "made_by": "scripts/make_ssim_fixture.py",
        "skimage_version": skimage.__version__,
        "numpy_version": np.__version__,
        "call": "structural_similarity(Ya, Yb, gaussian_weights=True, sigma=1.5, "
                "use_sample_covariance=False, data_range=255), Y = 0.299 R + 0.587 G + 0.114 B",
        "pairs": out,
    }
    (OUT / "expected.json").write_text(json.dumps(doc, indent=1) + "\n")
    if args.bench:
        ya, yb = luma(face_a), luma(face_b)
        structural_similarity(ya, yb, gaussian_weights=True, sigma=1.5,
                              use_sample_covariance=False, data_range=255)
        n = 20
        t = time.perf_counter()
        for _ in range(n):
            structural_similarity(ya, yb, gaussian_weights=True, sigma=1.5,
                                  use_sample_covariance=False, data_range=255)
        print(f"scikit-image {skimage.__version__}: {(time.perf_counter() - t) / n * 1e3:.2f} ms "
              f"per 512x512 pair (luma given)")


if __name__ == "__main__":
    main()
