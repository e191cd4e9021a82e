"""A bounded, seeded fuzz of every reader of what users hand the project: at least 200 mutations per file kind.

Each reader runs in a subprocess of its own (tests/fuzz_worker.py), so that a
crash is seen as a signal and named by the mutation it happened on. The
mutations are byte flips, truncations, insertions and removed spans, and
headers with huge or zero sizes (numbers made huge, zero or not a number in
the text files). Every outcome must be the original's result, or one of
the project's errors naming the file (a cache is refused and rebuilt, with
a warning). Never an other exception, a signal, a hang past the bound, or
a different result, with the exceptions that a format without a check of
its own makes unavoidable, and which the test confines to where they are:

- a JPEG's quantisation tables and compressed scan carry no checksum, so
  a change there decodes to another picture of the same size;
- a `.npy`'s data is raw numbers: a changed byte of it is another depth;
- a text file (YAML, calibration, camera.json) whose change still parses
  and validates is another valid file, such as a different focal length.

A model's digest leaves it no such case: every mutation is refused.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKER = os.path.join(ROOT, "tests", "fuzz_worker.py")
MUTATIONS = 200
SEED = 20261224
# Where a change may give another result without any reader being able to tell (see the module's docstring).
TEXT_READERS = ("yaml", "calibration", "camera")


@pytest.fixture(scope="module")
def originals(tmp_path_factory):
    """One small, valid file of each kind, as the project writes or reads them."""
    import cv2
    from conftest import tiny_tflite

    from banet_tf.runtime import metadata

    folder = tmp_path_factory.mktemp("originals")
    rng = np.random.default_rng(0)
    files = {}
    photo = cv2.GaussianBlur(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8), (5, 5), 0)
    for name, ext in (("png", ".png"), ("jpeg", ".jpg")):
        files[name] = folder / f"photo{ext}"
        cv2.imwrite(str(files[name]), photo)
    files["depth_png"] = folder / "depth.png"
    cv2.imwrite(str(files["depth_png"]), rng.integers(0, 80 * 256, (48, 64)).astype(np.uint16))
    files["npy"] = folder / "depth.npy"
    np.save(files["npy"], rng.uniform(1, 80, (48, 64)).astype(np.float32))
    files["model"] = folder / "model.tflite"
    files["model"].write_bytes(metadata.embed(tiny_tflite(), {"variant": "full", "format": "float32",
                                                               "training": {"focal_px": 360.7}}))
    files["yaml"] = folder / "recipe.yaml"
    files["yaml"].write_text("# a recipe\ndata:\n  dataset: kitti\n  data_root: /data/kitti\n  max_depth_m: 80.0\n"
                             "model:\n  variant: full\n  backbone: mobilenet_v2\n  input_size: [96, 320]\n"
                             "train:\n  epochs: 3\n  batch_size: 4\n  learning_rate: 0.0001\n  name: fuzzed\n")
    files["calibration"] = folder / "calib_cam_to_cam.txt"
    files["calibration"].write_text(_kitti_calibration())
    files["camera"] = folder / "camera.json"
    files["camera"].write_text(json.dumps({"focal_px": 180.4, "image_focal_px": 721.5, "downsample": 4,
                                           "samples_with_fx": 8, "fx_range": [721.5, 721.5], "mixed": False}))
    files["index_cache"] = _index_cache(tmp_path_factory.mktemp("kitti"), tmp_path_factory.mktemp("cache"))
    return files


def _kitti_calibration() -> str:
    """A calib_cam_to_cam.txt in KITTI raw's layout (its 2011_09_26 values)."""
    lines = ["calib_time: 09-Jan-2012 13:57:47", "corner_dist: 9.950000e-02"]
    for camera in range(4):
        lines += [f"S_{camera:02d}: 1.392000e+03 5.120000e+02",
                  f"K_{camera:02d}: 9.842439e+02 0.000000e+00 6.900000e+02 0.000000e+00 9.808141e+02 "
                  "2.331966e+02 0.000000e+00 0.000000e+00 1.000000e+00",
                  f"R_rect_{camera:02d}: 1 0 0 0 1 0 0 0 1",
                  f"P_rect_{camera:02d}: 7.215377e+02 0.000000e+00 6.095593e+02 {-camera * 3.8e2:.6e} "
                  "0.000000e+00 7.215377e+02 1.728540e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 "
                  "0.000000e+00"]
    return "\n".join(lines) + "\n"


