"""Reading an X2C-layout dataset (the public release's, or one `x2c dataset render` wrote):

    DIR/metadata.jsonl   {"file_name": "images0/000123.png", "ctrl_value": [30 floats]}
    DIR/images<idx // 10000>/...
    DIR/landmarks.jsonl  (x2c renders) {"file_name": ..., "landmarks": [[x, y] x 47]}
    DIR/dataset.json     (x2c renders) seed, size, look, ...
    DIR/split.json       (x2c renders) {"seed": S, "train": [...], "test": [...]}
    DIR/images.raw       (x2c renders with --raw N, instead of the PNG folders) every image as
                         N x N whole-pixel box sums, uint16 little-endian, HWC, in metadata
                         order; dataset.json's `raw` says the box (see `RawImages`)

The same rules as the Rust reader (dataset/src/layout.rs): a bare file name is looked up in
`images<line // 10000>/`, angles may be stored in degrees (converted to radians here), and a
dataset without split.json is split with the same seeded SplitMix64 shuffle as the Rust
`layout::split`, so `x2c eval` holds out the same images.
"""

import hashlib
import json
import math
import os

import numpy as np

from . import schema

METADATA = "metadata.jsonl"
LANDMARKS = "landmarks.jsonl"
MANIFEST = "dataset.json"
SPLIT = "split.json"
RAW = "images.raw"
PER_FOLDER = 10_000
MASK64 = (1 << 64) - 1


class DatasetError(Exception):
    pass


class Dataset:
    """Records of one dataset directory, in metadata order."""

    def __init__(self, root, files, controls, metadata_sha256):
        self.root = root
        self.files = files                  # paths relative to root
        self.controls = controls            # float32 [N, 30], canonical order, radians
        self.metadata_sha256 = metadata_sha256

    def __len__(self):
        return len(self.files)

    def path(self, i):
        return os.path.join(self.root, self.files[i])

    @property
    def hash(self):
        """Identity of the training data: `sha256:` + hex of its metadata.jsonl bytes (the
        contract's `training_data_hash`)."""
        return "sha256:" + self.metadata_sha256

    def manifest(self):
        p = os.path.join(self.root, MANIFEST)
        if not os.path.exists(p):
            return None
        with open(p) as f:
            return json.load(f)


