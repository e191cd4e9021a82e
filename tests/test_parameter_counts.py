"""With DenseNet161 the trainable parameters equal the paper's tables (DESIGN.md section 1)."""

import pytest

from banet_tf import build_banet
from banet_tf.summary import summarize

PAPER_MILLIONS = {
    (384, 512): {"vanilla": 28.73, "forward": 32.58, "backward": 32.58, "markov": 35.64, "local": 35.08, "full": 35.64},
    (192, 608): {"vanilla": 28.73, "forward": 32.34, "backward": 32.34, "markov": 35.28, "local": 35.08, "full": 35.28},
}
CASES = [(size, variant, m) for size, row in PAPER_MILLIONS.items() for variant, m in row.items()]


@pytest.mark.slow
@pytest.mark.parametrize("input_size, variant, paper_millions", CASES, ids=[f"{v}-{s[0]}x{s[1]}" for s, v, _ in CASES])
def test_trainable_parameters_match_the_paper(input_size, variant, paper_millions):
    model = build_banet(variant=variant, backbone="densenet161", input_size=input_size)
    summary = summarize(model)
    trainable = summary["parameters"]["trainable"]
    assert trainable == sum(int(w.numpy().size) for w in model.trainable_weights)
    assert abs(trainable / 1e6 - paper_millions) / paper_millions < 0.005
    # The construction reproduces the tables to their two decimals.
    assert round(trainable / 1e6, 2) == paper_millions
    # torchvision's DenseNet161 without its classifier: 26,472,000 parameters.
    assert summary["parameters"]["by_part"]["backbone"]["trainable"] == 26_472_000
