import numpy as np
import pytest

from banet_tf.metrics import METRIC_NAMES, MetricAccumulator, average_metrics, compute_depth_metrics, depth_metrics_tf


def test_hand_computed_four_pixels():
    gt = np.array([1.0, 4.0, 2.0, 2.0])
    pred = np.array([2.0, 2.0, 2.0, 2.4])
    m = compute_depth_metrics(pred, gt)
    # e = [1, -2, 0, 0.4], e/gt = [1, -0.5, 0, 0.2], d = [ln 2, -ln 2, 0, ln 1.2], ratios [2, 2, 1, 1.2].
    assert m["absrel"] == pytest.approx(42.5)
    assert m["sqrel"] == pytest.approx(32.25)
    assert m["mae"] == pytest.approx(0.85)
    assert m["rmse"] == pytest.approx(np.sqrt(1.29))
    assert m["irmse"] == pytest.approx(1000 * np.sqrt((0.25 + 0.0625 + 0 + (0.5 - 1 / 2.4) ** 2) / 4))
    d = np.array([np.log(2), -np.log(2), 0, np.log(1.2)])
    assert m["silog"] == pytest.approx(100 * np.sqrt(np.mean(d**2) - np.mean(d) ** 2))
    assert m["silog"] == pytest.approx(49.6447, abs=1e-4)
    assert (m["d25"], m["d56"], m["d95"]) == (50.0, 50.0, 50.0)


def test_perfect_prediction():
    gt = np.random.default_rng(0).uniform(1, 80, (5, 7))
    m = compute_depth_metrics(gt.copy(), gt)
    for name in ("silog", "sqrel", "absrel", "mae", "rmse", "irmse"):
        assert m[name] == pytest.approx(0.0, abs=1e-9)
    assert (m["d25"], m["d56"], m["d95"]) == (100.0, 100.0, 100.0)


def test_single_valid_pixel_and_masks():
    gt = np.array([[0.0, 2.0], [3.0, 0.0]])
    pred = np.array([[5.0, 4.0], [9.0, 1.0]])
    # The mask removes the 3 m pixel: only gt = 2, pred = 4 remains.
    m = compute_depth_metrics(pred, gt, mask=np.array([[True, True], [False, True]]))
    assert m["silog"] == pytest.approx(0.0, abs=1e-9)
    assert (m["sqrel"], m["absrel"], m["mae"], m["rmse"]) == pytest.approx((100.0, 100.0, 2.0, 2.0))
    assert m["irmse"] == pytest.approx(250.0)
    # The ratio is 2, above 1.25^3 = 1.95.
    assert (m["d25"], m["d56"], m["d95"]) == (0.0, 0.0, 0.0)


def test_scale_error_and_sqrel_divides_by_gt_squared():
    gt = np.array([1.0, 10.0])
    m = compute_depth_metrics(gt * 1.2, gt)
    assert m["silog"] == pytest.approx(0.0, abs=1e-5)  # scale-invariant
    assert m["sqrel"] == pytest.approx(4.0)  # 100 * 0.2^2, unlike Eigen's e^2 / gt
    assert m["d25"] == 100.0


def test_delta_thresholds_are_1_25_and_its_square_and_cube():
    """Ratios just inside and just outside 1.25, 1.5625 and 1.953125, over and under the truth alike."""
    gt = np.full(8, 10.0)
    ratios = np.array([1.24, 1.26, 1.55, 1.57, 1.95, 1.96, 1 / 1.24, 1 / 1.96])
    in_graph, _ = depth_metrics_tf((gt * ratios)[None, None].astype(np.float32), gt[None, None].astype(np.float32))
    for name, metrics in (("numpy", compute_depth_metrics(gt * ratios, gt)),
                          ("tf", {k: float(v[0]) for k, v in in_graph.items()})):
        # Inside 1.25: 1.24 and 1/1.24. Inside 1.25^2: also 1.26 and 1.55. Inside 1.25^3: also 1.57 and 1.95.
        assert (metrics["d25"], metrics["d56"], metrics["d95"]) == pytest.approx((25.0, 50.0, 75.0)), name


def test_images_are_averaged_not_pixels():
    a = compute_depth_metrics(np.array([2.0]), np.array([1.0]))  # absrel 100
    b = compute_depth_metrics(np.full(9, 1.0), np.full(9, 1.0))  # absrel 0
    assert average_metrics([a, b])["absrel"] == pytest.approx(50.0)


def test_bad_input():
    with pytest.raises(ValueError, match="one shape"):
        compute_depth_metrics(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="no valid ground-truth pixel"):
        compute_depth_metrics(np.ones(3), np.zeros(3))


def test_tensorflow_matches_numpy_reference():
    rng = np.random.default_rng(1)
    gt = rng.uniform(0.5, 80, (3, 16, 20, 1)).astype(np.float32)
    gt[rng.random(gt.shape) < 0.6] = 0  # sparse, LiDAR-like
    pred = (np.clip(gt * rng.uniform(0.7, 1.4, gt.shape), 0, None).astype(np.float32)
            + rng.uniform(0, 3, gt.shape).astype(np.float32))
    mask = rng.random(gt.shape) < 0.9
    gt[2] = 0  # an image without ground truth
    values, has_pixels = depth_metrics_tf(pred, gt, mask)
    assert has_pixels.numpy().tolist() == [True, True, False]
    for i in range(2):
        reference = compute_depth_metrics(pred[i], gt[i], mask[i])
        for name in METRIC_NAMES:
            np.testing.assert_allclose(values[name].numpy()[i], reference[name], rtol=1e-5, atol=1e-6)
        assert np.isnan(values["silog"].numpy()[2])
    accumulator = MetricAccumulator()
    accumulator.update({k: v.numpy() for k, v in values.items()}, has_pixels.numpy())
    assert accumulator.images == 2
    expected = average_metrics([compute_depth_metrics(pred[i], gt[i], mask[i]) for i in range(2)])
    for name in METRIC_NAMES:
        assert accumulator.result()[name] == pytest.approx(expected[name], rel=1e-5)
