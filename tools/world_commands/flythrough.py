"""`cuvr-world flythrough WORLD --path path.json -o walk.mp4 [--force]`: a walk through a world
as video. An existing video is replaced only with --force.

path.json holds keyframes, each [x, y, yaw_degrees, seconds] with increasing seconds:

    {"fps": 30, "keyframes": [[2, 4, 0, 0], [10, 4, 0, 4], [10, 4, 90, 6]]}

Position and yaw (the short way round) are interpolated linearly between keyframes.
`--interlace` draws alternate rows while the camera moves, as the paper's engine did.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from client.render.renderer import Camera, Renderer
from client.render.sprites import Sprite
from tools.progress import progress_bar
from tools.world_cli import EXIT_OK, add_force_option
from tools.world_commands.render import (
    add_view_options,
    load_compiled,
    parse_size,
    placed_camera,
    world_exhibits,
)
from worlds.compiled import CompiledWorld
from worlds.errors import WorldError
from worlds.staged import (
    MAX_VIDEO_SIDE,
    check_new_target,
    check_video_target,
    opencv_quiet,
    staged,
)

DEFAULT_FPS = 30.0
MAX_FRAMES = 1_000_000  # over nine hours at 30 fps: longer paths are mistakes


@dataclass(frozen=True)
class FlightPath:
    fps: float
    keyframes: np.ndarray  # (n, 4): x, y, yaw (deg), seconds

    def poses(self) -> np.ndarray:
        """(frames, 3): x, y, yaw (deg) at every frame time."""
        x, y, yaw, seconds = self.keyframes.T
        times = np.arange(seconds[0], seconds[-1] + 1e-9, 1.0 / self.fps)
        # Unwrap yaw so that interpolation turns the short way.
        turns = np.degrees(np.unwrap(np.radians(yaw)))
        return np.column_stack([np.interp(times, seconds, v) for v in (x, y, turns)])


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "flythrough",
        help="render a walk along keyframes to a video file",
        description="Render a camera path through a world to video (OpenCV VideoWriter).",
    )
    parser.add_argument("world", type=Path, help="world file (.usda or .usdc)")
    parser.add_argument("--path", type=Path, required=True, help="keyframes (JSON)")
    add_view_options(parser)
    parser.add_argument("--interlace", action="store_true", help="alternate rows while moving")
    parser.add_argument("-o", "--output", type=Path, required=True, help="video file (.mp4)")
    add_force_option(parser)
    parser.set_defaults(run=run)


def read_path(path: Path) -> FlightPath:
    hint = 'write {"fps": 30, "keyframes": [[x, y, yaw_deg, seconds], ...]}'
    try:
        document = json.loads(path.read_text())
        fps = float(document.get("fps", DEFAULT_FPS))
        keyframes = np.array(document["keyframes"], dtype=float)
    # RecursionError: arrays nested thousands deep, which no path is.
    except (ValueError, KeyError, TypeError, AttributeError, RecursionError) as error:
        raise WorldError(str(path), f"is not a flight path ({error})", hint) from None
    if keyframes.ndim != 2 or keyframes.shape[1] != 4 or len(keyframes) < 2:
        raise WorldError(str(path), "needs at least two [x, y, yaw, seconds] keyframes", hint)
    if not np.all(np.isfinite(keyframes)) or np.any(np.diff(keyframes[:, 3]) <= 0):
        raise WorldError(str(path), "keyframe times must be finite and increasing", hint)
    if not 1 <= fps <= 240:
        raise WorldError(str(path), f"fps {fps:g} is out of range", "use 1..240")
    frames = (keyframes[-1, 3] - keyframes[0, 3]) * fps
    if frames > MAX_FRAMES:
        raise WorldError(str(path), f"would be {frames:.3g} frames long",
                         f"keep a path under {MAX_FRAMES:,} frames")  # fmt: skip
    return FlightPath(fps, keyframes)


def run(args: argparse.Namespace) -> int:
    width, height = parse_size(args.size)
    if min(width, height) < 2 or max(width, height) > MAX_VIDEO_SIDE:
        raise WorldError(f"--size {args.size}", "is out of range for MPEG-4 video",
                         f"use 2..{MAX_VIDEO_SIDE} pixels a side")  # fmt: skip
    check_video_target(args.output)
    check_new_target(args.output, args.force)
    flight = read_path(args.path)
    compiled = load_compiled(args.world)
    exhibits = world_exhibits(compiled)
    cameras = [placed_camera(compiled, x, y, yaw, args) for x, y, yaw in flight.poses()]
    # FFmpeg logs a broken file in lines of its own before ours; OpenCV reads this setting
    # when it first opens a video in the process, so it is set before the writer opens.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
    with staged(args.output) as (partial,), opencv_quiet():
        _write_video(partial, args, compiled, exhibits, cameras, flight.fps)
        _check_frames(partial, args.output, len(cameras))
    seconds = len(cameras) / flight.fps
    print(f"{args.output}: {len(cameras)} frames, {seconds:.1f} s at {flight.fps:g} fps, "
          f"{width}x{height}")  # fmt: skip
    return EXIT_OK


def _check_frames(video: Path, output: Path, expected: int) -> None:
    """The finished file decoded and its frames counted: VideoWriter.write reports nothing,
    so a full disk leaves a short file, or one without the index that makes it play."""
    capture = cv2.VideoCapture(str(video), cv2.CAP_FFMPEG)
    frames = 0
    while capture.grab():
        frames += 1
    capture.release()
    if frames != expected:
        raise WorldError(str(output), f"could not be written whole: {frames} of {expected} "
                         "frames read back", "is the disk full? nothing was replaced")  # fmt: skip


def _write_video(
    path: Path,
    args: argparse.Namespace,
    compiled: CompiledWorld,
    exhibits: list[Sprite],
    cameras: list[Camera],
    fps: float,
) -> None:
    width, height = parse_size(args.size)
    fourcc = cv2.VideoWriter_fourcc(*"mp4v")
    # FFmpeg alone, the backend that reads it back: the others write other things by name.
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, fourcc, fps, (width, height))
    if not writer.isOpened():
        raise WorldError(str(args.output), "cannot be opened for video by OpenCV's FFmpeg",
                         "try another name, e.g. walk.mp4")  # fmt: skip
    renderer = Renderer(width, height)
    frame = np.zeros((height, width, 3), np.uint8)
    bgr = np.zeros_like(frame)
    try:
        with progress_bar() as progress:
            task = progress.add_task(f"rendering {args.output.name}", total=len(cameras))
            for i, camera in enumerate(cameras):
                moving = i > 0 and cameras[i - 1] != camera
                phase = i % 2 if args.interlace and moving else -1
                renderer.render(compiled, camera, exhibits, out=frame, painter=args.painter,
                                interlace_phase=phase)  # fmt: skip
                cv2.cvtColor(frame, cv2.COLOR_RGB2BGR, dst=bgr)
                writer.write(bgr)
                progress.advance(task)
    finally:
        writer.release()
