"""The house kept tidy: no link in the tree, no import circle, each helper once, one error tree."""
from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("stomax", "stomax_adapters")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = f
    return mods


def _trees() -> dict[str, tuple[Path, ast.Module]]:
    return {m: (f, ast.parse(f.read_text(), str(f))) for m, f in _modules().items()}


def import_graph() -> dict[str, dict[str, int]]:
    """module -> {imported module of the two packages: line}, every import statement counted:
    top-level, inside functions (lazy) and under ``if TYPE_CHECKING``.  ``from pkg import sub``
    is an edge to ``pkg.sub`` when that is a module, else to ``pkg``."""
    trees = _trees()
    graph: dict[str, dict[str, int]] = {m: {} for m in trees}

    def known(name: str) -> str | None:
        while name and name not in trees:
            name = name.rpartition(".")[0]
        return name or None

    for mod, (path, tree) in trees.items():
        package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package[:len(package) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in trees else base for a in node.names]
            else:
                continue
            for t in targets:
                hit = known(t)
                if hit and hit != mod:
                    graph[mod].setdefault(hit, node.lineno)
    return graph


def circles(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_has_no_circle():
    graph = import_graph()
    assert graph["stomax.evaluate.core"] and "stomax.errors" in graph["stomax.plugins"]  # the walk sees imports
    found = circles(graph)
    detail = [f"{a} -> {b} (line {graph[a][b]})" for comp in found for a in comp for b in graph[a] if b in comp]
    assert not found, "import circles:\n" + "\n".join(detail)


def test_circle_finder_finds_a_lazy_circle():
    g = {"a": {"b": 1}, "b": {"c": 3}, "c": {"a": 9}, "d": {"a": 2}}
    assert circles(g) == [["a", "b", "c"]]


# ----------------------------------------------------------------------------- no link

def test_no_symbolic_link_in_the_tree():
    """A link checks out as a text file on Windows (the package is then gone)."""
    links = [str(Path(d, n).relative_to(ROOT)) for d, dirs, files in os.walk(ROOT)
             if ".git" not in Path(d).relative_to(ROOT).parts for n in dirs + files if Path(d, n).is_symlink()]
    assert links == []
    out = subprocess.run(["git", "ls-files", "-s"], cwd=ROOT, capture_output=True, text=True)
    if out.returncode == 0:  # a checkout: git records no link (mode 120000) either
        assert [ln for ln in out.stdout.splitlines() if ln.startswith("120000")] == []


def test_an_adapter_module_exists_once():
    """From the repository root there is one adapters package, stomax_adapters: `import
    adapters.edm` cannot make a second module object beside stomax_adapters.edm."""
    code = ("import importlib.util, stomax_adapters.edm as m; s = importlib.util.find_spec('adapters'); "
            "print(s.origin if s else None, m.__file__)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    other, where = out.stdout.split()
    assert Path(where).parent == ROOT / "stomax_adapters"
    assert other == "None" or ROOT not in Path(other).parents  # (another checkout's folder is not ours)


# ------------------------------------------------------------------------- each helper once

def _defs(name_pred) -> list[str]:
    out = []
    for mod, (path, tree) in _trees().items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and name_pred(node.name):
                out.append(mod)
    return out


def _calls(attr: str, owner: str) -> list[str]:
    """Modules calling ``owner.attr(...)``."""
    out = []
    for mod, (path, tree) in _trees().items():
        for node in ast.walk(tree):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == attr
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == owner):
                out.append(mod)
    return sorted(set(out))


def test_each_helper_is_defined_once():
    assert _defs(lambda n: "remove_mean" in n and n != "_remove_mean_with_mask") == ["stomax.noise"]
    assert _defs(lambda n: "sha256" in n) == ["stomax._io", "stomax._io"]  # sha256_bytes, sha256_file
    # atomic replacement of a file: stomax._io's writers only (fsync, unique temp name, cleanup)
    assert _calls("replace", "os") == ["stomax._io"]
    # sha256 of bytes or files: stomax._io; the other modules hash short strings (config keys)
    for mod in _calls("sha256", "hashlib"):
        src = _modules()[mod].read_text()
        assert mod == "stomax._io" or "read_bytes()" not in src.split("hashlib.sha256(", 1)[1][:40], mod


def test_unigem_centre_of_mass_of_a_molecule_without_atoms_is_zero():
    from stomax_adapters.unigem_bfn import _remove_mean_with_mask

    x = torch.randn(2, 4, 3)
    mask = torch.ones(2, 4, 1)
    mask[1] = 0.0  # a molecule with no atoms
    out = _remove_mean_with_mask(x * mask, mask)
    assert torch.isfinite(out).all() and torch.equal(out[1], torch.zeros(4, 3))
    assert torch.allclose(out[0].sum(0), torch.zeros(3), atol=1e-6)


# --------------------------------------------------------------------------- one error tree

BUILTIN = {"ValueError", "TypeError", "RuntimeError", "KeyError", "FileNotFoundError", "OSError",
           "NotImplementedError", "IndexError", "PermissionError", "Exception"}
#: raises that never reach a user: signals caught a few lines below, in the same function
INTERNAL = {
    ("stomax.evaluate.io", 'raise ValueError("fewer than 4 fields")'),
    ("stomax.evaluate.io", "raise ValueError"),
    ("stomax.evaluate.tables", 'raise ValueError(f"duplicate pair {pair}")'),
    ("stomax.compat", "raise KeyError(name)"),
    ("stomax.data.qm9", "raise PermissionError(d)"),
}


def test_every_error_a_user_can_cause_is_a_stomax_error():
    """A bare ValueError (or RuntimeError, ...) is a traceback at the command line; a
    StomaxError is one line.  Every raise of a built-in exception is listed here."""
    bare = []
    for mod, (path, tree) in _trees().items():
        lines = path.read_text().splitlines()
        for node in ast.walk(tree):
            if not isinstance(node, ast.Raise) or node.exc is None:
                continue
            exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
            if isinstance(exc, ast.Name) and exc.id in BUILTIN:
                text = lines[node.lineno - 1].strip()
                if (mod, text.split(" from ")[0]) not in INTERNAL:
                    bare.append(f"{path.relative_to(ROOT)}:{node.lineno}: {text}")
    assert not bare, "raise a stomax.errors class instead:\n" + "\n".join(bare)


def test_error_classes_keep_the_builtin_base_callers_catch():
    from stomax import errors

    assert issubclass(errors.MissingInputError, (errors.StomaxError, FileNotFoundError))
    assert issubclass(errors.InputValueError, ValueError) and issubclass(errors.NotSupportedError, NotImplementedError)
    from stomax.evaluate import evaluate

    with pytest.raises(errors.InputValueError, match="unknown dataset"):
        evaluate(torch.zeros(1, 2, 3).numpy(), [[0, 0]], dataset="qm99")


def test_hookspecs_are_annotated_and_samplers_split_by_role():
    """The three hooks carry type annotations (pytest's hookspecs are the model) and say that a
    BFN adapter returns x0 from predict_eps; samplers.py holds samplers and factories only: the
    contract types live in contract.py, the hook implementations in builtin.py."""
    import inspect

    from stomax import builtin, contract, hookspecs, samplers

    for name in ("predict_eps", "schedule", "step"):
        sig = inspect.signature(getattr(hookspecs, name))
        assert sig.return_annotation is not inspect.Signature.empty, name
        assert all(p.annotation is not inspect.Parameter.empty for p in sig.parameters.values()), name
    assert "BFN" in hookspecs.predict_eps.__doc__ and "x0" in hookspecs.predict_eps.__doc__
    src = inspect.getsource(samplers)
    assert "hookimpl" not in src and "class Coefficients" not in src and "class StepOutput" not in src
    assert all(hasattr(contract, n) for n in ("Coefficients", "StepOutput", "SamplerSpec", "Prediction", "StepState"))
    assert hasattr(builtin.step, "stomax_impl") and hasattr(builtin.stomax_samplers, "stomax_impl")
