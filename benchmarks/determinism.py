"""What reproducible training costs: the sample recipe's training step with and without `enable_determinism`.

    python benchmarks/determinism.py                       # BANet-full, mobilenet_v2, 96x320, batch 8
    python benchmarks/determinism.py --backbone densenet121 --steps 10

Each setting runs in a process of its own (Grappler's options hold for the
functions first called after they are set), in turn, `--rounds` times:

- `default`: TensorFlow as it comes (op determinism off, Grappler's memory
  optimizer on);
- `op determinism`: `tf.config.experimental.enable_op_determinism()` alone,
  what `--deterministic` did before;
- `deterministic`: `banet_tf.determinism.enable_determinism()`, what
  `--deterministic` does now (op determinism and the memory optimizer off);
- `one inter-op thread`, `Grappler off`: op determinism with one of the
  two other settings that also reproduced, tried and not kept.

A process builds the model from seed 0, then runs `--steps` training steps
(forward, backward and Adam, as `banet_tf.training.trainer` runs them) on
one fixed random batch, and reports its median step time and a SHA-256 of
every weight after the steps. Equal digests across a setting's rounds mean
its runs reproduce bit for bit. Prints steps per second and the digests,
and writes them as JSON with the CPU. A benchmark, not a test: nothing is
asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from banet_tf import fileio  # noqa: E402
from banet_tf.errors import run  # noqa: E402
from banet_tf.runtime.litert import cpu_description  # noqa: E402

SETTINGS = ("default", "op determinism", "deterministic", "one inter-op thread", "Grappler off")

# One process's steps: the settings first, then the model, the optimizer and the step as the trainer has them.
_STEPS = """
import hashlib, json, sys, time
import numpy as np, keras, tensorflow as tf
setting, backbone, size, batch, steps = sys.argv[1], sys.argv[2], tuple(map(int, sys.argv[3].split("x"))), \\
    int(sys.argv[4]), int(sys.argv[5])
if setting == "op determinism":
    tf.config.experimental.enable_op_determinism()
elif setting == "deterministic":
    from banet_tf.determinism import enable_determinism
    enable_determinism()
elif setting == "one inter-op thread":
    tf.config.experimental.enable_op_determinism()
    tf.config.threading.set_inter_op_parallelism_threads(1)
elif setting == "Grappler off":
    tf.config.experimental.enable_op_determinism()
    tf.config.optimizer.set_experimental_options({"disable_meta_optimizer": True})
from banet_tf.config import ModelConfig
from banet_tf.losses import get_loss
from banet_tf.models.estimator import build_banet_from_config
keras.utils.set_random_seed(0)
model = build_banet_from_config(ModelConfig(variant="full", backbone=backbone, input_size=size))
optimizer = keras.optimizers.Adam(learning_rate=1e-3)
optimizer.build(model.trainable_variables)
loss_fn = get_loss("silog")
rng = np.random.default_rng(0)
images = tf.constant(rng.uniform(0, 255, (batch, *size, 3)).astype(np.float32))
depth = tf.constant(rng.uniform(1, 80, (batch, *size, 1)).astype(np.float32))
mask = tf.constant((rng.uniform(size=(batch, *size, 1)) < 0.2).astype(np.float32))

@tf.function(autograph=False)
def step():
    with tf.GradientTape() as tape:
        loss = loss_fn(tf.cast(model(images, training=True), tf.float32), depth, mask)
    optimizer.apply(tape.gradient(loss, model.trainable_variables), model.trainable_variables)
    return loss

step()  # traced and optimized
times = []
for _ in range(steps):
    start = time.perf_counter()
    step().numpy()
    times.append(time.perf_counter() - start)
digest = hashlib.sha256(b"".join(w.numpy().tobytes() for w in model.weights)).hexdigest()
print(json.dumps({"median_ms": 1000 * float(np.median(times)), "weights_sha256": digest}))
"""


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backbone", default="mobilenet_v2", help="backbone (default mobilenet_v2, the sample's)")
    parser.add_argument("--input-size", default="96x320", help="HxW (default 96x320, the sample's)")
    parser.add_argument("--batch-size", type=int, default=8, help="batch size (default 8, the sample's)")
    parser.add_argument("--steps", type=int, default=12, help="timed steps per process (default 12)")
    parser.add_argument("--rounds", type=int, default=2, help="processes per setting, in turn (default 2)")
    parser.add_argument("--out", default=os.path.join("runs", "bench", "determinism.json"),
                        help="JSON result (default runs/bench/determinism.json)")
    args = parser.parse_args(argv)
    for name in ("batch_size", "steps", "rounds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    return args


def _one(setting: str, args) -> dict:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    result = subprocess.run(
        [sys.executable, "-c", _STEPS, setting, args.backbone, args.input_size, str(args.batch_size),
         str(args.steps)], capture_output=True, text=True, cwd=root, env={**os.environ, "PYTHONPATH": root})
    if result.returncode:
        raise RuntimeError(f"{setting}: exit {result.returncode}: {result.stderr[-2000:]}")
    return json.loads(result.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    args = parse_args(argv)
    cpu = cpu_description()
    print(f"CPU: {cpu['name']}, int8 dot products: {cpu['int8_dot_product'] or 'none'}, {cpu['cpus']} cores; "
          f"BANet-full {args.backbone} {args.input_size}, batch {args.batch_size}, {args.steps} steps a process")
    runs = {setting: [] for setting in SETTINGS}
    for round_ in range(args.rounds):
        for setting in SETTINGS:
            runs[setting].append(_one(setting, args))
            print(f"  round {round_ + 1}, {setting}: {runs[setting][-1]['median_ms']:.0f} ms a step, "
                  f"weights {runs[setting][-1]['weights_sha256'][:12]}", flush=True)
    summary = {}
    for setting, results in runs.items():
        ms = sorted(r["median_ms"] for r in results)[len(results) // 2]
        summary[setting] = {"median_ms": ms, "steps_per_s": 1000.0 / ms,
                            "reproduced": len({r["weights_sha256"] for r in results}) == 1, "runs": results}
        print(f"{setting:>15}: {summary[setting]['steps_per_s']:.2f} steps/s ({ms:.0f} ms), "
              f"{'the same weights in every round' if summary[setting]['reproduced'] else 'weights differ'}")
    fileio.write_json(args.out, {"cpu": cpu, "settings": vars(args), "results": summary})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
