"""`cuvr-client`: not built yet; says what it will do."""

import sys

PLAN = (
    "cuvr-client will download a world, "
    "render it, send and receive live video, audio, position and chat, and hop rooms."
)


def main(argv: list[str] | None = None) -> int:
    print(PLAN)
    return 0


if __name__ == "__main__":
    sys.exit(main())
