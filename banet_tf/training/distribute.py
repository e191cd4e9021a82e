"""The `tf.distribute` strategy of a run, and which task of a cluster is the chief."""

from __future__ import annotations

import json
import os

import tensorflow as tf


def make_strategy(name: str = "auto") -> tf.distribute.Strategy:
    """The distribution strategy for `name` (see `TrainConfig.strategy`). Create it before any other TF op."""
    cluster = json.loads(os.environ.get("TF_CONFIG", "{}")).get("cluster", {})
    workers = len(cluster.get("worker", [])) + len(cluster.get("chief", []))
    if name == "auto":
        gpus = tf.config.list_physical_devices("GPU")
        name = "multi_worker" if workers > 1 else ("mirrored" if len(gpus) > 1 else "default")
    if name == "multi_worker":
        return tf.distribute.MultiWorkerMirroredStrategy()
    if name == "mirrored":
        return tf.distribute.MirroredStrategy()
    return tf.distribute.get_strategy()


def task() -> tuple[str, int]:
    """This process's `(type, index)` in `TF_CONFIG`'s cluster; `("worker", 0)` without one."""
    entry = json.loads(os.environ.get("TF_CONFIG", "{}")).get("task", {})
    return entry.get("type", "worker"), int(entry.get("index", 0))


def is_chief(strategy: tf.distribute.Strategy) -> bool:
    if not isinstance(strategy, tf.distribute.MultiWorkerMirroredStrategy):
        return True
    task_type, task_index = task()
    return task_type == "chief" or (task_type == "worker" and task_index == 0)
