"""The one exception every decoder in `protocol` raises for bytes it cannot accept."""


class ProtocolError(ValueError):
    """Malformed, truncated, oversized or otherwise unacceptable bytes.

    `where` names the format and field, so a dropped-packet counter can say what was wrong.
    """

    def __init__(self, where: str, problem: str) -> None:
        super().__init__(f"{where}: {problem}")
        self.where = where
        self.problem = problem


def check_size(where: str, data: bytes, minimum: int, maximum: int) -> None:
    """Refuse `data` shorter than `minimum` or longer than `maximum` bytes, before parsing it."""
    if len(data) < minimum:
        raise ProtocolError(where, f"{len(data)} bytes, need at least {minimum}")
    if len(data) > maximum:
        raise ProtocolError(where, f"{len(data)} bytes, at most {maximum}")
