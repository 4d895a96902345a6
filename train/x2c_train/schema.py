"""The 30 controls (read from shared/data/controls.csv, the one copy of these facts) and the
model contract (docs/model-contract.md; Rust: shared/src/contract.rs)."""

import csv
import json
import os

NUM_CONTROLS = 30
CONTRACT_KEY = "x2c.contract"
CONTRACT_VERSION = 1
#: Extra metadata this package writes beside the contract (the contract rejects unknown fields).
TRAINING_KEY = "x2c.training"
LMKC_KEY = "x2c.lmkc"

# The X2C public code's normalisation (paper section 3); also the contract's example values.
X2C_MEAN = (0.4885, 0.4294, 0.3233)
X2C_STD = (0.1382, 0.1195, 0.1087)

_HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(_HERE))


#: The contract's resize modes (docs/model-contract.md, preprocess.py).
RESIZES = ("bilinear", "area")


class SchemaError(Exception):
    pass


def controls_csv_path():
    """`X2C_CONTROLS_CSV`, else the repository's shared/data/controls.csv."""
    return os.environ.get("X2C_CONTROLS_CSV") or os.path.join(REPO, "shared", "data", "controls.csv")


_CACHE = {}


def controls():
    """The 30 controls in canonical (alphabetical) order, as dicts with name, abbrev, group,
    unit, min, max, neutral."""
    path = controls_csv_path()
    if path in _CACHE:
        return _CACHE[path]
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise SchemaError(f"{path}: {e} (set X2C_CONTROLS_CSV to x2c's shared/data/controls.csv)")
    out = []
    for r in rows:
        out.append({
            "name": r["name"],
            "abbrev": r["abbrev"],
            "group": r["group"],
            "unit": r["range_unit"],
            "min": float(r["range_min"]),
            "max": float(r["range_max"]),
            "neutral": float(r["neutral"]),
            "alpha_index": int(r["alpha_index"]),
        })
    out.sort(key=lambda c: c["name"])
    if len(out) != NUM_CONTROLS:
        raise SchemaError(f"{path}: expected {NUM_CONTROLS} controls, found {len(out)}")
    for i, c in enumerate(out):
        if c["alpha_index"] != i:
            raise SchemaError(f"{path}: {c['name']!r} has alpha_index {c['alpha_index']}, sorted position {i}")
    _CACHE[path] = out
    return out


def names():
    return [c["name"] for c in controls()]


def units():
    return [c["unit"] for c in controls()]


def angle_mask():
    """True for the controls measured in radians (gaze, head, neck)."""
    return [c["unit"] == "rad" for c in controls()]


# How the warp outputs a model trains on framed the source image (docs/warp.md); absent = whole.
SOURCE_FRAMINGS = ("whole", "crop", "paste-back")


def contract(model_id, trained, backbone, height, width, training_data_hash=None,
             source_image=None, channel_order="RGB", scale=1.0 / 255.0, mean=X2C_MEAN,
             std=X2C_STD, input_name="image", output_name="controls", resize="bilinear",
             source_framing=None):
    """The contract dict, fields in the order of shared/src/contract.rs (`source_framing`
    only when given)."""
    c = {
        "contract_version": CONTRACT_VERSION,
        "model_id": model_id,
        "trained": bool(trained),
        "backbone": backbone,
        "training_data_hash": training_data_hash,
        "source_image": source_image,
        "input": {
            "name": input_name,
            "layout": "NCHW",
            "height": int(height),
            "width": int(width),
            "channel_order": channel_order,
            "scale": float(scale),
            "mean": [float(v) for v in mean],
            "std": [float(v) for v in std],
            "resize": resize,
        },
        "output": {
            "name": output_name,
            "controls": names(),
            "units": units(),
        },
    }
    if source_framing is not None:
        c["source_framing"] = source_framing
    return c


#: The contract's fields (shared/src/contract.rs; each struct there denies unknown fields):
#: (required, optional) per level.
_FIELDS = {
    "": (("contract_version", "model_id", "trained", "backbone", "input", "output"),
         ("training_data_hash", "source_image", "source_framing")),
    "input": (("name", "layout", "height", "width", "channel_order", "scale", "mean", "std"),
              ("resize",)),
    "output": (("name", "controls", "units"), ()),
}


