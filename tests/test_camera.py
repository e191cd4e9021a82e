"""The training camera's focal length: read from each dataset's own files, and the runtime's rescaling for another."""

from __future__ import annotations

import os

import numpy as np
import pytest


def test_kitti_samples_carry_the_focal_length_of_their_calibration(kitti_root, tmp_path):
    from banet_tf.data.camera import kitti_calibration_fx, training_camera
    from banet_tf.data.kitti import index_kitti
    from banet_tf.data.sample import KITTI_FX

    root, _ = kitti_root
    assert kitti_calibration_fx(str(root / "2011_09_26" / "calib_cam_to_cam.txt")) == \
        {"image_02": pytest.approx(KITTI_FX, abs=1e-4), "image_03": pytest.approx(KITTI_FX, abs=1e-4)}
    for split in ("train", "val_selection", "test"):
        index = index_kitti(str(root), split, validation="headers", progress=False)
        focal = [s.focal_px for s in index.samples]
        assert focal and all(f == pytest.approx(KITTI_FX, abs=1e-4) for f in focal), (split, focal)
    camera = training_camera(index_kitti(str(root), "train", validation="headers", progress=False).samples, 2)
    assert camera["focal_px"] == pytest.approx(KITTI_FX / 2) and camera["mixed"] is False


def test_kitti_calibration_and_intrinsics_errors_name_the_file(tmp_path):
    from banet_tf.data.camera import intrinsics_fx, kitti_calibration_fx
    from banet_tf.data.index import DatasetError

    calib = tmp_path / "calib_cam_to_cam.txt"
    calib.write_text("calib_time: 09-Jan-2012 13:57:47\nP_rect_02: 7.2e+02 0 6.0e+02\n")
    with pytest.raises(DatasetError, match=r"calib_cam_to_cam.txt:2: P_rect_02 is not 12 numbers"):
        kitti_calibration_fx(str(calib))
    matrix = tmp_path / "cam.txt"
    matrix.write_text("720 0 600 0 720 170 0 0\n")
    with pytest.raises(DatasetError, match=r"calibration: .*cam.txt is not a 3x3 camera matrix"):
        intrinsics_fx(str(matrix), source="calibration")
    matrix.write_text("720.5 0 600 0 720 170 0 0 1\n")
    assert intrinsics_fx(str(matrix)) == 720.5
    with pytest.raises(DatasetError, match="intrinsics file not found: .*none.txt"):
        intrinsics_fx(str(tmp_path / "none.txt"))


def test_csv_fx_column_and_its_bad_values(tmp_path):
    import cv2

    from banet_tf.data.camera import training_camera
    from banet_tf.data.csv_dataset import index_csv
    from banet_tf.data.index import DatasetError

    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((16, 16, 3), np.uint8))
    cv2.imwrite(str(tmp_path / "a_depth.png"), np.full((16, 16), 2560, np.uint16))
    (tmp_path / "train.csv").write_text("image,depth,mask,fx\na.png,a_depth.png,,500\na.png,a_depth.png,,520\n")
    index = index_csv(str(tmp_path), "train", progress=False)
    assert [s.focal_px for s in index.samples] == [500.0, 520.0] and index.samples[0].mask is None
    camera = training_camera(index.samples, 2)
    assert camera["focal_px"] == pytest.approx(255.0) and camera["mixed"] is True
    (tmp_path / "bad.csv").write_text("a.png,a_depth.png,,-3\n")
    with pytest.raises(DatasetError, match=r"bad.csv row 1: fx must be a focal length in pixels > 0, got '-3'"):
        index_csv(str(tmp_path / "bad.csv"), progress=False)
    (tmp_path / "none.csv").write_text("a.png,a_depth.png\n")
    assert training_camera(index_csv(str(tmp_path / "none.csv"), progress=False).samples, 2)["focal_px"] is None


