"""The browser page's server: what it serves, with which headers, and what it refuses."""

import http.client
import json
import os
import threading

import pytest

from banet_tf.errors import MissingFileError
from banet_tf.runtime import web_server


@pytest.fixture
def served(tmp_path):
    """A server on a free port of a web root and an export folder written here, serving in a thread."""
    web = tmp_path / "web"
    (web / "tools").mkdir(parents=True)
    (web / "index.html").write_text("<!doctype html><title>page</title>")
    (web / "app.js").write_text("export {};")
    (web / "package.json").write_text("{}")
    (web / "tools" / "cdp.mjs").write_text("// not served")
    for folder in web_server.VENDOR.values():
        (web / "node_modules" / folder).mkdir(parents=True)
    (web / "node_modules" / web_server.VENDOR["litertjs-core"] / "runtime.wasm").write_bytes(b"\0asm")
    (web / "node_modules" / web_server.VENDOR["litertjs-core"] / ".hidden.js").write_text("")
    export = tmp_path / "export"
    export.mkdir()
    (export / "banet_float32.tflite").write_bytes(b"model")
    (export / "export.json").write_text("{}")
    (tmp_path / "secret.tflite").write_bytes(b"secret")
    os.symlink(tmp_path / "secret.tflite", export / "linked.tflite")
    os.symlink(tmp_path, web / "up")
    server = web_server.make_server(str(export), port=0, web_root=str(web), quiet=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server.server_address
    server.shutdown()
    server.server_close()


def _get(address, path, method="GET"):
    connection = http.client.HTTPConnection(*address, timeout=10)
    connection.request(method, path)  # sent as it is: no client-side normalisation of "..", "//" or "%2e"
    response = connection.getresponse()
    body = response.read()
    connection.close()
    return response.status, dict(response.getheaders()), body


def test_the_page_its_libraries_and_the_models_are_served_cross_origin_isolated(served):
    assert served[0] == "127.0.0.1"
    status, headers, body = _get(served, "/")
    assert status == 200 and body.startswith(b"<!doctype html>") and headers["Content-Type"].startswith("text/html")
    # Without these two the page is not cross-origin isolated, and LiteRT.js's threaded WASM cannot start.
    assert headers["Cross-Origin-Opener-Policy"] == "same-origin"
    assert headers["Cross-Origin-Embedder-Policy"] == "require-corp"
    status, headers, _ = _get(served, "/app.js?v=1")
    assert status == 200 and headers["Content-Type"] == "text/javascript"
    status, headers, body = _get(served, "/vendor/litertjs-core/runtime.wasm")
    assert (status, headers["Content-Type"], body) == (200, "application/wasm", b"\0asm")
    status, _, body = _get(served, "/models/index.json")
    assert status == 200 and json.loads(body) == [{"name": "banet_float32.tflite", "size_bytes": 5}]
    assert _get(served, "/models/banet_float32.tflite")[::2] == (200, b"model")
    status, headers, body = _get(served, "/models/banet_float32.tflite", method="HEAD")
    assert (status, headers["Content-Length"], body) == (200, "5", b"")


@pytest.mark.parametrize("path", [
    "/../secret.tflite", "/%2e%2e/secret.tflite", "/models/../secret.tflite", "/models/%2e%2e%2fsecret.tflite",
    "/models/export.json", "/models/linked.tflite", "//etc/passwd", "/package.json", "/tools/cdp.mjs",
    "/vendor/litertjs-core/../../../../secret.tflite", "/vendor/litertjs-core/.hidden.js", "/vendor/other/x.js",
    "/up/secret.tflite", "/models/", "/vendor/opencv", "/nothing.js", "/models/banet_float32.tflite/x",
    "/%00.js", "/models/..%5csecret.tflite", "//host/app.js", "/app.js/", "/models//banet_float32.tflite",
])
def test_anything_outside_what_it_serves_is_a_404(served, path):
    status, headers, _ = _get(served, path)
    assert status == 404, path
    assert headers["Cross-Origin-Embedder-Policy"] == "require-corp"


def test_other_methods_are_refused(served):
    assert _get(served, "/", method="POST")[0] == 501


def test_a_missing_page_install_or_an_empty_export_is_refused_with_what_to_run(tmp_path):
    web = tmp_path / "web"
    web.mkdir()
    (web / "index.html").write_text("")
    export = tmp_path / "export"
    export.mkdir()
    with pytest.raises(MissingFileError, match=r"node_modules.* is missing .*run `npm ci` in"):
        web_server.make_server(str(export), port=0, web_root=str(web))
    for folder in web_server.VENDOR.values():
        (web / "node_modules" / folder).mkdir(parents=True)
    with pytest.raises(MissingFileError, match="holds no .tflite model"):
        web_server.make_server(str(export), port=0, web_root=str(web))
    with pytest.raises(MissingFileError, match="export folder not found"):
        web_server.make_server(str(tmp_path / "nowhere"), port=0, web_root=str(web))


def test_the_command_line_checks_its_arguments(capsys):
    for argv, message in ((["x", "--port", "70000"], "--port must be in 0..65535"),
                          (["x", "--lifetime", "0"], "--lifetime must be > 0")):
        with pytest.raises(SystemExit) as exit_info:
            web_server.parse_args(argv)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
