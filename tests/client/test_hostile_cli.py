"""The real `cuvr-client --headless` used carelessly against a loopback scene server: each
mistake found only once the world is there (a script, an output) still ends the run on time,
in one line and a non-zero exit, and keeps what it recorded."""

from __future__ import annotations

import contextlib
import functools
import http.server
import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.client.conftest import REPO, two_rooms
from tests.client.test_hostile_room_geometry import _served
from tests.client.test_texture_budget import _scene_server
from tests.tools.test_hostile_use import file_limit

WORLD = "careless"


@pytest.fixture(scope="module")
def url() -> Iterator[str]:
    manifest, held, _ = _served(two_rooms(WORLD, 29))
    with _scene_server(manifest, held) as served:
        yield served


def client(url: str, *extra: object, timeout: float = 60, **options) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "tools.client_cli", "--server", url, "--world", WORLD,
               "--name", "ada", "--headless", "--no-video", "--no-audio", "--size", "64x48",
               *map(str, extra)]  # fmt: skip
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=timeout,
                          **options)  # fmt: skip


def script(folder: Path, data: object) -> Path:
    path = folder / "walk.json"
    path.write_text(json.dumps(data))
    return path


def test_a_looping_script_of_instant_steps_ends_with_its_duration(url: str, tmp_path: Path):
    """A loop of steps that take no time (face, say, look) ran round forever inside one step
    of the session: --duration was never looked at again, nor the network served."""
    walk = script(tmp_path, {"loop": True, "steps": [{"face": 90}, {"look": "nearest"}]})
    done = client(url, "--script", walk, "--duration", "1", timeout=30)
    assert done.returncode == 0, done.stderr
    assert "ada (you): west" in done.stdout


def test_a_contact_sheet_the_disk_cannot_hold_is_named_not_lost(url: str, tmp_path: Path):
    """OpenCV's imwrite says only False when the disk is full, and that went unread: the run
    ended well and the sheet was not there."""
    sheet = tmp_path / "sheet.png"
    done = client(url, "--duration", "1", "--contact-sheet", sheet, preexec_fn=file_limit(64))
    assert done.returncode == 1, done.stderr
    assert done.stderr.strip().splitlines()[-1].startswith(f"cuvr-client: {sheet}: "), done.stderr


@contextlib.contextmanager
def web_server(folder: Path) -> Iterator[str]:
    """A plain HTTP file server on loopback: something answers, but no scene server."""
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    with http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler) as httpd:
        threading.Thread(target=httpd.serve_forever, daemon=True).start()
        try:
            yield f"http://127.0.0.1:{httpd.server_address[1]}"
        finally:
            httpd.shutdown()


@pytest.mark.parametrize(
    "page, words",
    [
        (None, "HTTP 404: <!DOCTYPE HTML> <html"),  # its error page, a line at a time
        ("<html>\n<body>hello</body>\n</html>\n", "is that a cuvr scene server"),
    ],
)
def test_a_web_server_that_is_no_scene_server_is_one_line(tmp_path: Path, page, words):
    if page is not None:
        (tmp_path / "worlds").mkdir()
        (tmp_path / "worlds" / WORLD).write_text(page)
    with web_server(tmp_path) as site:
        done = client(site, "--duration", "1")
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 1 and len(lines) == 1 and "Traceback" not in done.stderr, lines
    assert lines[0].startswith(f"cuvr-client: no manifest from {site}/worlds/{WORLD}: "), lines
    assert words in lines[0] and "is the scene server running?" not in lines[0], lines[0]


@pytest.mark.parametrize("flag", ["--events", "--audio-out"])
def test_an_output_the_disk_cannot_hold_is_named(url: str, flag: str):
    """A full disk's OSError names no file: the line said only 'No space left on device'."""
    done = client(url, "--duration", "1", flag, "/dev/full")
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 1 and len(lines) == 1 and "Traceback" not in done.stderr, lines
    assert lines[0].startswith("cuvr-client: /dev/full: No space left on device"), lines[0]
