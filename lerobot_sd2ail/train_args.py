"""lerobot-train arguments checked before a run is started: parsed as lerobot-train parses its command line."""

from __future__ import annotations

import contextlib
import functools
import inspect
import io
import sys
from collections.abc import Iterator

from lerobot_sd2ail.errors import InputError, plugin_error_in_chain


def check_train_args(args: list[str]) -> None:
    """Parse lerobot-train's `args` with lerobot's own parser (plugin arguments, `.path` arguments, `--config_path`,
    draccus, the plugin's config checks); an InputError naming the first problem (an unknown argument, a value
    outside its range) instead of runs that each fail on it. The run's own checks (output folder, dataset) are left
    to lerobot-train."""
    from lerobot.configs import parser
    from lerobot.configs.train import TrainPipelineConfig

    import lerobot_sd2ail  # noqa: F401  (registers the sd2ail policy and mujoco env types)

    def identity(cfg):  # noqa: ANN001, ANN202
        return cfg

    identity.__annotations__ = {"cfg": TrainPipelineConfig}  # the class itself: lerobot reads it to parse
    parse = parser.wrap()(identity)
    argv, usage = sys.argv, io.StringIO()
    sys.argv = ["lerobot-train", *args]  # lerobot's parser reads the process's arguments
    try:
        with sources_read_once(), contextlib.redirect_stderr(usage), contextlib.redirect_stdout(io.StringIO()):
            parse()
    except SystemExit as e:  # argparse: an unknown or malformed argument, told on stderr after the usage text
        lines = usage.getvalue().strip().splitlines()
        reason = lines[-1].partition("error: ")[2] if lines else f"it would exit with status {e.code} (e.g. --help)"
        raise InputError(f"lerobot-train would refuse the arguments: {reason}") from None
    except Exception as e:  # noqa: BLE001 (draccus wraps every decoding or config error)
        raise InputError(f"lerobot-train would refuse the arguments: {_reason(e)}") from None
    finally:
        sys.argv = argv


def _reason(error: BaseException) -> str:
    """The plugin's own message in draccus's chain of wrappers, else the message of the last DecodingError in the
    chain (the one that names the field)."""
    from draccus.utils import DecodingError

    if (found := plugin_error_in_chain(error)) is not None:
        return str(found)
    named, seen, current = error, {id(error)}, error
    while (current := current.__cause__ or current.__context__) is not None and id(current) not in seen:
        seen.add(id(current))
        named = current if isinstance(current, DecodingError) else named
    return str(named).strip().splitlines()[0]


@contextlib.contextmanager
def sources_read_once() -> Iterator[None]:
    """Within the block, `inspect.getsource` reads each object's source once. lerobot's parser (draccus) looks every
    field's help text up in the source of its config class, tokenising the whole class again for each of lerobot's
    ~900 fields: seconds of CPU a parse, which this brings to a fraction of a second. The parse is unchanged."""
    original = inspect.getsource
    inspect.getsource = functools.cache(original)
    try:
        yield
    finally:
        inspect.getsource = original
