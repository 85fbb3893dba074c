"""`cuvr-client`: walk a world, see and hear the others, chat, hop rooms.

    cuvr-client --server http://127.0.0.1:8700 --world museum --name ada --camera 0
    cuvr-client --server URL --world ID --name bot --synthetic 3 --say "hello" \\
        --headless --script walk.json --duration 60 --record out.mp4 --audio-out out.wav \\
        --events out.jsonl
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import os
import signal
import sys
import time
import unicodedata
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from client.audio.devices import AudioDeviceError, open_input, open_output, read_wav
from client.headless import (
    ContactSheet,
    Recorder,
    ScriptError,
    load_script,
    run_headless,
    scene_server_line,
    whereabouts,
)
from client.net.groups import Reach
from client.net.scene import SceneError
from client.outgoing import LocalVideo, MicVoice, WavVoice, spoken
from client.session import Session, SessionConfig
from client.video.capture import OpenCVSource, SyntheticScene, SyntheticSource, VideoSourceError
from client.video.segmentation import PRESETS, SegmentationError, Segmenter
from client.warmup import warm_up
from protocol.errors import ProtocolError
from protocol.scene import check_world_id
from tools.arguments import joined_dash_values
from tools.interrupts import interrupts_unwrapped
from worlds.errors import WorldError
from worlds.staged import (
    MAX_VIDEO_SIDE,
    check_image_target,
    check_video_target,
    check_writable_target,
)

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
MAX_NAME_BYTES = 128


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cuvr-client",
        description="Join a cuvr world: walk, see, hear, chat, hop rooms.",
        epilog="In the window: arrows or W/S walk and A/D turn (or hold the on-screen arrows), "
        "Q/E step sideways, Enter types a chat line, F3 shows frame rate and network, "
        "Esc quits. The window resizes.",
    )
    parser.add_argument("--server", required=True, help="scene server URL, http://HOST:PORT")
    parser.add_argument("--world", required=True, help="world id on that server")
    parser.add_argument("--name", required=True, help="your display name (RTCP SDES NAME)")
    video = parser.add_mutually_exclusive_group()
    video.add_argument("--camera", type=int, metavar="N", help="camera index")
    video.add_argument("--video", type=Path, metavar="FILE", help="video file, looped")
    video.add_argument("--synthetic", type=int, metavar="SEED", help="synthetic figure (bots)")
    video.add_argument("--no-video", action="store_true", help="send no video (a lurker)")
    audio = parser.add_mutually_exclusive_group()
    audio.add_argument("--mic", metavar="DEV", help="microphone device (index or name)")
    audio.add_argument("--wav", type=Path, metavar="FILE", help="speak this WAV, looped")
    audio.add_argument("--say", metavar="TEXT", help="speak this text (espeak-ng), looped")
    audio.add_argument("--no-audio", action="store_true", help="send no audio")
    parser.add_argument(
        "--segment",
        action="store_true",
        help="capture the background at start and send segmented video",
    )
    parser.add_argument(
        "--segmentation",
        choices=sorted(PRESETS),
        default="tuned",
        help="segmentation settings: the paper's algorithm, or those a held-out benchmark chose"
        " (UV colour distance, 30 captured views, per-pixel noise thresholds, drift; default)",
    )
    parser.add_argument("--speaker", metavar="DEV", help="speaker device (windowed mode)")
    parser.add_argument("--headless", action="store_true", help="no window")
    parser.add_argument("--script", type=Path, help="walk script (JSON) for headless runs")
    parser.add_argument(
        "--duration",
        type=float,
        default=0.0,
        help="seconds to run headless (0: until the script ends; with no script, until stopped)",
    )
    parser.add_argument("--record", type=Path, help="record the 3D view to this MP4")
    parser.add_argument("--audio-out", type=Path, help="write the spatial mix to this WAV")
    parser.add_argument("--events", type=Path, help="write events (JSON lines) here")
    parser.add_argument("--contact-sheet", type=Path, help="PNG of views with people, and map")
    parser.add_argument("--spawn", type=int, default=0, help="which spawn point to start at")
    parser.add_argument("--radius", type=float, default=12.0, help="visibility radius (m)")
    parser.add_argument(
        "--budget",
        type=int,
        default=32,
        metavar="N",
        help="decode the video of at most N participants in range (best ranked)",
    )
    parser.add_argument("--size", default="640x480", help="3D view size WxH")
    parser.add_argument(
        "--reverb", action="store_true", help="room reverb on what you hear (size, absorption)"
    )
    parser.add_argument("--mcast-if", default="127.0.0.1", help="multicast interface address")
    return parser  # fmt: skip


def _video(args: argparse.Namespace) -> LocalVideo | None:
    if args.no_video:
        return None
    segmenter = Segmenter(PRESETS[args.segmentation])
    if args.synthetic is not None:
        scene = SyntheticScene(seed=args.synthetic, noise_sigma=2.0)
        video = LocalVideo(SyntheticSource(scene), segmenter)
        if args.segment:
            video.capture_background(scene.clean_frame(-1))
        return video
    if args.video is not None:
        video = LocalVideo(OpenCVSource(args.video, loop=True), segmenter)
    elif args.camera is not None:
        video = LocalVideo(OpenCVSource(args.camera), segmenter)
    else:
        try:
            video = LocalVideo(OpenCVSource(0), segmenter)
        except VideoSourceError as error:
            _warn(f"{error}; joining without video (a lurker)")
            return None
    if args.segment:
        video.capture_background()
    return video


def _voice(args: argparse.Namespace):
    if args.no_audio:
        return None
    if args.wav is not None:
        return WavVoice(read_wav(args.wav))
    if args.say is not None:
        return WavVoice(spoken(args.say))
    if args.mic is not None:
        return MicVoice(open_input(int(args.mic) if args.mic.isdigit() else args.mic))
    try:
        return MicVoice(open_input(None))
    except AudioDeviceError as error:
        _warn(f"{error}; joining without a microphone")
        return None


def _warn(text: str) -> None:
    """The default camera or microphone is missing: say so once and carry on without it."""
    print(f"cuvr-client: {text}", file=sys.stderr)


def _is_http_url(text: str) -> bool:
    """http://HOST:PORT and no more: the client appends its paths (/worlds/ID) to it, so a
    pasted manifest URL's path or a query would make every request miss."""
    try:
        parts = urlsplit(text)  # an unclosed "[" of an IPv6 host is refused here
        parts.port  # noqa: B018 -- urlsplit checks the port's range only when asked
    except ValueError:
        return False
    bare = parts.path in ("", "/") and not parts.query and not parts.fragment
    return parts.scheme in ("http", "https") and bool(parts.hostname) and bare


