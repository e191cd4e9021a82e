"""Converts torchvision's ImageNet DenseNet161 checkpoint into a backbone weights file.

    python -m banet_tf.weights.convert_torchvision densenet161-8d451a50.pth \\
        --out weights/densenet161_imagenet.weights.h5

`keras.applications` has no DenseNet161, so the paper's ImageNet-pretrained
backbone comes from torchvision's checkpoint (`torchvision.models.densenet161(
weights="IMAGENET1K_V1")` downloads it to `~/.cache/torch/hub/checkpoints/`).
The result loads with `build_banet(..., backbone_weights=PATH)` or
`training/fit.py --backbone-weights PATH`, at any input size.

The mapping, for every layer of `banet_tf.models.densenet`, whose names are
torchvision's `features.*` keys with dots turned into underscores:
- conv kernels go from torch's OIHW to Keras' HWIO;
- BN weight, bias, running mean and running variance become gamma, beta,
  moving mean and moving variance; the epsilon stays torchvision's 1e-5;
- `num_batches_tracked` and the ImageNet classifier are dropped.

Both key spellings torchvision has used are read: the current one
(`denselayer1.norm1.weight`) and the one of the published checkpoint file
(`denselayer1.norm.1.weight`). A checkpoint with a missing, unexpected or
misshapen tensor is refused, naming the first mismatch.

Only this module imports torch (`pip install banet-tf[torch]`).

torch is imported where a checkpoint is read, and Keras where the backbone is built, so that `--help`, argument
errors and a missing torch are reported at once.
"""

from __future__ import annotations

import argparse
import os
import re
import sys

import numpy as np

from banet_tf import fileio
from banet_tf.errors import BanetError, MissingFileError, run

# The published checkpoint spells `denselayer1.norm1` as `denselayer1.norm.1`.
_OLD_DENSE_LAYER_KEY = re.compile(
    r"^(.*denselayer\d+\.(?:norm|relu|conv))\.([12])\.(weight|bias|running_mean|running_var)$")
_BN_FIELDS = (("gamma", "weight"), ("beta", "bias"), ("moving_mean", "running_mean"),
              ("moving_variance", "running_var"))
# Tensors of the checkpoint that the backbone has no place for, by design.
_DROPPED = re.compile(r"^(classifier\.(weight|bias)|.*\.num_batches_tracked)$")


class CheckpointMismatchError(BanetError, ValueError):
    """The checkpoint's tensors do not match torchvision's DenseNet161."""


def canonical_keys(state_dict: dict) -> dict:
    """The state dict with the published checkpoint's `norm.1` keys renamed to `norm1`."""
    out = {}
    for key, value in state_dict.items():
        new_key = _OLD_DENSE_LAYER_KEY.sub(r"\1\2.\3", key)
        if new_key in out:
            raise CheckpointMismatchError(f"checkpoint has both spellings of {new_key!r}")
        out[new_key] = value
    return out


def torch_prefix(layer_name: str) -> str:
    """`denseblock1_denselayer1_norm1` -> `features.denseblock1.denselayer1.norm1`."""
    return "features." + layer_name.replace("_", ".")


