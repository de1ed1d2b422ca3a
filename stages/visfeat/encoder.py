"""The image encoder of the HyperDCM-VisFeat ablation: EfficientNet-B0 features.

Architecture: EfficientNet-B0 from the ``efficientnet-pytorch`` package (pure
PyTorch, the implementation NoMaD's observation encoder uses), its
``extract_features`` output (1280 channels after the head convolution)
averaged over space -> a 1280-d vector per image.

Normalisation. NoMaD replaces every BatchNorm of its EfficientNet by
GroupNorm (channels/16 groups); ``norm = "group"`` (default) does the same.
Per-image normalisation keeps activations at unit scale whatever the
weights, which a randomly initialised BatchNorm network does not (its
features shrink to ~1e-5 or blow up, image by image). ``norm = "batch"``
keeps the original BatchNorm layers for an ImageNet checkpoint.

Weights. No weights can be downloaded on this project's machines, so by
default the network has fixed *random* weights: He-normal convolutions and
linear layers drawn from a local generator seeded by config (parameter names
in sorted order), norm affine = identity. Random conv features keep colour
and layout statistics but are no substitute for learned ones. For the
paper's setting put real weights on disk and set ``weights_path`` and
``weights_sha256``: with ``norm = "batch"`` an efficientnet-pytorch
EfficientNet-B0 state dict (e.g. the ImageNet checkpoint
``efficientnet-b0-355c32eb.pth`` that ``EfficientNet.from_pretrained``
fetches, copied from a machine with internet); with ``norm = "group"`` a
GroupNorm EfficientNet-B0 such as NoMaD's trained observation encoder
(``weights_prefix`` strips the key prefix, e.g. "vision_encoder.obs_encoder.").

A fixed seeded Gaussian matrix (entries N(0, 1/dim), Johnson-Lindenstrauss:
lengths and distances kept in expectation) maps 1280 -> ``dim`` (128 by
default, the scene-graph embedding's size), so the ablation differs from
HyperDCM-Hyp only in where the vector comes from.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipeline.errors import ConfigError
from pipeline.filehash import sha256_file

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)
FEATURE_DIM = 1280  # EfficientNet-B0 head channels




def batchnorm_to_groupnorm_(module: nn.Module) -> None:
    """Every BatchNorm2d(C) -> GroupNorm(C // 16, C), as NoMaD does."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, nn.GroupNorm(max(child.num_features // 16, 1), child.num_features, eps=child.eps))
        else:
            batchnorm_to_groupnorm_(child)


def seeded_init_(model: nn.Module, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in sorted(model.named_parameters(), key=lambda kv: kv[0]):
            if p.dim() >= 2:
                p.normal_(0.0, math.sqrt(2.0 / p[0].numel()), generator=g)  # He: fan_in = in/groups * kh * kw
            elif name.endswith("weight"):
                p.fill_(1.0)
            else:
                p.zero_()


class VisualEncoder:
    def __init__(
        self,
        input_size: int = 96,
        seed: int = 0,
        dim: int | None = 128,
        norm: str = "group",
        weights_path: str | None = None,
        weights_sha256: str | None = None,
        weights_prefix: str = "",
    ) -> None:
        from efficientnet_pytorch import EfficientNet

        self.input_size = input_size
        self.model = EfficientNet.from_name("efficientnet-b0", image_size=input_size)
        if norm == "group":
            batchnorm_to_groupnorm_(self.model)
        if weights_path:
            self._load(Path(weights_path).expanduser(), weights_sha256, weights_prefix)
        else:
            seeded_init_(self.model, seed)
        self.model = self.model.to(memory_format=torch.channels_last).eval()
        self.out_dim = FEATURE_DIM if dim is None else dim
        self.proj: torch.Tensor | None = None
        if dim is not None:
            g = torch.Generator().manual_seed(seed + 1)
            self.proj = torch.randn(FEATURE_DIM, dim, generator=g) / math.sqrt(dim)

    def _load(self, path: Path, sha256: str | None, prefix: str) -> None:
        if not path.is_file():
            raise ConfigError(f"stages.visfeat.weights_path: {path} does not exist")
        digest = sha256_file(path)
        if digest != sha256:
            raise ConfigError(f"stages.visfeat.weights_sha256 does not match {path} (its sha256 is {digest})")
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
            state = state["state_dict"]
        if prefix:
            state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        missing, unexpected = self.model.load_state_dict(state, strict=False)
        missing = [k for k in missing if not k.startswith("_fc.")]
        unexpected = [k for k in unexpected if not k.startswith("_fc.")]
        if missing or unexpected:
            raise ConfigError(
                f"stages.visfeat.weights_path: {path} is not an EfficientNet-B0 state dict for this norm setting "
                f"(missing {missing[:3]}, unexpected {unexpected[:3]}); check `norm` and `weights_prefix`"
            )

    def preprocess(self, jpegs: list[bytes]) -> torch.Tensor:
        """JPEG bytes -> (B, 3, S, S) float32, RGB, [0,1] then ImageNet mean/std."""
        import cv2

        s = self.input_size
        out = np.empty((len(jpegs), s, s, 3), dtype=np.float32)
        for i, b in enumerate(jpegs):
            img = cv2.imdecode(np.frombuffer(b, dtype=np.uint8), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"image {i} of the batch is not a decodable JPEG")
            if img.shape[0] != s or img.shape[1] != s:
                img = cv2.resize(img, (s, s), interpolation=cv2.INTER_AREA)
            out[i] = img[:, :, ::-1]
        out = (out / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
        return torch.from_numpy(out).permute(0, 3, 1, 2)  # NHWC memory = channels_last

    def encode(self, jpegs: list[bytes]) -> np.ndarray:
        """(B, out_dim) float32 features of the images."""
        if not jpegs:
            return np.zeros((0, self.out_dim), dtype=np.float32)
        x = self.preprocess(jpegs)
        with one_torch_thread(), torch.inference_mode():
            f = self.model.extract_features(x).mean(dim=(2, 3))
            if self.proj is not None:
                f = f @ self.proj
        return f.numpy().astype(np.float32, copy=False)


@contextmanager
def one_torch_thread() -> Iterator[None]:
    """Run on one intra-op thread. How torch and BLAS split a reduction over
    threads changes the float rounding, so with the default (one thread per
    core) the features' bytes would follow the machine and the executor (a Ray
    actor gets one thread per reserved CPU). Parallelism comes from running
    several batches at once instead (actors)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