def _bad(field, expected, actual):
    raise SchemaError(f"contract field `{field}`: expected {expected}, actual {actual}")


def _structure(c):
    """The shape serde checks on the Rust side: every level an object with exactly its fields,
    numbers where numbers go, three-value mean and std."""
    for level, (required, optional) in _FIELDS.items():
        d = c if level == "" else c.get(level)
        where = level or "(top level)"
        if not isinstance(d, dict):
            _bad(where, "an object", type(d).__name__)
        for k in required:
            if k not in d:
                _bad(f"{level}.{k}" if level else k, "present", "missing")
        for k in d:
            if k not in required and k not in optional:
                _bad(f"{level}.{k}" if level else k, "no such field", "present")
    if not isinstance(c["contract_version"], int) or isinstance(c["contract_version"], bool):
        _bad("contract_version", "an integer", repr(c["contract_version"]))
    if not isinstance(c["trained"], bool):
        _bad("trained", "true or false", repr(c["trained"]))
    i = c["input"]
    for k in ("height", "width"):
        if not isinstance(i[k], int) or isinstance(i[k], bool):
            _bad(f"input.{k}", "an integer", repr(i[k]))
    if not isinstance(i["scale"], (int, float)) or isinstance(i["scale"], bool):
        _bad("input.scale", "a number", repr(i["scale"]))
    for k in ("mean", "std"):
        if not isinstance(i[k], list) or len(i[k]) != 3:
            _bad(f"input.{k}", "3 numbers", repr(i[k]))
    o = c["output"]
    for k in ("controls", "units"):
        if not isinstance(o[k], list) or not all(isinstance(v, str) for v in o[k]):
            _bad(f"output.{k}", "a list of strings", repr(o[k]))


def validate_contract(c):
    """The checks of ModelContract::validate (Rust) and of its types, so a bad contract fails
    at export, not at deployment. Raises SchemaError naming the field. Both validators run the
    same fixtures (shared/data/contracts), so they cannot drift apart unnoticed."""
    bad = _bad
    _structure(c)
    if c.get("source_framing") not in (None, *SOURCE_FRAMINGS):
        bad("source_framing", " or ".join(f'"{f}"' for f in SOURCE_FRAMINGS), c["source_framing"])
    if c.get("contract_version") != CONTRACT_VERSION:
        bad("contract_version", CONTRACT_VERSION, c.get("contract_version"))
    i = c["input"]
    if i["layout"] != "NCHW":
        bad("input.layout", '"NCHW"', i["layout"])
    if i.get("resize", "bilinear") not in RESIZES:
        bad("input.resize", " or ".join(f'"{r}"' for r in RESIZES), i["resize"])
    for k in ("height", "width"):
        if not 8 <= i[k] <= 1024:
            bad(f"input.{k}", "8..=1024", i[k])
    if i["channel_order"] not in ("RGB", "BGR"):
        bad("input.channel_order", '"RGB" or "BGR"', i["channel_order"])
    if not i["scale"] > 0:
        bad("input.scale", "a positive number", i["scale"])
    if not all(s > 0 for s in i["std"]):
        bad("input.std", "3 positive numbers", i["std"])
    o = c["output"]
    if len(o["controls"]) != NUM_CONTROLS:
        bad("output.controls", f"{NUM_CONTROLS} control names", f"{len(o['controls'])} names")
    unknown = [n for n in o["controls"] if n not in names()]
    if unknown:
        bad("output.controls", "only x2c control names", f"unknown {unknown[0]!r}")
    missing = [n for n in names() if n not in o["controls"]]
    if missing:
        bad("output.controls", "all 30 controls", f"{missing[0]!r} missing")
    if len(o["units"]) != len(o["controls"]):
        bad("output.units", f"{len(o['controls'])} units", f"{len(o['units'])} units")
    unit_of = {c["name"]: c["unit"] for c in controls()}
    for n, u in zip(o["controls"], o["units"]):
        if unit_of[n] != u:
            bad("output.units", unit_of[n], f"{u!r} for {n!r}")
    return c


def contract_json(c):
    return json.dumps(validate_contract(c), separators=(",", ":"))
