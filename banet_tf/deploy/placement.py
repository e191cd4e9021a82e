"""Where a GPU runtime puts each exported file's ops, measured and reported by the export."""

from __future__ import annotations

import os

from banet_tf.runtime import browser


def gpu_placement(mode: str, out: str, files: dict, infos: dict) -> dict:
    """Measures where a GPU runtime (LiteRT.js on WebGPU) puts each file's ops, sets each `infos[fmt]["webgpu"]`
    and prints it; returns the runtime's record (`browser.webgpu_placement` without the files), or why none ran."""
    if mode == "off":
        measured = {"measured": False, "reason": "--gpu-placement off"}
    else:
        print("  placement on a GPU: LiteRT.js on WebGPU, in headless Chromium", flush=True)
        measured = browser.webgpu_placement(out, [os.path.basename(path) for path in files.values()])
    if not measured["measured"]:
        print(f"  placement on a GPU not measured: {measured['reason']}")
        return measured
    where = f"{measured['runtime']}, adapter {measured['adapter']['vendor']} {measured['adapter']['architecture']}"
    for fmt, path in files.items():
        infos[fmt]["webgpu"] = measured["files"][os.path.basename(path)]
        print(f"  {os.path.basename(path)} on WebGPU: {browser.describe_placement(infos[fmt]['webgpu'])}")
    print(f"  (measured with {where})")
    return {key: value for key, value in measured.items() if key != "files"}
