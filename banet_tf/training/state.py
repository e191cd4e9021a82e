"""What a training checkpoint holds: every variable of the model and the optimizer by name, and the run's state."""

from __future__ import annotations

import dataclasses
import math

import tensorflow as tf


def variables_by_name(variables) -> dict:
    """Variables keyed by their unique path.

    A checkpoint of `model=model` would miss what Keras 3 tracks only inside a
    nested model (the backbone's BN statistics); naming every variable keeps
    the checkpoint complete and lets `assert_consumed` prove the restore.
    """
    named = {}
    for variable in variables:
        key = variable.path.replace("/", ".")
        if key in named:
            raise ValueError(f"two variables share the path {variable.path!r}; cannot checkpoint them apart")
        named[key] = variable
    return named


@dataclasses.dataclass
class TrainingState:
    """Where a run is and its schedule: what a checkpoint holds besides the weights and the optimizer.

    Each field is a scalar `tf.Variable`, checkpointed under its field name
    (the names of runs saved before, which `--resume` restores).
    """

    step: tf.Variable
    epoch: tf.Variable
    step_in_epoch: tf.Variable
    learning_rate: tf.Variable
    best_monitor: tf.Variable
    plateau_best: tf.Variable
    plateau_wait: tf.Variable

    @classmethod
    def start(cls, learning_rate: float) -> TrainingState:
        """Step 0 of epoch 0 at `learning_rate`, nothing seen yet."""
        def counter():
            return tf.Variable(0, dtype=tf.int64, trainable=False)

        def unseen():
            return tf.Variable(math.inf, dtype=tf.float64, trainable=False)

        return cls(step=counter(), epoch=counter(), step_in_epoch=counter(),
                   learning_rate=tf.Variable(learning_rate, dtype=tf.float64, trainable=False),
                   best_monitor=unseen(), plateau_best=unseen(), plateau_wait=counter())

    def variables(self) -> dict[str, tf.Variable]:
        return {field.name: getattr(self, field.name) for field in dataclasses.fields(self)}

    def value(self, name: str):
        """A field's value as a Python int or float."""
        number = getattr(self, name).numpy()
        return int(number) if getattr(self, name).dtype.is_integer else float(number)
