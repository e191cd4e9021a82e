"""The LiteRT forms of the head's small convolutions that run fastest on the exporting machine.

Three of the head's computations have several exact forms, and which is
faster depends on the CPU:

- the attention fusion G of Eq. 2 (a 3x3 convolution of 10 -> 5 maps at full
  resolution, `banet_tf.layers.BlockConvolution`): plain, or on blocks of
  1 x 2 or 1 x 4 pixels;
- the D2S modules' 1x1 convolutions of the finest stages, which have few
  outputs (4 at stage 1, 16 at stage 2): plain, or on blocks of 1 x 4 or
  1 x 8 pixels (`BlockConvolution` too);
- the attention's 9x9 convolutions of Eq. 1 and BANet-Local's context
  (`banet_tf.layers.DirectionalAttention`, `MapwiseConvolution`): on blocks
  of 2 x 4 or of 4 x 4 pixels; where each output sees few maps
  (BANet-Markov, the local context), as one grouped convolution or as
  dense ones with zeros between the maps; and where two convolutions
  execute fewer MACs than one (the forward and backward attention), as
  those two or as one.

Where int8 has dot-product instructions (AVX-512 VNNI, AVX-VNNI, Arm's
dotprod) the wider blocks fill the GEMM kernels and run faster, and grouped
int8 convolutions run slower than dense ones with twice their MACs; on AVX2
without VNNI the narrower and grouped forms measured faster in int8, while
float32 there ran the attention faster as one dense convolution and
BANet-Markov's without the grouped one (benchmarks/README.md). Which form
is fastest differs between the precisions as well as between CPUs, so the
export times each form of the model's own layers under LiteRT at the
model's size, once in int8 (for the int8 and dynamic-range files) and once
in float32 (for the float32 and float16 files, `PRECISIONS`), one
invocation of each form in turn, and keeps the faster of each;
`export.json` records the timings and the forms kept (`forms`). A form
changes how a layer computes, not what (tests/test_blocks.py).

Timings move by a few percent, and forms often lie within that of each
other, so two timed exports of one model can keep different forms and
write different bytes. `--head-forms fixed` (the default for a run trained
with `--deterministic`) times nothing: it takes `FIXED_FORMS` for the CPU's
kind, with int8 dot products or without.

The float32 and float16 files are the ones a GPU runs, so their choice is
among the forms a GPU delegate takes whole (`gpu_runs`): the attention's
grouped and split forms stack the maps' planes into 6-D blocks, which
LiteRT's GPU delegate leaves to the CPU (measured on WebGPU,
`banet_tf.runtime.browser`). Every form is still timed, and the report
says what the GPU forms cost on this CPU against the fastest of all.
"""

from __future__ import annotations

import re
import warnings

import numpy as np
import tensorflow as tf

from banet_tf.deploy.conversion import converted, make_converter
from banet_tf.errors import ConfigError
from banet_tf.fast.blocks import attention_parts, conv_same_on_blocks, directional_attention, windowed
from banet_tf.fast.planes import from_planes, to_planes
from banet_tf.layers import BlockConvolution, DirectionalAttention
from banet_tf.models import names
from banet_tf.quiet import native_output
from banet_tf.runtime.litert import cpu_description, interleaved_times_ms, interpreter_of

