"""cuvr-world and cuvr-client used carelessly: bad numbers, bad output places, Ctrl-C midway.

Each failure must be one line naming what and where, exit 2, and leave no file behind, nor
harm the file that was there before.
"""

import json
import os
import re
import resource
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from PIL import Image

from worlds import samples
from worlds.usd_store import rooms_layer_path

ROOT = Path(__file__).parents[2]
BIN = ROOT / ".venv" / "bin"
OFFICE = samples.path("office")
FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")
FREEDOOM1 = FREEDOOM2.with_name("freedoom1.wad")


def run(program: str, *args: object, **options) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / program), *map(str, args)], capture_output=True, text=True,
                          timeout=120, cwd=ROOT, **options)  # fmt: skip


def file_limit(size: int):
    """A preexec_fn under which writing a file past `size` bytes fails as on a full disk (the
    write returns EFBIG: SIGXFSZ, which would kill the process, is ignored)."""

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))

    return limit


def assert_one_line(result: subprocess.CompletedProcess, prefix: str, *words: str) -> None:
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert lines[0].startswith(prefix) and all(w in lines[0] for w in words), lines[0]


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if ".partial" in p.name)


def drawn_plan(path: Path, width: int = 400, height: int = 300) -> Path:
    """A plan of one room: a dark rectangle 40 pixels in from the edges of a white page."""
    image = np.full((height, width), 255, np.uint8)
    cv2.rectangle(image, (40, 40), (width - 40, height - 40), 0, 8)
    cv2.imwrite(str(path), image)
    return path


def office_point() -> tuple[float, float]:
    """A point inside the office's first spawn room, read from the world itself."""
    from worlds.usd_store import load_world

    thing = load_world(OFFICE).things[0]
    return float(thing["x"]), float(thing["y"])


def test_world_written_over_a_folder_or_under_a_file_is_one_line(tmp_path):
    (tmp_path / "taken.usda").mkdir()
    (tmp_path / "plain").write_text("a file, not a folder")
    cases = {
        "taken.usda": ("convert", OFFICE, tmp_path / "taken.usda"),
        "plain": ("convert", OFFICE, tmp_path / "plain" / "w.usdc"),
    }
    for name, args in cases.items():
        assert_one_line(run("cuvr-world", *args), f"cuvr-world {args[0]}: ", name)
    forced = run("cuvr-world", "new", tmp_path / "taken.usda", "--force")
    assert_one_line(forced, "cuvr-world new: ", "taken.usda", "folder")
    doom = run("cuvr-world", "import-doom", FREEDOOM2, "MAP01", "-o", tmp_path / "taken.usda")
    assert_one_line(doom, "cuvr-world import-doom: ", "taken.usda", "folder")
    assert leftovers(tmp_path) == [] and (tmp_path / "taken.usda").is_dir()


def test_a_saved_world_replaces_the_old_one_whole(tmp_path):
    target = tmp_path / "w.usda"
    assert run("cuvr-world", "new", target).returncode == 0
    converted = run("cuvr-world", "convert", OFFICE, target, "--force")
    assert converted.returncode == 0, converted.stderr
    info = json.loads(run("cuvr-world", "info", target, "--json").stdout)
    office = json.loads(run("cuvr-world", "info", OFFICE, "--json").stdout)
    assert info["rooms"] == office["rooms"] and rooms_layer_path(target).is_file()
    assert leftovers(tmp_path) == []


def test_interrupted_flythrough_keeps_the_video_that_was_there(tmp_path):
    x, y = office_point()
    path = tmp_path / "path.json"  # an hour of standing still: far longer than the test
    path.write_text(json.dumps({"fps": 30, "keyframes": [[x, y, 0, 0], [x, y, 90, 3600]]}))
    video = tmp_path / "walk.mp4"
    video.write_bytes(b"the walk from yesterday")
    command = [BIN / "cuvr-world", "flythrough", OFFICE, "--path", path, "-o", video,
               "--size", "64x48", "--force"]  # fmt: skip
    process = subprocess.Popen(list(map(str, command)), stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not leftovers(tmp_path) and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.05)  # the partial video appears once frames are being written
    assert leftovers(tmp_path), "flythrough never started writing"
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130 and "interrupted" in stderr and "Traceback" not in stderr
    assert video.read_bytes() == b"the walk from yesterday"
    assert leftovers(tmp_path) == []


def test_a_flythrough_that_cannot_be_written_whole_keeps_the_video_that_was_there(tmp_path):
    x, y = office_point()
    path = tmp_path / "path.json"
    path.write_text(json.dumps({"fps": 10, "keyframes": [[x, y, 0, 0], [x, y, 360, 3]]}))
    video = tmp_path / "walk.mp4"
    video.write_bytes(b"the walk from yesterday")
    command = ("flythrough", OFFICE, "--path", path, "-o", video, "--size", "320x240", "--force")
    result = run("cuvr-world", *command, preexec_fn=file_limit(20_000))  # the video is ~80 KB
    assert video.read_bytes() == b"the walk from yesterday"
    assert_one_line(result, "cuvr-world flythrough: ", "walk.mp4", "could not be written whole",
                    "0 of 31 frames", "nothing was replaced")  # fmt: skip
    assert leftovers(tmp_path) == []


