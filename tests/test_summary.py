import json
import subprocess
import sys

from banet_tf import build_banet
from banet_tf.summary import PARTS, main, summarize


def test_parts_add_up_and_macs_match_hand_counts():
    model = build_banet("full", backbone="mobilenet_v2", input_size=(64, 96))
    summary = summarize(model)
    params, macs = summary["parameters"], summary["macs"]
    assert set(params["by_part"]) == set(PARTS) == set(macs["by_part"])
    assert params["trainable"] == sum(p["trainable"] for p in params["by_part"].values())
    assert params["trainable"] == sum(int(w.numpy().size) for w in model.trainable_weights)
    assert params["total"] == sum(int(w.numpy().size) for w in model.weights)
    hw = 64 * 96
    # 1x1 convs to stride^2 channels: C_i * H * W each, three module sets; FC of n = 2*3 cells.
    channels = (96, 144, 192, 576, 1280)
    assert macs["by_part"]["d2s_modules"] == 3 * sum(channels) * hw + 15 * 6 * 6
    # 9x9 convs: a^f_i sees i maps, a^b_i sees 6 - i maps.
    assert macs["by_part"]["attention"] == 2 * 81 * sum(range(1, 6)) * hw
    # G: 3x3 conv from 10 maps to 5.
    assert macs["by_part"]["fusion"] == 9 * 10 * 5 * hw
    # Head parameters by hand: BN on each stage (x3), convs, FCs, output BNs, 9x9s, G.
    assert params["by_part"]["d2s_modules"]["trainable"] == 3 * (
        2 * sum(channels) + sum(c * s * s for c, s in zip(channels, (2, 4, 8, 16, 32), strict=True))
    ) + 15 * (36 + 6) + 10 * 2
    assert params["by_part"]["attention"]["trainable"] == 2 * (81 * 15 + 5)
    assert params["by_part"]["fusion"]["trainable"] == 9 * 10 * 5 + 5


def test_vanilla_macs():
    summary = summarize(build_banet("vanilla", backbone="mobilenet_v2", input_size=(64, 96)))
    assert summary["macs"]["by_part"]["d2s_modules"] == 2 * 3 * 1280 * 1024
    assert summary["macs"]["by_part"]["attention"] == 0 == summary["macs"]["by_part"]["fusion"]


def test_cli_json(capsys):
    assert main(["--variant", "local", "--backbone", "mobilenet_v2", "--input-size", "64x96", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["config"]["variant"] == "local" and out["config"]["input_size"] == [64, 96]
    # Local context: one 9x9 conv (81 + 1) in place of each FC.
    assert out["parameters"]["trainable"] > 0 and out["macs"]["total"] > out["macs"]["by_part"]["backbone"]


def test_cli_rejects_bad_size():
    result = subprocess.run(
        [sys.executable, "-m", "banet_tf.summary", "--input-size", "100x200"], capture_output=True, text=True
    )
    assert result.returncode == 2
    assert "Nearest valid size: (96, 192)" in result.stderr
