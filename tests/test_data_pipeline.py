import dataclasses

import cv2
import numpy as np
import pytest

from banet_tf.config import DataConfig
from banet_tf.data.index import read_depth, read_mask
from banet_tf.data.pipeline import build_dataset
from banet_tf.data.registry import index_dataset


def _kitti(root, split="train", **overrides):
    config = DataConfig(dataset="kitti", data_root=str(root), split=split, deterministic=True, **overrides)
    return index_dataset(config, progress=False), config


def _batches(dataset):
    return [{k: v.numpy() for k, v in b.items()} for b in dataset]


def test_kitti_train_batches(kitti_root):
    index, config = _kitti(kitti_root[0])
    batches = _batches(build_dataset(index, config, "train", batch_size=2))
    assert len(batches) == len(index) // 2
    batch = batches[0]
    assert batch["image"].shape == (2, 192, 608, 3) and batch["image"].dtype == np.float32
    assert batch["depth"].shape == batch["mask"].shape == (2, 192, 608, 1)
    assert 0 <= batch["image"].min() and batch["image"].max() <= 255
    # 176 real rows (352 / 2), then 16 rows of padding: zero and invalid.
    assert not batch["mask"][:, 176:].any() and not batch["image"][:, 176:].any() and not batch["depth"][:, 176:].any()
    assert batch["mask"][:, :176].mean() > 0.15
    valid = batch["mask"] > 0
    assert np.all(batch["depth"][valid] > 0) and np.all(batch["depth"][valid] <= 80)
    assert not batch["depth"][~valid].any()


def test_half_sampling_never_averages_invalid_zeros(tmp_path):
    # Checkerboard ground truth: every 2x2 block holds two valid pixels of 10 m and two zeros.
    image = np.full((64, 96, 3), 100, np.uint8)
    depth = np.zeros((64, 96), np.uint16)
    depth[::2, ::2] = depth[1::2, 1::2] = 10 * 256
    depth[:32, :2] = 0  # one fully invalid block column in the top rows
    cv2.imwrite(str(tmp_path / "a.png"), image)
    cv2.imwrite(str(tmp_path / "a_depth.png"), depth)
    (tmp_path / "train.csv").write_text("a.png,a_depth.png\n")
    config = DataConfig(dataset="csv", data_root=str(tmp_path), split="train", input_size=(32, 64),
                        crop_size=None, deterministic=True)
    batch = _batches(build_dataset(index_dataset(config, progress=False), config, "eval"))[0]
    small, mask = batch["depth"][0, ..., 0], batch["mask"][0, ..., 0]
    assert np.all(small[mask > 0] == 10.0)
    assert not mask[:16, 0].any() and mask[16:, 0].all() and not mask[:, 48:].any()


def test_half_sampling_matches_a_numpy_reference_on_an_odd_sized_sample(tmp_path):
    rng = np.random.default_rng(3)
    h, w = 37, 51  # odd: the last block row and column hold fewer real pixels
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 90.0, (h, w)).astype(np.float32)
    depth[rng.uniform(size=(h, w)) < 0.6] = 0.0
    bad = rng.uniform(size=(h, w))
    depth[bad < 0.05] = np.nan
    depth[(bad >= 0.05) & (bad < 0.1)] = np.inf
    depth[(bad >= 0.1) & (bad < 0.15)] = -3.0
    cv2.imwrite(str(tmp_path / "a.png"), image[..., ::-1])
    # The index refuses NaN, inf and negative depth; the pipeline masks them all the same. Indexed with
    # them cleared, then read with them in.
    np.save(tmp_path / "a.npy", np.where(np.isfinite(depth) & (depth >= 0), depth, 0.0))
    (tmp_path / "train.csv").write_text("a.png,a.npy\n")
    config = DataConfig(dataset="csv", data_root=str(tmp_path), split="train", input_size=(32, 32),
                        crop_size=None, max_depth_m=80.0, validation="headers", deterministic=True)
    index = index_dataset(config, progress=False)
    np.save(tmp_path / "a.npy", depth)
    batch = _batches(build_dataset(index, config, "eval"))[0]

    valid = np.isfinite(depth) & (depth > 0) & (depth <= 80.0)
    clean = np.where(valid, depth, 0.0)
    ref_image = np.zeros((19, 26, 3))
    ref_depth = np.zeros((19, 26))
    for i in range(19):
        for j in range(26):
            block = (slice(2 * i, 2 * i + 2), slice(2 * j, 2 * j + 2))
            ref_image[i, j] = image[block].reshape(-1, 3).mean(0)
            if valid[block].any():
                ref_depth[i, j] = clean[block][valid[block]].mean()
    np.testing.assert_allclose(batch["image"][0, :19, :26], ref_image, atol=1e-3)
    np.testing.assert_allclose(batch["depth"][0, :19, :26, 0], ref_depth, rtol=1e-5)
    assert np.array_equal(batch["mask"][0, :19, :26, 0] > 0, ref_depth > 0)
    assert np.array_equal(batch["mask_full"][0, :h, :w, 0] > 0, valid)
    np.testing.assert_array_equal(batch["depth_full"][0, :h, :w, 0], clean)


