"""Test-session setup: the command line switches JAX's persistent compilation
cache on (``squealjax.compilation_cache``); tests that call it in process must
not write to the user's ``~/.cache``, so the cache is off here unless a test
turns it on for a subprocess of its own (``tests/test_compilation_cache.py``)."""

import os

from squealjax.compilation_cache import CACHE_ENV

os.environ[CACHE_ENV] = "off"
