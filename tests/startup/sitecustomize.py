"""Imported at start-up by every Python process the tests start (PYTHONPATH names this folder).

- The network guard (`netguard.py`), where the suite set SD2AIL_NETGUARD_LOG.
- `inspect.getsource` memoised: lerobot's parser (draccus) reads a config class's source again for every one of its
  fields to find their help texts, seconds of CPU at each lerobot-train / lerobot-eval start. What it parses is
  unchanged (`lerobot_sd2ail.train_args.sources_read_once` does the same within one parse; tests/test_bench.py checks
  that the policy config's help text is the same with and without it).

pytest-xdist's workers start after conftest named this folder, so they run it too; conftest installs the guard in a
process that started before (the controller, or the single process of `-n 0`).
"""

import functools
import inspect
import os

import netguard

if os.environ.get("SD2AIL_NETGUARD_LOG"):
    netguard.install()
inspect.getsource = functools.cache(inspect.getsource)
