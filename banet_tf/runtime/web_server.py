"""`python deploy/serve_web.py EXPORT_DIR`: the browser depth page (`web/`) for an export folder, on 127.0.0.1.

The standard library's HTTP server, with the headers that make the page
cross-origin isolated (COOP/COEP), which LiteRT.js's threaded WebAssembly
build needs. It serves exactly three things:

- the page itself: the files at the top of `web/` (`index.html`, `app.js`, ...);
- the browser libraries the page imports, from `web/node_modules/` (`npm ci` in
  `web/` installs them): `/vendor/<package>/<path>`, for the packages in
  `VENDOR` only;
- the export folder's `.tflite` files, `/models/<name>.tflite`, and their list,
  `/models/index.json`.

Any other path, one with `..` or a link in it among them, is a 404.
"""

from __future__ import annotations

import argparse
import http.server
import json
import mimetypes
import os
import sys
import threading
import urllib.parse

from banet_tf.commands import prog
from banet_tf.errors import MissingFileError, run

# The page ships inside the package (package data), beside its npm lock: `npm ci` there installs what it imports.
WEB_ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "web")
# The npm packages whose files the page loads, by the name they have under /vendor/.
VENDOR = {
    "litertjs-core": os.path.join("@litertjs", "core"),
    "litertjs-wasm-utils": os.path.join("@litertjs", "wasm-utils"),
    "opencv": os.path.join("@techstark", "opencv-js", "dist"),
}
PAGE_FILES = (".html", ".js", ".css", ".svg")
ISOLATION_HEADERS = {
    "Cross-Origin-Opener-Policy": "same-origin",
    "Cross-Origin-Embedder-Policy": "require-corp",
    "Cross-Origin-Resource-Policy": "same-origin",
}
_TYPES = {".js": "text/javascript", ".mjs": "text/javascript", ".wasm": "application/wasm",
          ".json": "application/json", ".tflite": "application/octet-stream", ".html": "text/html; charset=utf-8",
          ".css": "text/css", ".svg": "image/svg+xml"}


def check_web_root(web_root: str) -> None:
    """Raises a MissingFileError, saying what to run, when the page or its npm packages are not installed."""
    if not os.path.isfile(os.path.join(web_root, "index.html")):
        raise MissingFileError(f"{web_root}: no index.html: not the project's page folder (banet_tf/web)")
    for name, folder in VENDOR.items():
        if not os.path.isdir(os.path.join(web_root, "node_modules", folder)):
            raise MissingFileError(f"{os.path.join(web_root, 'node_modules', folder)} is missing (for /vendor/{name}): "
                                   f"run `npm ci` in {web_root}")


def model_list(export_dir: str) -> list[dict]:
    """The `.tflite` files of an export folder, sorted by name: `[{"name", "size_bytes"}]` (links left out)."""
    found = []
    for name in sorted(os.listdir(export_dir)):
        path = os.path.join(export_dir, name)
        if name.endswith(".tflite") and not name.startswith(".") and os.path.isfile(path) and not os.path.islink(path):
            found.append({"name": name, "size_bytes": os.path.getsize(path)})
    return found


def _inside(root: str, parts: list[str]) -> str | None:
    """The file `root/parts...`, or None unless every part is a plain name and nothing on the way is a link."""
    path = root
    for part in parts:
        if part in ("", ".", "..") or "\\" in part or "\x00" in part or part.startswith("."):
            return None
        path = os.path.join(path, part)
        if os.path.islink(path):
            return None
    return path if os.path.isfile(path) else None


def resolve(path: str, web_root: str, export_dir: str) -> str | dict | list | None:
    """What a URL path serves: a file's path, a JSON value, or None for a 404."""
    # The path as sent, less its query: urlsplit would read a leading "//" as a host name.
    parts = urllib.parse.unquote(path.split("?", 1)[0].split("#", 1)[0]).split("/")
    if not parts or parts[0] != "":
        return None
    parts = parts[1:]
    if parts in ([""], ["index.html"]):
        return os.path.join(web_root, "index.html")
    if len(parts) == 1:
        return _inside(web_root, parts) if parts[0].endswith(PAGE_FILES) else None
    if parts[0] == "models":
        if parts[1:] == ["index.json"]:
            return model_list(export_dir)
        return _inside(export_dir, parts[1:]) if len(parts) == 2 and parts[1].endswith(".tflite") else None
    if parts[0] == "vendor" and len(parts) >= 3 and parts[1] in VENDOR:
        return _inside(os.path.join(web_root, "node_modules", VENDOR[parts[1]]), parts[2:])
    return None