def test_the_run_camera_file_and_its_log_line(tmp_path):
    """`camera.json` as training writes it, read back; a corrupt or foreign one is an error naming it."""
    import json

    from banet_tf.data.camera import CAMERA_FILE, describe_camera, read_camera, training_camera
    from banet_tf.data.index import DatasetError, Sample

    samples = [Sample(f"s{i}", "a.png", "a_depth.png", focal_px=fx) for i, fx in enumerate((720.0, 721.0, 722.0))]
    camera = training_camera(samples, 2)
    assert camera["focal_px"] == pytest.approx(360.5) and camera["image_focal_px"] == pytest.approx(721.0)
    assert camera["fx_range"] == [720.0, 722.0] and camera["samples_with_fx"] == 3 and camera["mixed"] is False
    assert describe_camera(camera) == ("  camera: fx 721.0 px in the images, 360.5 px in the network's input "
                                       "(half-sampled by 2)")
    mixed = training_camera([*samples, Sample("s3", "b.png", "b_depth.png", focal_px=1500.0)], 4)
    assert mixed["mixed"] is True and "(several cameras: their median)" in describe_camera(mixed)
    unknown = training_camera([Sample("s", "a.png", "a_depth.png")], 2)
    assert unknown["focal_px"] is None and "cannot be rescaled for another camera" in describe_camera(unknown)

    assert read_camera(str(tmp_path)) is None
    (tmp_path / CAMERA_FILE).write_text(json.dumps(camera))
    assert read_camera(str(tmp_path)) == camera
    (tmp_path / CAMERA_FILE).write_text('{"focal_px": 360.5')
    with pytest.raises(DatasetError, match=rf"{CAMERA_FILE}:1:19: not valid JSON: Expecting ',' delimiter"):
        read_camera(str(tmp_path))
    (tmp_path / CAMERA_FILE).write_text('{"fx": 360.5}')
    with pytest.raises(DatasetError, match=rf"{CAMERA_FILE} does not describe a camera \(no focal_px\)"):
        read_camera(str(tmp_path))


def test_diode_samples_have_the_published_focal_length(diode_root):
    from banet_tf.data.camera import DIODE_FX
    from banet_tf.data.diode import index_diode

    root, _ = diode_root
    index = index_diode(str(root), "val", validation="headers", progress=False)
    assert {s.focal_px for s in index.samples} == {DIODE_FX}


def test_focal_scale_of_a_synthetic_pinhole_scene():
    """A plane at depth Z seen through two focal lengths: the rescaled depth is the true one."""
    from banet_tf.runtime.imaging import Placement, focal_scale

    # Training: images 1216 wide at fx 720, half-sampled -> fx 360 at the network's input.
    # An object of width S at depth Z spans fx * S / Z input pixels; the network reads depth from that.
    def network_depth(apparent_px, size_m=2.0, trained_fx=360.0):
        return trained_fx * size_m / apparent_px

    # The user's camera: fx 1500 on 3000-pixel-wide images, fitted to a 608-wide input.
    placement = Placement(image_size=(1000, 3000), valid_size=(203, 608))
    z = 12.0
    apparent_in_input = 1500 * 2.0 / z * 608 / 3000
    predicted = network_depth(apparent_in_input)
    assert predicted != pytest.approx(z, rel=0.1)
    assert predicted * focal_scale(1500.0, placement, 360.0) == pytest.approx(z)
    # The training camera itself (fx 720 at 1216 wide, fitted to 608): no change.
    assert focal_scale(720.0, Placement((352, 1216), (176, 608)), 360.0) == pytest.approx(1.0)
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="focal length in pixels > 0"):
            focal_scale(bad, placement, 360.0)


