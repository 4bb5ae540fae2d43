"""The numba cache follows the sources: an edit anywhere a kernel can reach recompiles it."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numba

from wnm3d_cli import kernel_cache
from wnm3d_cli.kernel_cache import KERNEL_SCOPE, PACKAGE, source_digest, use_source_keyed_cache

_KERNEL = re.compile(r"^\s*@(numba\.)?(njit|jit|vectorize|guvectorize|cfunc)\b", re.MULTILINE)
_INIT = "from pathlib import Path\nfrom wnm3d_cli.kernel_cache import use_source_keyed_cache\n" \
        "use_source_keyed_cache(Path(__file__).parent, ('k',))\n"
_CALLEE = "from numba import njit\n\n@njit(cache=True)\ndef g():\n    return {value}\n"
_CALLER = "from numba import njit\nfrom .b import g\n\n@njit(cache=True)\ndef f():\n    return g() + 10\n"


def _package(root: Path) -> Path:
    pkg = root / "kpkg"
    (pkg / "k").mkdir(parents=True)
    (pkg / "__init__.py").write_text(_INIT)
    (pkg / "k" / "__init__.py").write_text("")
    (pkg / "k" / "b.py").write_text(_CALLEE.format(value=1))
    (pkg / "k" / "a.py").write_text(_CALLER)
    return pkg


def _call_f(root: Path) -> int:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH")]))
    out = subprocess.run([sys.executable, "-c", "from kpkg.k.a import f; print(f())"], env=env,
                         capture_output=True, text=True, check=True)
    return int(out.stdout.strip())


def test_an_edit_to_a_called_kernel_in_another_file_is_compiled(tmp_path):
    pkg = _package(tmp_path)
    assert _call_f(tmp_path) == 11  # compiled and cached
    assert _call_f(tmp_path) == 11  # loaded from the cache
    # numba's own cache would keep serving f with the old g inlined: a.py did not change
    (pkg / "k" / "b.py").write_text(_CALLEE.format(value=2))
    assert _call_f(tmp_path) == 12
    (pkg / "k" / "b.py").write_text(_CALLEE.format(value=1))
    assert _call_f(tmp_path) == 11  # the earlier sources find their cache again
    assert len(list((pkg / "__pycache__" / "numba").iterdir())) == 2


def test_digest_follows_the_kernel_scope_only(tmp_path):
    for rel in ("top.py", "sim/kern.py", "cli/command.py"):
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text("X = 1\n")
    base = source_digest(tmp_path, ("sim",))
    (tmp_path / "cli/command.py").write_text("X = 2\n")
    assert source_digest(tmp_path, ("sim",)) == base
    (tmp_path / "sim/kern.py").write_text("X = 2\n")
    moved = source_digest(tmp_path, ("sim",))
    assert moved != base
    (tmp_path / "top.py").write_text("X = 2\n")
    assert source_digest(tmp_path, ("sim",)) != moved


def _module_path(name: str) -> Path | None:
    rel = Path(*name.split(".")[1:])
    for candidate in (PACKAGE / rel.with_suffix(".py"), PACKAGE / rel / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _package_imports(path: Path) -> set[Path]:
    """Files of the package that `path` imports (relative or absolute imports, names of modules included)."""
    parts = ["wnm3d_cli", *path.relative_to(PACKAGE).with_suffix("").parts]
    if parts[-1] == "__init__":
        parts = parts[:-1]
    found: set[Path] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names: list[str] = []
        if isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = parts[: len(parts) - node.level] if path.name != "__init__.py" else parts[: len(parts) - node.level + 1]
                module = ".".join(anchor + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            names = [module] + [f"{module}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        for name in names:
            if name.startswith("wnm3d_cli.") and (target := _module_path(name)) is not None:
                found.add(target)
    return found


def test_every_kernel_and_what_it_imports_lies_in_the_digest():
    in_scope = set(kernel_cache.scope_files())
    kernels = [p for p in PACKAGE.rglob("*.py") if _KERNEL.search(p.read_text())]
    assert kernels, "no numba kernels found: the scan is broken"
    seen: set[Path] = set()
    todo = list(kernels)
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        assert path in in_scope, f"{path.relative_to(PACKAGE)} feeds a kernel but is outside KERNEL_SCOPE {KERNEL_SCOPE}"
        todo.extend(_package_imports(path) - seen)


def test_old_digests_are_pruned_but_recent_ones_kept(tmp_path, monkeypatch):
    monkeypatch.setattr(numba.config, "CACHE_DIR", numba.config.CACHE_DIR)
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    (tmp_path / "top.py").write_text("X = 1\n")
    base = tmp_path / "__pycache__" / "numba"
    two_days_ago = time.time() - 2 * 86400
    for i in range(6):
        old = base / f"old{i}"
        old.mkdir(parents=True)
        os.utime(old, (two_days_ago + i, two_days_ago + i))
    (base / "recent").mkdir()
    folder = use_source_keyed_cache(tmp_path, ())
    assert numba.config.CACHE_DIR == str(folder) and folder.parent == base
    left = {p.name for p in base.iterdir()}
    # the current one, the 3 most recently used, and the day-old ones beyond them removed
    assert left == {folder.name, "recent", "old5", "old4"}


def test_a_users_numba_cache_dir_is_kept_as_the_base(tmp_path, monkeypatch):
    monkeypatch.setattr(numba.config, "CACHE_DIR", numba.config.CACHE_DIR)
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    (tmp_path / "top.py").write_text("X = 1\n")
    folder = use_source_keyed_cache(tmp_path, ())
    assert folder == tmp_path / "mine" / "wnm3d" / source_digest(tmp_path, ())
    assert folder.is_dir()
