"""X2CNet's mapping network: a torchvision backbone without its classifier, then the paper's
head Linear(F,256)-ReLU-Linear(256,256)-ReLU-Linear(256,30).

Backbones are built with `weights=None` (nothing is downloaded); `weights_file` loads a local
torchvision state dict into the backbone before its classifier is removed. Only long-standing
torchvision APIs are used (the `weights=` builder argument, torchvision >= 0.13), so the same
code runs on Debian's torch 1.13 and on a current CUDA PyTorch.
"""

import torch
import torch.nn as nn
import torchvision

#: The paper's backbones, then small ones that train on a CPU.
PAPER_BACKBONES = ("resnet18", "efficientnet_b0", "vgg16", "vit_b_16")
SMALL_BACKBONES = ("shufflenet_v2_x0_5", "shufflenet_v2_x1_0", "mobilenet_v3_small",
                   "mobilenet_v2", "mnasnet0_5", "regnet_x_400mf", "resnet10", "resnet34")
BACKBONES = PAPER_BACKBONES + SMALL_BACKBONES


class BackboneError(Exception):
    pass


def _resnet10(weights=None):
    """torchvision's ResNet with one BasicBlock per stage (ResNet18 has two): the ResNet18
    design at about half its compute and 4.9 M parameters (ONNX ~20 MB instead of ~45 MB)."""
    if weights is not None:
        raise BackboneError("resnet10 has no published weights; use --weights FILE")
    from torchvision.models.resnet import BasicBlock, ResNet
    return ResNet(BasicBlock, [1, 1, 1, 1])


def _strip_classifier(name, m):
    """Replaces the ImageNet classifier by Identity so the module returns its features."""
    if name.startswith(("resnet", "shufflenet", "regnet")):
        m.fc = nn.Identity()
    elif name.startswith(("efficientnet", "mobilenet", "mnasnet", "vgg")):
        m.classifier = nn.Identity()
    elif name.startswith("vit"):
        m.heads = nn.Identity()
    else:
        raise BackboneError(f"don't know where {name}'s classifier is")
    return m


def backbone(name, image_size, weights_file=None):
    """(feature module, feature width F) for a torchvision model name."""
    if name not in BACKBONES:
        raise BackboneError(f"unknown backbone {name!r}; choose one of {', '.join(BACKBONES)}")
    builder = _resnet10 if name == "resnet10" else getattr(torchvision.models, name, None)
    if builder is None:
        raise BackboneError(f"this torchvision ({torchvision.__version__}) has no {name}")
    kwargs = {"weights": None}
    if name.startswith("vit"):
        if image_size % 16:
            raise BackboneError(f"{name} needs an image size divisible by 16, got {image_size}")
        kwargs["image_size"] = image_size
    m = builder(**kwargs)
    if weights_file:
        state = torch.load(weights_file, map_location="cpu")
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        try:
            m.load_state_dict(state)
        except RuntimeError as e:
            raise BackboneError(f"{weights_file}: not a {name} state dict: {e}")
    m = _strip_classifier(name, m)
    m.eval()
    with torch.no_grad():
        f = m(torch.zeros(1, 3, image_size, image_size))
    if f.ndim != 2:
        raise BackboneError(f"{name} features have shape {list(f.shape)}, expected [N, F]")
    return m, int(f.shape[1])


class MappingNet(nn.Module):
    """Backbone features -> the paper's 3-layer head -> 30 raw control values (canonical order,
    radians for angles)."""

    def __init__(self, name, image_size, num_controls=30, weights_file=None):
        super().__init__()
        self.features, width = backbone(name, image_size, weights_file)
        self.head = nn.Sequential(
            nn.Linear(width, 256), nn.ReLU(inplace=True),
            nn.Linear(256, 256), nn.ReLU(inplace=True),
            nn.Linear(256, num_controls),
        )
        self.feature_width = width
        # Both stay neutral (zeros, ones) unless training asks for them; they are constants of
        # the exported graph, so the contract's preprocessing does not change.
        self.register_buffer("mean_image", torch.zeros(1, 3, image_size, image_size))
        self.register_buffer("out_scale", torch.ones(num_controls))

    def init_output(self, mean, scale=None):
        """Starts the last layer's bias at the training mean, so training spends its steps on
        the deviations instead of on finding the offsets of 30 differently-ranged controls.
        The weights keep their default init: shrinking them would shrink every gradient that
        reaches the backbone, and with the Huber delta of 0.01 those are already near Adam's
        epsilon (the backbone then barely learns).

        `scale` (per control, e.g. the training SD) makes the head work in those units: the
        output is head(features) * scale, so a head output of 1 is one SD of every control,
        instead of 4.6 rad of gaze range and 0.04 rad of head pitch."""
        last = self.head[-1]
        with torch.no_grad():
            if scale is not None:
                self.out_scale.copy_(torch.as_tensor(scale, dtype=last.bias.dtype))
            last.bias.copy_(torch.as_tensor(mean, dtype=last.bias.dtype) / self.out_scale)

    def set_mean_image(self, image):
        """Subtracts `image` ([3, H, W] or [1, 3, H, W], preprocessed units) from every input
        before the backbone: AlexNet's per-pixel mean image. The robot's face and the
        background are the same in every frame; without it the first layers must learn to
        cancel that template before the few pixels an expression moves can show."""
        with torch.no_grad():
            self.mean_image.copy_(torch.as_tensor(image, dtype=torch.float32).reshape(self.mean_image.shape))

    def forward(self, x):
        return self.head(self.features(x - self.mean_image)) * self.out_scale


class Deployed(nn.Module):
    """What is exported: the network, then each control clamped into its legal range (the
    contract asks a well-behaved model to stay inside; the actuator would clamp anyway)."""

    def __init__(self, net, lo, hi):
        super().__init__()
        self.net = net
        self.register_buffer("lo", torch.as_tensor(lo, dtype=torch.float32).view(1, -1))
        self.register_buffer("hi", torch.as_tensor(hi, dtype=torch.float32).view(1, -1))

    def forward(self, image):
        return torch.max(torch.min(self.net(image), self.hi), self.lo)