class Handler(http.server.BaseHTTPRequestHandler):
    """GET and HEAD of what `resolve` serves; 404 for anything else, 405 for other methods."""

    server_version = "banet-tf-web"
    web_root = WEB_ROOT
    export_dir = "."
    quiet = False

    def do_GET(self):  # noqa: N802 (the standard library's name)
        self._serve(body=True)

    def do_HEAD(self):  # noqa: N802
        self._serve(body=False)

    def _serve(self, body: bool) -> None:
        found = resolve(self.path, self.web_root, self.export_dir)
        if found is None:
            self._send(404, b"not found\n", "text/plain; charset=utf-8", body)
        elif isinstance(found, str):
            try:
                with open(found, "rb") as f:
                    content = f.read()
            except OSError:
                self._send(404, b"not found\n", "text/plain; charset=utf-8", body)
                return
            extension = os.path.splitext(found)[1]
            kind = _TYPES.get(extension) or mimetypes.guess_type(found)[0] or "application/octet-stream"
            self._send(200, content, kind, body)
        else:
            self._send(200, json.dumps(found).encode(), "application/json", body)

    def _send(self, status: int, content: bytes, kind: str, body: bool) -> None:
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(content)))
        self.send_header("Cache-Control", "no-store")
        for key, value in ISOLATION_HEADERS.items():
            self.send_header(key, value)
        self.end_headers()
        if body:
            self.wfile.write(content)

    def log_message(self, format, *args):  # noqa: A002 (the standard library's signature)
        if not self.quiet:
            super().log_message(format, *args)


def make_server(export_dir: str, host: str = "127.0.0.1", port: int = 8000, web_root: str = WEB_ROOT,
                quiet: bool = False) -> http.server.ThreadingHTTPServer:
    """A server of the page for `export_dir`, bound but not yet serving (`port=0` takes a free one)."""
    if not os.path.isdir(export_dir):
        raise MissingFileError(f"export folder not found: {export_dir}")
    check_web_root(web_root)
    if not model_list(export_dir):
        raise MissingFileError(f"{export_dir} holds no .tflite model: give an export folder "
                               "(deploy/export_tflite.py writes runs/<run>/export)")
    handler = type("PageHandler", (Handler,), {"web_root": os.path.abspath(web_root),
                                               "export_dir": os.path.abspath(export_dir), "quiet": quiet})
    server = http.server.ThreadingHTTPServer((host, port), handler)
    server.daemon_threads = True
    return server


def parse_args(argv=None):
    parser = argparse.ArgumentParser(
        prog=prog("python deploy/serve_web.py"),
        description="Serve the browser depth page (banet_tf/web) for an export folder: LiteRT.js runs its .tflite "
                    f"files on WebAssembly or WebGPU in the browser. Needs `npm ci` in {WEB_ROOT} once.")
    parser.add_argument("export_dir", help="an export folder of deploy/export_tflite.py (runs/<run>/export)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to bind (default 127.0.0.1: this machine only; 0.0.0.0 opens it to the network)")
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000; 0 takes a free one)")
    parser.add_argument("--lifetime", type=float, default=None, metavar="SECONDS",
                        help="stop serving after this many seconds (default: until interrupted)")
    parser.add_argument("--quiet", action="store_true", help="do not log each request")
    args = parser.parse_args(argv)
    if not 0 <= args.port <= 65535:
        parser.error(f"--port must be in 0..65535, got {args.port}")
    if args.lifetime is not None and not args.lifetime > 0:
        parser.error(f"--lifetime must be > 0 seconds, got {args.lifetime}")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        server = make_server(args.export_dir, args.host, args.port, quiet=args.quiet)
    except MissingFileError:
        raise
    except OSError as error:  # the address is taken, or not this machine's
        print(f"error: cannot serve on {args.host}:{args.port}: {error.strerror or error}", file=sys.stderr)
        return 2
    host, port = server.server_address[:2]
    models = ", ".join(m["name"] for m in model_list(args.export_dir))
    print(f"serving {args.export_dir} ({models}) at http://{host}:{port}/", flush=True)
    timer = None
    if args.lifetime is not None:
        timer = threading.Timer(args.lifetime, server.shutdown)
        timer.daemon = True
        timer.start()
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        if timer is not None:
            timer.cancel()
        server.server_close()
    return 0


if __name__ == "__main__":
    sys.exit(run(main))
