"""The drawn house: each subpackage imports only what its ``__init__`` docstring allows, the
subpackages form no circle, and numerics never import files, the command line or plots."""

import ast
import os
import pathlib
import re
import subprocess
import sys

import pytest

import fluxpilot

ROOT = pathlib.Path(fluxpilot.__file__).parent
SUBPACKAGES = sorted(p.name for p in ROOT.iterdir() if (p / "__init__.py").exists())
FOUNDATION = {"errors", "files"}                # top-level modules below everything
NUMERICS = ("kernels", "config", "model", "inference", "env", "agents")


def _unit(module: str) -> str | None:
    """The subpackage or foundation module a ``fluxpilot.*`` import belongs to."""
    parts = module.split(".")
    if parts[0] != "fluxpilot" or len(parts) < 2:
        return None
    return parts[1]


def _absolute(path: pathlib.Path, node: ast.ImportFrom) -> str:
    """The absolute module of a ``from`` import; relative ones (``from ..viz import x``)
    resolved against the importing module's package."""
    if node.level == 0:
        return node.module or ""
    package = ["fluxpilot", *path.relative_to(ROOT).parent.parts]
    base = package[:len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(path: pathlib.Path) -> set[str]:
    """Every fluxpilot unit a module imports, at any depth (function-level imports too), in
    absolute or relative form."""
    tree = ast.parse(path.read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {u for a in node.names if (u := _unit(a.name))}
        elif isinstance(node, ast.ImportFrom):
            module = _absolute(path, node)
            if module == "fluxpilot":
                found |= {a.name for a in node.names}
            elif (u := _unit(module)):
                found.add(u)
    return found


def test_relative_imports_are_resolved():
    # from ..viz import figures inside model/plume.py is an import of viz
    node = ast.parse("from ..viz import figures").body[0]
    assert _absolute(ROOT / "model" / "plume.py", node) == "fluxpilot.viz"
    node = ast.parse("from . import grid").body[0]
    assert _absolute(ROOT / "model" / "plume.py", node) == "fluxpilot.model"


def _allowed(package: str) -> set[str]:
    doc = ast.get_docstring(ast.parse((ROOT / package / "__init__.py").read_text())) or ""
    m = re.search(r"May import:(.*?)(?:\.\s|\.$|$)", doc, flags=re.S)
    assert m, f"fluxpilot.{package}'s __init__ docstring does not say what it may import"
    return set(re.findall(r"fluxpilot\.(\w+)", m.group(1)))


def _graph() -> dict[str, set[str]]:
    graph = {}
    for package in SUBPACKAGES:
        used = set()
        for path in (ROOT / package).rglob("*.py"):
            used |= _imports(path)
        graph[package] = used - {package}
    return graph


def test_every_subpackage_says_what_it_holds_and_may_import():
    for package in SUBPACKAGES:
        doc = ast.get_docstring(ast.parse((ROOT / package / "__init__.py").read_text()))
        assert doc and len(doc) > 80 and "Holds" in doc, package
        _allowed(package)


@pytest.mark.parametrize("package", SUBPACKAGES)
def test_the_docstring_names_every_module_it_holds(package):
    doc = ast.get_docstring(ast.parse((ROOT / package / "__init__.py").read_text())) or ""
    holds = doc.split("May import:")[0]
    modules = {p.stem for p in (ROOT / package).glob("*.py")} - {"__init__", "__main__"}
    missing = sorted(m for m in modules
                     if not re.search(rf"fluxpilot\.{package}\.{m}\b", holds))
    assert not missing, f"fluxpilot.{package}'s __init__ docstring does not name {missing}"


@pytest.mark.parametrize("package", SUBPACKAGES)
def test_imports_stay_within_what_the_docstring_allows(package):
    if package == "cli":
        return                                   # the top: it may import everything
    extra = _graph()[package] - _allowed(package)
    assert not extra, f"fluxpilot.{package} imports {sorted(extra)} beyond its docstring"


def test_the_subpackages_form_no_circle():
    graph = {k: v & set(SUBPACKAGES) for k, v in _graph().items()}
    state: dict[str, int] = {}

    def visit(node, trail):
        if state.get(node) == 1:
            raise AssertionError("import circle: " + " -> ".join(trail + [node]))
        if state.get(node) == 2:
            return
        state[node] = 1
        for nxt in sorted(graph[node]):
            visit(nxt, trail + [node])
        state[node] = 2

    for node in graph:
        visit(node, [])


def test_numerics_import_no_files_cli_or_plots():
    for package in NUMERICS:
        for path in (ROOT / package).rglob("*.py"):
            used = _imports(path)
            assert not used & {"files", "cli", "viz", "experiments", "survey"}, path
            assert "matplotlib" not in path.read_text(), path
    for name in FOUNDATION:
        assert _imports(ROOT / f"{name}.py") <= {"errors"}


def test_field_use_does_not_load_gymnasium_or_matplotlib():
    code = ("import sys, fluxpilot.survey.infer, fluxpilot.survey.logs; "
            "print(sorted(m for m in ('gymnasium', 'matplotlib', 'torch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_a_read_only_install_and_home_cache_the_kernels_in_the_temporary_folder(tmp_path,
                                                                                 monkeypatch):
    # numba raised at import ("cannot cache function ...: no locator available"), so every
    # command, --version too, was a traceback in a read-only image run with HOME=/
    import os
    import tempfile

    import fluxpilot

    home = tmp_path / "cache"
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(home))
    assert fluxpilot._numba_cache_dir() is None        # an install numba can write beside
    writable = {os.path.dirname(fluxpilot.__file__): False, str(home / "numba"): False}
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: writable.get(str(p), real(p, mode)))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    own = tmp_path / f"fluxpilot-numba-{os.getuid()}"
    assert fluxpilot._numba_cache_dir() == str(own)
    assert own.stat().st_mode & 0o777 == 0o700
    own.chmod(0o777)            # a folder others may write (or another user's): not trusted,
    other = fluxpilot._numba_cache_dir()     # numba's index files being pickles
    assert other != str(own) and os.path.basename(other).startswith("fluxpilot-numba-")
    assert os.stat(other).st_mode & 0o777 == 0o700
    writable[str(home / "numba")] = True                 # numba's own user-wide cache
    assert fluxpilot._numba_cache_dir() is None
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))   # the user's choice
    writable[str(home / "numba")] = False
    assert fluxpilot._numba_cache_dir() is None


