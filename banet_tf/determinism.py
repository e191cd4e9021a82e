"""Runs that give the same bytes back: one call before any step is traced.

With `--deterministic`, two runs of one command on one machine write the same checkpoints, the same
`metrics.json` and the same exported files, and a run killed and resumed ends where the one that never stopped
does. What made runs part, and what closes each:

- **Grappler's memory optimizer.** Its scheduling pass rewrites every AddN of three or more inputs (the
  gradient of a tensor that several layers read: a backbone stage feeds its next block and the three D2S
  modules, a BN input its mean, its variance and its normalisation) into a temporary variable and one
  `AssignAdd` per input, run in the order the inputs arrive. Under inter-op parallelism that order changes
  from step to step, and float addition is not associative: the gradients parted in their last bits at the
  first step, then grew apart. It is turned off for the training step; a step is no slower without it
  (benchmarks/results/2026-12-25-determinism.md).
- **Ops.** `tf.config.experimental.enable_op_determinism`: kernels that TensorFlow knows to be
  nondeterministic raise rather than run.
- **Data.** `tf.data` keeps its element order under parallel maps (`Options.deterministic`), the shuffle is
  seeded by `(seed, epoch)`, and every augmentation draws from a stateless seed of its element's position
  (`banet_tf.data.pipeline`), so parallelism never changes which sample gets which flip or jitter.
- **Weights.** `keras.utils.set_random_seed(seed)` before the model is built.

What stays machine-bound: oneDNN and XNNPACK pick kernels by the CPU's instruction set (AVX2, AVX-512, VNNI,
Arm's dotprod), and a kernel sums in its own order, so another kind of CPU gives other last bits. So does
another thread count, or another TensorFlow release.
"""

from __future__ import annotations

from banet_tf import internals


def enable_determinism() -> None:
    """Makes this thread's training steps reproducible bit for bit (see the module docstring).

    Call it before the first step is traced: a `tf.function` is optimized on its first call.
    """
    import tensorflow as tf
    from tensorflow.python.eager import context

    tf.config.experimental.enable_op_determinism()
    internals.tf_function_memory_optimizer_off(context.context())
