import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
# With several test processes on the machine's cores (pytest-xdist), each one's TensorFlow ops run on one
# thread, and so do the processes it starts: the processes fill the cores, where each one's own pool of a
# thread per core would spin and wait beside the others'. Alone (`-n 0`), TensorFlow takes every core.
if int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1")) > 1:
    os.environ.setdefault("TF_NUM_INTRAOP_THREADS", "1")

import numpy as np
import pytest

# Five stages of a 64x64 input at strides 2..32, with small, distinct channel counts.
TINY_INPUT = (64, 64)
TINY_STAGE_SHAPES = ((32, 32, 3), (16, 16, 4), (8, 8, 5), (4, 4, 6), (2, 2, 7))


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_stages(rng, shapes=TINY_STAGE_SHAPES, batch=2):
    return [rng.normal(size=(batch, *shape)).astype("float32") for shape in shapes]


def random_images(rng, size=TINY_INPUT, batch=2):
    return rng.uniform(0, 255, size=(batch, *size, 3)).astype("float32")


@pytest.fixture(scope="session", autouse=True)
def index_cache_folder(tmp_path_factory):
    """The index cache (`banet_tf.data.index_cache`) of this session, and of the processes its tests start."""
    folder = tmp_path_factory.mktemp("cache")
    previous = os.environ.get("BANET_CACHE_DIR")
    os.environ["BANET_CACHE_DIR"] = str(folder)
    yield folder
    if previous is None:
        os.environ.pop("BANET_CACHE_DIR", None)
    else:
        os.environ["BANET_CACHE_DIR"] = previous


@pytest.fixture(scope="session")
def kitti_root(tmp_path_factory):
    """A small KITTI-layout sample: 8 annotated samples (2 drives), written once per session."""
    from banet_tf.data.sample import write_kitti_sample

    root = tmp_path_factory.mktemp("kitti")
    counts = write_kitti_sample(str(root), count=8, seed=3)
    return root, counts


@pytest.fixture(scope="session")
def diode_root(tmp_path_factory):
    from banet_tf.data.sample import write_diode_sample

    root = tmp_path_factory.mktemp("diode")
    counts = write_diode_sample(str(root), count=4, seed=5)
    return root, counts


def run_tflite(content: bytes, x):
    """The first output of a `.tflite` (bytes) on one input `x`, under LiteRT, the batch dimension dropped."""
    from banet_tf.runtime.litert import interpreter_of

    interpreter = interpreter_of(model_content=content)
    interpreter.allocate_tensors()
    interpreter.set_tensor(interpreter.get_input_details()[0]["index"], x)
    interpreter.invoke()
    return interpreter.get_tensor(interpreter.get_output_details()[0]["index"])[0]


def tiny_tflite() -> bytes:
    """A small float32 image model `.tflite` (a 3x3 convolution of a 1x8x8x3 image to one map), without metadata."""
    import tensorflow as tf

    kernel = tf.constant(np.random.default_rng(0).normal(size=(3, 3, 3, 1)).astype("float32"))

    @tf.function(input_signature=[tf.TensorSpec((1, 8, 8, 3), tf.float32)])
    def f(x):
        return tf.nn.relu(tf.nn.conv2d(x, kernel, 1, "SAME"))

    return tf.lite.TFLiteConverter.from_concrete_functions([f.get_concrete_function()], f).convert()


def png_claiming(width: int, height: int, bit_depth: int = 8, colour: int = 2) -> bytes:
    """A PNG whose header (with a valid CRC) says `width` x `height`, with a few bytes of image data."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + \
        chunk(b"IEND", b"")


def copy_tree(source, destination):
    import shutil

    shutil.copytree(source, destination)
    return destination



def pytest_collection_modifyitems(config, items):
    """Work units for the processes the suite runs on (pytest-xdist, `--dist loadgroup`), heaviest first.

    A test module is one unit, so that its module-scoped fixtures and cached builds are made once, on one
    process. A slow test that shares nothing with its module (no module-scoped fixture) is a unit of its own,
    so that one module's long tests can run side by side. Units are queued heaviest first (pyproject.toml
    keeps xdist from reordering them): the modules whose slow tests share a fixture (a trained run, an
    export), then the other modules with slow tests, then the stand-alone slow tests, then the rest, so
    that the longest work starts first and short tests fill the other processes at the end.
    """
    def shares_module_state(item):
        info = getattr(item, "_fixtureinfo", None)
        return info is not None and any(
            d.scope in ("module", "class", "package") for name in info.names_closure
            for d in info.name2fixturedefs.get(name, ()))

    def group_of(item):
        mark = item.get_closest_marker("xdist_group")
        return None if mark is None else (mark.args[0] if mark.args else mark.kwargs.get("name"))

    # Per group, negated for an ascending sort: its slow tests that share a module-scoped fixture, all its slow tests.
    slow_in_group: dict[str, list[int]] = {}
    for item in items:
        slow, shared = item.get_closest_marker("slow") is not None, shares_module_state(item)
        if group_of(item) is None and not (slow and not shared):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
        if group_of(item) is not None:
            counts = slow_in_group.setdefault(group_of(item), [0, 0])
            counts[0] -= slow and shared
            counts[1] -= slow

    def weight(item):
        if group_of(item) is None:
            return (1, 0, 0)
        counts = slow_in_group[group_of(item)]
        return (0, *counts) if counts[1] else (2, 0, 0)

    items.sort(key=weight)  # stable: a unit's tests keep their order


def require_browser():
    """Skips, saying why, where Chromium, Node or web/'s npm packages are absent; CI (BANET_REQUIRE_WEB=1) fails."""
    from banet_tf.runtime import browser

    reason = browser.missing()
    if reason is None:
        return
    if os.environ.get("BANET_REQUIRE_WEB") == "1":
        pytest.fail(f"the browser tests must run here (BANET_REQUIRE_WEB=1): {reason}")
    pytest.skip(f"the browser page's tests need Chromium, Node.js and `npm ci` in web/: {reason}")


def require_arm64():
    """The arm64 sysroot of tools/arm64_sysroot.sh, with qemu; skips, saying why, where either is absent, and CI
    (BANET_REQUIRE_ARM64=1) fails."""
    import shutil

    sysroot = os.environ.get("BANET_ARM64_SYSROOT") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "banet-tf", "arm64-sysroot")
    reason = None
    if shutil.which("qemu-aarch64-static") is None:
        reason = "qemu-aarch64-static is not installed (Debian's qemu-user-static)"
    elif not os.path.isfile(os.path.join(sysroot, ".built-sha256")):
        reason = f"no arm64 sysroot at {sysroot}"
    if reason is None:
        return sysroot
    if os.environ.get("BANET_REQUIRE_ARM64") == "1":
        pytest.fail(f"the emulated Arm tests must run here (BANET_REQUIRE_ARM64=1): {reason}")
    pytest.skip(f"the emulated Arm tests need tools/arm64_sysroot.sh: {reason}")
