"""The training loop: one custom step under `tf.distribute`, for one CPU, many GPUs or many hosts.

Keras 3's `fit` fails under `MultiWorkerMirroredStrategy` (keras-team/keras#20585),
so training runs its own step under `strategy.run` on every strategy; the Keras
optimizer all-reduces the gradients across replicas itself.

A run folder `<out_dir>/<name>/` holds:

- `config.json`: the fully resolved data, model and train configuration;
- `checkpoints/`: `tf.train` checkpoints of the model, the optimizer, the
  epoch and step, and the learning-rate schedule's state (written by TF
  through a temporary file and a rename, so a killed run never leaves a torn
  checkpoint);
- `best.keras`: the model with the best validation score so far;
- `tensorboard/`: losses, learning rate and validation metrics;
- `metrics.json`: the validation table of the best model, the constant-median
  baseline on the same split, and the steps and epochs trained: with
  `--deterministic`, the same bytes on every run of one command;
- `throughput.json`: this process's images per second, peak memory and
  seconds (a resumed run counts its own part);
- `train_log.jsonl`: one line per step (step, epoch, loss, learning rate);
- `bad_samples_<split>.jsonl`: samples skipped with `skip_bad`.

Data order depends only on `(seed, epoch)`, and a resumed run skips the
batches its epoch had already consumed, so `resume` continues the same stream.
"""

from __future__ import annotations

import json
import math
import os
import resource
import shutil
import signal
import time

import keras
import tensorflow as tf

from banet_tf import fileio
from banet_tf.config import DataConfig, ModelConfig, TrainConfig
from banet_tf.data.camera import CAMERA_FILE, describe_camera, training_camera
from banet_tf.data.pipeline import build_dataset, naming_bad_files
from banet_tf.data.registry import index_dataset
from banet_tf.determinism import enable_determinism
from banet_tf.errors import ConfigError, MissingFileError
from banet_tf.losses import get_loss
from banet_tf.metrics import format_metrics_table
from banet_tf.models.estimator import build_banet_from_config, load_model, save_model
from banet_tf.textfiles import read_json
from banet_tf.training.distribute import is_chief, make_strategy, task
from banet_tf.training.evaluation import evaluate, make_eval_step, median_depth
from banet_tf.training.run_folder import check_resume_config, config_dict, holds_run, resolve_run_dir, truncate_log
from banet_tf.training.state import TrainingState, variables_by_name

THROUGHPUT_FILE = "throughput.json"


class TrainingDiverged(RuntimeError):
    """The loss became NaN or inf; the last good checkpoint is kept."""


class TrainingInterrupted(RuntimeError):
    """SIGINT: a checkpoint was saved and the run can be resumed."""


def _all_layers(model):
    for layer in model.layers:
        yield layer
        if isinstance(layer, keras.Model):
            yield from _all_layers(layer)


def _batchnorm_layers(model):
    return [layer for layer in _all_layers(model) if isinstance(layer, keras.layers.BatchNormalization)]


