"""Options from the environment: every option ``--some-option`` of a command may be set as ``MBOA_SOME_OPTION``.

The command line wins: a variable is used only for an option the command line does not give. A flag
(``--no-zenoh``) is set by ``1``, ``true``, ``yes`` or ``on`` and left unset by ``0``, ``false``, ``no``,
``off`` or an empty value; a repeatable option (``--zenoh-listen``) takes a comma-separated list. A value
is checked as its option's would be, and a bad one is named by its variable. docs/configuration.md has the
table.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping, Sequence

PREFIX = "MBOA_"
TRUE, FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off", "")


class BadVariable(ValueError):
    """A variable whose value its option does not accept; the message names the variable."""


def variable(option: str) -> str:
    """``--zenoh-listen`` -> ``MBOA_ZENOH_LISTEN``."""
    return PREFIX + option.lstrip("-").upper().replace("-", "_")


def options(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    """The parser's optional arguments that the environment may set (not --help, not positionals)."""
    return [
        action
        for action in parser._actions  # argparse has no public list of a parser's actions
        if action.option_strings and not isinstance(action, argparse._HelpAction)
    ]


def _long_option(action: argparse.Action) -> str:
    return max(action.option_strings, key=len)


def _given(action: argparse.Action, argv: Sequence[str]) -> bool:
    return any(a == o or a.startswith(o + "=") for a in argv for o in action.option_strings)


def _check(action: argparse.Action, value: str, name: str) -> None:
    try:
        converted = action.type(value) if callable(action.type) else value
    except (argparse.ArgumentTypeError, TypeError, ValueError) as error:
        raise BadVariable(f"{name}: {error}") from None
    if action.choices is not None and converted not in action.choices:
        choices = ", ".join(map(str, action.choices))
        raise BadVariable(f"{name}: must be one of {choices}")


def arguments(
    parser: argparse.ArgumentParser, argv: Sequence[str], environ: Mapping[str, str] | None = None
) -> list[str]:
    """The command-line arguments the environment adds to ``argv`` for ``parser``'s options.

    Raises BadVariable naming the variable when a value is not one its option accepts.
    """
    environ = os.environ if environ is None else environ
    added: list[str] = []
    for action in options(parser):
        option = _long_option(action)
        name = variable(option)
        value = environ.get(name)
        if value is None or _given(action, argv):
            continue
        if action.nargs == 0:  # a flag
            if value.strip().lower() in TRUE:
                added.append(option)
            elif value.strip().lower() not in FALSE:
                raise BadVariable(f"{name}: a flag takes 1/true/yes/on or 0/false/no/off")
            continue
        values = (
            [v.strip() for v in value.split(",")] if isinstance(action, argparse._AppendAction) else [value]
        )
        for each in values:
            if not each:
                continue
            _check(action, each, name)
            added += [option, each]
    return added
