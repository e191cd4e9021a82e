"""Where a run lives: its folder's name, whether it holds a run, and what resuming it must match."""

from __future__ import annotations

import json
import os

import tensorflow as tf

from banet_tf import fileio
from banet_tf.config import DataConfig, ModelConfig, TrainConfig, read_run_config
from banet_tf.errors import ConfigError


def run_name(data: DataConfig, model: ModelConfig, train: TrainConfig) -> str:
    return train.name or f"{data.dataset}_{model.variant}_{model.backbone}"


def holds_run(folder: str) -> bool:
    return tf.train.latest_checkpoint(os.path.join(folder, "checkpoints")) is not None


def resolve_run_dir(data: DataConfig, model: ModelConfig, train: TrainConfig, numbered: bool) -> str:
    """The run folder: `<out_dir>/<name>`.

    A name given by the user is used as it is (a folder that holds a run is
    then refused unless resuming). With the default name and `numbered`, a
    new run takes the first free folder of `<name>`, `<name>_2`, `<name>_3`,
    ... so that running the same command twice never collides, and `resume`
    takes the newest of them that holds a run.
    """
    base = os.path.join(train.out_dir, run_name(data, model, train))
    if train.name or not numbered:
        return base
    folders = [base]
    while os.path.isdir(f"{base}_{len(folders) + 1}"):
        folders.append(f"{base}_{len(folders) + 1}")
    if train.resume:
        holding = [folder for folder in folders if holds_run(folder)]
        return holding[-1] if holding else base
    free = [folder for folder in folders if not holds_run(folder)]
    return free[0] if free else f"{base}_{len(folders) + 1}"


def config_dict(data, model, train):
    return {"data": data.to_dict(), "model": model.to_dict(), "train": train.to_dict()}


def check_resume_config(path: str, current: dict) -> None:
    saved = read_run_config(path)
    differences = []
    for section in ("data", "model", "train"):
        for key, value in current[section].items():
            # Neither changes what is trained on: how a dataset's files are checked, and resuming itself.
            if key == "resume" or (section, key) == ("data", "validation"):
                continue
            if saved.get(section, {}).get(key) != value:
                differences.append(f"{section}.{key}: {saved.get(section, {}).get(key)!r} -> {value!r}")
    if differences:
        raise ConfigError(
            f"--resume with a configuration that differs from {path}: {'; '.join(differences)}. "
            "Resume with the same settings, or start a new run with another --name.")


def truncate_log(path: str, last_step: int) -> None:
    """Drops the log lines of steps after the checkpoint a run resumes from: they are redone."""
    if not os.path.isfile(path):
        return
    with open(path) as f:
        lines = f.read().splitlines()
    kept = []
    for line in lines:
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            continue  # the torn last line of a killed run
        if entry["step"] <= last_step:
            kept.append(line)
    fileio.write_text(path, "".join(line + "\n" for line in kept))
