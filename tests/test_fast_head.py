"""The head converts to the LiteRT operators its fast formulation was built for.

The reference and wiring tests check the function; these check the form, which
the latency depends on and which a rewrite could lose without changing a value.
"""

import re

import numpy as np
import pytest

H, W, N = 64, 128, 5


def _operators(variant, fold=False):
    """`[(op name, output name, output shape, [input shapes])]` of the variant's float32 .tflite; `fold`: with
    the output BNs folded, as the export does (`banet_tf.deploy.fold`)."""
    import keras
    import tensorflow as tf
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    from banet_tf import build_banet
    from banet_tf.runtime.litert import op_details

    model = build_banet(variant, "mobilenet_v2", (H, W))
    rng = np.random.default_rng(0)
    for layer in model.layers + model.backbone.layers:
        if isinstance(layer, keras.layers.BatchNormalization):  # as trained: the converter drops identity BNs
            n = layer.moving_mean.shape[0]
            layer.set_weights([rng.uniform(0.5, 1.5, n), rng.normal(0, 0.2, n), rng.normal(0, 0.2, n),
                               rng.uniform(0.5, 1.5, n)][:len(layer.get_weights())])
    if fold:
        from banet_tf.deploy.fold import fold_output_batchnorms

        fold_output_batchnorms(model)
    content = tf.lite.TFLiteConverter.from_keras_model(model).convert()
    interpreter = Interpreter(model_content=content,
                              experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
    tensors = {t["index"]: t for t in interpreter.get_tensor_details()}
    return [(op["op_name"], tensors[op["outputs"][0]]["name"], tuple(tensors[op["outputs"][0]]["shape"]),
             [tuple(tensors[i]["shape"]) for i in op["inputs"] if i >= 0])
            for op in op_details(interpreter)]


@pytest.fixture(scope="module")
def operators():
    """BANet-Local's operators (`_operators`)."""
    return _operators("local")


@pytest.fixture(scope="module")
def markov_operators():
    """BANet-Markov's, with its output BNs folded."""
    return _operators("markov", fold=True)


def _named(operators, scope):
    return [op for op in operators if f"/{scope}" in op[1]]


def test_the_softmax_and_fusion_run_on_planes(operators):
    names = {op[0] for op in operators}
    assert "SOFTMAX" not in names
    assert {op[0] for op in _named(operators, "attention_1/")} >= {"TRANSPOSE", "EXP", "DIV"}
    sums = [op for op in operators if op[0] == "SUM"]
    assert sums and all(op[2][1] == 1 for op in sums)  # summed over the plane axis, not over channels


def test_the_maps_are_stacked_as_planes(operators):
    for role in ("forward", "backward", "feature"):
        concat = [op for op in _named(operators, f"d2s_{role}_local") if op[0] == "CONCATENATION"]
        assert [op[2] for op in concat] == [(1, N, H * W)], concat
    # No channel concatenation of one-channel full-resolution maps anywhere.
    assert not [op for op in operators if op[0] == "CONCATENATION" and op[2] == (1, H, W, N)]


def test_the_output_bns_run_on_the_planes(operators):
    for role in ("forward", "backward"):
        ops = _named(operators, f"d2s_{role}_out_bn") + _named(operators, f"d2s_{role}_maps")
        assert ops and {op[0] for op in ops} <= {"MUL", "ADD", "RESHAPE"}, ops  # the BN, with the ReLU fused
        assert all(op[2] == (1, N, H * W) for op in ops if op[0] != "RESHAPE"), ops


@pytest.mark.parametrize("role", ["forward", "backward"])
def test_a_folded_output_bn_leaves_the_map_addition_alone_at_full_resolution(markov_operators, role):
    """The BN's scale went into the stage convolutions and its offset onto the context's cells: between the
    stacking and the attention, one ADD (the ReLU fused) is all that touches the five full-resolution maps."""
    ops = [op for op in markov_operators
           if f"/d2s_{role}_" in op[1] and not re.search(r"_\d_(bn|relu|conv|d2s)", op[1])]
    assert not [op for op in ops if "out_bn" in op[1] or op[0] == "RELU"], ops
    full = [op[0] for op in ops if op[2] == (1, N, H * W) and op[0] not in ("RESHAPE", "CONCATENATION")]
    assert full == ["ADD"], ops
    cells = (1, H // 32, W // 32, N)
    assert [op[0] for op in ops if op[2] == cells and op[0] in ("MUL", "ADD")] == ["MUL", "MUL", "ADD"], ops


def test_no_transpose_of_the_maps_between_the_stacking_and_the_attention(operators):
    """The maps stay planes from their stacking through the context, the sum and the BN to the attention."""
    moved = [op for op in operators if op[0] == "TRANSPOSE" and op[2] in ((1, N, H * W), (1, H * W, N))]
    assert all(any(f"/{scope}" in op[1] for scope in ("features", "attention_1/", "depth_logits")) for op in moved), \
        moved  # only the float tail (Eq. 2 and 3) transposes five maps
    assert [op[2] for op in operators if op[0] == "TRANSPOSE" and "attention_inputs" in op[1]] == [(1, H * W, 2 * N)]


@pytest.mark.parametrize("scope,filters", [
    # OHWI filters: a 9x9 kernel as 5x3 on the blocks, a_1..a_3 from s_1..s_3 and a_4, a_5 from all five maps
    ("forward_attention", [(3 * 8, 5, 3, 3 * 8), (2 * 8, 5, 3, 5 * 8)]),
    ("backward_attention", [(2 * 8, 5, 3, 5 * 8), (3 * 8, 5, 3, 3 * 8)]),  # a_1, a_2 from all; a_3..a_5 from s_3..s_5
])
def test_the_attention_runs_as_two_convolutions_on_2x4_blocks(operators, scope, filters):
    convs = [op for op in _named(operators, scope) if op[0] == "CONV_2D"]
    assert [op[3][1] for op in convs] == filters
    assert [op[2] for op in convs] == [(1, H // 2, W // 4, f[0]) for f in filters]


@pytest.mark.parametrize("scope", ["forward_attention", "backward_attention"])
def test_the_markov_attention_is_one_grouped_convolution_of_two_map_windows(markov_operators, scope):
    ops = _named(markov_operators, scope)
    (conv,) = [op for op in ops if op[0] == "CONV_2D"]
    assert conv[3][0] == (1, H // 2, W // 4, 2 * 8 * N)  # the five windows' two maps, 8 sub-pixels each
    assert conv[3][1] == (8 * N, 5, 3, 2 * 8)  # 5 groups: each output sees its window only
    assert [op[2] for op in ops if op[0] == "GATHER"] == [(1, 2 * N, H * W)]  # the windows' planes


@pytest.mark.parametrize("role", ["forward", "backward", "feature"])
def test_the_local_context_is_one_grouped_convolution(operators, role):
    (conv,) = [op for op in _named(operators, f"d2s_{role}_context_conv") if op[0] == "CONV_2D"]
    assert conv[3][0] == (1, H // 2, W // 4, 8 * N)
    assert conv[3][1] == (8 * N, 5, 3, 8)  # each output sees its own map's 8 sub-pixels: 5 groups
    assert np.prod(conv[3][1]) == N * 8 * 8 * 15


def test_the_fusion_convolution_runs_on_1x4_blocks(operators):
    """G of Eq. 2 (10 -> 5 maps, 3x3) as one convolution of 40 -> 20 channels on a quarter of the pixels."""
    (conv,) = [op for op in _named(operators, "attention_logits") if op[0] == "CONV_2D"]
    assert conv[3][0] == (1, H, W // 4, 4 * 2 * N)
    assert conv[3][1] == (4 * N, 3, 3, 4 * 2 * N)
    assert conv[2] == (1, H, W // 4, 4 * N)


@pytest.mark.parametrize("role", ["forward", "backward", "feature"])
def test_the_stage_bns_are_depthwise_convolutions_with_the_relu_fused(operators, role):
    for i in range(1, N + 1):
        ops = [op for op in operators if f"/d2s_{role}_{i}_bn" in op[1] or f"/d2s_{role}_{i}_relu" in op[1]]
        assert [op[0] for op in ops] == ["DEPTHWISE_CONV_2D"], ops  # no MUL, ADD or separate ReLU
        assert ops[0][3][1][:3] == (1, 1, 1)


def test_the_export_keeps_the_forms_that_run_faster_here(monkeypatch):
    from banet_tf import build_banet
    from banet_tf.deploy import forms
    from banet_tf.layers import DirectionalAttention

    model = build_banet("local", "mobilenet_v2", (H, W))
    attention = [layer for layer in model.layers if isinstance(layer, DirectionalAttention)]
    assert len(attention) == 5  # forward, backward and the three roles' local contexts
    report = forms.choose_forms(model, threads=1, runs=3)
    for what, options in (("fusion", forms.FUSION_FORMS), ("attention", forms.ATTENTION_FORMS)):
        assert set(report[what]["int8_ms"]) == set(options) and all(ms > 0 for ms in report[what]["int8_ms"].values())
        assert report[what]["kept"] == min(report[what]["int8_ms"], key=report[what]["int8_ms"].get)
    assert model.get_layer("attention_logits").block == forms.FUSION_FORMS[report["fusion"]["kept"]]["block"]
    kept = forms.ATTENTION_FORMS[report["attention"]["kept"]]
    assert {(layer.block, layer.grouped, layer.split) for layer in attention} == {
        (kept["block"], kept["grouped"], kept["split"])}
    # Timed as if the smallest blocks were the faster (as on an AVX2 CPU without VNNI): they are kept.
    monkeypatch.setattr(forms, "_time_forms", lambda shapes, compute, options, threads, runs, precision: {
        name: float(np.prod(form["block"])) - 0.5 * form.get("grouped", False) for name, form in options.items()})
    report = forms.choose_forms(model, threads=1)
    assert (report["fusion"]["kept"], report["attention"]["kept"]) == ("plain", "2x4 blocks")
    assert model.get_layer("attention_logits").block == (1, 1)
    assert {(layer.block, layer.grouped, layer.split) for layer in attention} == {((2, 4), True, True)}
    # The stage 1x1 convolutions with few outputs (4 at stage 1, 16 at stage 2), each stage on its own.
    assert [key for key in report if key.startswith("stage")] == ["stage 1 1x1 convs", "stage 2 1x1 convs"]
    assert report["stage 1 1x1 convs"]["layers"] == [f"d2s_{role}_1_conv" for role in ("forward", "backward",
                                                                                      "feature")]
    assert report["stage 1 1x1 convs"]["kept"] == "plain"
    assert model.get_layer("d2s_feature_1_conv").block == (1, 1)
    # A model with no grouped convolution is not timed without them; one with nothing to split, not unsplit.
    full = forms.choose_forms(build_banet("full", "mobilenet_v2", (H, W)), threads=1)
    assert set(full["attention"]["int8_ms"]) == {"2x4 blocks", "4x4 blocks", "2x4 blocks, one convolution",
                                                 "4x4 blocks, one convolution"}
    assert forms.choose_forms(build_banet("vanilla", "mobilenet_v2", (H, W)), threads=1) == {"fusion": None,
                                                                                              "attention": None}


@pytest.mark.parametrize("dot_product", [True, False])
def test_fixed_forms_are_untimed_and_the_cpu_kinds_own(monkeypatch, dot_product):
    """`--head-forms fixed`: nothing timed, `FIXED_FORMS` of the CPU's kind, a GPU's within what it runs whole."""
    from banet_tf import build_banet
    from banet_tf.deploy import forms
    from banet_tf.layers import DirectionalAttention

    def untimed(*args):
        raise AssertionError("fixed forms are not timed")

    monkeypatch.setattr(forms, "_time_forms", untimed)
    monkeypatch.setattr(forms, "cpu_description",
                        lambda: {"name": "a CPU", "int8_dot_product": "avx512_vnni" if dot_product else None})
    model = build_banet("full", "mobilenet_v2", (H, W))
    attention = [layer for layer in model.layers if isinstance(layer, DirectionalAttention)]
    table = forms.FIXED_FORMS[dot_product]
    int8 = forms.choose_forms(model, threads=1, head_forms="fixed")
    assert (int8["fusion"]["kept"], int8["attention"]["kept"]) == (table["int8"]["fusion"], table["int8"]["attention"])
    assert int8["stage 1 1x1 convs"]["kept"] == "plain" and int8["fusion"]["fixed"]["int8_dot_product"] == dot_product
    kept = forms.ATTENTION_FORMS[table["int8"]["attention"]]
    assert {(layer.block, layer.grouped, layer.split) for layer in attention} == {
        (kept["block"], kept["grouped"], kept["split"])}
    assert "fixed, untimed" in forms.describe(int8)
    float32 = forms.choose_forms(model, threads=1, precision="float32", gpu=True, head_forms="fixed")
    assert float32["attention"]["kept"] == table["float32"]["attention"] and forms.runs_whole_on_gpu(float32)
    # int8's forms for a GPU (int8_gpu, the integer-only file): the table's, within the forms a GPU runs whole.
    assert forms.runs_whole_on_gpu(forms.for_gpu(int8)) and not forms.differ(forms.for_gpu(int8), float32)
    # The same choice on every call: two exports of one model take the same forms.
    assert forms.choose_forms(model, threads=1, head_forms="fixed") == int8
    with pytest.raises(ValueError, match="Unknown head forms 'fast'"):
        forms.choose_forms(model, threads=1, head_forms="fast")


def test_each_precision_keeps_its_own_forms_and_either_is_set_again(monkeypatch):
    """float32 and int8 are timed apart (as on the AVX2 EPYCs, where float32 runs the attention unsplit)."""
    from banet_tf import build_banet
    from banet_tf.deploy import forms
    from banet_tf.layers import DirectionalAttention

    model = build_banet("full", "mobilenet_v2", (H, W))
    attention = [layer for layer in model.layers if isinstance(layer, DirectionalAttention)]

    def timed(shapes, compute, options, threads, runs, precision):  # float32 unsplit and plain, int8 not
        assert precision in ("int8", "float32")
        faster = (lambda form: not form.get("split", True)) if precision == "float32" else (
            lambda form: form.get("split", True))
        return {name: 1.0 + np.prod(form["block"]) / 100 - faster(form) for name, form in options.items()}

    monkeypatch.setattr(forms, "_time_forms", timed)
    int8 = forms.choose_forms(model, threads=1)
    float32 = forms.choose_forms(model, threads=1, precision="float32")
    assert int8["attention"]["kept"] == "2x4 blocks" and "float32_ms" not in int8["attention"]
    assert float32["attention"]["kept"] == "2x4 blocks, one convolution" and set(float32["attention"]) == {
        "kept", "float32_ms", "layers", "threads"}
    # For a GPU, only the forms its delegate runs whole: int8's fastest split form is passed over, at its cost.
    gpu = forms.choose_forms(model, threads=1, gpu=True)
    assert gpu["attention"]["kept"] == "2x4 blocks, one convolution"
    assert gpu["attention"]["gpu"] == {"fastest": "2x4 blocks", "cost": round(1.08 / 0.08, 4)}
    assert "kept for a GPU at 13.50x the CPU time of 2x4 blocks" in forms.describe(gpu)
    assert [name for name, form in forms.ATTENTION_FORMS.items() if forms.gpu_runs(form)] == [
        "2x4 blocks, one convolution", "4x4 blocks, one convolution"]
    assert all(forms.gpu_runs(form) for form in [*forms.FUSION_FORMS.values(), *forms.STAGE_CONV_FORMS.values()])
    assert forms.differ(int8, float32) and not forms.differ(int8, int8)
    assert {layer.split for layer in attention} == {False}  # the last choice is set
    forms.apply_forms(model, int8)
    assert {(layer.block, layer.split) for layer in attention} == {((2, 4), True)}
    forms.apply_forms(model, float32)
    assert {(layer.block, layer.split) for layer in attention} == {((2, 4), False)}
    with pytest.raises(ValueError, match="not this model's"):
        forms.apply_forms(build_banet("markov", "mobilenet_v2", (H, W)), {**float32, "attention": None})
    with pytest.raises(ValueError, match="Unknown precision 'float16'"):
        forms.choose_forms(model, threads=1, precision="float16")
    assert "float32 here: 2x4 blocks" in forms.describe(float32)
    forms.apply_forms(build_banet("vanilla", "mobilenet_v2", (H, W)), {"fusion": None, "attention": None})  # none


def test_the_formats_of_each_precision_are_converted_from_a_savedmodel_of_its_forms(tmp_path, monkeypatch):
    from ai_edge_litert.interpreter import Interpreter

    from banet_tf import build_banet
    from banet_tf.deploy import forms
    from banet_tf.deploy.export import convert, export_saved_models, int8_float_reference
    from banet_tf.runtime.litert import op_details

    def attention_convolutions(content):
        interpreter = Interpreter(model_content=content)
        names = {t["index"]: t["name"] for t in interpreter.get_tensor_details()}
        return sum(op["op_name"] == "CONV_2D" and "/backward_attention" in names[op["outputs"][0]]
                   for op in op_details(interpreter))

    model = build_banet("backward", "mobilenet_v2", (H, W))
    monkeypatch.setattr(forms, "_time_forms", lambda shapes, compute, options, threads, runs, precision: {
        name: 1.0 + (form.get("split", True) == (precision == "float32")) for name, form in options.items()})
    chosen = {precision: {"formats": list(formats), "chosen": forms.choose_forms(model, threads=1, precision=precision)}
              for precision, formats in forms.PRECISIONS.items()}
    assert chosen["float32"]["chosen"]["attention"]["kept"] == "2x4 blocks, one convolution"
    # The int8 GPU file's forms: int8's fastest that a GPU runs whole, here float32's, so from its SavedModel.
    chosen["int8_gpu"] = {"formats": ["int8_gpu"], "chosen": forms.for_gpu(chosen["int8"]["chosen"])}
    folders = export_saved_models(model, str(tmp_path / "export"), chosen, str(tmp_path / "scratch"))
    assert folders["float32"] == folders["float16"] == folders["int8_gpu"] == str(tmp_path / "export" / "saved_model")
    assert folders["int8"] == folders["dynamic"] == str(tmp_path / "scratch" / "int8")
    float32 = convert(folders["float32"], "float32")
    assert attention_convolutions(float32) == 1  # one convolution
    # int8's float32 reference, whose op names its float-layer selection reads, has int8's forms: split.
    int8_reference = int8_float_reference(folders, float32)
    assert attention_convolutions(int8_reference) == 2
    assert int8_float_reference(folders, float32, "int8_gpu") is float32

    def ranks(content):  # the input ranks of the RESHAPE and TRANSPOSE ops, which a GPU delegate takes up to 4-D
        interpreter = Interpreter(model_content=content)
        shapes = {t["index"]: t["shape"] for t in interpreter.get_tensor_details()}
        return {len(shapes[op["inputs"][0]]) for op in op_details(interpreter)
                if op["op_name"] in ("RESHAPE", "TRANSPOSE")}

    rng = np.random.default_rng(0)
    images = lambda: (rng.uniform(0, 255, (1, H, W, 3)).astype(np.float32) for _ in range(2))  # noqa: E731
    gpu_file = convert(folders["int8_gpu"], "int8_gpu", images, float_content=float32, select=False)
    assert max(ranks(gpu_file)) <= 4 < max(ranks(int8_reference)), (ranks(gpu_file), ranks(int8_reference))
    chosen.pop("int8_gpu")
    # Where the two precisions agree, every format comes from saved_model/, and the float32 file is the reference.
    chosen["int8"]["chosen"] = chosen["float32"]["chosen"]
    folders = export_saved_models(model, str(tmp_path / "again"), chosen, str(tmp_path / "scratch2"))
    assert set(folders.values()) == {str(tmp_path / "again" / "saved_model")}
    assert not (tmp_path / "scratch2").exists()
    assert int8_float_reference(folders, float32) is float32


def test_the_int8_gpu_forms_are_int8s_fastest_that_a_gpu_runs_whole(monkeypatch):
    from banet_tf import build_banet
    from banet_tf.deploy import forms

    model = build_banet("full", "mobilenet_v2", (H, W))
    # As on this project's AVX2 EPYCs: int8 runs the attention split on 2x4 blocks fastest, float32 unsplit.
    monkeypatch.setattr(forms, "_time_forms", lambda shapes, compute, options, threads, runs, precision: {
        name: 1.0 + np.prod(form["block"]) / 100 + (form.get("split", True) == (precision == "float32"))
        for name, form in options.items()})
    int8 = forms.choose_forms(model, threads=1)
    float32 = forms.choose_forms(model, threads=1, precision="float32", gpu=True)
    gpu = forms.for_gpu(int8)
    assert int8["attention"]["kept"] == "2x4 blocks" and not forms.runs_whole_on_gpu(int8)
    assert gpu["attention"]["kept"] == "2x4 blocks, one convolution" and forms.runs_whole_on_gpu(gpu)
    assert gpu["attention"]["gpu"] == {"fastest": "2x4 blocks", "cost": round(2.08 / 1.08, 4)}
    assert gpu["fusion"]["kept"] == int8["fusion"]["kept"]
    assert gpu["attention"]["int8_ms"] == int8["attention"]["int8_ms"]  # int8's own timings, none new
    assert forms.runs_whole_on_gpu(float32) and not forms.differ(gpu, float32)
    assert forms.for_gpu({"fusion": None, "attention": None}) == {"fusion": None, "attention": None}  # vanilla


@pytest.mark.parametrize("precision,dtype", [("int8", np.int8), ("float32", np.float32)])
def test_the_forms_are_timed_in_the_precision_asked_for(precision, dtype):
    from banet_tf.deploy import forms
    from banet_tf.runtime.litert import op_counts

    interpreter = forms._interpreter([(8, 8, 4)], lambda x: x * 2.0 + 1.0, 1, precision)
    assert interpreter.get_input_details()[0]["dtype"] == dtype
    assert interpreter.get_output_details()[0]["dtype"] == dtype
    assert "QUANTIZE" not in op_counts(interpreter)


def test_the_attention_forms_are_timed_on_the_planes_the_model_gives_them(rng):
    """As in the model, where the converter cancels the transposes a form begins or ends with."""
    import tensorflow as tf

    from banet_tf import build_banet
    from banet_tf.deploy import forms
    from banet_tf.layers import DirectionalAttention

    model = build_banet("markov", "mobilenet_v2", (H, W))
    attention = [layer for layer in model.layers if isinstance(layer, DirectionalAttention)]
    shapes, compute = forms._attention_timing(attention)
    assert shapes == [(N, H * W)] * 2
    planes = [tf.constant(rng.normal(size=(1, *shape)).astype("float32")) for shape in shapes]
    for form in forms.ATTENTION_FORMS.values():
        got = compute(form)(*planes)
        assert [tuple(p.shape) for p in got] == [(1, N, H * W)] * 2
        if form["block"] == (4, 4) and not form["grouped"]:
            dense = [np.asarray(p) for p in got]
        if form["block"] == (2, 4) and form["grouped"]:
            grouped = [np.asarray(p) for p in got]
    np.testing.assert_allclose(grouped[0], dense[0], atol=1e-4)  # two forms, one function, on the same planes


def test_the_context_is_pooled_and_upsampled_by_matrix_products_on_planes():
    operators = _operators("full")
    assert not {"RESIZE_BILINEAR", "AVERAGE_POOL_2D"} & {op[0] for op in operators}
    for role in ("forward", "backward", "feature"):
        pooling = [op for op in _named(operators, f"d2s_{role}_context_pool") if op[0] == "FULLY_CONNECTED"]
        assert [op[3][0] for op in pooling] == [(1, N, H, W), (1, N, W // 32, H)]  # the planes, read once
    for role in ("forward", "backward", "feature"):
        products = [op for op in _named(operators, f"d2s_{role}_context_upsample") if op[0] == "FULLY_CONNECTED"]
        assert [op[2][-1] for op in products] == [H, W]  # along the rows, then the columns
        # No transpose of the upsampled maps: the second product writes the planes the addition takes.
        assert not [op for op in _named(operators, f"d2s_{role}_add") if op[0] == "TRANSPOSE"]



def test_a_stage_convolution_on_blocks_is_the_plain_one(rng):
    """The D2S modules' 1x1 convolutions as `BlockConvolution`: a Conv2D's weights; on 1x8 blocks, the same values."""
    from banet_tf import build_banet
    from banet_tf.layers import BlockConvolution

    model = build_banet("forward", "mobilenet_v2", (H, W))
    layer = model.get_layer("d2s_forward_1_conv")
    assert isinstance(layer, BlockConvolution) and layer.block == (1, 1) and not layer.use_bias
    x = rng.uniform(0, 255, (1, H, W, 3)).astype("float32")
    expected = np.asarray(model(x))
    layer.block = (1, 8)
    np.testing.assert_allclose(np.asarray(model(x)), expected, rtol=1e-5, atol=1e-4)