def _check_outputs(args: argparse.Namespace) -> None:
    """Every output's place, and the video's and sheet's names, checked before joining."""
    checks = (
        (args.record, check_video_target),
        (args.audio_out, check_writable_target),
        (args.events, check_writable_target),
        (args.contact_sheet, check_image_target),
    )
    for output, check in checks:
        if output is not None:
            check(output)
            output.parent.mkdir(parents=True, exist_ok=True)


def _check_name(name: str) -> None:
    """A name every participant is sent (RTCP SDES NAME, and CNAME as name@host) and shown."""
    shown = f"--name {name!r}"
    if not name:
        raise ValueError("--name is empty; give the name others will see you by")
    if any(unicodedata.category(c) == "Cc" for c in name):
        raise ValueError(f"{shown} has a control character (a newline, an escape); remove it")
    try:
        size = len(name.encode())
    except UnicodeEncodeError:  # a byte of the command line that is no UTF-8
        raise ValueError(f"{shown} is not UTF-8 text; type it again") from None
    # An SDES item holds 255 bytes, and the CNAME adds "@" and a host name of up to 64.
    if size > MAX_NAME_BYTES:
        raise ValueError(f"{shown[:40]}... is over {MAX_NAME_BYTES} bytes; shorten it")


def _config(args: argparse.Namespace) -> SessionConfig:
    if not _is_http_url(args.server):
        raise ValueError(f"--server {args.server!r} is not a scene server URL "
                         "(write http://HOST:PORT, e.g. http://127.0.0.1:8700)")  # fmt: skip
    _check_name(args.name)
    try:
        check_world_id(args.world, "--world")  # a path (a/../b) fetched some other manifest
    except ProtocolError as error:
        raise ValueError(f"{error}; see {args.server.rstrip('/')}/worlds for the ids") from None
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise ValueError(f"--size {args.size!r} is not WIDTHxHEIGHT") from None
    if not (1 <= width <= 8192 and 1 <= height <= 8192):
        raise ValueError(f"--size {args.size!r} is out of range (use 1..8192 per side)")
    recordable = 2 <= width <= MAX_VIDEO_SIDE and 2 <= height <= MAX_VIDEO_SIDE
    if args.record is not None and not recordable:
        raise ValueError(f"--size {args.size!r} is out of range for MPEG-4 video "
                         f"(use 2..{MAX_VIDEO_SIDE} per side with --record)")  # fmt: skip
    if args.budget < 0 or not 0 < args.radius < math.inf:
        raise ValueError("--budget must be 0 or more and --radius positive")
    if not 0 <= args.duration < math.inf:
        raise ValueError(f"--duration {args.duration:g} is not a number of seconds (0 or more)")
    try:
        ipaddress.IPv4Address(args.mcast_if)
    except ValueError:
        raise ValueError(f"--mcast-if {args.mcast_if!r} is not an IPv4 address "
                         "(give this machine's, e.g. 127.0.0.1)") from None  # fmt: skip
    _check_outputs(args)
    return SessionConfig(args.server, args.world, args.name, width, height,
                         Reach(args.radius, args.radius * 4 / 3), args.budget,
                         interface=args.mcast_if, spawn=args.spawn,
                         reverb=args.reverb)  # fmt: skip