def _asymmetric_sample(folder):
    """The left half is bright with ground truth, the right half dark without."""
    image = np.zeros((64, 128, 3), np.uint8)
    image[:, :64] = 220
    depth = np.zeros((64, 128), np.uint16)
    depth[:, :64] = 5 * 256
    cv2.imwrite(str(folder / "a.png"), image)
    cv2.imwrite(str(folder / "a_depth.png"), depth)
    (folder / "train.csv").write_text("image,depth\na.png,a_depth.png\n")


def test_flips_move_image_depth_and_mask_together(tmp_path):
    _asymmetric_sample(tmp_path)
    config = DataConfig(dataset="csv", data_root=str(tmp_path), input_size=(32, 64), crop_size=None,
                        brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, deterministic=True, seed=7)
    index = index_dataset(config, progress=False)
    flipped = 0
    for batch in _batches(build_dataset(index, config, "train", repeat=16)):
        image, depth, mask = batch["image"][0, ..., 0], batch["depth"][0, ..., 0], batch["mask"][0, ..., 0]
        bright = image > 100
        assert np.array_equal(bright, mask > 0) and np.array_equal(depth > 0, mask > 0)
        flipped += bool(bright[:, -1].all())
    assert 0 < flipped < 16


def test_random_crop_moves_and_keeps_image_depth_and_mask_aligned(tmp_path):
    """Every pixel says where it came from: the image's red and green hold its row and column, the depth
    both, and the mask a pattern of them. Each crop must show one offset in all three, and move."""
    rows, cols = np.mgrid[0:48, 0:80]
    image = np.stack([np.zeros_like(rows), cols, rows], -1).astype(np.uint8)  # BGR on disk: R = row, G = col
    cv2.imwrite(str(tmp_path / "a.png"), image)
    np.save(tmp_path / "a_depth.npy", (1000.0 + 100.0 * rows + cols).astype(np.float32))
    cv2.imwrite(str(tmp_path / "a_mask.png"), (((rows + 2 * cols) % 5 != 0) * 255).astype(np.uint8))
    (tmp_path / "train.csv").write_text("image,depth,mask\na.png,a_depth.npy,a_mask.png\n")
    config = DataConfig(dataset="csv", data_root=str(tmp_path), input_size=(32, 64), crop_size=(24, 40),
                        downsample=1, max_depth_m=1e5, flip=False, brightness=0.0, contrast=0.0, saturation=0.0,
                        hue=0.0, deterministic=True, seed=3)
    index = index_dataset(config, progress=False)
    offsets = set()
    for batch in _batches(build_dataset(index, config, "train", repeat=12)):
        picture, depth, mask = batch["image"][0], batch["depth"][0, ..., 0], batch["mask"][0, ..., 0]
        assert not picture[24:].any() and not picture[:, 40:].any() and not mask[24:].any()  # the padding
        crop_rows, crop_cols = np.rint(picture[:24, :40, 0]), np.rint(picture[:24, :40, 1])
        top, left = int(crop_rows[0, 0]), int(crop_cols[0, 0])
        expected_rows, expected_cols = np.mgrid[top:top + 24, left:left + 40]
        np.testing.assert_array_equal(crop_rows, expected_rows)
        np.testing.assert_array_equal(crop_cols, expected_cols)
        pattern = (expected_rows + 2 * expected_cols) % 5 != 0
        np.testing.assert_array_equal(mask[:24, :40] > 0, pattern)
        np.testing.assert_allclose(depth[:24, :40], np.where(pattern, 1000.0 + 100.0 * expected_rows
                                                             + expected_cols, 0.0))
        assert 0 <= top <= 48 - 24 and 0 <= left <= 80 - 40
        offsets.add((top, left))
    assert len(offsets) >= 6, offsets  # the crop moves, in both directions
    assert len({t for t, _ in offsets}) > 1 and len({c for _, c in offsets}) > 1


def test_colour_jitter_touches_the_image_only(tmp_path):
    _asymmetric_sample(tmp_path)
    config = DataConfig(dataset="csv", data_root=str(tmp_path), input_size=(32, 64), crop_size=None,
                        flip=False, deterministic=True)
    index = index_dataset(config, progress=False)
    batches = _batches(build_dataset(index, config, "train", repeat=4))
    means = {round(float(b["image"][0, :, :32].mean()), 3) for b in batches}
    assert len(means) > 1
    for b in batches:
        assert np.all(b["depth"][0, :, :32] == 5.0) and not b["depth"][0, :, 32:].any()


