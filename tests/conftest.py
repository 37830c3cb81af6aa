"""The test session: one compilation cache shared by the workers of a run.

`make test` runs the suite in two pytest-xdist worker processes (this machine's two cores;
XLA compiles on one thread). Each worker would compile the same programs again (the tracking,
the chain, the FRRN) for the files it is given; with a compilation cache shared by the
workers, the second to ask for a program loads the first's executable instead. The cache is a
temporary folder of this run alone, made before the workers start and removed at the end, so
no run ever loads another's programs. A run without workers (plain `pytest`) uses no cache.
The command line's own cache (``sewer_jax.cli.compilation_cache_dir``, in the user's home)
is pointed at the same folder, or off: tests never write to the user's cache.
"""

from __future__ import annotations

import os
import shutil
import tempfile

_CACHE_ENV = "SEWER_JAX_TEST_COMPILATION_CACHE"
_CLI_CACHE_ENV = "SEWER_JAX_COMPILATION_CACHE"  # sewer_jax.cli.COMPILATION_CACHE_ENV


def pytest_configure(config):
    if hasattr(config, "workerinput"):  # a worker: use the controller's cache, if it made one
        cache = os.environ.get(_CACHE_ENV)
        if cache:
            import jax

            jax.config.update("jax_compilation_cache_dir", cache)
            # Only programs worth loading: small ones compile faster than they load.
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
        return
    if getattr(config.option, "numprocesses", None):
        os.environ[_CACHE_ENV] = tempfile.mkdtemp(prefix="sewer-jax-test-jit-")
    os.environ[_CLI_CACHE_ENV] = os.environ.get(_CACHE_ENV, "off")


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput") and os.environ.get(_CACHE_ENV):
        shutil.rmtree(os.environ.pop(_CACHE_ENV), ignore_errors=True)
