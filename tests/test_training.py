import json
import os
import signal
import socket
import subprocess
import sys
import time

import cv2
import keras
import numpy as np
import pytest

from banet_tf.config import DataConfig, ModelConfig, TrainConfig
from banet_tf.models.estimator import load_model
from banet_tf.training import options

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIT = os.path.join(ROOT, "training", "fit.py")


def _fit_args(data_root, out, name, epochs=2, steps=3):
    return ["--data-root", str(data_root), "--backbone", "mobilenet_v2", "--input-size", "96x320",
            "--downsample", "4", "--batch-size", "2", "--steps-per-epoch", str(steps), "--epochs", str(epochs),
            "--val-split", "val", "--max-val-samples", "2", "--learning-rate", "1e-3", "--batchnorm-momentum", "0.9",
            "--deterministic", "--checkpoint-every-steps", "1", "--out", str(out), "--name", name]


def _run(args, **kwargs):
    return subprocess.run([sys.executable, FIT, *args], capture_output=True, text=True, timeout=600, cwd=ROOT, **kwargs)


# --- configuration ---------------------------------------------------------------------------------


def test_no_arguments_is_the_embedded_sample_recipe():
    data, model, train, sample = options.resolve([])
    assert sample and data.dataset == "kitti" and data.data_root == options.SAMPLE_ROOT
    assert (model.variant, model.backbone, model.backbone_weights) == ("full", "mobilenet_v2", None)
    assert data.input_size == model.input_size and train.loss == "silog"


def test_real_kitti_defaults_are_the_paper_recipe():
    data, model, train, sample = options.resolve(["--data-root", "/data/kitti"])
    assert not sample
    assert (model.backbone, model.input_size, model.max_depth_m) == ("densenet161", (192, 608), 80.0)
    assert (data.crop_size, data.downsample, data.max_depth_m) == ((352, 1216), 2, 80.0)
    assert (train.epochs, train.batch_size, train.learning_rate, train.weight_decay) == (50, 32, 1e-4, 0.0)
    assert (train.plateau_patience, train.plateau_factor, train.min_learning_rate) == (10, 0.1, 1e-5)
    assert train.loss == "silog" and train.val_split == "val_selection"
    assert train.sync_batchnorm and not train.resume
    _, _, train, _ = options.resolve(["--data-root", "/data/kitti", "--no-sync-batchnorm", "--resume"])
    assert not train.sync_batchnorm and train.resume


def test_diode_defaults_and_config_file_precedence(tmp_path):
    data, model, train, _ = options.resolve(["--dataset", "diode", "--data-root", "/d", "--scene-type", "indoors"])
    assert train.loss == "l1" and model.input_size == (384, 512) and model.max_depth_m == 50.0
    assert data.crop_size is None
    config = tmp_path / "run.yaml"
    config.write_text("data: {dataset: diode, data_root: /d}\nmodel: {variant: markov}\n"
                      "train: {epochs: 7, batch_size: 4}\n")
    data, model, train, _ = options.resolve(["--config", str(config), "--epochs", "9"])
    assert (data.dataset, model.variant, train.epochs, train.batch_size) == ("diode", "markov", 9, 4)


def test_a_config_file_overrides_its_base_key_by_key(tmp_path):
    from banet_tf.errors import ConfigError, MissingFileError

    (tmp_path / "base").mkdir()
    (tmp_path / "base" / "recipe.yaml").write_text(
        "data: {dataset: diode, data_root: /d, scene_type: outdoor}\nmodel: {variant: markov}\n"
        "train: {epochs: 7, batch_size: 4}\n")
    child = tmp_path / "child.yaml"
    child.write_text("base: base/recipe.yaml\ndata: {scene_type: indoors}\ntrain: {epochs: 3}\n")
    data, model, train, _ = options.resolve(["--config", str(child), "--batch-size", "2"])
    assert (data.dataset, data.data_root, data.scene_type) == ("diode", "/d", "indoors")
    assert (model.variant, train.epochs, train.batch_size) == ("markov", 3, 2)
    # A base that is missing is named with the file that wants it; bases that loop are refused.
    (tmp_path / "orphan.yaml").write_text("base: nowhere.yaml\n")
    with pytest.raises(MissingFileError, match=r"nowhere.yaml \(the base of .*orphan.yaml\)"):
        options.read_config_file(str(tmp_path / "orphan.yaml"))
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ConfigError, match=r"cycle: .*a.yaml -> .*b.yaml -> .*a.yaml"):
        options.read_config_file(str(tmp_path / "a.yaml"))


