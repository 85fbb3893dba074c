"""Write files under temporary names and put them in place only once they are whole.

A world is two files and a video grows frame by frame: written in place, a Ctrl-C or a full
disk halfway leaves a file that looks like output but is not, and has already destroyed the one
it replaced. Here the writer fills hidden files beside the targets (same folder, so the rename
is atomic; same suffix, so USD, OpenCV and trimesh still pick the format from the name), and
they are renamed over the targets only when the block ends without an exception. Files that
name each other are renamed one after another, so until the last is in place the earlier
ones' old versions stay beside them (`previous_path`): a failed rename puts them back, and a
crash between the renames loses neither version.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np

from worlds.errors import WorldError

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv", ".avi")
MAX_VIDEO_SIDE = 8191  # pixels: MPEG-4 part 2 gives width and height 13 bits


def check_writable_target(target: Path) -> None:
    """Refuse, before any work, a target that is a folder or whose folder cannot be made.

    Nothing is created here: a command refused later for another reason leaves no folder.
    """
    if target.is_dir():
        raise WorldError(str(target), "is a folder", "give a file name inside it")
    folder = target.absolute().parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise WorldError(str(folder), "is a file, not a folder", "choose another path")
    if not os.access(folder, os.W_OK):
        raise WorldError(str(folder), "is not writable", "choose a folder you can write to")


def check_new_target(target: Path, force: bool) -> None:
    """Refuse a `target` that exists, unless `force`: someone may have edited it by hand, or
    it may not be ours at all."""
    if target.exists() and not force:
        raise WorldError(str(target), "already exists", "pass --force to overwrite it")


def check_image_target(target: Path) -> None:
    """`check_writable_target`, and the name must be one OpenCV can encode (.png, .jpg ...)."""
    if not cv2.haveImageWriter(str(target)):
        raise WorldError(str(target), "is not an image name OpenCV can write", "name it .png")
    check_writable_target(target)


def check_video_target(target: Path) -> None:
    """`check_writable_target`, and only containers that take MPEG-4 video: given an image
    name (.png), FFmpeg wrote a raw stream under it, or OpenCV's fallback a numbered image a
    frame beside it."""
    if target.suffix.lower() not in VIDEO_SUFFIXES:
        raise WorldError(str(target), "is not a video file name",
                         f"name it {', '.join(VIDEO_SUFFIXES)}")  # fmt: skip
    check_writable_target(target)


@contextmanager
def opencv_quiet() -> Iterator[None]:
    """OpenCV's log silenced where the caller checks what OpenCV did and says what failed in
    one line of its own: OpenCV's lines would come first and name our hidden temporary files."""
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(level)


def encoded_image(image: np.ndarray, target: Path) -> bytes:
    """`image` in the format `target`'s name asks for, encoded in memory: a format that cannot
    hold it (colour as .pbm) is refused before any file is written or replaced."""
    with opencv_quiet():
        encoded, data = cv2.imencode(target.suffix, image)
    if not encoded:
        raise WorldError(str(target), f"OpenCV cannot write this image as {target.suffix}",
                         "name it .png")  # fmt: skip
    return data.tobytes()


@contextmanager
def staged(*targets: Path) -> Iterator[tuple[Path, ...]]:
    """Temporary paths for `targets`; on success they replace the targets, else vanish."""
    for target in targets:
        check_writable_target(target)
        target.parent.mkdir(parents=True, exist_ok=True)
    temps = tuple(t.with_name(f".{t.name}.{os.getpid()}.partial{t.suffix}") for t in targets)
    try:
        yield temps
        _replace_in_order(temps, targets)
    finally:
        for temp in temps:
            temp.unlink(missing_ok=True)


@contextmanager
def staged_together(*targets: Path) -> Iterator[tuple[Path, ...]]:
    """`staged` for files that name each other (a world's root names its rooms layer), so
    they must be written, and read back, under their own names: in a hidden folder beside
    the targets (which share one folder), moved over them in order only when the block ends
    without an exception."""
    for target in targets:
        check_writable_target(target)
    partial = targets[-1].with_name(f".{targets[-1].name}.{os.getpid()}.partial")
    partial.mkdir(parents=True, exist_ok=True)
    try:
        temps = tuple(partial / t.name for t in targets)
        yield temps
        _replace_in_order(temps, targets)
    finally:
        shutil.rmtree(partial, ignore_errors=True)


def previous_path(target: Path) -> Path:
    """Where a multi-file write keeps `target`'s old version until the whole set is in place."""
    return target.with_name(f".{target.name}.previous")


def _replace_in_order(temps: tuple[Path, ...], targets: tuple[Path, ...]) -> None:
    """Each temp renamed over its target in order, the earlier targets' old files kept (hard
    links, so nothing is copied) until the last rename is done. A rename that fails (or an
    interrupt between two) puts the replaced targets' old files back, so the set stays the
    old one. Only a crash leaves kept files; one left by a crash stays as it is: it is the
    one that belongs with the files not yet replaced then."""
    kept = [previous_path(target) for target in targets[:-1]]
    new = [not target.exists() for target in targets[:-1]]
    for target, previous in zip(targets[:-1], kept, strict=True):
        if target.is_file() and not previous.exists():
            with contextlib.suppress(OSError):  # a file system without hard links: no copy
                os.link(target, previous)
    done = 0
    try:
        for temp, target in zip(temps, targets, strict=True):
            os.replace(temp, target)
            done += 1
    except BaseException:
        if done < len(targets):  # the set is not yet the new one: make it the old one again
            _put_back(targets[:done], new)
        raise
    for previous in kept:
        previous.unlink(missing_ok=True)


def _put_back(replaced: tuple[Path, ...], new: list[bool]) -> None:
    """Each replaced target's kept old file renamed back over it; one that was new removed."""
    for target, was_new in zip(replaced, new, strict=False):  # `new` may name more
        previous = previous_path(target)
        if previous.is_file():
            os.replace(previous, target)
        elif was_new:
            target.unlink(missing_ok=True)


def name_for_content(folder: Path, stem: str, suffix: str, data: bytes) -> Path:
    """`folder/STEM.suffix`, unless a different file holds that name (another world's image,
    say): that one is never replaced; STEM-2, or the first after it that is free or holds
    `data` already, is taken instead. A file holding `data` is shared as it is."""
    path, number = folder / f"{stem}{suffix}", 1
    while path.exists() and not _holds(path, data):
        number += 1
        path = folder / f"{stem}-{number}{suffix}"
    return path


def write_by_content(folder: Path, stem: str, suffix: str, data: bytes) -> Path:
    """`data` at `name_for_content`'s path, renamed into place whole; a file there holding
    `data` already is left untouched, since other worlds may point at it and rewriting it in
    place could leave them a truncated file."""
    path = name_for_content(folder, stem, suffix, data)
    if not path.exists():
        with staged(path) as (partial,):
            partial.write_bytes(data)
    return path


def _holds(path: Path, data: bytes) -> bool:
    return path.is_file() and path.stat().st_size == len(data) and path.read_bytes() == data