FUSION_LAYER = names.FUSION_LOGITS
# name -> the layers' attributes; a (1, 1) block is the plain convolution.
FUSION_FORMS = {"1x4 blocks": {"block": (1, 4)}, "1x2 blocks": {"block": (1, 2)}, "plain": {"block": (1, 1)}}
ATTENTION_FORMS = {
    "2x4 blocks": {"block": (2, 4), "grouped": True, "split": True},
    "4x4 blocks": {"block": (4, 4), "grouped": True, "split": True},
    "2x4 blocks, no grouped convolutions": {"block": (2, 4), "grouped": False, "split": True},
    "4x4 blocks, no grouped convolutions": {"block": (4, 4), "grouped": False, "split": True},
    "2x4 blocks, one convolution": {"block": (2, 4), "grouped": False, "split": False},
    "4x4 blocks, one convolution": {"block": (4, 4), "grouped": False, "split": False},
}
# The D2S modules' stage 1x1 convolutions with at most this many outputs (stride^2: 4 at stage 1, 16 at
# stage 2) are timed on blocks too; wider ones keep the GEMM kernels busy as they are.
STAGE_CONV_FORMS = {"plain": {"block": (1, 1)}, "1x4 blocks": {"block": (1, 4)}, "1x8 blocks": {"block": (1, 8)}}
STAGE_CONV_MAX_FILTERS = 16
TIMED_RUNS = 100  # interleaved rounds of one invocation of each form
# The precision each form choice is timed in, and the export formats that take its choice: float16
# weights run float32 kernels under XNNPACK; dynamic-range weights are int8.
PRECISIONS = {"int8": ("int8", "dynamic"), "float32": ("float32", "float16")}
# The precisions whose files must run whole on a GPU: their forms are chosen among `gpu_runs` ones.
GPU_PRECISIONS = ("float32",)
HEAD_FORMS = ("timed", "fixed")
# `--head-forms fixed`: {int8 dot products: {precision: {group: form}}}, the forms timed fastest on AMD EPYC Zen 3
# (no VNNI) and Zen 5 (VNNI) (benchmarks/README.md); a group not named here ("stage i 1x1 convs") is plain.
FIXED_FORMS = {
    True: {"int8": {"fusion": "1x2 blocks", "attention": "4x4 blocks"},
           "float32": {"fusion": "1x2 blocks", "attention": "4x4 blocks, one convolution"}},
    False: {"int8": {"fusion": "plain", "attention": "2x4 blocks"},
            "float32": {"fusion": "plain", "attention": "2x4 blocks, one convolution"}},
}


def gpu_runs(form: dict) -> bool:
    """Whether LiteRT's GPU delegate runs a form whole: the attention's grouped and split forms reshape and
    transpose 6-D tensors (`planes_to_blocks`; "bad input dims size: 6"), the other forms stay within 4-D."""
    return not form.get("grouped", False) and not form.get("split", False)


def _interpreter(input_shapes, compute, threads: int, precision: str):
    """A LiteRT interpreter of `compute(*inputs)` (its weights are constants) on inputs of these shapes.

    `precision` "int8": weights and maps int8, int8 in and out; "float32": float32 throughout.
    """
    rng = np.random.default_rng(0)
    module = tf.Module()
    module.compute = tf.function(compute, autograph=False)
    function = module.compute.get_concrete_function(*(tf.TensorSpec((1, *s), tf.float32) for s in input_shapes))
    def inputs():  # two random calibration inputs (the forms' timing needs ranges, not real maps)
        return ([rng.normal(size=(1, *s)).astype(np.float32) for s in input_shapes] for _ in range(2))

    converter = make_converter((function, module), "int8_only" if precision == "int8" else "float32", inputs)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Statistics for quantized inputs")
        content = converted(converter)
    interpreter = interpreter_of(threads, model_content=content)
    with native_output():  # the XNNPACK delegate's start-up line, on the first invoke
        interpreter.allocate_tensors()
        interpreter.invoke()
    return interpreter


def _time_forms(input_shapes, compute, forms: dict, threads: int, runs: int, precision: str) -> dict[str, float]:
    """The median latency in ms, in `precision`, of `compute(form)` for each of `forms`, timed in turn.

    One invocation of each form per round (`interleaved_times_ms`), so that
    a busy neighbour slows all of them alike and does not pick the form.
    """
    interpreters = [_interpreter(input_shapes, compute(form), threads, precision) for form in forms.values()]
    times = interleaved_times_ms([interpreter.invoke for interpreter in interpreters], runs, warmup=5)
    return {name: float(np.median(t)) for name, t in zip(forms, times, strict=True)}


def _constants(shapes, seed=0):
    rng = np.random.default_rng(seed)
    return [tf.constant(rng.normal(size=shape).astype(np.float32)) for shape in shapes]


def _convolution_timing(layers):
    """`(input shapes, compute(form))` of `BlockConvolution` layers with constant weights of their shapes."""
    shapes = [tuple(int(d) for d in layer.input.shape[1:]) for layer in layers]
    weights = [_constants([tuple(layer.kernel.shape), (layer.filters,)]) for layer in layers]
    return shapes, lambda form: lambda *xs: [conv_same_on_blocks(x, k, b, form["block"])
                                            for x, (k, b) in zip(xs, weights, strict=True)]


