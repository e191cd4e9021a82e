"""The training camera's focal length: read from each dataset's own files, and the runtime's rescaling for another."""

from __future__ import annotations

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
    with pytest.raises(DatasetError, match=r"calib_cam_to_cam.txt: P_rect_02 is not 12 numbers"):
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
