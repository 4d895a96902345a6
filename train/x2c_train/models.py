"""X2CNet's mapping network: a torchvision backbone without its classifier, then the paper's
head Linear(F,256)-ReLU-Linear(256,256)-ReLU-Linear(256,30).

Backbones are built with `weights=None` (nothing is downloaded); `weights_file` loads a local
torchvision state dict into the backbone before its classifier is removed. Only long-standing
torchvision APIs are used (the `weights=` builder argument, torchvision >= 0.13), so the same
code runs on Debian's torch 1.13 and on a current CUDA PyTorch. The resnet10 family (the shipped
default's) also builds without torchvision (`_LocalResNet10`: a machine that has torch alone, as
the GPU machine's advertised packages are), with torchvision's module names, so a state dict
moves between the two.
"""

import os
import re

import torch
import torch.nn as nn


def torchvision_or_none():
    """torchvision, or None where it is not installed (or X2C_TRAIN_NO_TORCHVISION=1, which the
    tests and the GPU rehearsal use to run the fallback)."""
    if os.environ.get("X2C_TRAIN_NO_TORCHVISION") == "1":
        return None
    try:
        import torchvision
        return torchvision
    except ImportError:
        return None

#: The paper's backbones, then small ones that train on a CPU.
PAPER_BACKBONES = ("resnet18", "efficientnet_b0", "vgg16", "vit_b_16")
SMALL_BACKBONES = ("shufflenet_v2_x0_5", "shufflenet_v2_x1_0", "mobilenet_v3_small",
                   "mobilenet_v2", "mnasnet0_5", "regnet_x_400mf", "resnet10", "resnet34")
BACKBONES = PAPER_BACKBONES + SMALL_BACKBONES

#: The resnet10 family: `resnet10[_wW][_flatK]` - W channels in the first stage (64 default;
#: each later stage doubles it), and with `_flatK` only the first K stages, their last feature
#: map flattened instead of averaged (see `_resnet10`). E.g. resnet10_w48_flat3 (the default
#: model's).
RESNET10 = re.compile(r"^resnet10(?:_w(\d+))?(?:_flat([1-4]))?$")


class BackboneError(Exception):
    pass


def is_backbone(name):
    return name in BACKBONES or RESNET10.match(name) is not None


def unknown_backbone(name):
    """The one wording of the refusal, for the command line and for `backbone`."""
    return f"unknown backbone {name!r}; choose one of {', '.join(BACKBONES)} or resnet10_wW_flatK"


def _resnet10(width=64, stages=None):
    """torchvision's ResNet with one BasicBlock per stage (ResNet18 has two): the ResNet18
    design at about half its compute and 4.9 M parameters (ONNX ~20 MB instead of ~45 MB).

    `width` (first-stage channels, torchvision's 64 by default) trades capacity for steps: on
    this project's 2-core CPU a 30-minute budget is short of steps, and resnet10_w48_flat3 runs
    ~2.7x the images per second of resnet10, both in bf16 (BENCHMARKS.md, fourth round of
    pilots), for a 22 % lower MAE in the same time. `stages` (1-4) keeps only the first stages and
    flattens their last feature map instead of averaging it: the camera and the robot's face
    are fixed, so *where* an edge is (the eyelid's row, a lip corner's column) is the signal,
    and the head reads it per position; layer4's 2 x 2 map at 64 px adds compute that CPUs run
    poorly. Built from torchvision's own ResNet and BasicBlock (`_LocalResNet10` where
    torchvision is missing)."""
    tv = torchvision_or_none()
    if tv is None:
        m = _LocalResNet10(width)
    else:
        from torchvision.models.resnet import BasicBlock, ResNet
        m = ResNet(BasicBlock, [1, 1, 1, 1])
    if width != 64 and tv is not None:
        m.inplanes = width
        m.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        m.bn1 = nn.BatchNorm2d(width)
        m.layer1 = m._make_layer(BasicBlock, width, 1)
        m.layer2 = m._make_layer(BasicBlock, 2 * width, 1, stride=2)
        m.layer3 = m._make_layer(BasicBlock, 4 * width, 1, stride=2)
        m.layer4 = m._make_layer(BasicBlock, 8 * width, 1, stride=2)
    if stages is not None:
        for k in range(stages + 1, 5):
            setattr(m, f"layer{k}", nn.Identity())
        m.avgpool = nn.Identity()       # ResNet.forward flattens what is left: C x H x W
    return m


class _Block(nn.Module):
    """torchvision's BasicBlock: the same layers, names and forward."""

    def __init__(self, inplanes, planes, stride=1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False),
                                            nn.BatchNorm2d(planes))

    def forward(self, x):
        out = self.bn2(self.conv2(self.relu(self.bn1(self.conv1(x)))))
        return self.relu(out + (x if self.downsample is None else self.downsample(x)))


class _LocalResNet10(nn.Module):
    """torchvision's ResNet(BasicBlock, [1, 1, 1, 1]) at `width` first-stage channels, without
    torchvision: the same modules under the same names (a state dict loads strictly either way;
    tests/test_recipe.py checks it against torchvision's), the same forward and initialisation:
    at width 64 torchvision's (Kaiming normal, fan-out, for convolutions; BatchNorm at 1 and 0);
    at another width PyTorch's defaults, because `_resnet10` re-makes torchvision's layers at
    that width after ResNet's own initialisation ran (the shipped model was trained so)."""

    def __init__(self, width=64):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        w = [width, 2 * width, 4 * width, 8 * width]
        self.layer1 = nn.Sequential(_Block(width, w[0]))
        self.layer2 = nn.Sequential(_Block(w[0], w[1], 2))
        self.layer3 = nn.Sequential(_Block(w[1], w[2], 2))
        self.layer4 = nn.Sequential(_Block(w[2], w[3], 2))
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(w[3], 1000)
        for m in self.modules() if width == 64 else ():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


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
    r10 = RESNET10.match(name)
    if name not in BACKBONES and r10 is None:
        raise BackboneError(unknown_backbone(name))
    if r10 is not None:
        width = int(r10.group(1) or 64)
        if not 4 <= width <= 256:
            raise BackboneError(f"{name}: width {width} is outside 4..256")
        m = _resnet10(width, int(r10.group(2)) if r10.group(2) else None)
    else:
        torchvision = torchvision_or_none()
        if torchvision is None:
            raise BackboneError(f"{name} needs torchvision, which this Python lacks (the resnet10 "
                                "family builds without it)")
        builder = getattr(torchvision.models, name, None)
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