def _peak_memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Trainer:
    """Trains one BANet model as the three configs say; `run()` returns the metrics.json content."""

    def __init__(self, data: DataConfig, model: ModelConfig, train: TrainConfig, log=print):
        self.data, self.model_config, self.train_config = data, model, train
        self.log = log
        self.strategy = make_strategy(train.strategy)
        self.chief = is_chief(self.strategy)
        # Several workers must agree on the folder without talking: no numbering under a cluster.
        multi_worker = isinstance(self.strategy, tf.distribute.MultiWorkerMirroredStrategy)
        self.run_dir = resolve_run_dir(data, model, train, numbered=not multi_worker)
        self.monitor = "silog" if train.loss == "silog" else "mae"
        self._interrupted = False
        self.losses: list[float] = []  # this process's training losses, step by step
        self.batch_names: list[list[str]] = []  # the samples of each of those steps
        if data.deterministic:
            enable_determinism()

    # --- set-up -----------------------------------------------------------------------------------

    def _prepare_run_dir(self) -> None:
        config_path = os.path.join(self.run_dir, "config.json")
        current = config_dict(self.data, self.model_config, self.train_config)
        has_checkpoint = holds_run(self.run_dir)
        if self.train_config.resume:
            if not has_checkpoint:
                raise MissingFileError(f"--resume: no checkpoint in {os.path.join(self.run_dir, 'checkpoints')}")
            check_resume_config(config_path, current)
        elif has_checkpoint:
            raise ConfigError(
                f"{self.run_dir} already holds a run; pass --resume to continue it or --name for a new one")
        if self.chief:
            os.makedirs(self.run_dir, exist_ok=True)
            if not self.train_config.resume:
                # A run that died before its first checkpoint leaves nothing to continue: start clean.
                for stale in ("train_log.jsonl", "best.keras", "best_epoch.json", "metrics.json", THROUGHPUT_FILE):
                    if os.path.exists(os.path.join(self.run_dir, stale)):
                        os.remove(os.path.join(self.run_dir, stale))
                shutil.rmtree(os.path.join(self.run_dir, "tensorboard"), ignore_errors=True)
            fileio.write_json(config_path, current)

    def _indexes(self):
        # Every worker indexes (each reads its shard of the same index); only the chief writes the cache.
        train_index = index_dataset(self.data, self.data.split, write_cache=self.chief)
        val_index = index_dataset(self.data, self.train_config.val_split, write_cache=self.chief)
        for index in (train_index, val_index):
            self.log(index.describe())
            if index.bad and self.chief:
                path = os.path.join(self.run_dir, f"bad_samples_{index.split.replace('/', '_')}.jsonl")
                index.write_bad_list(path)
                self.log(f"  listed the {len(index.bad)} skipped sample(s) in {path}")
        camera = training_camera(train_index.samples, self.data.downsample)
        if self.chief:
            fileio.write_json(os.path.join(self.run_dir, CAMERA_FILE), camera)
        self.log(describe_camera(camera))
        return train_index, val_index.head(self.train_config.max_val_samples)

    def _build(self):
        keras.utils.set_random_seed(self.train_config.seed)
        with self.strategy.scope():
            model = build_banet_from_config(self.model_config, precision=self.train_config.mixed_precision)
        sync = self.train_config.sync_batchnorm and self.strategy.num_replicas_in_sync > 1
        with self.strategy.scope():
            for layer in _batchnorm_layers(model):
                if self.train_config.batchnorm_momentum is not None:
                    layer.momentum = self.train_config.batchnorm_momentum
                # Read at call time: training all-reduces the batch statistics, inference is unchanged.
                layer.synchronized = sync
            # An explicit name keeps the optimizer's variable paths, and so its checkpoint keys, stable.
            optimizer = keras.optimizers.Adam(
                name="adam",
                learning_rate=self.train_config.learning_rate,
                weight_decay=self.train_config.weight_decay or None,
            )
            if self.train_config.mixed_precision == "mixed_float16":
                optimizer = keras.optimizers.LossScaleOptimizer(optimizer)
            optimizer.build(model.trainable_variables)
            state = TrainingState.start(self.train_config.learning_rate)
        return model, optimizer, state

    def _checkpoint_dir(self) -> str:
        if self.chief:
            return os.path.join(self.run_dir, "checkpoints")
        _, index = task()
        # Other workers must write too (collectives), but to a private folder.
        return os.path.join(self.run_dir, "checkpoints", f".worker_{index}")

    def _train_step(self, model, optimizer, loss_fn):
        strategy = self.strategy
        replicas = strategy.num_replicas_in_sync

        def step_fn(batch):
            with tf.GradientTape() as tape:
                pred = tf.cast(model(batch["image"], training=True), tf.float32)
                loss = loss_fn(pred, batch["depth"], batch["mask"])
                scaled = loss / replicas
                if isinstance(optimizer, keras.optimizers.LossScaleOptimizer):
                    scaled = optimizer.scale_loss(scaled)
            grads = tape.gradient(scaled, model.trainable_variables)
            optimizer.apply(grads, model.trainable_variables)
            return loss

        @tf.function(autograph=False)  # as Keras' own steps: the model and the loss need no conversion
        def train_step(batch):
            per_replica = strategy.run(step_fn, args=(batch,))
            return strategy.reduce(tf.distribute.ReduceOp.MEAN, per_replica, axis=None)

        return train_step

    def _epoch_dataset(self, train_index, epoch, steps, skip):
        ds = build_dataset(train_index, self.data, "train", self.train_config.batch_size, repeat=None, epoch=epoch)
        ds = ds.take(steps).skip(skip)
        options = tf.data.Options()
        options.experimental_distribute.auto_shard_policy = tf.data.experimental.AutoShardPolicy.DATA
        return self.strategy.experimental_distribute_dataset(ds.with_options(options))

    def _on_sigint(self, signum, frame):
        if self._interrupted:
            raise KeyboardInterrupt
        self._interrupted = True
        self.log("\ninterrupt: saving a checkpoint after this step (interrupt again to abort at once)")

    # --- the loop ---------------------------------------------------------------------------------

    def run(self) -> dict:
        """Trains for the configured epochs (from the last checkpoint with `resume`); returns metrics.json's content."""
        self._prepare_run_dir()
        train_index, val_index = self._indexes()
        baseline_m = median_depth(train_index, seed=self.train_config.seed)
        self.log(f"constant baseline: the training median, {baseline_m:.2f} m")
        model, optimizer, state = self._build()
        self.model, self.optimizer = model, optimizer
        manager = self._restore(model, optimizer, state)
        steps = self.train_config.steps_per_epoch or len(train_index) // self.train_config.batch_size
        if steps < 1:
            raise ConfigError(
                f"{train_index.describe()}: fewer samples than batch_size={self.train_config.batch_size}")
        val_ds = build_dataset(val_index, self.data, "eval", self.train_config.eval_batch_size)
        self.eval_step = make_eval_step(model, with_baseline=False)  # traced once, for every epoch's validation
        train_step = self._train_step(model, optimizer, get_loss(self.train_config.loss,
                                                                 self.train_config.variance_focus))
        writer = tf.summary.create_file_writer(os.path.join(self.run_dir, "tensorboard")) if self.chief else None
        # One JSON line per step, appended and flushed: what a killed run had done stays on disk.
        log_path = os.path.join(self.run_dir, "train_log.jsonl")
        if self.chief and self.train_config.resume:
            truncate_log(log_path, state.value("step"))
        log_file = open(log_path, "a") if self.chief else None
        previous_handler = signal.signal(signal.SIGINT, self._on_sigint)
        images, train_seconds, start_wall = 0, 0.0, time.perf_counter()
        try:
            # A file that the header checks passed and that cannot be decoded stops the run, named.
            with naming_bad_files(train_index, val_index):
                while state.value("epoch") < self.train_config.epochs:
                    epoch_start = time.perf_counter()
                    images += self._train_epoch(train_index, steps, train_step, state, manager, log_file, writer)
                    train_seconds += time.perf_counter() - epoch_start
                    # The baseline is the same every epoch: scored once, at the end.
                    result = evaluate(model, val_ds, step=self.eval_step)
                    self._end_epoch(state.value("epoch"), result, state, optimizer, model, writer)
                    state.epoch.assign_add(1)
                    state.step_in_epoch.assign(0)
                    manager.save(checkpoint_number=state.value("step"))
        finally:
            signal.signal(signal.SIGINT, previous_handler)
            if log_file:
                log_file.close()
            if not self.chief:
                shutil.rmtree(self._checkpoint_dir(), ignore_errors=True)
        return self._finish(val_ds, baseline_m, images, train_seconds, time.perf_counter() - start_wall, state)

    def _restore(self, model, optimizer, state: TrainingState) -> tf.train.CheckpointManager:
        """The run's checkpoint manager, after restoring the last checkpoint into all three with `resume`."""
        checkpoint = tf.train.Checkpoint(model=variables_by_name(model.weights),
                                         optimizer=variables_by_name(optimizer.variables), **state.variables())
        manager = tf.train.CheckpointManager(checkpoint, self._checkpoint_dir(), self.train_config.keep_checkpoints)
        if self.train_config.resume:
            checkpoint.restore(tf.train.latest_checkpoint(os.path.join(self.run_dir, "checkpoints"))).assert_consumed()
            self.log(f"resumed from step {state.value('step')} (epoch {state.value('epoch') + 1}, "
                     f"{state.value('step_in_epoch')} step(s) into it)")
        optimizer.learning_rate = state.value("learning_rate")
        return manager

    def _train_epoch(self, train_index, steps, train_step, state: TrainingState, manager, log_file, writer) -> int:
        """The rest of the current epoch's steps (all of them unless resumed inside it); returns its images."""
        epoch, skip = state.value("epoch"), state.value("step_in_epoch")
        progbar = keras.utils.Progbar(steps, stateful_metrics=["lr"], verbose=1 if self.chief else 0)
        self.log(f"epoch {epoch + 1}/{self.train_config.epochs}")
        if skip:
            progbar.update(skip)
        images = 0
        for batch in self._epoch_dataset(train_index, epoch, steps, skip):
            loss = float(train_step(batch).numpy())
            if not math.isfinite(loss):
                raise TrainingDiverged(
                    f"loss became {loss} at step {state.value('step') + 1} (epoch {epoch + 1}); "
                    f"stopped without saving: the last good checkpoint in {manager.directory} is kept")
            self.losses.append(loss)
            self.batch_names.append([n.decode() for part in self.strategy.experimental_local_results(
                batch["name"]) for n in part.numpy()])
            state.step.assign_add(1)
            state.step_in_epoch.assign_add(1)
            images += self.train_config.batch_size
            self._log_step(state, loss, progbar, log_file, writer)
            self._checkpoint_step(state, manager)
        return images

    def _log_step(self, state: TrainingState, loss: float, progbar, log_file, writer) -> None:
        """The step's loss and learning rate: a train_log.jsonl line, the progress bar, TensorBoard."""
        step, learning_rate = state.value("step"), state.value("learning_rate")
        if log_file:
            log_file.write(json.dumps({"step": step, "epoch": state.value("epoch") + 1, "loss": loss,
                                       "learning_rate": learning_rate}) + "\n")
            log_file.flush()
        progbar.update(state.value("step_in_epoch"), [("loss", loss), ("lr", learning_rate)])
        if writer:
            with writer.as_default(step=step):
                tf.summary.scalar("train/loss", loss)

    def _checkpoint_step(self, state: TrainingState, manager) -> None:
        """Saves every `checkpoint_every_steps` steps, and on SIGINT, which then ends the run."""
        step, every = state.value("step"), self.train_config.checkpoint_every_steps
        if every and step % every == 0:
            manager.save(checkpoint_number=step)
        if self._interrupted:
            manager.save(checkpoint_number=step)
            raise TrainingInterrupted(f"interrupted at step {step}; checkpoint saved in {manager.directory}. "
                                      "Continue with the same command and --resume.")

    def _end_epoch(self, epoch, result, state: TrainingState, optimizer, model, writer) -> None:
        metrics = result["metrics"]
        value = metrics[self.monitor]
        self.log(f"val ({result['images']} images): " + ", ".join(f"{k} {v:.3f}" for k, v in metrics.items()))
        if writer:
            with writer.as_default(step=state.value("step")):
                for name, v in metrics.items():
                    tf.summary.scalar(f"val/{name}", v)
                tf.summary.scalar("train/learning_rate", state.value("learning_rate"))
        # Plateau: x factor after `patience` epochs without a better validation score, down to the minimum.
        if value < state.value("plateau_best"):
            state.plateau_best.assign(value)
            state.plateau_wait.assign(0)
        else:
            state.plateau_wait.assign_add(1)
            if state.value("plateau_wait") >= self.train_config.plateau_patience:
                lr = max(state.value("learning_rate") * self.train_config.plateau_factor,
                         self.train_config.min_learning_rate)
                state.learning_rate.assign(lr)
                optimizer.learning_rate = lr
                state.plateau_wait.assign(0)
                self.log(f"validation {self.monitor} has not improved for {self.train_config.plateau_patience} "
                         f"epoch(s): learning rate {lr:g}")
        if value < state.value("best_monitor"):
            state.best_monitor.assign(value)
            if self.chief:
                # The file's config is the model's arguments: the BN momentum and cross-replica BN set here
                # are training settings, and a loaded model is for one device.
                save_model(model, os.path.join(self.run_dir, "best.keras"))
                fileio.write_json(os.path.join(self.run_dir, "best_epoch.json"),
                                  {"epoch": epoch + 1, "step": state.value("step"), "val": metrics})

    def _finish(self, val_ds, baseline_m, images, train_seconds, wall_seconds, state) -> dict:
        # What the run did, the same on every run of one command (metrics.json), apart from what this
        # process measured of the machine (throughput.json: a resumed run counts its own part only).
        done = {"steps": state.value("step"), "epochs": state.value("epoch"),
                "replicas": self.strategy.num_replicas_in_sync, "strategy": type(self.strategy).__name__}
        throughput = {
            "images_per_s": images / train_seconds if train_seconds else None,
            "peak_memory_mb": _peak_memory_mb(),
            "images": images,
            "train_seconds": train_seconds,
            "wall_seconds": wall_seconds,
        }
        if not self.chief:
            return {"train": done, "throughput": throughput}
        best_path = os.path.join(self.run_dir, "best.keras")
        best = read_json(os.path.join(self.run_dir, "best_epoch.json"))
        # The table is the best model's, evaluated again from the saved file.
        result = evaluate(load_model(best_path), val_ds, baseline_m)
        summary = {
            "val": result["metrics"],
            "baseline": result["baseline"],
            "relative_absrel_improvement": 1.0 - result["metrics"]["absrel"] / result["baseline"]["absrel"],
            "val_images": result["images"],
            "val_split": self.train_config.val_split,
            "best_epoch": best["epoch"],
            "baseline_depth_m": baseline_m,
            "train": done,
            "model": os.path.basename(best_path),  # beside metrics.json: the run folder may move
        }
        fileio.write_json(os.path.join(self.run_dir, "metrics.json"), summary)
        fileio.write_json(os.path.join(self.run_dir, THROUGHPUT_FILE), throughput)
        self.log(format_metrics_table({"BANet": summary["val"], "baseline": summary["baseline"]}))
        self.log(f"AbsRel {100 * summary['relative_absrel_improvement']:.1f} % below the constant baseline; "
                 f"{throughput['images_per_s']:.1f} images/s, peak memory "
                 f"{throughput['peak_memory_mb']:.0f} MB; run folder {self.run_dir}")
        return {**summary, "throughput": throughput}


def train(data: DataConfig, model: ModelConfig, train_config: TrainConfig, log=print) -> dict:
    """Trains and evaluates; returns what `metrics.json` holds, with `throughput.json`'s as `"throughput"`."""
    return Trainer(data, model, train_config, log=log).run()
