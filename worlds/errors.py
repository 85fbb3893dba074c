"""Errors from reading, writing or building worlds, phrased for the person at the keyboard."""


class WorldError(Exception):
    """Something about a world file or its inputs is wrong.

    `where` is the file (and, when known, the element) at fault; `hint` says what to do.
    """

    def __init__(self, where: str, problem: str, hint: str = "") -> None:
        message = f"{where}: {problem}"
        if hint:
            message += f" ({hint})"
        super().__init__(message)
        self.where = where
        self.problem = problem
        self.hint = hint
