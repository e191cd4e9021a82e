import json
import os

import cv2
import numpy as np
import pytest
from conftest import copy_tree

from banet_tf.data import check
from banet_tf.data.csv_dataset import index_csv
from banet_tf.data.diode import index_diode
from banet_tf.data.index import DatasetError, read_depth, read_mask
from banet_tf.data.kitti import index_kitti


def test_kitti_splits_match_what_was_written(kitti_root):
    root, counts = kitti_root
    train, val = index_kitti(str(root), "train"), index_kitti(str(root), "val")
    assert (len(train), len(val)) == (counts["train"], counts["val"])
    assert len(index_kitti(str(root), "val", cameras=("image_02",))) == counts["val"] // 2
    sample = train.samples[0]
    assert sample.name == "2011_09_26_drive_0001_sync/image_02/0000000005"
    assert sample.image.endswith("2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000005.png")
    depth = read_depth(sample)
    raw = cv2.imread(sample.depth, cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(depth, raw / 256.0)
    selection = index_kitti(str(root), "val_selection")
    assert len(selection) == counts["val_selection"] and selection.stats[0].image_size == (352, 1216)
    test = index_kitti(str(root), "test")
    assert len(test) == counts["test"] and test.samples[0].depth is None


def test_kitti_parts_can_live_elsewhere(kitti_root, tmp_path):
    root, counts = kitti_root
    annotated = copy_tree(root / "data_depth_annotated", tmp_path / "annotated")
    elsewhere = tmp_path / "empty_root"
    elsewhere.mkdir()
    index = index_kitti(str(elsewhere), "train", raw_root=str(root), annotated_root=str(annotated))
    assert len(index) == counts["train"] and index.samples[0].depth.startswith(str(annotated))
    assert index.samples[0].image.startswith(str(root))


def test_diode_scene_types_and_ranges(diode_root):
    root, counts = diode_root
    indoors = index_diode(str(root), "train", "indoors")
    outdoor = index_diode(str(root), "train", "outdoor")
    both = index_diode(str(root), "train", "all")
    assert (len(indoors), len(outdoor)) == (counts["train/indoors"], counts["train/outdoor"])
    assert len(both) == len(indoors) + len(outdoor)
    assert {s.max_depth_m for s in indoors.samples} == {50.0} and {s.max_depth_m for s in outdoor.samples} == {300.0}
    sample = outdoor.samples[0]
    assert sample.depth_array.dtype == "float32" and sample.depth_array.shape == (768, 1024, 1)
    np.testing.assert_array_equal(read_depth(sample), np.load(sample.depth)[..., 0])
    np.testing.assert_array_equal(read_mask(sample), np.load(sample.mask) > 0)


def _write_pair(folder, name, size=(40, 60), depth_kind="png", mask_kind=None, rng=None):
    rng = rng or np.random.default_rng(0)
    image = rng.integers(0, 255, (*size, 3), dtype=np.uint8)
    depth = rng.uniform(1, 50, size).astype(np.float32)
    depth[rng.random(size) < 0.3] = 0
    cv2.imwrite(str(folder / f"{name}.png"), image)
    if depth_kind == "png":
        cv2.imwrite(str(folder / f"{name}_depth.png"), np.round(depth * 256).astype(np.uint16))
        depth_name = f"{name}_depth.png"
    elif depth_kind == "npy":
        np.save(folder / f"{name}_depth.npy", depth)
        depth_name = f"{name}_depth.npy"
    else:
        np.savez(folder / f"{name}_depth.npz", depth=depth[..., None])
        depth_name = f"{name}_depth.npz"
    row = [f"{name}.png", depth_name]
    if mask_kind:
        mask = (rng.random(size) < 0.8)
        if mask_kind == "png":
            cv2.imwrite(str(folder / f"{name}_mask.png"), mask.astype(np.uint8) * 255)
        else:
            np.save(folder / f"{name}_mask.npy", mask)
        row.append(f"{name}_mask.{mask_kind}")
    return row


def _write_csv(path, rows, header=True):
    lines = (["image,depth,mask"] if header else []) + [",".join(r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_csv_formats_and_relative_paths(tmp_path):
    (tmp_path / "data").mkdir()
    rows = [
        _write_pair(tmp_path / "data", "a", depth_kind="png"),
        _write_pair(tmp_path / "data", "b", depth_kind="npy", mask_kind="png"),
        _write_pair(tmp_path / "data", "c", depth_kind="npz", mask_kind="npy"),
    ]
    rows = [[f"data/{cell}" for cell in row] for row in rows]
    _write_csv(tmp_path / "train.csv", rows)
    index = index_csv(str(tmp_path), "train")
    assert len(index) == 3 and index.split == "train"
    assert index.samples[2].depth_array.offset > 0 and index.samples[2].depth_array.shape == (40, 60, 1)
    for sample in index.samples:
        depth = read_depth(sample)
        assert depth.shape == (40, 60) and depth.max() <= 50
    # One .csv file also works, and the split is named after it.
    assert index_csv(str(tmp_path / "train.csv")).split == "train"


# --- Bad input: each names the file and what is wrong, when the index is built. -------------------


def test_missing_rgb_counterpart(kitti_root, tmp_path):
    root = copy_tree(kitti_root[0], tmp_path / "kitti")
    os.remove(root / "2011_09_26/2011_09_26_drive_0001_sync/image_03/data/0000000006.png")
    with pytest.raises(DatasetError) as info:
        index_kitti(str(root), "train")
    message = str(info.value)
    assert "image_03/0000000006.png" in message and "no RGB counterpart" in message
    assert "2011_09_26_drive_0001_sync/image_03/data/0000000006.png is missing" in message


def test_missing_val_selection_ground_truth(kitti_root, tmp_path):
    root = copy_tree(kitti_root[0], tmp_path / "kitti")
    folder = root / "depth_selection/val_selection_cropped/groundtruth_depth"
    os.remove(folder / sorted(os.listdir(folder))[0])
    with pytest.raises(DatasetError,
                       match="no ground-truth counterpart: .*groundtruth_depth_0000000005_image_02.png is missing"):
        index_kitti(str(root), "val_selection")


def test_truncated_and_unreadable_pngs(kitti_root, tmp_path):
    root = copy_tree(kitti_root[0], tmp_path / "kitti")
    gt = root / "data_depth_annotated/train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02/0000000005.png"
    gt.write_bytes(gt.read_bytes()[:-100])
    with pytest.raises(DatasetError, match=r"bad sample .*image_02/0000000005.png: truncated PNG"):
        index_kitti(str(root), "train")
    gt.write_bytes(b"this is not a png at all" * 10)
    with pytest.raises(DatasetError, match=r"0000000005.png: not a PNG file"):
        index_kitti(str(root), "train", validation="headers")


def test_eight_bit_depth_png(kitti_root, tmp_path):
    root = copy_tree(kitti_root[0], tmp_path / "kitti")
    gt = root / "data_depth_annotated/val/2011_09_26_drive_0002_sync/proj_depth/groundtruth/image_02/0000000005.png"
    depth = cv2.imread(str(gt), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(gt), (depth // 256).astype(np.uint8))
    with pytest.raises(DatasetError, match=r"0000000005.png: 8-bit depth PNG; depth PNGs must be 16-bit"):
        index_kitti(str(root), "val", validation="headers")


def test_image_depth_size_mismatch(tmp_path):
    row = _write_pair(tmp_path, "a", size=(40, 60))
    cv2.imwrite(str(tmp_path / "a_depth.png"), np.ones((40, 61), np.uint16))
    _write_csv(tmp_path / "train.csv", [row])
    with pytest.raises(DatasetError, match=r"a_depth.png: depth is 40x61 but its image .*a.png is 40x60"):
        index_csv(str(tmp_path), "train")


@pytest.mark.parametrize("value, reason", [(np.nan, "NaN/inf"), (np.inf, "NaN/inf"), (-1.0, "negative")])
def test_non_finite_or_negative_depth(tmp_path, value, reason):
    row = _write_pair(tmp_path, "a", depth_kind="npy")
    depth = np.load(tmp_path / "a_depth.npy")
    depth[3, 4] = value
    np.save(tmp_path / "a_depth.npy", depth)
    _write_csv(tmp_path / "train.csv", [row])
    with pytest.raises(DatasetError, match=rf"a_depth.npy: depth has 1 {reason}"):
        index_csv(str(tmp_path), "train")


def test_pickled_arrays_are_refused_without_running_them(diode_root, tmp_path):
    root = copy_tree(diode_root[0], tmp_path / "diode")
    mask = sorted((root / "train/indoors").glob("scene_*/scan_*/*_depth_mask.npy"))[0]
    marker = tmp_path / "executed"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    np.save(mask, np.array([Payload()], dtype=object), allow_pickle=True)
    with pytest.raises(DatasetError, match=r"_depth_mask.npy: holds pickled Python objects \(dtype=object\); refused"):
        index_diode(str(root), "train", "indoors")
    assert not marker.exists()
    row = _write_pair(tmp_path, "p", depth_kind="npy")
    np.savez(tmp_path / "p_depth.npz", depth=np.array([Payload()], dtype=object))
    _write_csv(tmp_path / "train.csv", [[row[0], "p_depth.npz"]])
    with pytest.raises(DatasetError, match=r"p_depth.npz: holds pickled Python objects"):
        index_csv(str(tmp_path), "train")
    assert not marker.exists()


def test_compressed_npz_is_explained(tmp_path):
    row = _write_pair(tmp_path, "a")
    np.savez_compressed(tmp_path / "a.npz", depth=np.ones((40, 60), np.float32))
    _write_csv(tmp_path / "train.csv", [[row[0], "a.npz"]])
    with pytest.raises(DatasetError, match=r"a.npz: array 'depth.npy' is compressed"):
        index_csv(str(tmp_path), "train")


def test_empty_or_wrong_roots(tmp_path):
    with pytest.raises(DatasetError, match=r"kitti: data root not found: .*nope"):
        index_kitti(str(tmp_path / "nope"), "train")
    with pytest.raises(DatasetError, match=r"kitti: folder not found: .*data_depth_annotated/train \(expected"):
        index_kitti(str(tmp_path), "train")
    (tmp_path / "data_depth_annotated" / "train").mkdir(parents=True)
    with pytest.raises(DatasetError, match=r"kitti train: no samples found under"):
        index_kitti(str(tmp_path), "train")
    with pytest.raises(DatasetError, match=r"diode: folder not found: .*val"):
        index_diode(str(tmp_path), "val")
    with pytest.raises(ValueError, match="Unknown KITTI split 'testing'"):
        index_kitti(str(tmp_path), "testing")


def test_csv_missing_columns_and_paths(tmp_path):
    row = _write_pair(tmp_path, "a")
    _write_csv(tmp_path / "train.csv", [row, ["a.png"]])
    with pytest.raises(DatasetError,
                       match=r"train.csv has rows without the columns image,depth\[,mask\[,fx\]\]: row 3: 1 column"):
        index_csv(str(tmp_path), "train")
    _write_csv(tmp_path / "train.csv", [row, ["b.png", "b_depth.png"]], header=False)
    with pytest.raises(DatasetError, match=r"b.png: listed in .*train.csv row 2 but does not exist"):
        index_csv(str(tmp_path), "train")
    (tmp_path / "empty.csv").write_text("image,depth\n")
    with pytest.raises(DatasetError, match="empty.csv lists no samples"):
        index_csv(str(tmp_path), "empty")
    with pytest.raises(DatasetError, match=r"no val.csv in .* \(found: empty.csv, train.csv\)"):
        index_csv(str(tmp_path), "val")


def test_skip_bad_reports_and_lists(kitti_root, tmp_path):
    root = copy_tree(kitti_root[0], tmp_path / "kitti")
    os.remove(root / "2011_09_26/2011_09_26_drive_0001_sync/image_02/data/0000000005.png")
    gt = root / "data_depth_annotated/train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_03/0000000006.png"
    gt.write_bytes(gt.read_bytes()[:200])
    with pytest.raises(DatasetError, match=r"\(1 more bad sample\(s\); pass --skip-bad"):
        index_kitti(str(root), "train")
    index = index_kitti(str(root), "train", skip_bad=True)
    assert len(index) == kitti_root[1]["train"] - 2 and len(index.bad) == 2
    assert "2 bad sample(s) skipped" in index.describe()
    listing = tmp_path / "run" / "bad_samples.jsonl"
    index.write_bad_list(str(listing))
    entries = [json.loads(line) for line in listing.read_text().splitlines()]
    assert {e["reason"].split(":")[0] for e in entries} == {"no RGB counterpart", "truncated PNG"}


def test_check_cli(kitti_root, tmp_path, capsys):
    root, counts = kitti_root
    assert check.main(["--dataset", "kitti", "--data-root", str(root), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["splits"]["train"]["samples"] == counts["train"]
    assert report["splits"]["val_selection"]["image_sizes"] == {"352x1216": counts["val_selection"]}
    assert 0.15 < report["splits"]["val"]["gt_density"]["mean"] < 0.3 and report["bad"] == []
    broken = copy_tree(root, tmp_path / "kitti")
    gt = broken / "data_depth_annotated/val/2011_09_26_drive_0002_sync/proj_depth/groundtruth/image_02/0000000005.png"
    cv2.imwrite(str(gt), np.zeros((375, 1242), np.uint8))
    assert check.main(["--dataset", "kitti", "--data-root", str(broken), "--split", "val"]) == 1
    out = capsys.readouterr().out
    assert "1 bad sample(s):" in out and "0000000005.png: 8-bit depth PNG" in out
    assert check.main(["--dataset", "diode", "--data-root", str(tmp_path / "missing")]) == 2


def test_diode_missing_orphan_and_mismatched_files_are_named(tmp_path):
    """A scan whose depth or mask is missing, a depth without its image, a mask of another size."""
    from banet_tf.data.sample import write_diode_sample

    root = tmp_path / "diode"
    write_diode_sample(str(root), count=12, seed=1)
    images = sorted((root / "train" / "indoors").glob("scene_*/scan_*/*.png"))
    total = len(index_diode(str(root), "train", "indoors", progress=False))
    assert len(images) == total >= 3
    no_depth, no_mask, small_mask = (str(p)[:-4] for p in images[:3])
    os.remove(no_depth + "_depth.npy")
    os.remove(no_mask + "_depth_mask.npy")
    mask = np.load(small_mask + "_depth_mask.npy")
    np.save(small_mask + "_depth_mask.npy", mask[:-2])
    orphan = os.path.join(os.path.dirname(no_depth), "99999_99999_indoors_999_999")
    np.save(orphan + "_depth.npy", np.ones((8, 8, 1), np.float32))

    with pytest.raises(DatasetError, match=rf"diode train/indoors: bad sample {no_depth}.png: no counterpart: "
                       rf"{no_depth}_depth.npy missing \(3 more bad sample\(s\); pass --skip-bad"):
        index_diode(str(root), "train", "indoors", progress=False)
    index = index_diode(str(root), "train", "indoors", skip_bad=True, progress=False)
    reasons = {os.path.basename(b.file): b.reason for b in index.bad}
    assert len(index) == total - 3 and len(reasons) == 4, reasons
    assert reasons[os.path.basename(no_depth) + ".png"] == f"no counterpart: {no_depth}_depth.npy missing"
    assert reasons[os.path.basename(no_mask) + ".png"] == f"no counterpart: {no_mask}_depth_mask.npy missing"
    assert reasons[os.path.basename(orphan) + "_depth.npy"] == f"no image counterpart: {orphan}.png is missing"
    height, width = mask.shape[:2]
    assert reasons[os.path.basename(small_mask) + "_depth_mask.npy"] == \
        f"mask is {height - 2}x{width} but its image {small_mask}.png is {height}x{width}"
    assert {s.name for s in index.samples}.isdisjoint({os.path.relpath(p, root / "train") for p in
                                                      (no_depth, no_mask, small_mask)})


# --- the index cache -------------------------------------------------------------------------------


def _age(root, seconds=600):
    """Back-dates every file, so that the cache trusts them (it re-checks files changed just before it was written)."""
    then = os.stat(root).st_mtime - seconds
    for folder, _, files in os.walk(root):
        for name in files:
            os.utime(os.path.join(folder, name), (then, then))


def _counting_inspections(monkeypatch):
    from banet_tf.data import index as index_module

    inspected = []
    inspect = index_module.inspect_sample

    def counting(sample, full=True):
        inspected.append(sample.name)
        return inspect(sample, full)

    monkeypatch.setattr(index_module, "inspect_sample", counting)
    return inspected


def test_a_second_look_checks_only_what_changed(kitti_root, tmp_path, monkeypatch, capsys):
    from banet_tf.data import index_cache

    monkeypatch.setenv("BANET_CACHE_DIR", str(tmp_path / "cache"))
    root = copy_tree(kitti_root[0], tmp_path / "kitti")
    _age(root)
    inspected = _counting_inspections(monkeypatch)
    first = index_kitti(str(root), "train")
    assert len(inspected) == len(first) == kitti_root[1]["train"]
    [cache_file] = os.listdir(tmp_path / "cache" / "index")
    inspected.clear()
    second = index_kitti(str(root), "train")
    assert inspected == [] and second.samples == first.samples and second.stats == first.stats
    # A changed depth map (size and mtime) is checked again, and only it; so is an added drive's sample.
    gt_folder = root / "data_depth_annotated/train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02"
    gt = gt_folder / "0000000005.png"
    depth = cv2.imread(str(gt), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(gt), (depth // 256).astype(np.uint8))
    _age(root)
    with pytest.raises(DatasetError, match=r"0000000005.png: 8-bit depth PNG"):
        index_kitti(str(root), "train")
    assert inspected == ["2011_09_26_drive_0001_sync/image_02/0000000005"]
    # The bad result is cached too: the same error, with nothing decoded.
    inspected.clear()
    with pytest.raises(DatasetError, match=r"0000000005.png: 8-bit depth PNG"):
        index_kitti(str(root), "train")
    assert inspected == []
    cv2.imwrite(str(gt), depth)  # mended: now, so within the racy window; checked again on each look
    for _ in range(2):
        inspected.clear()
        assert index_kitti(str(root), "train").samples == first.samples
        assert inspected == ["2011_09_26_drive_0001_sync/image_02/0000000005"]
    # A removed sample is gone from the index, without a check of the others.
    removed = sorted(gt_folder.iterdir())[-1]
    removed.unlink()
    _age(root)
    inspected.clear()
    third = index_kitti(str(root), "train")
    removed_name = f"2011_09_26_drive_0001_sync/image_02/{removed.name[:-4]}"
    assert len(third) == len(first) - 1 and removed_name not in {s.name for s in third.samples}
    # Only the mended sample (back-dated since the cache saw it) is checked, unless it was the one removed.
    assert set(inspected) == {"2011_09_26_drive_0001_sync/image_02/0000000005"} - {removed_name}
    # A cache that is corrupt, changed, or from another version, is ignored with one line, and rewritten.
    import hashlib

    def sealed(body: str) -> str:  # a cache file as another version would have written it, its digest whole
        return hashlib.sha256(body.encode()).hexdigest() + "\n" + body

    path = tmp_path / "cache" / "index" / cache_file
    digest_changed = "its content does not match the digest it was written with"
    for spoil, why in ((lambda text: text[: len(text) // 2], digest_changed),
                       (lambda text: text.replace('"image_size":[', '"image_size":[1', 1), digest_changed),
                       (lambda text: sealed(text.partition("\n")[2][:-9]), "unreadable"),
                       (lambda text: sealed(text.partition("\n")[2].replace(f'"version":{index_cache.VERSION}',
                                                                            '"version":0', 1)),
                        "written by index cache version 0")):
        path.write_text(spoil(path.read_text()))
        capsys.readouterr()
        inspected.clear()
        assert index_kitti(str(root), "train").samples == third.samples
        warning = capsys.readouterr().err.strip().splitlines()
        assert len(warning) == 1 and warning[0].startswith(f"warning: ignoring the index cache {path}: {why}")
        assert len(inspected) == len(third)
        inspected.clear()
        index_kitti(str(root), "train")
        assert inspected == []


def test_only_a_writer_writes_the_cache_and_it_can_be_turned_off(kitti_root, tmp_path, monkeypatch):
    monkeypatch.setenv("BANET_CACHE_DIR", str(tmp_path / "cache"))
    root = copy_tree(kitti_root[0], tmp_path / "kitti")
    _age(root)
    index_kitti(str(root), "val", write_cache=False)  # a worker of a multi-worker run but its chief
    assert not (tmp_path / "cache").exists()
    monkeypatch.setenv("BANET_INDEX_CACHE", "0")
    inspected = _counting_inspections(monkeypatch)
    for _ in range(2):
        index_kitti(str(root), "val")
    assert not (tmp_path / "cache").exists() and len(inspected) == 2 * kitti_root[1]["val"]


def test_each_index_has_its_own_cache_file(diode_root, kitti_root, tmp_path, monkeypatch):
    monkeypatch.setenv("BANET_CACHE_DIR", str(tmp_path / "cache"))
    index_diode(str(diode_root[0]), "train", "indoors")
    index_diode(str(diode_root[0]), "train", "all")
    index_kitti(str(kitti_root[0]), "val")
    index_kitti(str(kitti_root[0]), "val", validation="full")
    names = sorted(os.listdir(tmp_path / "cache" / "index"))
    assert len(names) == 4 and all(os.path.isfile(tmp_path / "cache" / "index" / n) for n in names), names
    assert [n.rsplit("_", 1)[0] for n in names] == ["diode_train_all", "diode_train_indoors", "kitti_val", "kitti_val"]