def test_flythrough_refuses_an_output_name_that_is_no_video(tmp_path):
    x, y = office_point()
    path = tmp_path / "path.json"
    path.write_text(json.dumps({"fps": 10, "keyframes": [[x, y, 0, 0], [x, y, 90, 1]]}))
    for name in ("walk.png", "walk.gif", "walk.webm", "walk"):
        result = run("cuvr-world", "flythrough", OFFICE, "--path", path, "-o", tmp_path / name)
        assert_one_line(result, "cuvr-world flythrough: ", name, "not a video file name", ".mp4")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["path.json"]


@pytest.mark.parametrize(
    ("sig", "code", "said"),
    [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
)
def test_interrupted_doom_import_leaves_whole_textures_and_no_world(tmp_path, sig, code, said):
    """Ctrl-C, and SIGTERM (what `kill`, systemd and timeouts send) the same way."""
    world = tmp_path / "w.usda"
    command = [BIN / "cuvr-world", "import-doom", FREEDOOM2, "MAP12", "-o", world]
    process = subprocess.Popen(list(map(str, command)), stderr=subprocess.PIPE, text=True)
    textures = tmp_path / "textures"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and process.poll() is None:
        if textures.is_dir() and any(textures.glob("[!.]*.png")):
            break
        time.sleep(0.005)  # MAP12 has 200 textures and 1,661 rooms to save after them
    process.send_signal(sig)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == code and "Traceback" not in stderr, stderr
    assert stderr.strip().splitlines()[-1] == f"cuvr-world import-doom: {said}"
    assert not world.exists() and not rooms_layer_path(world).exists()
    assert leftovers(tmp_path) == []
    left = sorted(textures.iterdir())
    assert left, "interrupted before any texture was written"
    for png in left:  # each one whole: Pillow refuses a truncated PNG
        with Image.open(png) as image:
            image.load()


def _texture_pixels(world_file: Path) -> dict[str, np.ndarray]:
    """The images a world points at, by texture name (the ones its files hold)."""
    from worlds.usd_store import load_world

    textures = load_world(world_file).textures
    return {t.name: cv2.imread(str(world_file.parent / t.path)) for t in textures}


def test_doom_imports_sharing_a_folder_keep_each_others_textures(tmp_path):
    """Freedoom's two IWADs give some textures the same name and other pixels: a second world
    imported into the folder must not overwrite the first one's, and shares the alike ones."""
    maps = {"e1m1": (FREEDOOM1, "E1M1"), "map01": (FREEDOOM2, "MAP01")}
    shared = tmp_path / "shared"
    for stem, (wad, name) in maps.items():
        for world in (tmp_path / stem / "alone.usda", shared / f"{stem}.usda"):
            result = run("cuvr-world", "import-doom", wad, name, "-o", world)
            assert result.returncode == 0, result.stderr
    files = {p.name: p.read_bytes() for p in (shared / "textures").iterdir()}
    rerun = run("cuvr-world", "import-doom", FREEDOOM2, "MAP01", "-o", shared / "map01.usda", "-f")
    assert rerun.returncode == 0, rerun.stderr
    assert {p.name: p.read_bytes() for p in (shared / "textures").iterdir()} == files

    alone = {stem: _texture_pixels(tmp_path / stem / "alone.usda") for stem in maps}
    together = {stem: _texture_pixels(shared / f"{stem}.usda") for stem in maps}
    for stem in maps:  # each world sees in the shared folder what it saw alone
        assert alone[stem].keys() == together[stem].keys()
        for name, image in alone[stem].items():
            assert image is not None and np.array_equal(together[stem][name], image), name
    common = alone["e1m1"].keys() & alone["map01"].keys()
    differ = {n for n in common if not np.array_equal(alone["e1m1"][n], alone["map01"][n])}
    assert differ and len(differ) < len(common), "the two IWADs no longer clash"
    every = alone["e1m1"].keys() | alone["map01"].keys()
    assert len(files) == len(every) + len(differ)  # alike ones shared, each clash a second file
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("size", ["-5", "0", "100000000"])
def test_map_refuses_nonsense_sizes(tmp_path, size):
    result = run("cuvr-world", "map", OFFICE, tmp_path / "m.png", f"--size={size}")
    assert_one_line(result, "cuvr-world map: ", f"--size {size}")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("spelling", [("--size", "-5x10"), ("--size=-5x10",)])
def test_a_negative_size_is_refused_by_its_check_however_it_is_spelt(tmp_path, spelling):
    # argparse takes a lone "-5x10" for an option and says only "expected one argument".
    at = "--at={},{},0".format(*office_point())
    result = run("cuvr-world", "render", OFFICE, at, *spelling, "-o", tmp_path / "r.png")
    assert_one_line(result, "cuvr-world render: ", "--size '-5x10'", "out of range")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("spelling", [("--at", "-50,-50,0"), ("--at=-50,-50,0",)])
def test_a_point_west_of_the_origin_reaches_the_world_however_it_is_spelt(tmp_path, spelling):
    result = run("cuvr-world", "render", OFFICE, *spelling, "-o", tmp_path / "r.png")
    assert_one_line(result, "cuvr-world render: ", "(-50, -50)", "outside every room")


def test_map_into_a_folder_that_is_a_file_is_one_line(tmp_path):
    (tmp_path / "plain").write_text("")
    result = run("cuvr-world", "map", OFFICE, tmp_path / "plain" / "m.svg")
    assert_one_line(result, "cuvr-world map: ", "plain", "not a folder")


def test_render_refuses_nonsense_view_and_output(tmp_path):
    x, y = office_point()
    at = f"--at={x},{y},0"
    cases = {
        "--eye nan": (at, "--eye", "nan", "-o", tmp_path / "r.png"),
        "--eye -100": (at, "--eye", "-100", "-o", tmp_path / "r.png"),
        "--eye 1e+30": (at, "--eye", "1e30", "-o", tmp_path / "r.png"),
        "yaw nan": (f"--at={x},{y},nan", "-o", tmp_path / "r.png"),
        "r.txt": (at, "-o", tmp_path / "r.txt"),
        # A colour view as black and white: OpenCV's raw ERROR line, naming a hidden file.
        "r.pbm: OpenCV cannot write this image as .pbm": (at, "-o", tmp_path / "r.pbm"),
    }
    for words, args in cases.items():
        assert_one_line(run("cuvr-world", "render", OFFICE, *args), "cuvr-world render: ", words)
    assert list(tmp_path.iterdir()) == []


CLIENT = ("--server", "http://127.0.0.1:9", "--world", "office", "--name", "a", "--headless",
          "--no-video", "--no-audio")  # fmt: skip


@pytest.mark.parametrize("duration", ["nan", "-5", "inf"])
def test_client_refuses_a_duration_that_would_never_end(duration):
    result = run("cuvr-client", *CLIENT, f"--duration={duration}")
    assert_one_line(result, "cuvr-client: ", "--duration")


@pytest.mark.parametrize("spelling", [("--size", "-5x10"), ("--size=-5x10",)])
def test_the_client_refuses_a_negative_size_however_it_is_spelt(spelling):
    result = run("cuvr-client", *CLIENT, *spelling)
    assert_one_line(result, "cuvr-client: ", "--size '-5x10'", "out of range")


@pytest.mark.parametrize("size", ["1x1", "8192x8192"])
def test_client_refuses_a_size_mpeg4_cannot_record_before_joining(tmp_path, size):
    """Fine to look at, but no MPEG-4 video: the line said OpenCV had no mp4v encoder."""
    result = run("cuvr-client", *CLIENT, "--size", size, "--record", tmp_path / "v.mp4")
    assert_one_line(result, "cuvr-client: ", f"--size {size!r}", "2..8191", "--record")


def test_client_checks_its_output_places_before_joining(tmp_path):
    (tmp_path / "plain").write_text("")
    (tmp_path / "events").mkdir()
    for flag, target, words in (
        ("--record", tmp_path / "plain" / "v.mp4", ("plain", "not a folder")),
        ("--events", tmp_path / "events", ("events", "is a folder")),
        ("--contact-sheet", tmp_path / "sheet.txt", ("sheet.txt", "not an image name")),
        ("--record", tmp_path / "view.png", ("view.png", "is not a video file name", ".mp4")),
    ):
        result = run("cuvr-client", *CLIENT, "--duration", "1", flag, target)
        assert_one_line(result, "cuvr-client: ", *words)


@pytest.mark.parametrize("content", [b"\xff\xfe not json", b"[" * 100_000])
def test_client_names_a_script_that_is_not_json(tmp_path, content):
    script = tmp_path / "walk.json"
    script.write_bytes(content)  # bad UTF-8; nested past the parser's depth
    result = run("cuvr-client", *CLIENT, "--duration", "1", "--script", script)
    assert_one_line(result, "cuvr-client: ", "walk.json", "not a JSON walk script")


@pytest.mark.parametrize(
    "step, words",
    [
        ('{"goto": [NaN, 1]}', "nan is not a finite number"),  # failed only once sent as a pose
        ('{"face": Infinity}', "inf is not a finite number"),
        ('{"goto": [true, false]}', "True is not a finite number"),  # walked to (1, 0)
        ('{"wait": 1e999}', "inf is not a finite number"),
        ('{"wait": -5}', "less than none"),
        ('{"say": {"a": 1}}', "is not a string"),  # said "{'a': 1}"
    ],
)
def test_client_names_a_script_step_that_is_no_place_time_or_line(tmp_path, step, words):
    script = tmp_path / "walk.json"
    script.write_text(f'{{"steps": [{{"wait": 0}}, {step}]}}')
    result = run("cuvr-client", *CLIENT, "--duration", "1", "--script", script)
    assert_one_line(result, "cuvr-client: ", "walk.json", "step 1", words)


def test_demo_refuses_a_bad_output_folder_or_duration(tmp_path):
    (tmp_path / "plain").write_text("")
    cases = {
        "it is a file": ("--out", tmp_path / "plain"),
        "Not a directory": ("--out", tmp_path / "plain" / "demo"),
        "--duration nan": ("--duration", "nan", "--out", tmp_path / "d"),
        "--duration -5": ("--duration=-5", "--out", tmp_path / "d"),
    }
    for words, args in cases.items():
        result = subprocess.run([str(BIN / "python"), "-m", "tools.demo", "--headless",
                                 *map(str, args)], capture_output=True, text=True, cwd=ROOT,
                                timeout=60)  # fmt: skip
        assert_one_line(result, "demo: ", words)
    assert not (tmp_path / "d").exists()


def test_importers_and_convert_keep_an_existing_world_unless_forced(tmp_path):
    target = tmp_path / "mine.usda"
    assert run("cuvr-world", "new", target, "--name", "hand-edited").returncode == 0
    before = target.read_bytes(), rooms_layer_path(target).read_bytes()
    textures = sorted((tmp_path / "textures").iterdir())
    plan = drawn_plan(tmp_path / "plan.png")
    for command, *args in (
        ("convert", OFFICE, target),
        ("import-doom", FREEDOOM2, "MAP01", "-o", target),
        ("import-plan", plan, "--scale", "50", "-o", target),
    ):
        result = run("cuvr-world", command, *args)
        assert_one_line(result, f"cuvr-world {command}: ", "mine.usda", "--force")
    assert (target.read_bytes(), rooms_layer_path(target).read_bytes()) == before
    assert sorted((tmp_path / "textures").iterdir()) == textures  # refused before any work
    forced = run("cuvr-world", "convert", OFFICE, target, "--force")
    assert forced.returncode == 0, forced.stderr
    assert json.loads(run("cuvr-world", "info", target, "--json").stdout)["name"] == "office"


@pytest.mark.parametrize("command", ["render", "map", "flythrough"])
def test_views_keep_an_existing_output_unless_forced(tmp_path, command):
    """They replaced it silently, where export and the importers ask for --force."""
    x, y = office_point()
    path = tmp_path / "path.json"
    path.write_text(json.dumps({"fps": 2, "keyframes": [[x, y, 0, 0], [x, y, 90, 1]]}))
    fresh = tmp_path / "m.png"  # drawn beside an existing map: refused before either is
    output, args = {
        "render": (tmp_path / "v.png", (f"--at={x},{y},0", "--size", "32x24", "-o")),
        "map": (tmp_path / "m.svg", ("--size", "64", fresh)),
        "flythrough": (tmp_path / "w.mp4", ("--path", path, "--size", "32x24", "-o")),
    }[command]
    output.write_bytes(b"someone's own")
    refused = run("cuvr-world", command, OFFICE, *args, output)
    assert_one_line(refused, f"cuvr-world {command}: ", output.name, "already exists", "--force")
    assert output.read_bytes() == b"someone's own" and not fresh.exists()
    forced = run("cuvr-world", command, OFFICE, *args, output, "--force")
    assert forced.returncode == 0, forced.stderr
    assert output.read_bytes() != b"someone's own" and leftovers(tmp_path) == []


def test_import_plan_checks_the_preview_name_before_saving(tmp_path):
    plan = drawn_plan(tmp_path / "plan.png")
    result = run("cuvr-world", "import-plan", plan, "--scale", "50", "-o", tmp_path / "w.usda",
                 "--preview", tmp_path / "p.txt")  # fmt: skip
    assert_one_line(result, "cuvr-world import-plan: ", "p.txt", ".png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.png"]


def world_files(world: Path) -> tuple[bytes, bytes]:
    return world.read_bytes(), rooms_layer_path(world).read_bytes()


@pytest.mark.parametrize("cause", ["a format without colour", "a full disk"])
def test_a_plan_import_whose_preview_fails_keeps_the_world_that_was_there(tmp_path, cause):
    world = tmp_path / "keep.usda"
    assert run("cuvr-world", "new", world, "--template", "office").returncode == 0
    before = world_files(world)
    plan = drawn_plan(tmp_path / "plan.png", 800, 600)
    command = ("cuvr-world", "import-plan", plan, "--scale", "50", "-o", world, "-f")
    if cause == "a format without colour":  # .pbm is black and white only
        result = run(*command, "--preview", tmp_path / "pv.pbm")
        words = ("pv.pbm", "cannot write this image as .pbm", "name it .png")
    else:  # the new world's files are some 3 KB, its preview some 20 KB
        result = run(*command, preexec_fn=file_limit(8000))
        words = ("keep.preview.png", "could not be written", "nothing was replaced")
    assert world_files(world) == before
    assert_one_line(result, "cuvr-world import-plan: ", *words)
    assert not {"pv.pbm", "keep.preview.png"} & {p.name for p in tmp_path.iterdir()}
    assert leftovers(tmp_path) == []


def test_import_plan_never_overwrites_the_plan_or_an_unforced_preview(tmp_path):
    plan = drawn_plan(tmp_path / "plan.png")
    drawing = plan.read_bytes()
    itself = run("cuvr-world", "import-plan", plan, "--scale", "50", "-o", tmp_path / "w.usda",
                 "--preview", tmp_path / "." / "plan.png", "--force")  # fmt: skip
    assert_one_line(itself, "cuvr-world import-plan: ", "plan.png", "is the plan image itself")
    preview = tmp_path / "w.preview.png"
    preview.write_bytes(b"someone's own picture")
    default = run("cuvr-world", "import-plan", plan, "--scale", "50", "-o", tmp_path / "w.usda")
    assert_one_line(default, "cuvr-world import-plan: ", "w.preview.png", "--force")
    assert plan.read_bytes() == drawing and preview.read_bytes() == b"someone's own picture"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plan.png", "w.preview.png"]


@pytest.mark.parametrize("scale", ["inf", "1e-300", "1e300"])
def test_importers_refuse_a_scale_no_drawing_has(tmp_path, scale):
    plan = tmp_path / "plan.png"
    cv2.imwrite(str(plan), np.full((64, 64), 255, np.uint8))
    for command, source in (("import-doom", (FREEDOOM2, "MAP01")), ("import-plan", (plan,))):
        result = run("cuvr-world", command, *source, "--scale", scale, "-o", tmp_path / "o/w.usda")
        assert_one_line(result, f"cuvr-world {command}: ", "out of range")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "url",
    [
        "garbage",
        "ftp://127.0.0.1:8700",
        "http://127.0.0.1:99999",
        "http://[::1",  # said only "Invalid IPv6 URL"
        "http://127.0.0.1:8700/worlds/office",  # a 404 told to check --world
        "http://127.0.0.1:8700?x=1",  # fetched http://127.0.0.1:8700?x=1/worlds/office
    ],
)
def test_client_refuses_a_server_url_that_is_not_one(url):
    result = run("cuvr-client", "--server", url, *CLIENT[2:], "--duration", "1")
    assert_one_line(result, "cuvr-client: ", repr(url), "http://HOST:PORT")