def _attention_timing(layers):
    """`(input shapes, compute(form))` of the attention layers' convolutions with constant weights of their shapes,
    on the maps' planes in and out as in the model, where the converter cancels the transposes each form begins
    or ends with (`banet_tf.fast.planes`)."""
    maps = [tuple(int(d) for d in layer.input.shape[1:]) for layer in layers]
    weights = [(_constants([tuple(k.shape) for k in layer.kernels]), _constants([(1,)] * len(layer.biases)))
               for layer in layers]
    return [(n, h * w) for h, w, n in maps], lambda form: lambda *planes: [
        to_planes(directional_attention(from_planes(x, h, w), kernels, biases, layer.ranges, block=form["block"],
                                        grouped=form["grouped"], split=form["split"]))
        for x, (h, w, _), layer, (kernels, biases) in zip(planes, maps, layers, weights, strict=True)]


def _set(layers, form: dict) -> None:
    for layer in layers:
        for attribute, value in form.items():
            setattr(layer, attribute, value)


def _choose(layers, forms, timing, threads, runs, precision, gpu: bool) -> dict | None:
    """Times `layers` in each of `forms` (`_time_forms`), sets the fastest on them (of `gpu_runs` ones if `gpu`)."""
    if not layers:
        return None
    shapes, compute = timing(layers)
    medians = {name: round(ms, 3)
               for name, ms in _time_forms(shapes, compute, forms, threads, runs, precision).items()}
    report = {"kept": min(medians, key=medians.get), f"{precision}_ms": medians,
              "layers": [layer.name for layer in layers], "threads": threads}
    if gpu:
        report["kept"], report["gpu"] = _gpu_choice(medians, forms)
    _set(layers, forms[report["kept"]])
    return report


def _fixed_form(what: str, forms: dict, precision: str, gpu: bool, dot_product: bool) -> str:
    """`FIXED_FORMS`' form of group `what` among `forms`; with `gpu`, the precision's, float32's or the first
    of `forms` that a GPU runs whole."""
    named = [FIXED_FORMS[dot_product][p].get(what, "plain") for p in (precision, "float32")]
    allowed = [name for name in forms if not gpu or gpu_runs(forms[name])] or list(forms)
    return next((name for name in named if name in allowed), allowed[0])


def _fix(what, layers, forms, precision, gpu: bool, dot_product: bool) -> dict | None:
    """Sets on `layers` the form `FIXED_FORMS` names for this kind of CPU, untimed."""
    if not layers:
        return None
    kept = _fixed_form(what, forms, precision, gpu, dot_product)
    _set(layers, forms[kept])
    return {"kept": kept, "fixed": {"int8_dot_product": dot_product, "forms": list(forms)},
            "layers": [layer.name for layer in layers]}


def _gpu_choice(timings: dict[str, float], forms: dict) -> tuple[str, dict]:
    """The fastest of `timings`' forms that a GPU runs whole, and what it costs on this CPU against the fastest."""
    fastest = min(timings, key=timings.get)
    kept = min((name for name in timings if gpu_runs(forms[name])), key=timings.get)
    return kept, {"fastest": fastest, "cost": round(timings[kept] / timings[fastest], 4)}


def _groups(model) -> dict:
    """`{what: (layers, forms, timing)}` of the model's layers that have forms to choose from (see `choose_forms`)."""
    convolutions = [layer for layer in model.layers if isinstance(layer, BlockConvolution)]
    attention = [layer for layer in model.layers if isinstance(layer, DirectionalAttention)]
    forms = ATTENTION_FORMS
    if not any(windowed(layer.ranges) for layer in attention):  # no grouped convolution to leave out
        forms = {name: form for name, form in forms.items() if form["grouped"] or not form["split"]}
    if not any(len(attention_parts(layer.ranges)) > 1 for layer in attention):  # nothing to split
        forms = {name: form for name, form in forms.items() if form["split"]}
    # The forms of the fusion and the stages are `_forms_of` their group's name, which `qat_forms` reads too.
    groups = {"fusion": ([layer for layer in convolutions if layer.name == FUSION_LAYER], _forms_of("fusion"),
                         _convolution_timing),
              "attention": (attention, forms, _attention_timing)}
    stages: dict[int, list] = {}
    for layer in convolutions:
        match = names.STAGE_CONVOLUTION.fullmatch(layer.name)
        if match and layer.filters <= STAGE_CONV_MAX_FILTERS:
            stages.setdefault(int(match.group(1)), []).append(layer)
    for stage, layers in sorted(stages.items()):
        name = f"stage {stage} 1x1 convs"
        groups[name] = (layers, _forms_of(name), _convolution_timing)
    return groups