def _run_headless(args: argparse.Namespace, session: Session) -> None:
    script = load_script(args.script) if args.script else None
    recorder = Recorder(session, args.record, args.audio_out, args.events)
    session.audio_sink = recorder.audio_block
    sheet = ContactSheet() if args.contact_sheet else None
    try:
        session.connect(time.monotonic)
        run_headless(session, script, args.duration, recorder, sheet)
        here = session.compiled.world.room_names[session.room] if session.room >= 0 else "?"
        print(f"{session.config.name} (you): {here} at ({session.x:.1f}, {session.y:.1f})")
        for line in whereabouts(session, time.monotonic()):
            print(line)
        if (line := scene_server_line(session)) is not None:
            print(line)
    finally:
        if sheet is not None and session.compiled is not None:
            map_image = np.zeros((session.config.height, session.config.width, 3), np.uint8)
            session.draw_map(map_image, time.monotonic())
            sheet.write(args.contact_sheet, map_image)
        session.close(time.monotonic())
        recorder.close(session)


def _require_display() -> None:
    """SDL falls back to an invisible offscreen window when it finds no display; a window
    nobody can see, walk or quit is a hang, so say so unless that driver was asked for."""
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame

    pygame.display.init()
    if pygame.display.get_driver() == "offscreen" and "SDL_VIDEODRIVER" not in os.environ:
        raise ValueError("no display to open the window on (DISPLAY is not set); "
                         "run with --headless, or from a desktop session")  # fmt: skip


def _run_window(args: argparse.Namespace, session: Session) -> None:
    from client.ui.window import run_window

    _require_display()
    speaker = None
    if os.environ.get("SDL_AUDIODRIVER") != "dummy":
        try:
            speaker = open_output(args.speaker)
        except AudioDeviceError as error:
            _warn(f"{error}; joining without sound")
    if speaker is not None:
        session.audio_sink = lambda block: speaker.write(block.astype("float32"))
    try:
        session.connect(time.monotonic)
        run_window(session)
    finally:
        session.close(time.monotonic())


def _warm_up() -> None:
    """Kernels ready before joining, so no clock (a tour, a script) runs while they compile."""
    done = warm_up()
    if done.compiled:
        _warn(f"compiled {done.compiled} renderer and mixer kernels in {done.seconds:.0f} s "
              "(a first run; later runs load them from numba's cache)")  # fmt: skip


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt  # SIGTERM ends the run as Ctrl-C does: recordings are closed


def _session(args: argparse.Namespace) -> Session:
    config, video, voice = _config(args), _video(args), _voice(args)
    try:
        return Session(config, video, voice)
    except OSError as error:  # its one socket so far: the sender bound to --mcast-if
        raise ValueError(f"--mcast-if {args.mcast_if!r} cannot send multicast from it "
                         f"({error.strerror}); give an address of this machine, "
                         "e.g. 127.0.0.1") from None  # fmt: skip


def _run(args: argparse.Namespace) -> None:
    session = _session(args)
    _warm_up()
    if args.headless:
        _run_headless(args, session)
    else:
        _run_window(args, session)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(joined_dash_values(parser, sys.argv[1:] if argv is None else argv))
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        with interrupts_unwrapped():
            _run(args)
    except KeyboardInterrupt:
        return EXIT_OK
    except (ScriptError, ValueError, WorldError) as error:
        print(f"cuvr-client: {error}", file=sys.stderr)
        return EXIT_USAGE
    except (SceneError, VideoSourceError, AudioDeviceError, SegmentationError, RuntimeError,
            OSError) as error:  # fmt: skip
        print(f"cuvr-client: {error}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
