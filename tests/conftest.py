"""Shared test settings: CPU only, float32 as in production, one compilation cache per test session
(the commands' persistent XLA cache, so the many short subprocess runs compile each program once)."""

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JCPL_COMPILE_CACHE", tempfile.mkdtemp(prefix="jcpl-test-xla-"))