@pytest.mark.slow
def test_a_model_trained_on_one_camera_is_metric_on_another_with_its_focal_length(tmp_path):
    """The same street scenes rendered through two lenses, fx 721 px and 1.5 times that: train on the first,
    export, then infer on both with `deploy/infer_tflite.py`, with and without `--focal-px`.

    Scored on each camera's `val_selection_cropped` (352x1216, KITTI's benchmark crop, the geometry the
    network trained on), with each camera's own exact depth. A model that predicts the same depth
    everywhere would pass the first camera and fail the second: the test needs a model that learned
    depth from the image's geometry, and 120 steps of BANet-Vanilla give one (AbsRel about 27 %).
    """
    import subprocess
    import sys

    from banet_tf.config import DataConfig, ModelConfig, TrainConfig
    from banet_tf.data.index import read_depth
    from banet_tf.data.kitti import index_kitti
    from banet_tf.data.sample import KITTI_FX, write_kitti_sample
    from banet_tf.metrics import average_metrics, compute_depth_metrics
    from banet_tf.runtime.imaging import fit_to_input, focal_scale
    from banet_tf.training.trainer import Trainer

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ratio = 1.5
    cameras = {"train": tmp_path / "camera_a", "other": tmp_path / "camera_b"}
    write_kitti_sample(str(cameras["train"]), count=40, seed=7)
    write_kitti_sample(str(cameras["other"]), count=40, seed=7, focal_px=ratio * KITTI_FX)

    data = DataConfig(dataset="kitti", data_root=str(cameras["train"]), input_size=(96, 320), downsample=4,
                      deterministic=True)
    model = ModelConfig(variant="vanilla", backbone="mobilenet_v2", input_size=(96, 320))
    train = TrainConfig(out_dir=str(tmp_path / "runs"), name="run", epochs=3, steps_per_epoch=40, batch_size=4,
                        learning_rate=2e-3, loss="l1", val_split="val", batchnorm_momentum=0.9,
                        plateau_patience=50)
    Trainer(data, model, train, log=lambda *a: None).run()
    run = tmp_path / "runs" / "run"
    export = subprocess.run([sys.executable, "deploy/export_tflite.py", "--run", str(run), "--formats", "float32",
                             "--gpu-placement", "off",
                             "--no-parity"], capture_output=True, text=True, cwd=root, timeout=600)
    assert export.returncode == 0, export.stderr[-3000:]
    tflite = run / "export" / "banet_float32.tflite"

    def scored(camera: str, *flags) -> dict:
        index = index_kitti(str(cameras[camera]), "val_selection", validation="headers", progress=False)
        out = tmp_path / "infer" / camera / (flags[-1] if flags else "plain")
        images = os.path.dirname(index.samples[0].image)
        result = subprocess.run([sys.executable, "deploy/infer_tflite.py", str(tflite), images, "--out", str(out),
                                 *flags], capture_output=True, text=True, cwd=root, timeout=300)
        assert result.returncode == 0, result.stderr[-3000:]
        per_image, scales = [], []
        for sample in index.samples:
            stem = os.path.splitext(os.path.basename(sample.image))[0]
            depth, truth = np.load(out / f"{stem}_depth.npy"), read_depth(sample)
            per_image.append(compute_depth_metrics(depth, truth))
            scales.append(np.median(truth[truth > 0] / depth[truth > 0]))
        return {**average_metrics(per_image), "scale": float(np.median(scales)), "stdout": result.stdout,
                "fx": {s.focal_px for s in index.samples}}

    home = scored("train", "--focal-px", str(KITTI_FX))
    other = scored("other", "--focal-px", str(ratio * KITTI_FX))
    unscaled = scored("other")
    assert sorted(other["fx"]) == [pytest.approx(ratio * KITTI_FX)]  # the second camera's intrinsics files say so
    assert "depth rescaled from the training camera's 180.4 px" in other["stdout"]
    assert "the training camera is assumed" in unscaled["stdout"]
    summary = {name: (round(r["absrel"], 1), round(r["scale"], 3)) for name, r in
               (("training camera", home), ("other, --focal-px", other), ("other, no flag", unscaled))}
    # The model is metric on its own camera, and as metric on the other with its focal length...
    assert home["absrel"] < 40.0 and 0.8 < home["scale"] < 1.25, summary
    assert abs(other["absrel"] - home["absrel"]) < 0.3 * home["absrel"], summary
    assert other["scale"] == pytest.approx(home["scale"], rel=0.15), summary
    # ...and without it reads the longer lens's depth as 1 / 1.5 of the truth. (The training camera's own
    # rescale is not 1: its 352x1216 crops fit the 96x320 input at 320/1216, not at the 1/4 it trained at.)
    assert unscaled["absrel"] > other["absrel"] + 8.0, summary
    home_factor = focal_scale(KITTI_FX, fit_to_input(np.zeros((352, 1216, 3), np.uint8), (96, 320))[1],
                              KITTI_FX / 4)
    assert unscaled["scale"] / home["scale"] == pytest.approx(ratio * home_factor, rel=0.15), summary


def test_the_export_describes_the_training_camera_from_the_run_or_the_dataset(kitti_root, tmp_path):
    """`camera.json` beside the model when training wrote one; for an older run, the training split's files."""
    import json

    from banet_tf.config import DataConfig
    from banet_tf.data.camera import CAMERA_FILE
    from banet_tf.data.sample import KITTI_FX
    from banet_tf.deploy.export_run import training_description

    data = DataConfig(dataset="kitti", data_root=str(kitti_root[0]), downsample=4)
    model_path = str(tmp_path / "best.keras")
    older = training_description(data, "train", model_path)
    assert older["dataset"] == "kitti" and older["split"] == "train"
    assert older["focal_px"] == pytest.approx(KITTI_FX / 4) and older["image_focal_px"] == pytest.approx(KITTI_FX)
    (tmp_path / CAMERA_FILE).write_text(json.dumps({**older, "focal_px": 123.0}))
    assert training_description(data, "train", model_path)["focal_px"] == 123.0
