"""Frame -> model input, exactly as docs/model-contract.md specifies and the Rust regress stage
implements it (model/src/preprocess.rs, `Resampler`):

1. RGB8 rows in;
2. resize: `bilinear` with half-pixel centres, edge-clamped, no antialiasing (torch's
   `interpolate(mode="bilinear", align_corners=False, antialias=False)`), or `area`: each
   output pixel the mean of the source pixels its box covers, weighted by overlap (cv2's
   INTER_AREA when shrinking);
3. reverse the channels if the contract says BGR;
4. x * scale; 5. (x - mean[c]) / std[c]; 6. NCHW float32.

Training uses this same code on every image, so training and deployment cannot disagree (the
public X2CNet code trains on BGR and infers on RGB). The arithmetic is float32 in the Rust
order (sampling tables, then `v * (scale / std) - mean / std`), which makes the two agree to
rounding; tests/train_e2e.rs checks it against the Rust `Resampler` on a PNG.
"""

import numpy as np

from . import schema


def axis_table(src, dst):
    """Per output index: (left source index, right source index, weight of the right one),
    float32 as in Rust's `axis`."""
    scale = np.float32(src) / np.float32(dst)
    i = np.arange(dst, dtype=np.float32)
    s = np.maximum((i + np.float32(0.5)) * scale - np.float32(0.5), np.float32(0.0))
    i0 = np.minimum(np.floor(s).astype(np.int64), src - 1)
    i1 = np.minimum(i0 + 1, src - 1)
    w = (s - i0.astype(np.float32)).astype(np.float32)
    return i0, i1, w


def area_matrix(src, dst):
    """[dst, src] float32: row i holds the overlap of source pixel k ([k, k + 1)) with output
    box i ([i * src / dst, (i + 1) * src / dst)), divided by the box width, so each row sums
    to 1. Why `area` exists: shrinking 512 -> 64 without antialiasing samples 2 of every 8
    pixels, and an iris that moves 1-4 pixels mostly moves between the samples - the model
    cannot see it. The box mean turns such a shift into a proportional change of the pixels."""
    m = np.zeros((dst, src), dtype=np.float64)
    scale = src / dst
    for i in range(dst):
        a, b = i * scale, (i + 1) * scale
        k0, k1 = int(np.floor(a)), min(int(np.ceil(b)), src)
        for k in range(k0, k1):
            m[i, k] = (min(b, k + 1) - max(a, k)) / scale
    return m.astype(np.float32)


