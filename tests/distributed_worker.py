"""One worker of the two-worker MultiWorkerMirroredStrategy test (run by test_training.py).

    python tests/distributed_worker.py RUN_DIR DATA_ROOT OUT_JSON   (TF_CONFIG set by the caller)
"""

import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from banet_tf.config import DataConfig, ModelConfig, TrainConfig  # noqa: E402
from banet_tf.training.trainer import Trainer  # noqa: E402


def _layers(model):
    for layer in model.layers:
        yield layer
        if hasattr(layer, "layers"):
            yield from _layers(layer)


def main():
    run_dir, data_root, out_json = sys.argv[1:4]
    data = DataConfig(dataset="kitti", data_root=data_root, input_size=(96, 320), downsample=4, deterministic=True)
    model = ModelConfig(variant="full", backbone="mobilenet_v2", input_size=(96, 320))
    train = TrainConfig(out_dir=os.path.dirname(run_dir), name=os.path.basename(run_dir), epochs=1,
                        steps_per_epoch=6, batch_size=2, learning_rate=1e-3, val_split="val", max_val_samples=2,
                        strategy="multi_worker", batchnorm_momentum=0.9)
    trainer = Trainer(data, model, train, log=lambda *a: None)
    trainer.run()
    # Gradients and (synchronized BN) batch statistics are all-reduced every step: every weight,
    # moving statistics included, must be the same on both workers.
    weights = [np.asarray(v.numpy()) for v in trainer.model.weights]
    digest = float(sum(np.sum(w.astype(np.float64) * (i + 1)) for i, w in enumerate(weights)))
    with open(out_json, "w") as f:
        json.dump({"losses": trainer.losses, "weights_checksum": digest, "batch_names": trainer.batch_names,
                   "replicas": trainer.strategy.num_replicas_in_sync,
                   "synchronized_bn": sum(bool(getattr(layer, "synchronized", False))
                                          for layer in _layers(trainer.model))},
                  f)


if __name__ == "__main__":
    main()