@pytest.mark.parametrize("world", ["", "office/../office", "of\x01fice", "Office"])
def test_client_refuses_a_world_id_no_server_has(world):
    """`office/../office` fetched office's manifest, then waited 15 s for a world of that name
    and blamed the server; the others were 404s sent to the server."""
    result = run("cuvr-client", *CLIENT[:2], "--world", world, *CLIENT[4:], "--duration", "1")
    assert_one_line(result, "cuvr-client: --world: ", repr(world), "is not a world id",
                    "http://127.0.0.1:9/worlds")  # fmt: skip


@pytest.mark.parametrize(
    "name, words",
    [
        ("", "is empty"),  # joined nameless
        ("a\nb", "control character"),  # sent to everyone, printed as two lines
        ("a\x1b[31m", "control character"),
        ("x" * 200, "over 128 bytes"),  # said "rtcp.sdes.length: 203 is outside 0..255"
        ("\udcff", "not UTF-8"),  # a byte that is no UTF-8: said "'utf-8' codec can't encode"
    ],
)
def test_client_refuses_a_name_others_cannot_be_sent(name, words):
    result = run("cuvr-client", *CLIENT[:4], "--name", name, *CLIENT[6:], "--duration", "1")
    assert_one_line(result, "cuvr-client: --name ", words)


