"""The attention D2S modules' output BNs folded into the layers before them, for export.

Each attention D2S module ends in `ReLU(BN(local + context))` (Fig. 2, one
module per stage, run five at a time, `banet_tf.models.head.d2s_maps`).
Under LiteRT the BN is a MUL and an ADD over the five full-resolution maps,
for each role. With the BN's inference map `x * s + o` (one `s` and `o` per
map),

    s * (local + context) + o = (s * local) + (s * context + o),

and both terms come from layers that can take their share for free:

- `s * local`: map i is stage i's 1x1 convolution and depth-to-space, so its
  kernel scaled by `s_i` (a constant after export);
- `s * context + o`, the global context `upsample(ReLU(FC(pool(local))))`:
  the pooling divides its cells by `s` (it now pools `s * local`), and
  the cells take `* s + o` before the upsampling, whose weights sum to one;
  on 5 x (H/32) x (W/32) cells, a few hundred values;
- BANet-Local's context, one 9x9 convolution per map: linear, so only its
  biases change, to `s * b + o`.

The module is then `ReLU(local' + context')`: the map addition with the ReLU
fused, and two full-resolution ops fewer per role. Every layer reads `s`
and `o` from the BN's variables on each call (`OutputBatchNormFold`), so
the folded model computes the same function as the unfolded one wherever
the BN computes its inference map (inference, and training with the BN
frozen); where it normalises with the batch's statistics the folds step
aside (tests/test_fold.py). The feature modules have no output BN.
"""

from __future__ import annotations

from banet_tf.layers import (
    BlockConvolution,
    ContextPooling,
    ContextUpsampling,
    MapBatchNormalization,
    MapwiseConvolution,
    OutputBatchNormFold,
)
from banet_tf.models import names

OUTPUT_BN_SUFFIX = names.OUTPUT_BN_SUFFIX


def fold_output_batchnorms(model) -> dict:
    """Folds each attention D2S module's output BN of `model` into the layers before it (see the module).

    A module is left as it is, with the reason, where a layer the fold
    needs is not of the project's kind (a model built from stock layers,
    `banet_tf.models.head.stock_layers`).

    Returns:
        `{"folded": [BN names], "kept": {BN name: reason}}`.
    """
    layers = {layer.name: layer for layer in model.layers}
    report: dict = {"folded": [], "kept": {}}
    for bn in [layer for layer in model.layers if isinstance(layer, MapBatchNormalization)]:
        if not bn.name.endswith(OUTPUT_BN_SUFFIX) or bn.folded:
            continue
        module = bn.name[:-len(OUTPUT_BN_SUFFIX)]
        convolutions = [f"{module}_{i}_conv" for i in range(1, int(bn.moving_mean.shape[-1]) + 1)]
        needed = {name: BlockConvolution for name in convolutions}
        if f"{module}_context_conv" in layers:  # BANet-Local's context
            needed[f"{module}_context_conv"] = MapwiseConvolution
        else:
            needed.update({f"{module}_context_pool": ContextPooling, f"{module}_context_upsample": ContextUpsampling})
        missing = [name for name, kind in needed.items() if not isinstance(layers.get(name), kind)]
        if missing:
            report["kept"][bn.name] = f"not the project's layers: {', '.join(missing)}"
            continue
        for name in needed:
            index = convolutions.index(name) if name in convolutions else None
            layers[name].output_bn_fold = OutputBatchNormFold(bn, map_index=index)
        bn.folded = True
        report["folded"].append(bn.name)
    return report


def describe(report: dict) -> str:
    """One line: the BNs folded and those kept."""
    parts = [f"folded {', '.join(report['folded'])}" if report["folded"] else "none folded"]
    parts += [f"kept {name} ({reason})" for name, reason in report["kept"].items()]
    return "; ".join(parts)
