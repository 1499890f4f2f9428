"""The package's layout: every module imports on its own, no import circles, command lines on top."""

import ast
import os
import subprocess
import sys

PACKAGE = os.path.join(os.path.dirname(__file__), "..", "jcpl_jax")
COMMANDS = {"jcpl_jax.train", "jcpl_jax.evaluate", "jcpl_jax.reproduce", "jcpl_jax.render"}


def _modules() -> dict[str, str]:
    """module name -> file, for every module of jcpl_jax."""
    out = {}
    for folder, _, files in os.walk(PACKAGE):
        for f in files:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(folder, f), os.path.join(PACKAGE, ".."))
                name = rel[:-3].replace(os.sep, ".")
                out[name[:-len(".__init__")] if name.endswith(".__init__") else name] = os.path.join(folder, f)
    return out


def _imports(name: str, path: str, modules: dict[str, str]) -> set[str]:
    """The jcpl_jax modules `path` imports, at module level or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            base = node.module
            if node.level:  # relative import
                parts = name.split(".")[:-node.level] if not path.endswith("__init__.py") else name.split(".")
                base = ".".join(parts + [node.module])
            found.add(base)
            found |= {f"{base}.{a.name}" for a in node.names}
    return {m for m in found if m in modules and m != name}


def test_no_import_circles():
    modules = _modules()
    graph = {m: _imports(m, p, modules) for m, p in modules.items()}
    state: dict[str, int] = {}  # 1 on the path, 2 done

    def visit(m, path):
        state[m] = 1
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                raise AssertionError("import circle: " + " -> ".join(path[path.index(n):] + [n]))
            if n not in state:
                visit(n, path + [n])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_no_module_imports_a_command_line():
    modules = _modules()
    for m, p in modules.items():
        if m in COMMANDS:
            continue
        assert not _imports(m, p, modules) & COMMANDS, f"{m} imports a command line"


def _python(script: str) -> subprocess.CompletedProcess:
    """`script` in a fresh interpreter at the repository's root."""
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600,
                          cwd=os.path.join(PACKAGE, ".."))


def test_every_module_imports_alone():
    """Each module first, in one fresh interpreter, forgetting jcpl_jax's modules in between."""
    proc = _python("import importlib, sys\n"
                   f"for name in {sorted(_modules())!r}:\n"
                   "    for loaded in [k for k in sys.modules if k == 'jcpl_jax' or k.startswith('jcpl_jax.')]:\n"
                   "        del sys.modules[loaded]\n"
                   "    importlib.import_module(name)\n"
                   "print('ok', len(sys.argv))\n")
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr[-3000:]


# The wings, bottom to top: a module imports only modules of its own wing or of wings below it.
WINGS = [
    ("ground", {"jcpl_jax.config", "jcpl_jax.contexts", "jcpl_jax.files", "jcpl_jax.faults"}),
    ("envs", "jcpl_jax.envs"),
    ("algorithm", "jcpl_jax.algorithm"),
    ("measures", "jcpl_jax.measures"),
    ("running", "jcpl_jax.running"),
    ("commands and API", {"jcpl_jax.api", "jcpl_jax.cli"} | COMMANDS),
]


def _wing(module: str) -> int:
    for rank, (_, members) in enumerate(WINGS):
        if module in members if isinstance(members, set) else module == members or module.startswith(members + "."):
            return rank
    raise AssertionError(f"{module} belongs to no wing: add it to one in tests/test_layout.py")


def test_every_module_imports_only_its_own_wing_and_those_below():
    modules = _modules()
    for m, p in modules.items():
        if m == "jcpl_jax":
            continue
        for n in _imports(m, p, modules) - {"jcpl_jax"}:
            assert _wing(n) <= _wing(m), f"{m} ({WINGS[_wing(m)][0]}) imports {n} ({WINGS[_wing(n)][0]}), a wing above it"


def test_no_module_is_over_400_lines():
    for m, p in _modules().items():
        assert sum(1 for _ in open(p)) <= 420, f"{m} has grown past ~400 lines: split it by concern"


def test_importing_every_module_starts_no_thread_and_no_pool():
    """No process state at import: every module imported, the process has the threads it had and no
    module holds an executor or a thread (they are made on first use)."""
    proc = _python("import concurrent.futures, importlib, sys, threading\n"
                   "before = threading.active_count()\n"
                   f"for name in {sorted(_modules())!r}:\n"
                   "    importlib.import_module(name)\n"
                   "held = [f'{m}.{k}' for m in list(sys.modules) if m.startswith('jcpl_jax')\n"
                   "        for k, v in vars(sys.modules[m]).items()\n"
                   "        if isinstance(v, (concurrent.futures.Executor, threading.Thread))]\n"
                   "print(threading.active_count() - before, held)\n")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "0 []", f"importing the package made process state: {proc.stdout}"