def test_deterministic_by_seed(kitti_root):
    index, config = _kitti(kitti_root[0])
    first = _batches(build_dataset(index, config, "train", batch_size=2))
    again = _batches(build_dataset(index, config, "train", batch_size=2))
    other = _batches(build_dataset(index, dataclasses.replace(config, seed=1), "train", batch_size=2))
    for a, b in zip(first, again, strict=True):
        assert list(a["name"]) == list(b["name"])
        np.testing.assert_array_equal(a["image"], b["image"])
    assert any(not np.array_equal(a["image"], b["image"]) for a, b in zip(first, other, strict=True))
    # Each epoch is a new order and new augmentation.
    two = _batches(build_dataset(index, config, "train", batch_size=len(index), repeat=2))
    assert not np.array_equal(two[0]["image"], two[1]["image"])


def test_eval_keeps_full_resolution_ground_truth(kitti_root):
    index, config = _kitti(kitti_root[0], "val_selection")
    batch = _batches(build_dataset(index, config, "eval", batch_size=len(index)))[0]
    assert batch["depth_full"].shape == (len(index), 384, 1216, 1)
    assert batch["valid_size"].tolist() == [[176, 608]] * len(index)
    assert batch["full_size"].tolist() == [[352, 1216]] * len(index)
    for i, sample in enumerate(index.samples):
        assert batch["name"][i].decode() == sample.name
        gt = read_depth(sample)
        np.testing.assert_array_equal(batch["depth_full"][i, :352, :, 0], gt)
        np.testing.assert_array_equal(batch["mask_full"][i, :352, :, 0], (gt > 0).astype(np.float32))
        assert not batch["mask_full"][i, 352:].any()
        # No augmentation: the input is the plain 2x2 block average of the photo.
        rgb = cv2.cvtColor(cv2.imread(sample.image), cv2.COLOR_BGR2RGB).astype(np.float32)
        np.testing.assert_allclose(batch["image"][i, :176], rgb.reshape(176, 2, 608, 2, 3).mean((1, 3)), atol=1e-3)


def test_eval_crop_is_kitti_bottom_centre(kitti_root):
    index, config = _kitti(kitti_root[0], "val")
    batch = _batches(build_dataset(index, config, "eval", batch_size=1))[0]
    gt = read_depth(index.samples[0])
    np.testing.assert_array_equal(batch["depth_full"][0, :352, :, 0], gt[375 - 352 :, 13 : 13 + 1216])


def test_diode_validity_uses_mask_and_range(diode_root):
    config = DataConfig(dataset="diode", data_root=str(diode_root[0]), split="val", input_size=(384, 512),
                        crop_size=None, deterministic=True)
    index = index_dataset(config, progress=False)
    batch = _batches(build_dataset(index, config, "eval", batch_size=len(index)))[0]
    for i, sample in enumerate(index.samples):
        depth, mask = read_depth(sample), read_mask(sample)
        expected = mask & (depth > 0) & (depth <= sample.max_depth_m)
        np.testing.assert_array_equal(batch["mask_full"][i, ..., 0] > 0, expected)
        assert batch["mask"][i].mean() > 0.5


def test_calibration_mode_reads_images_only(kitti_root):
    index, config = _kitti(kitti_root[0], "test")
    batches = _batches(build_dataset(index, config, "calibration"))
    assert len(batches) == len(index) and set(batches[0]) == {"name", "image"}
    assert batches[0]["image"].shape == (1, 192, 608, 3)
    with pytest.raises(ValueError, match="has no ground truth: only mode='calibration'"):
        build_dataset(index, config, "eval")


def test_middlebury_through_the_diode_loader(tmp_path):
    from banet_tf.data.sample import write_middlebury_sample

    write_middlebury_sample(str(tmp_path))
    config = DataConfig(dataset="diode", data_root=str(tmp_path), split="val", scene_type="indoors",
                        input_size=(256, 384), crop_size=None)
    batch = _batches(build_dataset(index_dataset(config, progress=False), config, "eval"))[0]
    assert batch["valid_size"].tolist() == [[250, 371]] and batch["full_size"].tolist() == [[500, 741]]
    assert not batch["mask"][0, 250:].any() and not batch["mask"][0, :, 371:].any()
    depth = batch["depth"][0][batch["mask"][0] > 0]
    assert 2.0 < depth.min() and depth.max() < 5.1


