import keras
import numpy as np
import pytest

from banet_tf.losses import MaskedL1Loss, SILogLoss, get_loss, l1_loss, silog_loss


def test_silog_of_a_constant_log_offset():
    gt = np.random.default_rng(0).uniform(1, 80, (2, 8, 8, 1)).astype(np.float32)
    mask = np.ones_like(gt)
    pred = gt * np.exp(0.3)
    # d = 0.3 everywhere: sqrt(d^2 - lambda d^2) = 0.3 sqrt(1 - lambda).
    assert float(silog_loss(pred, gt, mask, variance_focus=0.85)) == pytest.approx(10 * 0.3 * np.sqrt(0.15), rel=1e-4)
    assert float(silog_loss(pred, gt, mask, variance_focus=1.0)) == pytest.approx(0.0, abs=1e-4)
    assert float(silog_loss(gt, gt, mask)) == pytest.approx(0.0, abs=1e-4)


def test_losses_ignore_invalid_pixels():
    gt = np.array([[2.0, 4.0, 0.0, 7.0]], np.float32).reshape(1, 1, 4, 1)
    mask = np.array([[1, 1, 1, 0]], np.float32).reshape(1, 1, 4, 1)
    pred = np.array([[3.0, 2.0, 100.0, 1000.0]], np.float32).reshape(1, 1, 4, 1)
    # Valid: the first two (the third has no ground truth, the fourth is masked out).
    assert float(l1_loss(pred, gt, mask)) == pytest.approx((1 + 2) / 2)
    d = np.log([1.5, 0.5])
    expected = 10 * np.sqrt(np.mean(d**2) - 0.85 * np.mean(d) ** 2)
    assert float(silog_loss(pred, gt, mask)) == pytest.approx(expected, rel=1e-5)
    assert float(l1_loss(pred, gt, np.zeros_like(mask))) == 0.0
    assert float(silog_loss(pred, gt, np.zeros_like(mask))) == 0.0


def test_wrappers_and_lookup():
    gt = np.full((1, 2, 2, 1), 4.0, np.float32)
    y_true = np.concatenate([gt, np.ones_like(gt)], -1)
    pred = gt + 1
    assert float(MaskedL1Loss()(y_true, pred)) == pytest.approx(1.0)
    loss = SILogLoss(variance_focus=0.5)
    restored = keras.losses.deserialize(keras.losses.serialize(loss))
    assert restored.variance_focus == 0.5
    assert float(restored(y_true, pred)) == pytest.approx(float(silog_loss(pred, gt, np.ones_like(gt), 0.5)))
    assert float(get_loss("l1")(pred, gt, np.ones_like(gt))) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="Unknown loss 'l2'. Valid losses: silog, l1."):
        get_loss("l2")
