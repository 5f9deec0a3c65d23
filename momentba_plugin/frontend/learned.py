"""The `learned` similarity: the shipped DescriptorNet, run once per image and pyramid level;
response = correlation of the reference descriptor with the descriptor map over each window.

Weights load from the package (`momentba_plugin/weights/descriptor_net.pt` + `.yaml`, via
importlib.resources, offline) or from a folder written by `momentba train descriptors`.
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import torch
import yaml

from momentba_plugin.errors import ConfigError
from momentba_plugin.frontend.correlation import correlate_windows, sample_descriptors
from momentba_plugin.frontend.network import STRIDE, DescriptorNet, NetworkConfig, bf16_is_fast
from momentba_plugin.frontend.pyramid import build_pyramid
from momentba_plugin.frontend.windows import PaddedMap

WEIGHTS_FILE = "descriptor_net.pt"
CONFIG_FILE = "descriptor_net.yaml"
#: weights shipped besides the default, by name (a subfolder of momentba_plugin/weights/):
#: "separable", the NetworkConfig.separable network (faster, a few valid tracks fewer;
#: docs/frontend-and-training.md "A faster network"); "handheld", the default network trained with
#: real handheld frames among its pairs (docs/frontend-and-training.md "Trained with real frames")
PACKAGED_WEIGHTS = ("separable", "handheld")


def load_network(weights_dir=None):
    """(DescriptorNet in eval mode, its YAML metadata dict) from `weights_dir` (a folder written by
    `momentba train descriptors`, or a name in PACKAGED_WEIGHTS) or, with None, the shipped default."""
    if weights_dir is None:
        root = resources.files("momentba_plugin.weights")
    elif str(weights_dir) in PACKAGED_WEIGHTS:
        root = resources.files("momentba_plugin.weights") / str(weights_dir)
    else:
        root = Path(weights_dir)
    weights, config = root / WEIGHTS_FILE, root / CONFIG_FILE
    if not (weights.is_file() and config.is_file()):
        raise ConfigError(f"learned tracker: weights not found ({weights}, {config}); "
                          f"train them with `momentba train descriptors --out DIR` and pass weights=DIR")
    with config.open("r") as f:
        meta = yaml.safe_load(f)
    try:
        net = DescriptorNet(NetworkConfig(**meta["network"]))
        with weights.open("rb") as f:
            net.load_state_dict(torch.load(f, map_location="cpu", weights_only=True))
    except (KeyError, TypeError, RuntimeError) as exc:
        raise ConfigError(f"{config} / {weights}: do not describe a DescriptorNet ({exc})") from exc
    return net.eval(), meta


@dataclass
class LearnedLevel:
    """One pyramid level of a prepared image: descriptor rows (h*w, D) unit length, map and image shape."""

    desc: np.ndarray
    map_shape: tuple
    image_shape: tuple
    score: np.ndarray  #: (h, w) sigmoid keypoint score (computed on level 0 only; others empty)
    padded: PaddedMap = None  #: the descriptors as an (h, w, D) map to cut windows from

    def __post_init__(self):
        if self.padded is None:
            self.padded = PaddedMap(self.desc.reshape(tuple(self.map_shape) + (-1,)), "edge")


class LearnedSimilarity:
    """Backend of SimilarityTracker(kind="learned")."""

    name = "learned"
    default_min_score = 0.5  #: minimum descriptor cosine at the peak

    def __init__(self, weights=None, bf16: bool | None = None):
        net, self.meta = load_network(weights)
        self.net = net.to(memory_format=torch.channels_last)  # what DescriptorNet.infer runs fastest with
        self.default_tau = float(self.meta["tau"])
        #: bfloat16 convolutions in DescriptorNet.infer (None: where the CPU runs them faster, `bf16_is_fast`)
        self.bf16 = bf16_is_fast() if bf16 is None else bool(bf16)

    def prepare(self, grey, levels: int):
        out = []
        for i, img in enumerate(build_pyramid(grey, levels)):
            logits, desc = self.net.infer(img, bf16=self.bf16)
            s = torch.sigmoid(torch.from_numpy(logits)).numpy() if i == 0 else np.zeros((0, 0), np.float32)
            out.append(LearnedLevel(desc, tuple(logits.shape), img.shape, s))
        return out

    def num_levels(self, prepared) -> int:
        return len(prepared)

    def responses(self, ref, cur, level, ref_points, centres, radius):
        r, c = ref[level], cur[level]
        ref_desc = sample_descriptors(r.desc, ref_points, STRIDE, r.map_shape).astype(np.float32)
        resp, valid = correlate_windows(c.padded, ref_desc, centres, radius, STRIDE, c.image_shape)
        return torch.from_numpy(np.ascontiguousarray(resp, dtype=np.float32)), torch.from_numpy(valid)

    def detection_score(self, prepared, texture):
        """(score map at 1/2 resolution, stride 2): the score head's reliability (sigmoid) times the
        Shi-Tomasi `texture` at the same cells, i.e. corners the network expects to match well. (The
        score head alone also ranks long edges high, which track well along one axis only.)"""
        score = prepared[0].score
        t = texture[::STRIDE, ::STRIDE][: score.shape[0], : score.shape[1]]
        return score[: t.shape[0], : t.shape[1]] * t, STRIDE