@pytest.mark.parametrize(
    "interface, words",
    [("garbage", "is not an IPv4 address"), ("8.8.8.8", "cannot send multicast from it")],
)
def test_client_names_a_multicast_interface_it_cannot_use(interface, words):
    """The lines were the socket module's alone: "illegal IP address string passed to
    inet_aton" and "[Errno 99] Cannot assign requested address"."""
    result = run("cuvr-client", *CLIENT, "--duration", "1", "--mcast-if", interface)
    assert_one_line(result, f"cuvr-client: --mcast-if {interface!r} ", words, "127.0.0.1")


def test_client_says_which_server_did_not_answer():
    with socket.socket() as probe:  # a port nobody listens on once this closes
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    url = f"http://127.0.0.1:{port}"
    result = run("cuvr-client", "--server", url, *CLIENT[2:], "--duration", "1")
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(lines) == 1 and "Traceback" not in result.stderr
    assert url in lines[0] and "is the scene server running?" in lines[0]


def test_a_folder_given_as_a_world_is_named_as_one(tmp_path):
    (tmp_path / "w.usda").mkdir()
    for command in ("info", "validate"):
        result = run("cuvr-world", command, tmp_path / "w.usda")
        assert_one_line(result, f"cuvr-world {command}: ", "w.usda", "is a folder")