def choose_forms(model, threads: int, runs: int = TIMED_RUNS, precision: str = "int8", gpu: bool = False,
                 head_forms: str = "timed") -> dict:
    """Sets `model`'s fusion, attention and few-output stage convolutions to their fastest forms here.

    Each form is timed in `precision` (one of `PRECISIONS`) under LiteRT;
    with `gpu`, the fastest of those a GPU delegate runs whole is kept
    (`gpu_runs`); `head_forms="fixed"` times nothing (`FIXED_FORMS`).
    Returns what was timed and kept; `apply_forms` sets a choice again.

    Returns:
        `{"fusion": ..., "attention": ..., "stage i 1x1 convs": ...}` (the stages whose convolutions have few
        outputs), each None where the model has no such layer (vanilla), else `{"kept": form, "<precision>_ms":
        {form: median ms}, "layers": [names], "threads": threads}`, with `gpu` also `"gpu": {"fastest": form,
        "cost": kept's time / fastest's}`; fixed: `{"kept", "fixed": {"int8_dot_product", "forms"}, "layers"}`.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"Unknown precision {precision!r}. Valid precisions: {', '.join(PRECISIONS)}.")
    if head_forms not in HEAD_FORMS:
        raise ValueError(f"Unknown head forms {head_forms!r}. Valid: {', '.join(HEAD_FORMS)}.")
    if head_forms == "fixed":
        dot_product = cpu_description()["int8_dot_product"] is not None
        return {what: _fix(what, layers, forms, precision, gpu, dot_product)
                for what, (layers, forms, _) in _groups(model).items()}
    return {what: _choose(layers, forms, timing, threads, runs, precision, gpu)
            for what, (layers, forms, timing) in _groups(model).items()}


def runs_whole_on_gpu(chosen: dict) -> bool:
    """Whether every form a `choose_forms` report kept is one a GPU delegate runs whole (`gpu_runs`)."""
    return all(gpu_runs(_forms_of(what)[report["kept"]]) for what, report in chosen.items() if report)


def for_gpu(chosen: dict) -> dict:
    """`chosen` (a `choose_forms` report) with each group's fastest `gpu_runs` form kept instead, from its timings
    (or `FIXED_FORMS`): the int8 GPU file's, no new timing; each timed group also says what the change costs on
    this CPU (`"gpu"`, as `choose_forms` with `gpu` does)."""
    result = {}
    for what, report in chosen.items():
        if not report:
            result[what] = report
            continue
        if "fixed" in report:  # untimed: the table's GPU form
            offered = {name: _forms_of(what)[name] for name in report["fixed"]["forms"]}
            kept = _fixed_form(what, offered, "int8", True, report["fixed"]["int8_dot_product"])
            result[what] = {**report, "kept": kept}
            continue
        (timings,) = (value for key, value in report.items() if key.endswith("_ms"))
        kept, gpu = _gpu_choice(timings, _forms_of(what))
        result[what] = {**report, "kept": kept, "gpu": gpu}
    return result


def apply_forms(model, chosen: dict) -> None:
    """Sets on `model` the forms that `choose_forms` kept (for the same model), e.g. another precision's."""
    for what, (layers, forms, _) in _groups(model).items():
        report = chosen.get(what)
        if not layers and report is None:  # nothing to choose (vanilla)
            continue
        if report is None or [layer.name for layer in layers] != report["layers"]:
            raise ValueError(f"the forms given are not this model's: {what!r} covers "
                             f"{report and report['layers']}, the model has {[layer.name for layer in layers]}")
        _set(layers, forms[report["kept"]])


def _forms_of(what: str) -> dict:
    """All the forms of a `choose_forms` group, by its name (`_groups` offers the attention a subset)."""
    if what == "fusion":
        return FUSION_FORMS
    if what == "attention":
        return ATTENTION_FORMS
    if re.fullmatch(r"stage \d+ 1x1 convs", what):
        return STAGE_CONV_FORMS
    raise ValueError(f"no head forms are called {what!r}")


def qat_forms(chosen: dict) -> dict[str, dict]:
    """`{layer name: {attribute: value}}` of every form that `chosen` (int8's) kept, JSON-ready.

    What the QAT model takes of int8's choice, for `python -m banet_tf.deploy.qat --forms`: its attention
    layers are the tf_keras twins of the same forms, and so are the fusion and stage convolutions on
    blocks, while a plain one is tfmot's stock Conv2D (`banet_tf.deploy.legacy`).
    """
    layer_forms = {}
    for what, report in chosen.items():
        if report:
            form = {attribute: list(value) if isinstance(value, tuple) else value
                    for attribute, value in _forms_of(what)[report["kept"]].items()}
            layer_forms.update({name: dict(form) for name in report["layers"]})
    return layer_forms


