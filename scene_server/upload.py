"""World uploads: a USD file off the network, parsed in a child process.

usd-core is C++, and a hostile crate file can make it allocate wildly, hang or crash, so the
server never parses an upload itself: `python -m scene_server.upload SOURCE STAGED` does, under
memory and CPU limits, and re-saves the world in our own two-layer form, which is all the
server then loads. An upload must be one self-contained layer (the flattened form that
`GET /worlds/{id}/world.usdc` serves): composition arcs to other files, and texture paths that
leave the worlds directory, are refused, so an upload cannot make the server read its files.
"""

from __future__ import annotations

import asyncio
import resource
import sys
from pathlib import Path, PurePosixPath

from pxr import Sdf, Tf

from worlds.errors import WorldError
from worlds.usd_store import load_world, rooms_layer_path, save_world

USDC_MAGIC, USDA_MAGIC = b"PXR-USDC", b"#usda"
CHILD_MEMORY = 4 << 30  # bytes of address space
CHILD_SECONDS = 60
EXIT_REFUSED = 2
PACKAGE_ROOT = Path(__file__).resolve().parents[1]


class UploadError(Exception):
    """An upload that is not a usable world file; the message says why, on one line."""


def upload_suffix(data: bytes) -> str:
    if data.startswith(USDC_MAGIC):
        return ".usdc"
    if data.startswith(USDA_MAGIC):
        return ".usda"
    raise UploadError("the body is not a USD file (.usdc or .usda, one self-contained layer)")


def stage_upload(source: Path, staged: Path) -> None:
    """In the child: check that `source` stands alone, load it, save it as `staged`."""
    try:
        layer = Sdf.Layer.FindOrOpen(str(source))
    except Tf.ErrorException as error:
        reason = str(error).split(" : '", 1)[-1].strip().rstrip("'")  # USD's words, not its C++
        raise UploadError(f"USD cannot parse it: {' '.join(reason.split())}") from None
    if layer is None:
        raise UploadError("USD cannot parse it")
    arcs = sorted(layer.GetCompositionAssetDependencies())
    if arcs:
        raise UploadError(f"it refers to {arcs[0]!r}; upload one flattened, self-contained file")
    # load_world opens the rooms layer beside the root; a flattened file needs none, so an
    # empty one stands in.
    Sdf.Layer.CreateNew(str(rooms_layer_path(source))).Save()
    try:
        world = load_world(source)
    except WorldError as error:
        raise UploadError(error.problem) from None
    for texture in world.textures:
        path = PurePosixPath(texture.path)
        if path.is_absolute() or ".." in path.parts:
            raise UploadError(f"texture {texture.name!r} path {texture.path!r} leaves the folder")
    save_world(world, staged)


def _limit_child() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (CHILD_MEMORY, CHILD_MEMORY))
    resource.setrlimit(resource.RLIMIT_CPU, (CHILD_SECONDS, CHILD_SECONDS))


async def stage_in_child(data: bytes, folder: Path, name: str) -> Path:
    """Write `data` into `folder`, have a child stage it as `name`.usdc; returns that path."""
    source = folder / f"upload{upload_suffix(data)}"
    source.write_bytes(data)
    staged = folder / "staged" / f"{name}.usdc"
    staged.parent.mkdir()
    child = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "scene_server.upload", str(source), str(staged),
        stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.PIPE, cwd=PACKAGE_ROOT,
    )  # fmt: skip
    try:
        _, errors = await asyncio.wait_for(child.communicate(), CHILD_SECONDS)
    except TimeoutError:
        await _ended(child)
        raise UploadError(f"parsing it took over {CHILD_SECONDS} s") from None
    except asyncio.CancelledError:  # the server shuts down: the child must not outlive it
        await asyncio.shield(_ended(child))
        raise
    if child.returncode == EXIT_REFUSED:
        lines = errors.decode(errors="replace").strip().splitlines()
        raise UploadError(lines[-1] if lines else "refused")
    if child.returncode != 0:
        raise UploadError(f"the USD parser failed on it (exit status {child.returncode})")
    return staged


async def _ended(child: asyncio.subprocess.Process) -> None:
    if child.returncode is None:
        child.kill()
    await child.wait()


def main(argv: list[str]) -> int:
    # Limited here, not in a preexec_fn: the server has threads, and fork-then-Python is unsafe.
    _limit_child()
    try:
        stage_upload(Path(argv[0]), Path(argv[1]))
    except UploadError as error:
        print(error, file=sys.stderr)
        return EXIT_REFUSED
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