def damaged_world(folder: Path, old: str, new: str) -> Path:
    """A fresh world with one value replaced in its text, as a careless hand edit would."""
    target = folder / "w.usda"
    assert run("cuvr-world", "new", target).returncode == 0
    for layer in (target, rooms_layer_path(target)):
        layer.write_text(layer.read_text().replace(old, new))
    return target


@pytest.mark.parametrize(
    ("old", "new", "words"),
    [
        ("cuvr:vertices:x = [0,", "cuvr:vertices:x = [nan,", "vertex 0 at (nan, 0)"),
        ("cuvr:walls:back = [-1,", "cuvr:walls:back = [7,", "refers to room 7"),
        ("cuvr:ceiling = 3", "cuvr:ceiling = nan", "ceiling at nan"),
    ],
)
def test_damaged_worlds_are_refused_by_what_draws_them_and_still_convert(tmp_path, old, new, words):
    world = damaged_world(tmp_path, old, new)
    for command, *args in (
        ("render", "--at", "4,4,0", "-o", tmp_path / "r.png"),
        ("map", tmp_path / "m.png"),
        ("export", "-o", tmp_path / "e.glb"),
    ):
        result = run("cuvr-world", command, world, *args)
        assert_one_line(result, f"cuvr-world {command}: ", "w.usda: is damaged", words)
    converted = run("cuvr-world", "convert", world, tmp_path / "fixable.usdc")
    assert converted.returncode == 0 and "no viewer geometry" in converted.stdout, converted
    assert not {"r.png", "m.png", "e.glb"} & {p.name for p in tmp_path.iterdir()}