def open_dataset(root, angles="radians"):
    """Reads root/metadata.jsonl. `angles` is the unit of the gaze/head/neck values in the file
    ("radians" or "degrees"); the result is always in radians."""
    if angles not in ("radians", "degrees"):
        raise DatasetError(f"angles must be 'radians' or 'degrees', got {angles!r}")
    path = os.path.join(root, METADATA)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise DatasetError(f"{path}: {e}")
    files, values = [], []
    for lineno, line in enumerate(raw.decode("utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            m = json.loads(line)
            name, v = m["file_name"], m["ctrl_value"]
        except (ValueError, KeyError, TypeError) as e:
            raise DatasetError(f"{path} line {lineno}: {e}")
        if not isinstance(v, list) or len(v) != schema.NUM_CONTROLS:
            raise DatasetError(f"{path} line {lineno}: ctrl_value has "
                               f"{len(v) if isinstance(v, list) else 'no'} values, expected {schema.NUM_CONTROLS}")
        if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
            raise DatasetError(f"{path} line {lineno}: ctrl_value holds a value that is not a finite number")
        idx = len(files)
        if "/" not in name:
            name = f"images{idx // PER_FOLDER}/{name}"
        if name.startswith("/") or ".." in name.split("/"):
            raise DatasetError(f"{path} line {lineno}: file_name {name!r} must stay inside the dataset directory")
        files.append(name)
        values.append(v)
    ctrl = np.asarray(values, dtype=np.float32).reshape(-1, schema.NUM_CONTROLS)
    if angles == "degrees":
        mask = np.asarray(schema.angle_mask())
        ctrl[:, mask] = np.deg2rad(ctrl[:, mask])
    return Dataset(root, files, ctrl, hashlib.sha256(raw).hexdigest())


class RawImages:
    """The images of a raw render (`x2c dataset render --raw N`): box sums, memory-mapped.
    `sums[i]` is record i's uint16 [height, width, 3]; dividing by `box_px[0] * box_px[1]` gives
    the `area` resize of the rendered image (preprocess.from_box_sums)."""

    def __init__(self, ds):
        man = ds.manifest() or {}
        r = man.get("raw")
        if not isinstance(r, dict):
            raise DatasetError(f"{ds.root}: not a raw render (dataset.json has no `raw`)")
        try:
            self.width, self.height = int(r["width"]), int(r["height"])
            self.box_px = (int(r["box_px"][0]), int(r["box_px"][1]))
            self.source = (int(man["width"]), int(man["height"]))
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise DatasetError(f"{ds.root}/{MANIFEST}: bad `raw` entry: {e}")
        if r.get("dtype") != "u16le box sums" or r.get("layout") != "HWC":
            raise DatasetError(f"{ds.root}/{MANIFEST}: raw images stored as {r.get('dtype')!r} "
                               f"{r.get('layout')!r}; this reader knows 'u16le box sums' 'HWC'")
        path = os.path.join(ds.root, r.get("file", RAW))
        per = self.height * self.width * 3 * 2
        size = os.path.getsize(path) if os.path.exists(path) else -1
        if size != per * len(ds):
            raise DatasetError(f"{path}: {size} bytes, expected {len(ds)} records of {per} "
                               "(a render that did not finish?)")
        self.sums = np.memmap(path, dtype="<u2", mode="r",
                              shape=(len(ds), self.height, self.width, 3))


def is_raw(ds):
    """Whether `ds` is a raw render (its images in images.raw, no image files)."""
    man = ds.manifest() or {}
    return isinstance(man.get("raw"), dict)


def read_landmarks(ds):
    """float32 [N, K, 2] in image pixels from landmarks.jsonl, in metadata order."""
    path = os.path.join(ds.root, LANDMARKS)
    try:
        with open(path) as f:
            lines = [l for l in f if l.strip()]
    except OSError as e:
        raise DatasetError(f"{path}: {e} (landmarks come with datasets x2c renders)")
    if len(lines) != len(ds):
        raise DatasetError(f"{path}: {len(lines)} lines for {len(ds)} images")
    out = []
    for lineno, line in enumerate(lines, 1):
        m = json.loads(line)
        if m["file_name"] != ds.files[lineno - 1]:
            raise DatasetError(f"{path} line {lineno}: file_name {m['file_name']!r}, metadata says {ds.files[lineno - 1]!r}")
        out.append(m["landmarks"])
    arr = np.asarray(out, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[2] != 2:
        raise DatasetError(f"{path}: landmarks must be lists of [x, y] pairs of one length")
    return arr


class SplitMix64:
    """x2c_sim::rng::Rng, bit for bit (sim/src/rng.rs)."""

    def __init__(self, seed):
        self.state = seed & MASK64

    @classmethod
    def stream(cls, seed, k):
        r = cls(seed ^ ((k * 0xD1B54A32D192ED03) & MASK64))
        r.next_u64()
        return r

    def next_u64(self):
        self.state = (self.state + 0x9E3779B97F4A7C15) & MASK64
        z = self.state
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & MASK64
        return z ^ (z >> 31)

    def below(self, n):
        return ((self.next_u64() >> 32) * n) >> 32

    def shuffle(self, v):
        for i in range(len(v) - 1, 0, -1):
            j = self.below(i + 1)
            v[i], v[j] = v[j], v[i]


def make_split(n, seed, test_fraction=0.2):
    """x2c_dataset::layout::split: shuffle 0..n with `seed`, hold out round(n * f) for test."""
    idx = list(range(n))
    SplitMix64.stream(seed, 0x5917).shuffle(idx)
    # Rust rounds half away from zero; Python's round() rounds half to even.
    n_test = int(math.floor(n * min(max(test_fraction, 0.0), 1.0) + 0.5))
    return {"seed": seed, "train": sorted(idx[n_test:]), "test": sorted(idx[:n_test])}


def load_split(ds, seed=0):
    """DIR/split.json if present (x2c renders write it), else make_split(len, seed)."""
    p = os.path.join(ds.root, SPLIT)
    if os.path.exists(p):
        with open(p) as f:
            sp = json.load(f)
        n = len(ds)
        for k in ("train", "test"):
            if any(not (0 <= i < n) for i in sp[k]):
                raise DatasetError(f"{p}: {k} holds an index outside 0..{n}")
        return sp
    return make_split(len(ds), seed)


def read_rgb(path):
    """Decodes an image file to uint8 [H, W, 3] (RGB, whatever the file's mode)."""
    from PIL import Image
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except OSError as e:
        raise DatasetError(f"cannot read image {path}: {e}")


def source_identity(rgb):
    """The warp stage's source-image identity (face/src/source.rs): `sha256:` + hex of
    SHA-256 over b"x2c-source-rgb8\\0", width and height (u32 little-endian), the RGB8 rows."""
    h, w, _ = rgb.shape
    d = hashlib.sha256()
    d.update(b"x2c-source-rgb8\0")
    d.update(int(w).to_bytes(4, "little"))
    d.update(int(h).to_bytes(4, "little"))
    d.update(np.ascontiguousarray(rgb, dtype=np.uint8).tobytes())
    return "sha256:" + d.hexdigest()
