"""The browser page (`banet_tf/web/`) under headless Chromium, driven from Python: for tests, benchmarks and the export.

`BrowserPage(export_dir)` starts the page's server (`deploy/serve_web.py`,
on a free port of 127.0.0.1, with a bounded lifetime) and a headless
Chromium with its own empty profile, WebGPU enabled (SwiftShader where the
machine has no GPU). `evaluate` opens the page and runs JavaScript
expressions on it through the DevTools protocol (`banet_tf/web/tools/cdp.mjs`, on
Node's own WebSocket). `close` stops both processes by their ids.

`missing()` says what of that is absent (Chromium, Node, `npm ci` in banet_tf/web),
so that a caller can skip or say why instead of failing.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import tempfile
import time

from banet_tf.commands import child_environment, module_command
from banet_tf.runtime.web_server import VENDOR, WEB_ROOT

DRIVER = os.path.join(WEB_ROOT, "tools", "cdp.mjs")
CHROMIUM_FLAGS = (
    "--headless=new", "--no-sandbox", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--disable-quic", "--disable-default-apps",
    "--enable-unsafe-webgpu", "--remote-debugging-port=0", "--remote-allow-origins=*",
)


def chromium() -> str | None:
    """The Chromium to drive: `$BANET_CHROMIUM`, or the first of chromium, chromium-browser, google-chrome on PATH."""
    if os.environ.get("BANET_CHROMIUM"):
        return os.environ["BANET_CHROMIUM"]
    return next((found for name in ("chromium", "chromium-browser", "google-chrome")
                 if (found := shutil.which(name))), None)


def missing() -> str | None:
    """What the browser page needs and this machine lacks, in words; None when everything is there."""
    if chromium() is None:
        return "no Chromium (apt-get install chromium, or set BANET_CHROMIUM)"
    if shutil.which("node") is None:
        return "no Node.js (node) for the DevTools driver"
    for folder in VENDOR.values():
        if not os.path.isdir(os.path.join(WEB_ROOT, "node_modules", folder)):
            return f"{WEB_ROOT}/node_modules lacks {folder}: run `npm ci` in {WEB_ROOT}"
    return None


class BrowserError(RuntimeError):
    """Chromium, the server or the page did not start or answer."""


class BrowserPage:
    """The page of one export folder in a headless Chromium, both started here and stopped by `close`.

    Args:
        export_dir: The export folder whose `.tflite` files the page offers.
        lifetime_s: The server's own bound: it stops serving after this long, whatever happens here.
        webgpu: False starts Chromium without WebGPU, as on a machine that has none.
    """

    def __init__(self, export_dir: str, lifetime_s: float = 1800.0, webgpu: bool = True):
        reason = missing()
        if reason is not None:
            raise BrowserError(reason)
        self._processes: list[subprocess.Popen] = []
        self._browser: subprocess.Popen | None = None
        self._profile = tempfile.mkdtemp(prefix="banet-chromium-")
        try:
            self.url = self._start_server(export_dir, lifetime_s)
            self.browser_ws = self._start_chromium(webgpu)
        except BaseException:
            self.close()
            raise

    def _start_server(self, export_dir: str, lifetime_s: float) -> str:
        server = subprocess.Popen(
            module_command("banet_tf.runtime.web_server", os.path.abspath(export_dir), "--port", "0",
                           "--lifetime", str(lifetime_s), "--quiet"),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_environment())
        self._processes.append(server)
        line = server.stdout.readline()
        if " at http://" not in line:
            raise BrowserError(f"the page's server did not start: {line}{server.stderr.read()}")
        return line.rsplit(" at ", 1)[1].strip()

    def _start_chromium(self, webgpu: bool) -> str:
        flags = [flag for flag in CHROMIUM_FLAGS if webgpu or flag != "--enable-unsafe-webgpu"]
        if not webgpu:
            flags.append("--disable-gpu")
        browser = subprocess.Popen([chromium(), *flags, f"--user-data-dir={self._profile}", "about:blank"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self._processes.append(browser)
        self._browser = browser
        active = os.path.join(self._profile, "DevToolsActivePort")
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if browser.poll() is not None:
                raise BrowserError(f"Chromium exited at start with status {browser.returncode}")
            if os.path.isfile(active):
                lines = open(active).read().split()
                if len(lines) == 2:
                    return f"ws://127.0.0.1:{lines[0]}{lines[1]}"
            time.sleep(0.1)
        raise BrowserError("Chromium did not open its DevTools port within 60 s")

    def evaluate(self, expressions: list[str], query: str = "", timeout_s: float = 300.0) -> dict:
        """Opens the page (`?query`), waits for it, and evaluates `expressions` in turn.

        Returns:
            `{"results": [...], "exceptions": [...], "console": [...]}`: each
            expression's value, and the page's uncaught exceptions and
            console errors and warnings.
        """
        url = self.url + (f"?{query}" if query else "")
        try:
            done = subprocess.run(["node", "--experimental-websocket", "--no-warnings", DRIVER, self.browser_ws, url,
                                   str(timeout_s)], input=json.dumps(expressions), capture_output=True, text=True,
                                  timeout=timeout_s + 30)
        except subprocess.TimeoutExpired as error:
            raise BrowserError(f"the DevTools driver did not finish within {timeout_s + 30:.0f} s") from error
        if done.returncode != 0:
            raise BrowserError(f"the DevTools driver failed ({done.returncode}): {done.stderr.strip()[-2000:]}")
        return json.loads(done.stdout)

    def close(self) -> None:
        """Stops Chromium (its whole process group) and the server, by process id, and removes the profile."""
        for process in reversed(self._processes):
            if process.poll() is None:
                try:
                    if process is self._browser:  # Chromium's renderers and GPU process are in its group
                        os.killpg(process.pid, signal.SIGTERM)
                    else:
                        process.terminate()
                    process.wait(timeout=10)
                except (ProcessLookupError, subprocess.TimeoutExpired):
                    process.kill()
                    process.wait(timeout=10)
            for stream in (process.stdout, process.stderr):
                if stream is not None:
                    stream.close()
        self._processes.clear()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> BrowserPage:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def litertjs_version() -> str:
    """The LiteRT.js version that `npm ci` installed in banet_tf/web."""
    with open(os.path.join(WEB_ROOT, "node_modules", VENDOR["litertjs-core"], "package.json")) as f:
        return json.load(f)["version"]


def webgpu_placement(export_dir: str, names: list[str], timeout_s: float = 600.0) -> dict:
    """Where LiteRT.js's WebGPU runtime puts each file's ops, measured in headless Chromium.

    Returns:
        `{"measured": True, "runtime": "...", "adapter": {...}, "files":
        {name: {"ops", "gpu", "cpu", "fully", "unsupported"}}}`, or
        `{"measured": False, "reason": ...}` where Chromium, LiteRT.js or a
        WebGPU adapter is not at hand.
    """
    reason = missing()
    if reason is not None:
        return {"measured": False, "reason": reason}
    expressions = ["window.banet.webgpuStatus()"] + [
        f"window.banet.placement({{model: {json.dumps(name)}, backend: 'webgpu'}})" for name in names]
    try:
        with BrowserPage(export_dir) as page:
            out = page.evaluate(expressions, query=f"model={names[0]}&backend=wasm", timeout_s=timeout_s)
    except BrowserError as error:
        return {"measured": False, "reason": str(error)}
    adapter, *results = out["results"]
    if not adapter.get("available"):
        return {"measured": False, "reason": adapter.get("reason", "no WebGPU adapter")}
    files = {name: (result["value"] if result["ok"] else {"error": result["error"]})
             for name, result in zip(names, results, strict=True)}
    return {"measured": True, "runtime": f"LiteRT.js {litertjs_version()} on WebGPU, headless Chromium",
            "adapter": {key: adapter[key] for key in ("vendor", "architecture")}, "files": files}


def describe_placement(placement: dict) -> str:
    """One line of a file's `webgpu_placement` entry."""
    if "error" in placement:
        return f"not run on WebGPU: {placement['error']}"
    if placement["fully"]:
        return f"all {placement['ops']} ops on the GPU"
    refused = ", ".join(f"{op} x{entry['count']}" for op, entry in sorted(placement["unsupported"].items()))
    return (f"{placement['gpu']} of {placement['ops']} ops on the GPU, {placement['cpu']} on the CPU"
            + (f" (refused: {refused})" if refused else ""))