def test_a_conversion_that_would_lose_data_replaces_nothing(tmp_path):
    # Text can carry a NUL in a string (an escape a hand edit may bring in); .usdc cuts it.
    source = damaged_world(tmp_path / "hand", 'cuvr:name = "w', 'cuvr:name = "w\\x00')
    target = tmp_path / "w.usdc"
    assert run("cuvr-world", "convert", OFFICE, target).returncode == 0
    before = target.read_bytes(), rooms_layer_path(target).read_bytes()
    result = run("cuvr-world", "convert", source, target, "--force")
    assert_one_line(result, "cuvr-world convert: ", "w.usdc", "would not read back the same",
                    "name differ", "nothing was replaced")  # fmt: skip
    assert (target.read_bytes(), rooms_layer_path(target).read_bytes()) == before
    fresh = run("cuvr-world", "convert", source, tmp_path / "fresh.usdc")
    assert_one_line(fresh, "cuvr-world convert: ", "fresh.usdc", "nothing was written")
    assert not (tmp_path / "fresh.usdc").exists() and leftovers(tmp_path) == []


def test_a_renamed_world_names_the_rooms_layer_it_lost_in_one_line(tmp_path):
    original = tmp_path / "office.usda"
    assert run("cuvr-world", "convert", OFFICE, original).returncode == 0
    renamed = tmp_path / "lobby.usda"
    original.rename(renamed)
    rooms_layer_path(original).rename(rooms_layer_path(renamed))
    result = run("cuvr-world", "info", renamed)
    assert_one_line(result, "cuvr-world info: ", "lobby.usda", rooms_layer_path(original).name)


