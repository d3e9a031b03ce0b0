"""What a Python FMU carries: its slave script and a private copy of what that imports.

A Python FMU runs inside somebody else's Python (the host). Whatever it puts on that
host's ``sys.path`` must not collide with the host's own packages, which may well include
ones named ``ikf``, ``models`` or ``estimation``. So the FMU carries no ``ikf`` at all: the
modules its slave script imports, found by following the script's ``import`` statements
(never a hand-kept list), are copied into a package with a private name,
``_ikf_fmu_<digest>``, and every ``ikf.`` import in the copies is rewritten to that name.
The digest is taken over the copied sources, so two different builds loaded into one host
cannot shadow each other either.

A slave may import only :mod:`ikf.core` (the NumPy-only runtime: filter step, noise
models, sensor curve, noise table, errors, checks) and :mod:`ikf.cosim.fmu_support` (the
FMI shell helpers); anything else of ikf is a build error that names the import.
"""

from __future__ import annotations

import ast
import hashlib
import importlib.util
import io
import tokenize
from pathlib import Path
from typing import NamedTuple

from ikf.core.errors import CosimError

ROOT = "ikf"
#: The ikf modules a slave, and whatever it imports, may reach inside an FMU.
RUNTIME_PACKAGE = "ikf.core"
SHELL_MODULES = ("ikf.cosim.fmu_support",)
PRIVATE_PREFIX = "_ikf_fmu_"


class Bundle(NamedTuple):
    """A staged bundle.

    Attributes
    ----------
    name : str
        The private package name (``_ikf_fmu_<digest>``).
    package : Path
        Its folder in the stage.
    script : Path
        The staged slave script (imports rewritten), named ``<name>_<slave stem>.py``.
    modules : tuple of str
        The ikf modules copied, sorted (``ikf.core.kalman``, ...).
    digest : str
        SHA-256 (hex) over the slave script and the copied sources.
    """

    name: str
    package: Path
    script: Path
    modules: tuple[str, ...]
    digest: str


def _allowed(module: str) -> bool:
    return module == RUNTIME_PACKAGE or module.startswith(RUNTIME_PACKAGE + ".") or module in SHELL_MODULES


def _is_module(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def _ikf_imports(source: str, filename: str) -> list[tuple[ast.stmt, list[str]]]:
    """The ``import`` statements of ``source`` that name ikf, with the modules each needs.

    ``from ikf.a import b`` needs ``ikf.a.b`` if that is a module, and ``ikf.a`` itself for
    any name that is not (a name defined in the package or module ``ikf.a``).

    Raises
    ------
    CosimError
        For a relative import, or ``import ikf.x`` without ``as`` (its code would refer to
        ``ikf.x.name``, and no ``ikf`` exists inside the FMU).
    """
    try:
        tree = ast.parse(source, filename=filename)
    except SyntaxError as exc:
        raise CosimError(f"{filename}, line {exc.lineno}: not valid Python ({exc.msg})") from None
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias for alias in node.names if alias.name.split(".")[0] == ROOT]
            for alias in names:
                if alias.asname is None:
                    raise CosimError(f"{filename}, line {node.lineno}: 'import {alias.name}' cannot be bundled "
                                     f"(no module named {ROOT} exists inside an FMU); write "
                                     f"'from {alias.name.rpartition('.')[0] or ROOT} import "
                                     f"{alias.name.rpartition('.')[2]}' or 'import {alias.name} as NAME'")
            if names:
                found.append((node, [alias.name for alias in names]))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                raise CosimError(f"{filename}, line {node.lineno}: a module bundled into an FMU must use "
                                 f"absolute imports, not relative ones")
            if node.module and node.module.split(".")[0] == ROOT:
                needed = []
                for alias in node.names:
                    submodule = f"{node.module}.{alias.name}"
                    needed.append(submodule if _is_module(submodule) else node.module)
                found.append((node, sorted(set(needed))))
    return found


def module_closure(script: Path) -> tuple[str, ...]:
    """Every ikf module that ``script`` imports, directly or through another, sorted.

    Raises
    ------
    CosimError
        If any of them lies outside what an FMU may carry, naming the import and its file.
    """
    seen: set[str] = set()
    pending = [(str(script), script.read_text(encoding="utf-8"))]
    while pending:
        filename, source = pending.pop()
        for node, modules in _ikf_imports(source, filename):
            for module in modules:
                if module in seen:
                    continue
                if not _allowed(module):
                    raise CosimError(f"{filename}, line {node.lineno}: imports {module}, which an FMU cannot "
                                     f"carry (only {RUNTIME_PACKAGE} and {', '.join(SHELL_MODULES)}: NumPy only)")
                spec = importlib.util.find_spec(module)
                if spec is None or spec.origin is None:
                    raise CosimError(f"{filename}, line {node.lineno}: no module {module}")
                seen.add(module)
                pending.append((spec.origin, Path(spec.origin).read_text(encoding="utf-8")))
    return tuple(sorted(seen))