def test_samples_too_large_for_the_input_fail_before_training(kitti_root, tmp_path):
    from banet_tf.data.sample import write_middlebury_sample

    write_middlebury_sample(str(tmp_path))
    config = DataConfig(dataset="diode", data_root=str(tmp_path), split="val", input_size=(192, 352), crop_size=None)
    with pytest.raises(ValueError, match=r"00000_00000_indoors_000_000.png is 500x741: after half-sampling it is "
                                         r"250x371, larger than input_size=\(192, 352\). "
                                         r"Use input_size of at least \(256, 384\)"):
        build_dataset(index_dataset(config, progress=False), config, "eval")
    index, kitti = _kitti(kitti_root[0], "val_selection", crop_size=(360, 1216))
    with pytest.raises(ValueError, match=r"is 352x1216, smaller than crop_size=\(360, 1216\)"):
        build_dataset(index, kitti, "eval")


def test_evaluation_at_ground_truth_resolution_against_numpy_and_cv2(kitti_root):
    """`evaluate_predictions` against an independent reckoning: KITTI's bottom-centred crop of the full
    image and ground truth, block-mean half-sampling (cv2's area resize), the predictor's map cropped of its
    padding and resized bilinearly (cv2) to the crop, and the metrics of each image averaged."""
    from banet_tf.metrics import average_metrics, compute_depth_metrics
    from banet_tf.training.evaluation import evaluate_predictions

    index, config = _kitti(kitti_root[0], split="val", input_size=(96, 320), downsample=4)
    rows = np.arange(96, dtype=np.float32)[:, None]

    def predict(network_input):  # depends on the pixels it is given and on where they are
        return 2.0 + network_input[..., 0] / 16.0 + 0.05 * rows + 0.01 * np.arange(320, dtype=np.float32)

    result = evaluate_predictions(predict, build_dataset(index, config, "eval", batch_size=2))
    per_image = []
    for sample in index.samples:
        image = cv2.cvtColor(cv2.imread(sample.image), cv2.COLOR_BGR2RGB).astype(np.float32)
        depth = read_depth(sample)
        h, w = depth.shape
        top, left = h - 352, (w - 1216) // 2
        image, depth = image[top:, left:left + 1216], depth[top:, left:left + 1216]
        small = cv2.resize(image, (304, 88), interpolation=cv2.INTER_AREA)
        network_input = np.zeros((96, 320, 3), np.float32)
        network_input[:88, :304] = small
        prediction = cv2.resize(predict(network_input)[:88, :304], (1216, 352), interpolation=cv2.INTER_LINEAR)
        per_image.append(compute_depth_metrics(prediction, depth, (depth > 0) & (depth <= config.max_depth_m)))
    expected = average_metrics(per_image)
    assert result["images"] == len(index.samples) >= 2
    for name, value in expected.items():
        assert result["metrics"][name] == pytest.approx(value, rel=2e-3, abs=2e-3), name


def test_a_file_the_pipeline_cannot_decode_is_named(kitti_root, tmp_path):
    from conftest import copy_tree

    from banet_tf.data.index import DatasetError
    from banet_tf.data.pipeline import naming_bad_files

    root = copy_tree(kitti_root[0], tmp_path / "kitti")
    gt = root / "data_depth_annotated/val/2011_09_26_drive_0002_sync/proj_depth/groundtruth/image_02/0000000005.png"
    content = bytearray(gt.read_bytes())
    content[100:-40] = bytes((b * 7 + 3) % 256 for b in content[100:-40])  # header and IEND trailer whole
    gt.write_bytes(bytes(content))
    config = DataConfig(dataset="kitti", data_root=str(root), input_size=(96, 320), downsample=4)
    index = index_dataset(config, "val", progress=False)  # the header checks pass it
    with pytest.raises(DatasetError, match=rf"kitti val: bad sample {gt}: cannot be decoded \(corrupt data"):
        with naming_bad_files(index):
            _batches(build_dataset(index, config, "eval", 2))
    # The int8 converter reads its calibration images itself and quotes the decoder's error in its own.
    import tensorflow as tf

    from banet_tf.deploy.export import ExportError

    with pytest.raises(DatasetError, match=rf"bad sample {gt}: cannot be decoded"), naming_bad_files(index):
        try:
            _batches(build_dataset(index, config, "eval", 2))
        except tf.errors.InvalidArgumentError as error:
            raise ExportError(f"int8 conversion failed with builtin ops only: {error}") from error
    # Another error passes through as it is.
    with pytest.raises(ValueError, match="unrelated"), naming_bad_files(index):
        raise ValueError("unrelated")
    with pytest.raises(ExportError, match="Flex"), naming_bad_files(index):
        raise ExportError("int8 needs Flex ops")