def test_bad_options_fail_with_the_value(tmp_path, capsys):
    with pytest.raises(SystemExit):
        options.resolve(["--data-root", "/d", "--variant", "bi"])
    assert "Unknown variant 'bi'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        options.resolve(["--data-root", "/d", "--learning-rate", "0"])
    assert "learning rates must satisfy" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        options.resolve(["--dataset", "csv"])
    assert "--data-root is required for --dataset csv" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"train": {"epoch": 3}}))
    with pytest.raises(SystemExit):
        options.resolve(["--config", str(bad), "--data-root", "/d"])
    assert "Unknown TrainConfig field(s) ['epoch']" in capsys.readouterr().err


# --- runs ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def reference_run(kitti_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    result = _run(_fit_args(kitti_root[0], out, "reference"))
    assert result.returncode == 0, result.stderr[-3000:]
    return out / "reference", result


def _checkpoint_steps(run_dir):
    folder = run_dir / "checkpoints"
    if not folder.is_dir():
        return []
    return sorted(int(f.split("-")[1].split(".")[0]) for f in os.listdir(folder) if f.endswith(".index"))


@pytest.mark.slow
def test_run_folder_contents(reference_run):
    run_dir, result = reference_run
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert set(metrics["val"]) == set(metrics["baseline"]) == {
        "silog", "sqrel", "absrel", "mae", "rmse", "irmse", "d25", "d56", "d95"}
    assert metrics["train"]["steps"] == 6 and metrics["train"]["epochs"] == 2 and metrics["model"] == "best.keras"
    throughput = json.loads((run_dir / "throughput.json").read_text())
    assert throughput["images_per_s"] > 0 and throughput["peak_memory_mb"] > 100 and throughput["images"] == 12
    config = json.loads((run_dir / "config.json").read_text())
    assert config["model"]["backbone"] == "mobilenet_v2" and config["train"]["steps_per_epoch"] == 3
    assert (run_dir / "best.keras").is_file() and os.listdir(run_dir / "tensorboard")
    assert "absrel" in result.stdout and "baseline" in result.stdout


# training/fit.py, killed with SIGKILL by the run itself once step 4 is logged and before its checkpoint: a kill
# at a known step, which no machine can outrun.
_KILL_AT_STEP_4 = """
import os, runpy, signal, sys
from banet_tf.training import trainer
log_step = trainer.Trainer._log_step
def killing(self, state, *args):
    log_step(self, state, *args)
    if state.value("step") == 4:
        os.kill(os.getpid(), signal.SIGKILL)
trainer.Trainer._log_step = killing
sys.argv = [{fit!r}, *sys.argv[1:]]
runpy.run_path({fit!r}, run_name="__main__")
"""