def test_an_unwritable_numba_cache_dir_or_an_empty_xdg_cache_home_falls_back(tmp_path,
                                                                              monkeypatch):
    # a NUMBA_CACHE_DIR that cannot be written had turned the fallback off: every command,
    # --help too, ended in numba's "no locator available" traceback at import; an empty
    # XDG_CACHE_HOME, which numba reads as the relative folder ./numba, had the kernels
    # written into the folder the command ran in (a traceback where that was read-only)
    import atexit
    import os
    import tempfile

    import fluxpilot

    real = os.access
    pkg = os.path.dirname(fluxpilot.__file__)
    blocked = {pkg, str(tmp_path / "shared")}
    (tmp_path / "shared").mkdir()
    monkeypatch.setattr(os, "access", lambda p, mode: False if str(p) in blocked
                        else real(p, mode))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    own = str(tmp_path / f"fluxpilot-numba-{os.getuid()}")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "shared"))
    monkeypatch.setattr(fluxpilot, "_cache_note", None)
    assert fluxpilot._numba_cache_dir() == own
    assert "shared cannot be written" in fluxpilot._cache_note
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", "")
    monkeypatch.chdir(tmp_path)
    assert fluxpilot._numba_cache_dir() == own and not (tmp_path / "numba").exists()
    # a private folder (another user holds the name) serves no later run: removed at exit
    os.chmod(own, 0o777)
    registered = []
    monkeypatch.setattr(atexit, "register", lambda *a, **kw: registered.append(a))
    private = fluxpilot._numba_cache_dir()
    assert private != own and registered and registered[0][1] == private


def test_the_commands_say_an_unwritable_numba_cache_dir_as_their_own_warning(tmp_path):
    # a raw Python warning at import had named fluxpilot's own line, and --strict and --json
    # had not seen it (exit 0, "warnings": [])
    env = {**os.environ, "NUMBA_CACHE_DIR": "/proc/fluxpilot-no-such-cache"}
    out = subprocess.run([sys.executable, "-m", "fluxpilot", "scenario", "--strict"],
                         capture_output=True, text=True, env=env, cwd=tmp_path)
    said = "NUMBA_CACHE_DIR=/proc/fluxpilot-no-such-cache cannot be written"
    assert out.returncode == 3 and out.stderr.count(said) == 1
    assert out.stderr.startswith(f"fluxpilot scenario: warning: {said}"), out.stderr
    out = subprocess.run([sys.executable, "-c", "import fluxpilot"], capture_output=True,
                         text=True, env=env, cwd=tmp_path)
    assert out.stderr.startswith("<string>:1: RuntimeWarning: " + said), out.stderr