class Preprocessor:
    """Precomputed tables for one (source size -> contract input) pair; call with uint8
    [H, W, 3] RGB, get float32 [3, height, width]."""

    def __init__(self, src_w, src_h, spec):
        self.src_w, self.src_h = src_w, src_h
        self.dst_w, self.dst_h = int(spec["width"]), int(spec["height"])
        self.resize = spec.get("resize", "bilinear")
        if self.resize not in schema.RESIZES:
            raise ValueError(f"resize {self.resize!r} is not one of {', '.join(schema.RESIZES)}")
        if self.resize == "area":
            self.ay = area_matrix(src_h, self.dst_h)
            self.axt = np.ascontiguousarray(area_matrix(src_w, self.dst_w).T)
        self.x0, self.x1, wx = axis_table(src_w, self.dst_w)
        self.y0, self.y1, wy = axis_table(src_h, self.dst_h)
        self.wx = wx[None, :, None]
        self.wy = wy[:, None, None]
        order = spec["channel_order"]
        if order not in ("RGB", "BGR"):
            raise ValueError(f"channel_order {order!r} is not RGB or BGR")
        self.src_ch = [0, 1, 2] if order == "RGB" else [2, 1, 0]
        scale = np.float32(spec["scale"])
        std = np.asarray(spec["std"], dtype=np.float32)
        mean = np.asarray(spec["mean"], dtype=np.float32)
        self.a = (scale / std).astype(np.float32)
        self.b = (-mean / std).astype(np.float32)

    def matches(self, rgb):
        return rgb.shape[0] == self.src_h and rgb.shape[1] == self.src_w

    def __call__(self, rgb):
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected uint8 [H, W, 3], got {rgb.dtype} {list(rgb.shape)}")
        if not self.matches(rgb):
            raise ValueError(f"image is {rgb.shape[1]}x{rgb.shape[0]}, tables are for {self.src_w}x{self.src_h}")
        if self.resize == "area":
            v = self._area(rgb)
        else:
            r0 = rgb[self.y0].astype(np.float32)
            r1 = rgb[self.y1].astype(np.float32)
            p00, p01 = r0[:, self.x0], r0[:, self.x1]
            p10, p11 = r1[:, self.x0], r1[:, self.x1]
            top = p00 + (p01 - p00) * self.wx
            bot = p10 + (p11 - p10) * self.wx
            v = top + (bot - top) * self.wy        # [h, w, 3] in source channel order
        return self.finish(v[None])[0]

    def finish(self, v):
        """float32 [N, h, w, 3] resized pixels (source channel order) -> [N, 3, h, w] model
        input: channel order, scale, mean/std."""
        out = np.empty((v.shape[0], 3, self.dst_h, self.dst_w), dtype=np.float32)
        for c in range(3):
            out[:, c] = v[..., self.src_ch[c]] * self.a[c] + self.b[c]
        return out

    def from_box_sums(self, sums, box_px):
        """Model inputs [N, 3, h, w] from a raw render's box sums (uint16 [N, h, w, 3], boxes of
        `box_px` = (columns, rows) source pixels): bit for bit what `__call__` makes of the
        rendered images, because `_area` sums whole-pixel boxes exactly too and scales by the
        same float32 1/(kx*ky)."""
        kx, ky = box_px
        if self.resize != "area" or sums.shape[1:3] != (self.dst_h, self.dst_w) \
                or (self.src_w, self.src_h) != (kx * self.dst_w, ky * self.dst_h):
            raise ValueError(
                f"the raw render holds {sums.shape[2]}x{sums.shape[1]} box sums of "
                f"{kx * sums.shape[2]}x{ky * sums.shape[1]} images; the model wants "
                f"{self.dst_w}x{self.dst_h} ({self.resize}) of {self.src_w}x{self.src_h}: train "
                f"it with --size {sums.shape[1]} --resize area")
        inv = np.float32(1.0 / (ky * kx))
        return self.finish(np.asarray(sums).astype(np.float32) * inv)

    def _area(self, rgb):
        """Rows, then columns, per channel -> float32 [h, w, 3]."""
        if self.src_h % self.dst_h == 0 and self.src_w % self.dst_w == 0:
            # Whole-pixel boxes: the same means without the matrix products. The box sums are
            # taken in integers (rows into uint16, then columns into uint32): they are exact, and
            # so is a float32 sum of bytes below 2**24, so the result is bit for bit the float32
            # sum's - 9x faster than summing floats, which made preprocessing cost more than
            # decoding the PNG.
            ky, kx = self.src_h // self.dst_h, self.src_w // self.dst_w
            inv = np.float32(1.0 / (ky * kx))
            if ky <= 257 and ky * kx * 255 < 2 ** 24:
                rows = rgb.reshape(self.dst_h, ky, -1).sum(axis=1, dtype=np.uint16)
                box = rows.reshape(self.dst_h, self.dst_w, kx, 3).sum(axis=2, dtype=np.uint32)
                return box.astype(np.float32) * inv
            box = rgb.reshape(self.dst_h, ky, self.dst_w, kx, 3).astype(np.float32)
            return box.sum(axis=(1, 3), dtype=np.float32) * inv
        f = rgb.astype(np.float32).reshape(self.src_h, -1)
        rows = (self.ay @ f).reshape(self.dst_h, self.src_w, 3).transpose(0, 2, 1)  # [h, 3, src_w]
        return (rows @ self.axt).transpose(0, 2, 1)                                 # [h, w, 3]


class Cache:
    """One Preprocessor per source size (datasets may mix sizes)."""

    def __init__(self, spec):
        self.spec = spec
        self.by_size = {}

    def __call__(self, rgb):
        key = (rgb.shape[1], rgb.shape[0])
        p = self.by_size.get(key)
        if p is None:
            p = self.by_size[key] = Preprocessor(key[0], key[1], self.spec)
        return p(rgb)


def preprocess_torch(rgb, spec):
    """The same steps with torch's interpolate (reference for the tests; training uses
    Preprocessor)."""
    import torch
    import torch.nn.functional as F
    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].to(torch.float32)
    x = F.interpolate(x, size=(int(spec["height"]), int(spec["width"])), mode="bilinear",
                      align_corners=False)
    if spec["channel_order"] == "BGR":
        x = x.flip(1)
    mean = torch.tensor(spec["mean"], dtype=torch.float32).view(1, 3, 1, 1)
    std = torch.tensor(spec["std"], dtype=torch.float32).view(1, 3, 1, 1)
    return ((x * float(spec["scale"]) - mean) / std)[0].numpy()