def set_layer_forms(model, layer_forms: dict[str, dict]) -> None:
    """Sets `qat_forms`'s `{layer name: {attribute: value}}` on `model`'s layers that have forms.

    Raises:
        ConfigError: a name that is no layer of `model` with forms to choose
            from (`choose_forms`' groups), or an attribute or value that is
            none of its forms'.
    """
    layers = {layer.name: (layer, forms) for layers, forms, _ in _groups(model).values() for layer in layers}
    for name, attributes in layer_forms.items():
        if name not in layers:
            raise ConfigError(f"--forms names {name!r}, which is no layer of {model.name} with forms "
                             f"(those are {', '.join(layers) or 'none'})")
        layer, forms = layers[name]
        allowed = {(attribute, tuple(value) if isinstance(value, list | tuple) else value)
                   for form in forms.values() for attribute, value in form.items()}
        for attribute, value in attributes.items():
            value = tuple(value) if isinstance(value, list) else value
            if (attribute, value) not in allowed:
                raise ConfigError(f"--forms sets {name}.{attribute} to {value!r}, which is none of its forms'")
            setattr(layer, attribute, value)


def describe(forms: dict) -> str:
    """One line: each kept form with the timings it was chosen on."""
    parts = []
    for what, report in forms.items():
        if report and "fixed" in report:
            kind = "with" if report["fixed"]["int8_dot_product"] else "without"
            parts.append(f"{what}: {report['kept']} (fixed, untimed: the CPU kind {kind} int8 dot products)")
        elif report:
            (key, timings), = ((k, v) for k, v in report.items() if k.endswith("_ms"))
            timed = ", ".join(f"{name} {ms:.2f} ms" for name, ms in timings.items())
            gpu = report.get("gpu")
            cost = f"; kept for a GPU at {gpu['cost']:.2f}x the CPU time of {gpu['fastest']}" \
                if gpu and gpu["fastest"] != report["kept"] else ""
            parts.append(f"{what}: {report['kept']} ({key[:-3]} here: {timed}{cost})")
    return "; ".join(parts) or "no head forms to choose (vanilla)"


def differ(a: dict, b: dict) -> bool:
    """Whether two `choose_forms` reports of one model kept a different form anywhere."""
    return any((a[what] or {}).get("kept") != (b[what] or {}).get("kept") for what in a)


def choose_export_forms(model, formats: list[str], threads: int, qat: bool,
                        head_forms: str = "timed") -> tuple[dict, list[str]]:
    """Each form choice the export's `formats` need, timed here: `({choice: {"formats", "chosen"}}, formats)`.

    float32's choice (the float32 and float16 files) is among the forms a
    GPU runs whole; int8's (int8, dynamic) among all, and QAT takes it too
    (`qat_forms`); int8_gpu's is int8's fastest GPU forms (`for_gpu`), and
    where int8's own already run whole on a GPU, int8_gpu is left out of the
    formats returned. The integer-only file takes int8's fastest forms that
    stay within 4-D tensors, as a GPU's (its SavedModel is its own:
    `deploy.integer.export_integer`).
    """
    forms = {}
    for precision, members in PRECISIONS.items():
        taking = [fmt for fmt in formats if fmt in members]
        if precision == "int8":
            taking += [fmt for fmt in ("int8_gpu", "integer") if fmt in formats] + ["qat_int8"] * qat
        if taking:
            forms[precision] = {"formats": [fmt for fmt in taking if fmt in members],
                                "chosen": choose_forms(model, threads, precision=precision,
                                                       gpu=precision in GPU_PRECISIONS, head_forms=head_forms)}
            print(f"  head forms for {', '.join(taking)}, {describe(forms[precision]['chosen'])}")
    if "integer" in formats:  # an accelerator's file: int8's fastest forms within 4-D, as a GPU's
        forms["integer"] = {"formats": [], "chosen": for_gpu(forms["int8"]["chosen"])}
    if "int8_gpu" in formats:
        if runs_whole_on_gpu(forms["int8"]["chosen"]):
            print("  int8_gpu: not written, int8's own head forms run whole on a GPU")
            return forms, [fmt for fmt in formats if fmt != "int8_gpu"]
        forms["int8_gpu"] = {"formats": ["int8_gpu"], "chosen": for_gpu(forms["int8"]["chosen"])}
        print(f"  head forms for int8_gpu, {describe(forms['int8_gpu']['chosen'])}")
    return forms, list(formats)
