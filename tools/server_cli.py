"""`cuvr-scene-server`: not built yet; says what it will do."""

import sys

PLAN = (
    "cuvr-scene-server will store worlds, "
    "map rooms to multicast groups, stream scenes progressively and order edits."
)


def main(argv: list[str] | None = None) -> int:
    print(PLAN)
    return 0


if __name__ == "__main__":
    sys.exit(main())