@pytest.mark.slow
def test_sigkill_then_resume_continues_the_same_run(reference_run, kitti_root, tmp_path):
    args = _fit_args(kitti_root[0], tmp_path, "killed")
    killed = subprocess.run([sys.executable, "-c", _KILL_AT_STEP_4.format(fit=FIT), *args], cwd=ROOT,
                            capture_output=True, text=True, timeout=600)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    assert _checkpoint_steps(tmp_path / "killed")[-1] == 3  # step 4 was done and logged, not saved
    assert len((tmp_path / "killed" / "train_log.jsonl").read_text().splitlines()) == 4
    killed_at = max(_checkpoint_steps(tmp_path / "killed"))
    assert not (tmp_path / "killed" / "metrics.json").exists()
    # Without --resume the folder is not overwritten.
    refused = _run(args)
    assert refused.returncode != 0 and "already holds a run; pass --resume" in refused.stderr
    resumed = _run([*args, "--resume"])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"resumed from step {killed_at}" in resumed.stdout
    metrics = json.loads((tmp_path / "killed" / "metrics.json").read_text())
    assert metrics["train"]["steps"] == 6
    log = [json.loads(line) for line in (tmp_path / "killed" / "train_log.jsonl").read_text().splitlines()]
    assert [entry["step"] for entry in log] == list(range(1, 7))  # steps redone after the kill logged once
    # With --deterministic, the same bytes as the run that never stopped: the killed process was a second run
    # of the same command up to its checkpoint of step 3, and the resumed one ends with the same weights,
    # optimizer slots, best model, metrics and losses. (`checkpoints/checkpoint`, TF's list of the
    # checkpoints, records when each was saved, and TensorBoard's events their wall times.)
    assert _checkpoint_steps(tmp_path / "killed") == _checkpoint_steps(reference_run[0]) == [4, 5, 6]
    for name in (f"ckpt-{step}.{part}" for step in (4, 5, 6) for part in ("index", "data-00000-of-00001")):
        assert (tmp_path / "killed" / "checkpoints" / name).read_bytes() == \
            (reference_run[0] / "checkpoints" / name).read_bytes(), name
    for name in ("metrics.json", "best.keras", "best_epoch.json", "train_log.jsonl", "camera.json"):
        assert (tmp_path / "killed" / name).read_bytes() == (reference_run[0] / name).read_bytes(), name


@pytest.mark.slow
def test_resume_restores_state_and_data_order(kitti_root, tmp_path, monkeypatch):
    """Interrupted after 3 of 4 steps and resumed: the same batches, and the weights, every optimizer slot,
    the learning rate and the plateau schedule exactly as the interrupted run held them."""
    import dataclasses

    from banet_tf.training.trainer import Trainer, TrainingInterrupted

    held = {}  # each run's model, optimizer and state, as `_restore` leaves them
    restore = Trainer._restore

    def capturing(self, model, optimizer, state):
        manager = restore(self, model, optimizer, state)
        held[self.train_config.resume] = (model, optimizer, state)
        if self.train_config.resume:  # what the resumed run starts from, before any step changes it
            held["restored"] = ([w.numpy() for w in model.weights],
                                {v.path: v.numpy() for v in optimizer.variables},
                                {k: v.numpy() for k, v in state.variables().items()},
                                float(np.asarray(optimizer.learning_rate)))
        return manager

    monkeypatch.setattr(Trainer, "_restore", capturing)

    data = DataConfig(dataset="kitti", data_root=str(kitti_root[0]), input_size=(96, 320), downsample=4,
                      deterministic=True)
    # BANet-Vanilla: the state and the data order do not depend on the head, which the end-to-end resume
    # tests (`fit.py` killed and resumed) cover with BANet-Full.
    model = ModelConfig(variant="vanilla", backbone="mobilenet_v2", input_size=(96, 320))
    base = TrainConfig(out_dir=str(tmp_path), name="uninterrupted", epochs=2, steps_per_epoch=2, batch_size=2,
                       learning_rate=1e-3, val_split="val", max_val_samples=2, checkpoint_every_steps=1)
    reference = Trainer(data, model, base, log=lambda *a: None)
    reference.run()
    # Both epochs' validations ran one graph, traced once (a step made per epoch traces the model again).
    assert reference.eval_step.experimental_get_tracing_count() == 1

    class StopAfter(list):
        def append(self, value):
            super().append(value)
            if len(self) == 3:
                interrupted._interrupted = True

    interrupted = Trainer(data, model, dataclasses.replace(base, name="cut"), log=lambda *a: None)
    interrupted.losses = StopAfter()
    with pytest.raises(TrainingInterrupted, match="interrupted at step 3"):
        interrupted.run()
    cut_model, cut_optimizer, cut_state = held[False]
    resumed = Trainer(data, model, dataclasses.replace(base, name="cut", resume=True), log=lambda *a: None)
    resumed.run()
    weights, slots, state, learning_rate = held["restored"]
    for restored, live in zip(weights, cut_model.weights, strict=True):
        np.testing.assert_array_equal(restored, live.numpy())
    live_slots = {v.path: v.numpy() for v in cut_optimizer.variables}
    assert set(slots) == set(live_slots) and len(slots) > 2 * len(cut_model.trainable_weights)  # Adam: m and v
    for path, value in live_slots.items():
        np.testing.assert_array_equal(slots[path], value, err_msg=path)
    assert int(slots[cut_optimizer.iterations.path]) == 3
    live_state = {k: v.numpy() for k, v in cut_state.variables().items()}
    assert state == live_state and state["step"] == 3 and state["epoch"] == 1 and state["step_in_epoch"] == 1
    assert np.isfinite(state["best_monitor"]) and np.isfinite(state["plateau_best"])  # epoch 1 was scored
    assert learning_rate == pytest.approx(float(live_state["learning_rate"]), rel=1e-7)
    assert interrupted.batch_names + resumed.batch_names == reference.batch_names
    assert len(resumed.batch_names) == 1
    # Deterministic: the resumed step is the uninterrupted run's fourth, to the bit, and so are the weights.
    assert interrupted.losses + resumed.losses == reference.losses
    for resumed_weight, reference_weight in zip(resumed.model.weights, reference.model.weights, strict=True):
        np.testing.assert_array_equal(resumed_weight.numpy(), reference_weight.numpy(), err_msg=resumed_weight.path)
    metrics = json.loads((tmp_path / "cut" / "metrics.json").read_text())
    assert metrics["train"]["steps"] == 4 and metrics["train"]["epochs"] == 2