def _index_cache(root, cache) -> object:
    """The index cache file of a small KITTI sample's train split, written by indexing it."""
    from banet_tf.config import DataConfig
    from banet_tf.data.registry import index_dataset
    from banet_tf.data.sample import write_kitti_sample

    write_kitti_sample(str(root), count=4, seed=1)
    previous = os.environ.get("BANET_CACHE_DIR")
    os.environ["BANET_CACHE_DIR"] = str(cache)
    try:
        index_dataset(DataConfig(dataset="kitti", data_root=str(root)), "train")
    finally:
        os.environ.pop("BANET_CACHE_DIR") if previous is None else os.environ.update(BANET_CACHE_DIR=previous)
    (path,) = (cache / "index").glob("*.json")
    return path


def _fuzz(reader: str, original, tmp_path) -> list[dict]:
    out = tmp_path / f"{reader}.jsonl"
    env = dict(os.environ, PYTHONPATH=ROOT)
    if reader == "index_cache":
        body = original.read_text().partition("\n")[2]  # after the digest line
        env["FUZZ_CACHE_KEY"] = json.dumps(json.loads(body)["key"])
    done = subprocess.run([sys.executable, WORKER, reader, str(original), str(MUTATIONS), str(SEED), str(out)],
                          capture_output=True, text=True, timeout=600, env=env)
    records = [json.loads(line) for line in out.read_text().splitlines()] if out.is_file() else []
    last = records[-1] if records else None
    assert done.returncode == 0, (f"the {reader} worker ended with {done.returncode} after mutation {last}: "
                                  f"{done.stderr[-3000:]}")
    assert len(records) == MUTATIONS
    return records


def _unchecked(reader: str, record: dict, original: bytes) -> bool:
    """Whether a mutation lies where the format itself has no check (the module's docstring)."""
    kind = record["kind"]
    if reader in TEXT_READERS:
        return True
    if reader == "jpeg":
        # a byte changed from the tables on (a flip's span runs from its first changed byte to its last)
        return kind in ("flip", "insert", "delete") and record["span"][1] > original.index(b"\xff\xdb")
    if reader == "npy":
        return kind == "flip" and record["span"][1] > 10 + int.from_bytes(original[8:10], "little")  # the data
    return False


@pytest.mark.parametrize("reader", ["model", "png", "jpeg", "depth_png", "npy", "yaml", "calibration", "camera",
                                    "index_cache"])
def test_every_mutation_is_read_as_the_original_or_refused_naming_the_file(reader, originals, tmp_path):
    original = originals[reader].read_bytes()
    records = _fuzz(reader, originals[reader], tmp_path)
    outcomes = {}
    for record in records:
        outcomes[record["outcome"]] = outcomes.get(record["outcome"], 0) + 1
    print(f"{reader}: {outcomes}")  # shown with -s
    bad = [(r["kind"], r["detail"]) for r in records if r["outcome"] in ("exception", "hang")]
    assert not bad, bad[:5]
    unnamed = [r for r in records if r["outcome"] == "error" and
               not any(name in r["detail"] for name in (r["path"], "camera.json"))]
    assert not unnamed, [(r["kind"], r["detail"]) for r in unnamed[:5]]
    different = [r for r in records if r["outcome"] == "different" and not _unchecked(reader, r, original)]
    assert not different, different[:5]
    if reader == "model":  # the digest: every change to a model's content is refused
        assert outcomes == {"error": MUTATIONS}, outcomes
        # most as a digest mismatch; the rest where the change broke the identifier or the digest's own key
        assert sum("does not match the digest" in r["detail"] for r in records) >= 0.75 * MUTATIONS
    if reader == "index_cache":  # a cache is trusted as it was written, or not at all
        assert set(outcomes) <= {"same", "ignored"} and outcomes.get("ignored", 0) >= 0.9 * MUTATIONS, outcomes
    else:
        assert outcomes.get("error", 0) >= MUTATIONS // 4, outcomes  # the mutations reach the checks
    # Every header that claims a huge or zero size is refused (or, in text, another valid value).
    for record in records[:6]:
        if reader in ("png", "depth_png", "jpeg", "npy"):
            assert record["outcome"] in ("error", "same"), record
