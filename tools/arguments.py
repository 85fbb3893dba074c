"""Command-line helpers the cuvr commands share."""

from __future__ import annotations

import argparse
from decimal import Decimal, InvalidOperation

# Decimal exponents past which a number is beyond float's range whichever way it is written
# (1.8e308 at the top, subnormals down to 5e-324): no plain spelling is worth the digits.
FLOAT_EXPONENTS = 324


def joined_dash_values(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """`argv` with a long option's value that starts with "-" joined to it: `--size -5x10`
    becomes `--size=-5x10`, `--at -3,4,90` `--at=-3,4,90` and `--say -hi` `--say=-hi`.
    argparse takes such a value for an unknown option and prints only its usage, where the
    value's own check says what is wrong (or, for a point west of the origin or a chat line,
    nothing is). Our own options, and what follows `--`, are left as they are."""
    known, valued = _option_strings(parser)
    joined: list[str] = []
    for token in argv:
        follows_value_option = joined and joined[-1] in valued and "--" not in joined
        if follows_value_option and token.startswith("-") and token not in known:
            joined[-1] = f"{joined[-1]}={token}"
        else:
            joined.append(token)
    return joined


def plain_negative_numbers(argv: list[str]) -> list[str]:
    """`argv` with each negative number in exponent notation that stands alone, as the values
    of an option taking several do (`--levels -1e-3 2`), written in plain decimals: the same
    number, -0.001. argparse reads only plain ones (-5, -0.001) as numbers and takes the others
    for unknown options, refusing the command line, so no line it took changes meaning. Run
    after `joined_dash_values`, whose joined values keep their own spelling; what follows
    `--` is left as it is."""
    end = argv.index("--") if "--" in argv else len(argv)
    return [*map(_plain_negative, argv[:end]), *argv[end:]]


def _plain_negative(token: str) -> str:
    if not token.startswith("-") or "e" not in token.lower():
        return token
    try:
        number = Decimal(token)
    except InvalidOperation:  # an option, or a value that is no number
        return token
    if not number.is_finite() or abs(number.adjusted()) > FLOAT_EXPONENTS:
        return token
    return format(number, "f")


def _option_strings(parser: argparse.ArgumentParser) -> tuple[set[str], set[str]]:
    """Every option string of `parser` and its subcommands, and the long ones taking one
    value. argparse offers no public walk of a parser's actions."""
    known: set[str] = set()
    valued: set[str] = set()
    for action in parser._actions:
        known.update(action.option_strings)
        if action.nargs is None:  # store and append: exactly one value
            valued.update(s for s in action.option_strings if s.startswith("--"))
        if isinstance(action, argparse._SubParsersAction):
            for subparser in action.choices.values():
                sub_known, sub_valued = _option_strings(subparser)
                known |= sub_known
                valued |= sub_valued
    return known, valued