def test_a_reader_that_stops_early_gets_no_error_message():
    process = subprocess.Popen([str(BIN / "cuvr-world"), "validate", OFFICE],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    process.stdout.close()  # as `| head -0` would, before the report is written
    assert process.wait(timeout=60) == 141
    assert process.stderr.read() == b""


def test_a_window_with_no_display_is_refused_not_left_running_unseen():
    hidden = {"DISPLAY", "WAYLAND_DISPLAY", "SDL_VIDEODRIVER"}
    env = {k: v for k, v in os.environ.items() if k not in hidden}
    result = subprocess.run([str(BIN / "cuvr-client"), *CLIENT[:6], "--no-video", "--no-audio"],
                            capture_output=True, text=True, timeout=60, env=env)  # fmt: skip
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert result.stderr.strip().splitlines()[-1].startswith("cuvr-client: no display")


def test_new_never_replaces_another_worlds_texture(tmp_path):
    (tmp_path / "textures").mkdir()
    (tmp_path / "textures" / "wood.png").write_bytes(b"someone's own wood")
    assert run("cuvr-world", "new", tmp_path / "a.usda").returncode == 0
    assert run("cuvr-world", "new", tmp_path / "b.usda").returncode == 0
    assert (tmp_path / "textures" / "wood.png").read_bytes() == b"someone's own wood"
    from worlds.usd_store import load_world

    for name in ("a.usda", "b.usda"):
        world = load_world(tmp_path / name)
        wood = next(t for t in world.textures if t.name == "wood")
        assert wood.path != "textures/wood.png"
        assert cv2.imread(str(tmp_path / wood.path)) is not None  # the template's, beside it


def _replaced(world: Path, *pairs: tuple[str, str]) -> Path:
    for layer in (world, rooms_layer_path(world)):
        text = layer.read_text()
        for old, new in pairs:
            text = text.replace(old, new)
        layer.write_text(text)
    return world


def test_indices_past_their_tables_draw_as_none_instead_of_crashing(tmp_path):
    """One past the texture list (the validator's texture-unknown warning) segfaulted the
    renderer, whose kernels index without bounds checks."""
    dangling = ("cuvr:floor_tex = 1", "cuvr:floor_tex = 2"), (
        "cuvr:walls:front_middle = [0,", "cuvr:walls:front_middle = [99,"), (
        "cuvr:walls:source = [-1,", "cuvr:walls:source = [99,")  # fmt: skip
    none = [(old, new.replace("99", "-1").replace("= 2", "= -1")) for old, new in dangling]
    views = {}
    for name, pairs in (("dangling", dangling), ("none", none)):
        world = tmp_path / name / "w.usda"
        assert run("cuvr-world", "new", world).returncode == 0
        _replaced(world, *pairs)
        result = run(
            "cuvr-world", "render", world, "--at", "4,4,45", "-o", tmp_path / f"{name}.png"
        )
        assert result.returncode == 0, result.stderr
        views[name] = cv2.imread(str(tmp_path / f"{name}.png"))
    assert (
        "texture-unknown" in run("cuvr-world", "validate", tmp_path / "dangling" / "w.usda").stdout
    )
    np.testing.assert_array_equal(views["dangling"], views["none"])


def test_a_cylinder_of_two_billion_facets_is_refused_before_it_is_drawn(tmp_path):
    """A 3.8 KB world made `map` allocate a point per facet until the kernel killed it."""
    world = damaged_world(tmp_path, "cuvr:things:kind = [1]", "cuvr:things:kind = [3]")
    _replaced(world, ("cuvr:things:facets = [0]", "cuvr:things:facets = [2000000000]"),
              ("cuvr:things:radius = [0]", "cuvr:things:radius = [1]"))  # fmt: skip
    for command, *args in (("map", tmp_path / "m.png"),
                           ("render", "--at", "4,4,0", "-o", tmp_path / "r.png")):  # fmt: skip
        result = run("cuvr-world", command, world, *args)
        assert_one_line(result, f"cuvr-world {command}: ", "cylinder 0 has 2000000000 facets")


def test_new_refuses_to_replace_another_worlds_file_with_its_rooms_layer(tmp_path):
    first = tmp_path / "k.rooms.usda"  # a world whose own name ends in .rooms
    assert run("cuvr-world", "new", first, "-t", "museum").returncode == 0
    before = first.read_bytes()
    result = run("cuvr-world", "new", tmp_path / "k.usda")
    assert_one_line(result, "cuvr-world new: ", "k.rooms.usda: already exists", "--force")
    assert first.read_bytes() == before and not (tmp_path / "k.usda").exists()


@pytest.mark.parametrize("name", ["new\nline.usda", "back\\slash.usda", "tab\there.usdc"])
def test_a_world_name_usd_cannot_write_is_refused_up_front(tmp_path, name):
    """A newline was a USD traceback; a backslash wrote a world that could not find its own
    rooms layer (USD reads it as a folder separator)."""
    result = run("cuvr-world", "new", tmp_path / name)
    assert_one_line(result, "cuvr-world new: ", "a backslash or a control character")
    assert list(tmp_path.iterdir()) == []


def test_info_json_of_a_damaged_world_is_strict_json(tmp_path):
    """A NaN vertex made info --json print a bare NaN, which is no JSON at all."""
    world = damaged_world(tmp_path, "cuvr:vertices:x = [0,", "cuvr:vertices:x = [nan,")
    result = run("cuvr-world", "info", world, "--json")
    assert result.returncode == 0, result.stderr

    def refuse(constant: str) -> None:
        raise AssertionError(f"{constant} in the JSON")

    summary = json.loads(result.stdout, parse_constant=refuse)
    assert summary["bounding_box"][0] is None and summary["bounding_box"][1] == 0


def test_export_refuses_a_wall_of_zero_length_in_one_line(tmp_path):
    # Vertex 1 moved onto vertex 0: the room is a triangle, its wall 3 a point.
    world = damaged_world(tmp_path, "cuvr:vertices:y = [0, 8,", "cuvr:vertices:y = [0, 0,")
    result = run("cuvr-world", "export", world, "-o", tmp_path / "e.glb")
    assert_one_line(result, "cuvr-world export: ", "w.usda: is damaged", "wall 3", "zero length")
    assert not (tmp_path / "e.glb").exists() and leftovers(tmp_path) == []


def world_without_rooms(folder: Path) -> Path:
    """A fresh world with its rooms (and so its walls, vertices and things) taken out."""
    from worlds.usd_store import load_world, save_world

    target = folder / "w.usda"
    assert run("cuvr-world", "new", target).returncode == 0
    world = load_world(target)
    tables = {name: getattr(world, name)[:0] for name in ("vertices", "walls", "rooms", "things")}
    save_world(world.with_changes(**tables, room_names=()), target)
    return target


@pytest.mark.parametrize("suffix", [".glb", ".3mf", ".obj", ".stl"])
def test_export_refuses_a_world_without_rooms_in_one_line(tmp_path, suffix):
    result = run(
        "cuvr-world", "export", world_without_rooms(tmp_path), "-o", tmp_path / f"e{suffix}"
    )
    assert_one_line(result, "cuvr-world export: ", "w.usda: has nothing to export", "add rooms")
    assert not (tmp_path / f"e{suffix}").exists() and leftovers(tmp_path) == []


def test_export_writes_obj_images_only_in_a_folder_of_its_own(tmp_path):
    """A texture's name is anyone's text (a hand edit, a WAD's lump): it must not choose where
    the export writes, nor replace a photo of the same name beside the OBJ."""
    world = tmp_path / "w" / "office.usda"
    world.parent.mkdir()
    shutil.copytree(OFFICE.parents[1] / "textures", tmp_path / "textures")
    shutil.copy(rooms_layer_path(OFFICE), rooms_layer_path(world))
    hostile = f'["{tmp_path / "victim"}", "../../XX", "carpet"]'
    world.write_text(OFFICE.read_text().replace('["plaster", "wood", "carpet"]', hostile))
    out = world.parent / "out"
    out.mkdir()
    theirs = {tmp_path / "victim.png": b"precious", tmp_path / "XX.png": b"mine",
              out / "carpet.png": b"a photo"}  # fmt: skip
    for path, data in theirs.items():
        path.write_bytes(data)
    before = set(tmp_path.rglob("*"))
    result = run("cuvr-world", "export", world, "-o", out / "o.obj")
    assert result.returncode == 0, result.stderr
    assert {path: path.read_bytes() for path in theirs} == theirs
    written = {p.relative_to(tmp_path).as_posix() for p in set(tmp_path.rglob("*")) - before}
    safe = re.compile(r"w/out/o\.textures/[A-Za-z0-9_-]+\.png")
    images = {name for name in written if safe.fullmatch(name)}
    assert written == {"w/out/o.obj", "w/out/o.mtl", "w/out/o.textures", *images}
    loaded = trimesh.load(out / "o.obj", force="scene")  # through the .mtl's references
    sizes = sorted(g.visual.material.image.size for g in loaded.geometry.values())
    expected = []
    for name in ("plaster", "wood", "carpet"):
        with Image.open(tmp_path / "textures" / f"{name}.png") as image:
            expected.append(image.size)
    assert len(images) == 3 and sizes == sorted(expected)


def test_a_file_where_a_folder_goes_is_named_with_what_to_do(tmp_path):
    (tmp_path / "textures").write_text("not a folder")  # where new copies the template's
    result = run("cuvr-world", "new", tmp_path / "w.usda", "-t", "office")
    assert_one_line(result, "cuvr-world new: ", "textures: is a file, but a folder is needed")


@pytest.fixture
def small_disk(tmp_path):
    """A 64 KiB file system of this test's own (tmpfs: mounting needs root, as CI runs)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(disk)],
                      capture_output=True).returncode != 0:  # fmt: skip
        pytest.skip("cannot mount a tmpfs here (not root)")
    yield disk
    subprocess.run(["umount", str(disk)], check=True)


def test_a_full_disk_names_the_output(small_disk):
    """A full disk's OSError names no file: the line said only 'No space left on device'."""
    result = run("cuvr-world", "import-doom", FREEDOOM2, "MAP01", "-o", small_disk / "w.usda")
    assert_one_line(result, f"cuvr-world import-doom: {small_disk}", "No space left on device")
    assert not (small_disk / "w.usda").exists()