def backbone_assignments(backbone, state_dict: dict) -> list[tuple[object, np.ndarray, str]]:
    """Pairs every variable of a DenseNet161 backbone with its checkpoint tensor.

    Args:
        backbone: `build_backbone("densenet161", ...)`.
        state_dict: torchvision's keys (either spelling) to numpy arrays.

    Returns:
        `(keras_variable, value_in_keras_layout, torch_key)` for every variable.

    Raises:
        CheckpointMismatchError: naming the first missing, misshapen or
            unexpected tensor.
    """
    import keras

    arrays = canonical_keys(state_dict)
    assignments = []
    used = set()

    def take(key, variable, transform=None):
        if key not in arrays:
            raise CheckpointMismatchError(
                f"checkpoint has no tensor {key!r} (needed for Keras layer variable {variable.path!r}); "
                "expected torchvision's DenseNet161 state_dict"
            )
        value = np.asarray(arrays[key])
        if transform is not None:
            value = transform(value)
        if tuple(value.shape) != tuple(variable.shape):
            raise CheckpointMismatchError(
                f"checkpoint tensor {key!r} has shape {tuple(np.asarray(arrays[key]).shape)}, which does not fit "
                f"Keras variable {variable.path!r} of shape {tuple(variable.shape)}"
                + (" (after OIHW -> HWIO)" if transform is not None else "")
            )
        used.add(key)
        assignments.append((variable, value.astype(np.float32), key))

    for layer in backbone.layers:
        prefix = torch_prefix(layer.name)
        if isinstance(layer, keras.layers.Conv2D):
            if layer.use_bias:
                raise CheckpointMismatchError(f"layer {layer.name!r} has a bias, which DenseNet161 convs do not")
            take(f"{prefix}.weight", layer.kernel, lambda w: np.transpose(w, (2, 3, 1, 0)))
        elif isinstance(layer, keras.layers.BatchNormalization):
            for attribute, field in _BN_FIELDS:
                take(f"{prefix}.{field}", getattr(layer, attribute))
        elif layer.weights:
            raise CheckpointMismatchError(f"no torchvision counterpart for Keras layer {layer.name!r}")

    unexpected = [k for k in arrays if k not in used and not _DROPPED.match(k)]
    if unexpected:
        raise CheckpointMismatchError(
            f"checkpoint tensor {unexpected[0]!r} has no place in DenseNet161 "
            f"({len(unexpected)} unexpected tensor(s)); is this torchvision's densenet161?"
        )
    return assignments


def read_state_dict(path: str) -> dict[str, np.ndarray]:
    """Reads a torch checkpoint (a `state_dict`, or a dict holding one under "state_dict") as numpy arrays."""
    if not os.path.isfile(path):
        raise MissingFileError(f"checkpoint not found: {path!r}")
    try:
        import torch
    except ImportError as error:
        raise ImportError(
            "Converting a torchvision checkpoint needs PyTorch: pip install 'banet-tf[torch]' "
            "(or pip install torch). Nothing else in banet-tf uses it."
        ) from error
    try:
        # weights_only: tensors and containers only; no code in the file runs.
        loaded = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:
        raise CheckpointMismatchError(f"{path}: not a readable torch checkpoint ({error})") from error
    if isinstance(loaded, dict) and isinstance(loaded.get("state_dict"), dict):
        loaded = loaded["state_dict"]
    if not isinstance(loaded, dict) or not loaded:
        raise CheckpointMismatchError(f"{path}: expected a state_dict (a mapping of names to tensors), "
                                      f"got {type(loaded).__name__}")
    out = {}
    for key, value in loaded.items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointMismatchError(f"{path}: entry {key!r} is a {type(value).__name__}, not a tensor")
        out[key] = value.detach().cpu().numpy()
    return out


def convert(checkpoint: str, out: str, log=print) -> str:
    """Converts `checkpoint` into the Keras weights file `out` (written atomically).

    Returns:
        `out`.
    """
    if not out.endswith(".weights.h5"):
        raise ValueError(f"--out must end in '.weights.h5' (a Keras 3 weights file). Received: {out!r}")
    state_dict = read_state_dict(checkpoint)
    from banet_tf.models.backbones import build_backbone

    # The backbone's variables do not depend on the input size.
    backbone = build_backbone("densenet161", (224, 224))
    assignments = backbone_assignments(backbone, state_dict)
    for variable, value, _ in assignments:
        variable.assign(value)
    with fileio.atomic_path(out) as tmp:
        backbone.save_weights(tmp)
    # Renaming leaves the dropped keys as they are.
    dropped = sum(1 for key in state_dict if _DROPPED.match(key))
    log(f"converted {len(assignments)} tensors of {checkpoint} into {out} "
        f"({sum(v.size for _, v, _ in assignments):,} values; dropped {dropped}: the classifier and "
        "the BN batch counters)")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m banet_tf.weights.convert_torchvision",
        description="Convert torchvision's DenseNet161 ImageNet checkpoint (a state_dict .pth) into a Keras "
        "backbone weights file for build_banet(backbone_weights=...) and training/fit.py --backbone-weights.",
    )
    parser.add_argument("checkpoint", help="torchvision DenseNet161 checkpoint, e.g. densenet161-8d451a50.pth")
    parser.add_argument("--out", required=True, help="output Keras weights file, ending in .weights.h5")
    args = parser.parse_args(argv)
    try:
        convert(args.checkpoint, args.out)
    except (FileNotFoundError, ImportError, CheckpointMismatchError, ValueError) as error:
        print(f"convert_torchvision: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
