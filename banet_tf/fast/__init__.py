"""The forms BANet's layers take to run fast under LiteRT, each the same function as the plain one.

`banet_tf.layers` holds the paper's layers, each `call` stating its
equation; where the plain op is slow on a CPU, the layer calls a form from
here instead: `planes` (per-pixel ops over a few maps, element-wise
between planes) and `blocks` (small-channel convolutions on blocks of pixels,
the attention of Eq. 1). `tests/test_planes.py` and `tests/test_blocks.py`
prove each equal to the plain op; `tests/test_fast_head.py` checks the
operators LiteRT gets. Timings: `benchmarks/README.md`.
"""
