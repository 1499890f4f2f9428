"""Shared test settings: CPU only, float32 as in production, and one persistent XLA compilation
cache per test worker, used by this process and by the commands' subprocesses alike, so a program
that several tests (or a killed run and its resume) build is compiled once."""

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JCPL_COMPILE_CACHE", tempfile.mkdtemp(prefix="jcpl-test-xla-"))

import jax  # noqa: E402  (after JAX_PLATFORMS, which jax reads when imported)

jax.config.update("jax_compilation_cache_dir", os.environ["JCPL_COMPILE_CACHE"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
