"""torchvision ResNet18 weights -> the actjax trunk: the one part of convert that training uses.

Training's `model.backbone_weights` points at a torchvision resnet18 state_dict (.safetensors,
.npz, or .pth with torch installed); `load_backbone_weights` puts it into a model's pure dict.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
from safetensors.numpy import save_file

from actjax.convert.errors import ConversionError
from actjax.convert.params import check_fits, flatten, path_of, unflatten
from actjax.convert.tensors import read_tensors, strip_prefix

_RESNET18_BLOCKS = 2  # BasicBlocks per stage; resnet34/50 have more (and 50 has bottlenecks)


def torchvision_to_trunk(sd: Mapping[str, np.ndarray]) -> dict[tuple, np.ndarray]:
    """torchvision resnet18 state_dict names -> actjax ResNet18 paths, arrays in Flax layout.

    `fc.*` (the classifier) and `num_batches_tracked` are dropped; BatchNorm buffers keep their
    names (the trunk stores them as frozen constants).
    """
    out = {}
    for name, value in sd.items():
        if name.startswith("fc.") or name.endswith("num_batches_tracked"):
            continue
        m = re.fullmatch(r"layer(\d)\.(\d+)\..*", name)
        if m and int(m.group(2)) >= _RESNET18_BLOCKS:
            raise ConversionError(
                f"backbone tensor {name!r}: block {m.group(2)} of layer{m.group(1)} does not exist "
                "in ResNet18; only torchvision resnet18 weights are supported (not resnet34/50)"
            )
        path = path_of(name)
        value = np.asarray(value, np.float32)
        if path[-1] == "weight" and value.ndim == 4:
            out[(*path[:-1], "kernel")] = value.transpose(2, 3, 1, 0)  # OIHW -> HWIO
        else:
            out[path] = value
    return out


def _find_backbone(flat: Mapping[tuple, Any]) -> tuple:
    """The path prefix of the trunk: the shortest prefix containing 'backbone' with a conv1."""
    prefixes = {
        p[: i + 1]
        for p in flat
        for i, k in enumerate(p)
        if isinstance(k, str) and "backbone" in k and p[i + 1 : i + 3] == ("conv1", "kernel")
    }
    if not prefixes:
        raise ConversionError(
            "these params have no ResNet18 trunk (no '...backbone.../conv1/kernel'); the model "
            "config has no cameras, so there is nothing to load backbone weights into"
        )
    return min(prefixes, key=len)


def load_backbone_weights(params: Mapping, path: str | Path) -> dict:
    """Return `params` (a pure dict) with the trunk replaced by torchvision ResNet18 weights.

    `path` is a torchvision resnet18 state_dict as .safetensors or .pth (e.g. IMAGENET1K_V1,
    saved with `torch.save(resnet18(weights=...).state_dict(), "resnet18.pth")`). Requires
    `backbone_norm="frozen_bn"`: the weights come with BatchNorm statistics.
    """
    sd = strip_prefix(read_tensors(path), ("module.", "model.backbone.", "backbone.", "body."))
    flat = flatten(params)
    prefix = _find_backbone(flat)
    trunk = {p[len(prefix) :]: v for p, v in flat.items() if p[: len(prefix)] == prefix}
    if any(p[-1] == "scale" for p in trunk):
        raise ConversionError(
            "the trunk uses GroupNorm (model.backbone_norm='group_norm'); pretrained torchvision "
            "weights need their BatchNorm statistics: set model.backbone_norm='frozen_bn' "
            "(--model.backbone-norm frozen_bn)"
        )
    converted = torchvision_to_trunk(sd)
    check_fits(converted, trunk, f"backbone weights {path}")
    new = dict(flat)
    for p, v in converted.items():
        new[(*prefix, *p)] = jnp.asarray(v, dtype=jnp.float32)
    return unflatten(new)


def save_backbone(src: str | Path, out: str | Path) -> int:
    """Write torchvision resnet18 weights from `src` (e.g. a .pth) to `out` as safetensors, which
    training reads without torch. Checks it is a resnet18 first; returns the tensor count."""
    sd = {k: v for k, v in read_tensors(src).items() if not k.endswith("num_batches_tracked")}
    torchvision_to_trunk(sd)  # refuses anything but a resnet18
    save_file(sd, str(out))
    return len(sd)