@pytest.mark.slow
def test_sigint_saves_a_checkpoint_and_exits_cleanly(kitti_root, tmp_path):
    args = _fit_args(kitti_root[0], tmp_path, "interrupted", epochs=3, steps=3)
    process = subprocess.Popen([sys.executable, FIT, *args], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and not _checkpoint_steps(tmp_path / "interrupted"):
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=300)
    assert process.returncode == 130, stderr[-3000:]
    assert "Continue with the same command and --resume" in stderr and "Traceback" not in stderr
    assert _checkpoint_steps(tmp_path / "interrupted")


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(kitti_root, tmp_path, monkeypatch):
    import tensorflow as tf

    from banet_tf.training import trainer as trainer_module

    calls = tf.Variable(0, dtype=tf.int64)
    real = trainer_module.get_loss("silog")

    def poisoned(name, variance_focus=0.85):
        def loss(pred, gt, mask):
            calls.assign_add(1)
            return tf.where(calls >= 3, tf.constant(np.nan, tf.float32), real(pred, gt, mask))
        return loss

    monkeypatch.setattr(trainer_module, "get_loss", poisoned)
    data = DataConfig(dataset="kitti", data_root=str(kitti_root[0]), input_size=(96, 320), downsample=4)
    model = ModelConfig(variant="vanilla", backbone="mobilenet_v2", input_size=(96, 320))  # the loss, not the head
    train = TrainConfig(out_dir=str(tmp_path), name="nan", epochs=1, steps_per_epoch=4, batch_size=2,
                        checkpoint_every_steps=1, val_split="val", max_val_samples=2)
    with pytest.raises(trainer_module.TrainingDiverged, match=r"loss became nan at step 3 .*last good checkpoint"):
        trainer_module.Trainer(data, model, train, log=lambda *a: None).run()
    assert _checkpoint_steps(tmp_path / "nan") == [1, 2]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_workers_on_localhost_train_in_lockstep(kitti_root, tmp_path):
    ports = [_free_port(), _free_port()]
    cluster = {"worker": [f"127.0.0.1:{p}" for p in ports]}
    workers = []
    for index in range(2):
        env = {**os.environ, "TF_CONFIG": json.dumps({"cluster": cluster, "task": {"type": "worker", "index": index}}),
               "BANET_CACHE_DIR": str(tmp_path / f"cache_{index}")}
        workers.append(subprocess.Popen(
            [sys.executable, os.path.join(ROOT, "tests", "distributed_worker.py"), str(tmp_path / "run"),
             str(kitti_root[0]), str(tmp_path / f"worker_{index}.json")],
            env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    for worker in workers:
        output, _ = worker.communicate(timeout=600)
        assert worker.returncode == 0, output[-3000:]
    results = [json.loads((tmp_path / f"worker_{i}.json").read_text()) for i in range(2)]
    assert results[0]["replicas"] == results[1]["replicas"] == 2
    # Both indexed the data; only the chief wrote the index cache (train and val).
    assert len(os.listdir(tmp_path / "cache_0" / "index")) == 2 and not (tmp_path / "cache_1").exists()
    # Each step, the two workers took the two halves of one global batch: different samples, which together
    # are the batch a single process draws at that step (the same 6 steps of the same shuffled epoch).
    from banet_tf.data.pipeline import build_dataset
    from banet_tf.data.registry import index_dataset

    data = DataConfig(dataset="kitti", data_root=str(kitti_root[0]), input_size=(96, 320), downsample=4,
                      deterministic=True)
    expected = [sorted(n.decode() for n in batch["name"].numpy()) for batch in
                build_dataset(index_dataset(data, progress=False), data, "train", 2, repeat=None).take(6)]
    first, second = (r["batch_names"] for r in results)
    assert len(first) == len(second) == 6
    for step, (mine, theirs) in enumerate(zip(first, second, strict=True)):
        assert len(mine) == len(theirs) == 1 and sorted(mine + theirs) == expected[step], step
    assert sum(a != b for a, b in zip(first, second, strict=True)) >= 5  # not the same shard on both
    assert results[0]["weights_checksum"] == results[1]["weights_checksum"]
    assert results[0]["losses"] == pytest.approx(results[1]["losses"])
    losses = results[0]["losses"]
    assert len(losses) == 6 and np.mean(losses[-2:]) < np.mean(losses[:2])
    assert (tmp_path / "run" / "metrics.json").is_file()
    assert not (tmp_path / "run" / "checkpoints" / ".worker_1").exists()
    assert results[0]["synchronized_bn"] > 50  # every BN layer of the model normalised with the global batch
    # Saved for one device: the loaded model's BNs use their own batch's statistics.
    loaded = load_model(str(tmp_path / "run" / "best.keras"))
    batchnorms = [layer for layer in [*loaded.layers, *loaded.backbone.layers]
                  if isinstance(layer, keras.layers.BatchNormalization)]
    assert len(batchnorms) > 50 and not any(layer.synchronized for layer in batchnorms)


@pytest.mark.slow
def test_evaluate_writes_the_table_row(reference_run):
    run_dir, _ = reference_run
    result = subprocess.run([sys.executable, os.path.join(ROOT, "training", "evaluate.py"), "--run", str(run_dir),
                             "--max-samples", "2"],
                            capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((run_dir / "evaluation.json").read_text())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert report["split"] == "val" and report["images"] == 2
    assert report["row"]["params_m"] == pytest.approx(6.673921)  # full BANet, MobileNetV2 backbone
    for name, value in metrics["val"].items():
        assert report["row"][name] == pytest.approx(value, rel=1e-4)
    markdown = (run_dir / "evaluation.md").read_text()
    assert "| paper, BANet-Full, KITTI val | 35.28 | - | 10.64 |" in markdown and "absrel" in markdown.splitlines()[0]
    assert report["paper"]["table"] == "Table IV: KITTI val" and report["paper"]["row"]["d25"] == 93.75


def test_evaluate_refuses_a_step_made_for_the_other_baseline_setting():
    # A step made without the baseline returns None in its place; with a baseline depth asked for, evaluate
    # would report no baseline. A step made with it would score one nobody asked for. Both are refused.
    from banet_tf.training.evaluation import evaluate, make_eval_step

    with pytest.raises(ValueError, match=r"with_baseline=False cannot score baseline_m=5.0"):
        evaluate(None, [], baseline_m=5.0, step=make_eval_step(None, with_baseline=False))
    with pytest.raises(ValueError, match=r"with_baseline=True cannot score baseline_m=None"):
        evaluate(None, [], step=make_eval_step(None, with_baseline=True))
    with pytest.raises(ValueError, match=r"with_baseline=None"):
        evaluate(None, [], step=lambda batch, baseline_m: None)
    with pytest.raises(ValueError, match="no image with valid ground truth"):  # accepted: the empty data fails
        evaluate(None, [], step=make_eval_step(None, with_baseline=False))


@pytest.mark.slow
def test_evaluate_a_model_file_on_its_own_range(reference_run, kitti_root, tmp_path, capsys):
    from banet_tf.training import evaluate

    run_dir, _ = reference_run
    out = tmp_path / "eval"
    assert evaluate.main(["--model", str(run_dir / "best.keras"), "--dataset", "kitti", "--data-root",
                          str(kitti_root[0]), "--split", "val", "--max-samples", "2", "--out", str(out)]) == 0
    report = json.loads((out / "evaluation.json").read_text())
    metrics = json.loads((run_dir / "metrics.json").read_text())
    # The same model on the same two images as --run: the same row.
    for name in ("absrel", "rmse", "d25"):
        assert report["row"][name] == pytest.approx(metrics["val"][name], rel=1e-4)
    assert report["paper"]["label"] == "paper, BANet-Full, KITTI val"
    with pytest.raises(SystemExit):
        evaluate.main(["--model", str(tmp_path / "none.keras"), "--dataset", "kitti", "--data-root", "/d"])
    assert "model file not found" in capsys.readouterr().err


def test_plateau_schedule(tmp_path):
    import keras

    from banet_tf.training.trainer import Trainer, TrainingState

    data = DataConfig(dataset="kitti", data_root=str(tmp_path))
    train = TrainConfig(out_dir=str(tmp_path), learning_rate=1e-3, min_learning_rate=2e-5, plateau_patience=2,
                        plateau_factor=0.1)
    trainer = Trainer(data, ModelConfig(backbone="mobilenet_v2", input_size=(64, 64)), train, log=lambda *a: None)
    trainer.run_dir = str(tmp_path)
    state = TrainingState.start(1e-3)
    optimizer = keras.optimizers.Adam(1e-3)
    model = keras.Sequential([keras.Input((2,)), keras.layers.Dense(1)])
    rates = []
    for epoch, silog in enumerate([5.0, 6.0, 6.0, 4.0, 7.0, 7.0, 7.0, 7.0, 7.0, 7.0]):
        trainer._end_epoch(epoch, {"metrics": {"silog": silog}, "images": 1}, state, optimizer, model, None)
        rates.append(state.value("learning_rate"))
    # Two epochs without improvement: x0.1 (1e-4); after 4.0, two more: 1e-5 is below the floor, so 2e-5.
    assert rates == pytest.approx([1e-3, 1e-3, 1e-4, 1e-4, 1e-4, 2e-5, 2e-5, 2e-5, 2e-5, 2e-5])
    assert float(optimizer.learning_rate.numpy()) == pytest.approx(2e-5)
    assert json.loads((tmp_path / "best_epoch.json").read_text())["epoch"] == 4


@pytest.mark.slow
def test_mixed_float16_trains_with_loss_scaling_and_a_float32_output(kitti_root, tmp_path):
    import keras

    from banet_tf.training.trainer import Trainer

    # A 256x384 crop at a quarter (64x96): float16 convolutions are emulated on a CPU, and slow.
    data = DataConfig(dataset="kitti", data_root=str(kitti_root[0]), input_size=(64, 96), crop_size=(256, 384),
                      downsample=4)
    model = ModelConfig(backbone="mobilenet_v2", input_size=(64, 96))
    train = TrainConfig(out_dir=str(tmp_path), name="fp16", epochs=1, steps_per_epoch=4, batch_size=2,
                        val_split="val", max_val_samples=2, mixed_precision="mixed_float16")
    trainer = Trainer(data, model, train, log=lambda *a: None)
    trainer.run()
    assert keras.mixed_precision.global_policy().name == "float32"  # not leaked to later models
    convs = [layer for layer in trainer.model.get_layer("backbone").layers if isinstance(layer, keras.layers.Conv2D)]
    assert convs and all(layer.compute_dtype == "float16" for layer in convs)
    assert all(v.dtype == "float32" for v in trainer.model.trainable_weights)  # float32 master weights
    assert trainer.model.get_layer("depth").compute_dtype == "float32"
    assert isinstance(trainer.optimizer, keras.optimizers.LossScaleOptimizer)
    # Dynamic loss scaling: a step whose float16 gradients overflow is skipped and halves the scale.
    applied = int(trainer.optimizer.iterations.numpy())
    skipped = int(np.log2(32768.0 / float(trainer.optimizer.dynamic_scale.numpy())))
    assert applied >= 1 and applied + skipped == 4
    assert len(trainer.losses) == 4 and all(np.isfinite(trainer.losses))
    metrics = json.loads((tmp_path / "fp16" / "metrics.json").read_text())
    assert all(np.isfinite(v) for v in metrics["val"].values())


def test_default_run_names_are_numbered_and_resume_takes_the_newest(tmp_path):
    import dataclasses

    import tensorflow as tf

    from banet_tf.training.trainer import Trainer, resolve_run_dir

    data = DataConfig(dataset="kitti", data_root="/d")
    model = ModelConfig(backbone="mobilenet_v2")
    train = TrainConfig(out_dir=str(tmp_path))
    base = str(tmp_path / "kitti_full_mobilenet_v2")

    def hold_run(folder):
        tf.train.Checkpoint(v=tf.Variable(1)).save(os.path.join(folder, "checkpoints", "ckpt"))

    assert resolve_run_dir(data, model, train, numbered=True) == base
    hold_run(base)
    assert resolve_run_dir(data, model, train, numbered=True) == base + "_2"
    os.makedirs(base + "_2/tensorboard")  # a run that died before its first checkpoint: its folder is reused
    with open(base + "_2/train_log.jsonl", "w") as f:
        f.write('{"step": 1, "epoch": 1, "loss": 9.0, "learning_rate": 0.001}\n')
    trainer = Trainer(data, model, train, log=lambda *a: None)
    assert trainer.run_dir == base + "_2"
    trainer._prepare_run_dir()  # and cleaned of what that run had written
    assert sorted(os.listdir(base + "_2")) == ["config.json"]
    hold_run(base + "_2")
    assert resolve_run_dir(data, model, train, numbered=True) == base + "_3"
    resume = dataclasses.replace(train, resume=True)
    assert resolve_run_dir(data, model, resume, numbered=True) == base + "_2"
    # A name the user chose, or a multi-host run: never renumbered.
    named = dataclasses.replace(train, name="kitti_full_mobilenet_v2")
    assert resolve_run_dir(data, model, named, numbered=True) == base
    assert resolve_run_dir(data, model, train, numbered=False) == base


def test_a_bare_model_file_implies_its_own_size_range_and_downsample():
    from banet_tf import build_banet
    from banet_tf.training.evaluation import data_config_for_model, default_eval_split

    model = build_banet("vanilla", backbone="mobilenet_v2", input_size=(64, 96), max_depth=50.0)
    diode = data_config_for_model(model, "diode", "/d", scene_type="indoors")
    # 768x1024 frames into 64x96: 12 rows and 11 columns per pixel, so 12; no crop; the model's 50 m.
    assert (diode.input_size, diode.downsample, diode.crop_size, diode.max_depth_m) == ((64, 96), 12, None, 50.0)
    assert diode.scene_type == "indoors" and default_eval_split("diode") == "val"
    kitti = data_config_for_model(model, "kitti", "/k")
    assert (kitti.crop_size, kitti.downsample) == ((352, 1216), 13) and default_eval_split("kitti") == "val_selection"
    assert data_config_for_model(model, "csv", "/c").downsample == 2
    assert data_config_for_model(model, "kitti", "/k", downsample=4).downsample == 4


def test_a_png_corrupt_inside_its_data_stops_training_naming_the_file(kitti_root, tmp_path):
    # Its signature, header and IEND trailer are whole, so the index's header checks pass it;
    # the decode in the input pipeline fails, and the trainer names the file.
    from conftest import copy_tree

    from banet_tf.data.index import DatasetError
    from banet_tf.data.registry import index_dataset
    from banet_tf.training.evaluation import median_depth
    from banet_tf.training.trainer import Trainer

    def spoil(path):
        content = bytearray(path.read_bytes())
        content[100:-40] = bytes((b * 7 + 3) % 256 for b in content[100:-40])
        path.write_bytes(bytes(content))
        assert cv2.imread(str(path), cv2.IMREAD_UNCHANGED) is None

    root = copy_tree(kitti_root[0], tmp_path / "kitti")
    image = root / "2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000005.png"
    spoil(image)
    data = DataConfig(dataset="kitti", data_root=str(root), input_size=(96, 320), downsample=4, deterministic=True)
    model = ModelConfig(variant="vanilla", backbone="mobilenet_v2", input_size=(96, 320))
    steps = kitti_root[1]["train"] // 2  # the whole epoch: the corrupt file is in one of its batches
    train = TrainConfig(out_dir=str(tmp_path / "runs"), name="corrupt", epochs=1, steps_per_epoch=steps,
                        batch_size=2, val_split="val", max_val_samples=2)
    with pytest.raises(DatasetError, match=rf"kitti train: bad sample {image}: cannot be decoded \(corrupt data"):
        Trainer(data, model, train, log=lambda *a: None).run()
    # A depth map is read before the first step, for the constant baseline: named there.
    gt = root / "data_depth_annotated/train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02/0000000005.png"
    spoil(gt)
    with pytest.raises(DatasetError, match=rf"kitti train: bad sample {gt}: depth PNG cannot be decoded"):
        median_depth(index_dataset(data, progress=False))


def test_resume_refuses_another_configuration_but_not_another_validation_level(tmp_path):
    import dataclasses

    from banet_tf import fileio
    from banet_tf.errors import ConfigError
    from banet_tf.training.run_folder import check_resume_config, config_dict

    data = DataConfig(dataset="kitti", data_root="/d", validation="full")
    model, train = ModelConfig(backbone="mobilenet_v2"), TrainConfig(learning_rate=1e-3)
    fileio.write_json(str(tmp_path / "config.json"), config_dict(data, model, train))
    # How the files are checked does not change what is trained on (the default changed to headers).
    check_resume_config(str(tmp_path / "config.json"),
                        config_dict(dataclasses.replace(data, validation="headers"), model, train))
    with pytest.raises(ConfigError, match=r"train.learning_rate: 0.001 -> 0.002"):
        check_resume_config(str(tmp_path / "config.json"),
                            config_dict(data, model, dataclasses.replace(train, learning_rate=2e-3)))
