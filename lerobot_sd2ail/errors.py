"""The plugin's errors, and the hook that shows them as one line in lerobot-train and lerobot-eval.

Every error the plugin raises on purpose is an `SD2AILError` with a one-line message naming the problem:
`InputError` (a bad option, config, dataset or checkpoint; `lerobot-sd2ail` exits 2) or `HubError` (a Hub transfer
that failed; exits 1).

lerobot parses its command line with draccus, which wraps any error raised while a config is built (the policy's
or env's `__post_init__`) in its own chained `DecodingError`s; Python then prints the chain with draccus's
"Couldn't instantiate class ..." last. `install_cli_error_hook` (called when LeRobot's plugin loader imports the
plugin) replaces that printout, for an uncaught exception whose chain holds an `SD2AILError`, by the plugin's own
message alone: `error: <message>` on stderr. Every other exception is printed as before.
"""

from __future__ import annotations

import sys
from pathlib import Path
from types import TracebackType

HOOKED_LEROBOT = "0.4.4"  # the lerobot release whose CLI entry points are known to leave errors to sys.excepthook


class SD2AILError(Exception):
    """An error the plugin raises on purpose; its message is one line. `exit_code`: `lerobot-sd2ail`'s exit status."""

    exit_code = 1


class InputError(SD2AILError, ValueError):
    """A bad input (option, config, dataset, checkpoint) the plugin names in a one-line message."""

    exit_code = 2


class ConfigError(InputError):
    """A config value outside its range, or config values that contradict each other or the dataset/env."""


class CheckpointError(InputError):
    """A checkpoint or training state that cannot be read, or does not fit the config, run or env it is used with."""


class HubError(SD2AILError, RuntimeError):
    """A Hub transfer that failed; the message is one line and says what is left locally."""


def plugin_error_in_chain(error: BaseException | None) -> SD2AILError | None:
    """The first `SD2AILError` in the cause/context chain of `error` (draccus chains its wrappers with `from`)."""
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, SD2AILError):
            return error
        seen.add(id(error))
        error = error.__cause__ or (None if error.__suppress_context__ else error.__context__)
    return None


def _hook(previous):
    def hook(kind: type[BaseException], error: BaseException, tb: TracebackType | None) -> None:
        found = plugin_error_in_chain(error)
        if found is None:
            previous(kind, error, tb)
            return
        print(f"error: {found}", file=sys.stderr, flush=True)

    hook.sd2ail = True
    return hook


def install_cli_error_hook() -> None:
    """Show the plugin's errors as one line when they end a lerobot-train / lerobot-eval run (idempotent).

    Installed only in LeRobot's command-line tools (a program named lerobot-* or lerobot_*: a user's own script that
    loads the plugin keeps Python's tracebacks) and for the lerobot release it was checked against (`HOOKED_LEROBOT`);
    the exit status stays Python's for an uncaught exception, 1.
    """
    import lerobot

    if not Path(sys.argv[0] if sys.argv else "").name.startswith(("lerobot-", "lerobot_")):
        return
    if getattr(lerobot, "__version__", None) != HOOKED_LEROBOT or getattr(sys.excepthook, "sd2ail", False):
        return
    sys.excepthook = _hook(sys.excepthook)
