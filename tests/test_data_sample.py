import hashlib
import os

import cv2
import numpy as np

from banet_tf.data import sample


def _files(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


def test_kitti_sample_layout(kitti_root):
    root, counts = kitti_root
    assert counts["train"] + counts["val"] == 8 and counts["val"] >= 2 and counts["test"] == 1
    files = _files(root)
    for calib in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt"):
        assert f"2011_09_26/{calib}" in files
    raw = [f for f in files if f.startswith("2011_09_26/2011_09_26_drive_0001_sync/image_02/data/")]
    annotated = [f for f in files if f.startswith(
        "data_depth_annotated/train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02/")]
    # Two annotated frames: raw has 5 more at each end without ground truth.
    assert [os.path.basename(f) for f in annotated] == ["0000000005.png", "0000000006.png"]
    assert len(raw) == 12 and raw[0].endswith("0000000000.png") and raw[-1].endswith("0000000011.png")
    assert "2011_09_26/2011_09_26_drive_0001_sync/oxts/timestamps.txt" in files
    selection = [f for f in files if f.startswith("depth_selection/val_selection_cropped/")]
    assert ("depth_selection/val_selection_cropped/image/"
            "2011_09_26_drive_0002_sync_image_0000000005_image_02.png") in selection
    assert ("depth_selection/val_selection_cropped/groundtruth_depth/"
            "2011_09_26_drive_0002_sync_groundtruth_depth_0000000005_image_02.png") in selection
    assert ("depth_selection/val_selection_cropped/velodyne_raw/"
            "2011_09_26_drive_0002_sync_velodyne_raw_0000000005_image_02.png") in selection
    intrinsics = (root / "depth_selection/val_selection_cropped/intrinsics"
                  / "2011_09_26_drive_0002_sync_image_0000000005_image_02.txt")
    k = np.array(intrinsics.read_text().split(), float).reshape(3, 3)
    assert k[0, 0] == sample.KITTI_FX and k[2, 2] == 1
    assert "depth_selection/test_depth_prediction_anonymous/image/0000000000.png" in files


def test_kitti_ground_truth_is_sparse_uint16_lidar(kitti_root):
    root, _ = kitti_root
    folder = root / "data_depth_annotated/train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_03"
    gt = cv2.imread(str(folder / "0000000005.png"), cv2.IMREAD_UNCHANGED)
    image = cv2.imread(str(root / "2011_09_26/2011_09_26_drive_0001_sync/image_03/data/0000000005.png"))
    assert gt.dtype == np.uint16 and gt.shape == image.shape[:2] == sample.KITTI_SIZE
    density = (gt > 0).mean()
    assert 0.15 <= density <= 0.30
    # Nothing above the top scan line (+2 degrees) and nothing beyond 80 m.
    top = int(sample.KITTI_CY - sample.KITTI_FX * np.tan(np.radians(2.0))) - 2
    assert not gt[:top].any()
    assert gt.max() / 256.0 <= sample.KITTI_MAX_DEPTH_M
    # Scan lines: rows are either dense with returns or empty.
    row_density = (gt[top:] > 0).mean(axis=1)
    assert (row_density < 0.05).mean() > 0.3 and (row_density > 0.5).mean() > 0.2


def test_render_depth_is_exact_for_the_ground_plane():
    camera = sample.kitti_camera(2, 0.0)
    scene = sample.render.Scene(boxes=(), ground_y=1.65)
    _, depth = sample.render.render(scene, camera)
    v = np.arange(camera.height) + 0.5
    expected = np.where(v > camera.cy, 1.65 * camera.fy / (v - camera.cy), np.inf)
    np.testing.assert_allclose(depth[:, 100], expected, rtol=1e-5)


def test_diode_sample_layout_and_masks(diode_root):
    root, counts = diode_root
    assert sum(counts.values()) == 4 and set(counts) == {"train/indoors", "train/outdoor", "val/indoors", "val/outdoor"}
    images = [f for f in _files(root) if f.endswith(".png")]
    assert len(images) == 4
    for image in images:
        split, kind, scene, scan, name = image.split("/")
        assert split in ("train", "val") and scene.startswith("scene_") and scan.startswith("scan_")
        assert name.split("_")[2] == kind
        stem = str(root / image)[:-4]
        depth = np.load(stem + "_depth.npy", allow_pickle=False)
        mask = np.load(stem + "_depth_mask.npy", allow_pickle=False)
        assert depth.shape == (768, 1024, 1) and depth.dtype == np.float32 and mask.shape == (768, 1024)
        assert set(np.unique(mask)) <= {0.0, 1.0} and 0.5 < mask.mean() < 1.0
        assert depth[mask > 0].max() <= sample.DIODE_RANGE_M[kind]


def test_sample_is_deterministic_by_seed(tmp_path):
    digests = []
    for run in ("a", "b", "c"):
        out = tmp_path / run
        sample.write_diode_sample(str(out), count=4, seed=1 if run != "c" else 2, workers=1)
        digests.append(hashlib.sha256(b"".join((out / f).read_bytes() for f in _files(out))).hexdigest())
    assert digests[0] == digests[1] != digests[2]


def test_middlebury_sample_is_one_diode_scan(tmp_path):
    counts = sample.write_middlebury_sample(str(tmp_path))
    assert counts == {"val/indoors": 1}
    stem = tmp_path / "val/indoors/scene_00000/scan_00000/00000_00000_indoors_000_000"
    depth = np.load(str(stem) + "_depth.npy")
    assert depth.shape == (500, 741, 1)
    valid = depth[..., 0] > 0
    assert 0.9 < valid.mean() < 0.95 and 2.0 < depth[valid].min() < depth[valid].max() < 5.1


def test_cli(tmp_path, capsys):
    assert sample.main(["--format", "middlebury", "--out", str(tmp_path)]) == 0
    assert "wrote middlebury sample" in capsys.readouterr().out