def _module_name_starts(node: ast.stmt, tokens: list[tokenize.TokenInfo]) -> list[tuple[int, int]]:
    """Where each module name of an import statement starts, as tokenize positions."""
    inside = [tok for tok in tokens if (node.lineno, node.col_offset) <= tok.start
              and tok.end <= (node.end_lineno, node.end_col_offset)]
    starts, expect, depth = [], False, 0
    for tok in inside:
        if tok.type == tokenize.OP and tok.string in "()":
            depth += 1 if tok.string == "(" else -1
        elif tok.type == tokenize.NAME and tok.string in ("from", "import") and depth == 0 and not starts \
                and (tok.string == "from" or isinstance(node, ast.Import)):
            expect = True
        elif tok.type == tokenize.NAME and expect:
            starts.append(tok.start)
            expect = False
        elif isinstance(node, ast.Import) and tok.type == tokenize.OP and tok.string == "," and depth == 0:
            expect = True
        if isinstance(node, ast.ImportFrom) and starts:
            break  # the names after "import" are not module names
    return starts


def rewrite_imports(source: str, filename: str, private: str) -> str:
    """``source`` with the leading ``ikf`` of every module name in its imports replaced by ``private``.

    The statements are found by :mod:`ast` and their module names by :mod:`tokenize`, so
    any layout (several statements on a line, parentheses, continuation lines, odd white
    space) is rewritten exactly; nothing else in the source (strings, comments) changes.
    """
    nodes = [node for node, _ in _ikf_imports(source, filename)]
    if not nodes:
        return source
    lines = io.StringIO(source).readlines()
    offsets = [0]
    for line in lines:
        offsets.append(offsets[-1] + len(line))
    tokens = list(tokenize.generate_tokens(io.StringIO(source).readline))
    positions = sorted(offsets[row - 1] + col for node in nodes for row, col in _module_name_starts(node, tokens)
                       if source.startswith(ROOT, offsets[row - 1] + col))
    out, last = [], 0
    for position in positions:
        out += [source[last:position], private]
        last = position + len(ROOT)
    rewritten = "".join(out) + source[last:]
    left = [n for n, _ in _ikf_imports(rewritten, filename)]
    if left:  # cannot happen for valid Python; a guard against a tokenizer surprise
        raise CosimError(f"{filename}, line {left[0].lineno}: could not rewrite this ikf import for the FMU")
    return rewritten


def stage_bundle(script: Path, stage: Path) -> Bundle:
    """Copy ``script`` and the ikf modules it needs into ``stage`` under a private name.

    Returns
    -------
    Bundle
    """
    modules = module_closure(script)
    specs = {m: importlib.util.find_spec(m) for m in modules}
    sources = {m: Path(specs[m].origin).read_text(encoding="utf-8") for m in modules}
    digest = hashlib.sha256(script.read_bytes())
    for module in modules:
        digest.update(module.encode() + b"\0" + sources[module].encode())
    name = PRIVATE_PREFIX + digest.hexdigest()[:16]
    package = stage / name
    for module in modules:
        parts = module.split(".")[1:]
        if specs[module].submodule_search_locations is not None:  # a package: its __init__
            target = package.joinpath(*parts, "__init__.py")
        else:
            target = package.joinpath(*parts[:-1], parts[-1] + ".py")
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(rewrite_imports(sources[module], module, name), encoding="utf-8")
    # A package level not in the closure gets an empty __init__: nothing imports a name from
    # it (a name imported from a package puts the package itself in the closure).
    for folder in [package, *(p for p in package.rglob("*") if p.is_dir())]:
        init = folder / "__init__.py"
        if not init.exists():
            init.write_text(f'"""Private copy of ikf modules bundled into an FMU ({name})."""\n', encoding="utf-8")
    staged_script = stage / f"{name}_{script.stem}.py"
    staged_script.write_text(rewrite_imports(script.read_text(encoding="utf-8"), str(script), name),
                             encoding="utf-8")
    return Bundle(name, package, staged_script, modules, digest.hexdigest())
