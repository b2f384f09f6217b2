"""What mutation testing covers: every function of the modules in ``scripts/mutation.sh`` is one mutmut mutates.

mutmut leaves a decorated function out entirely (it cannot route calls through its trampoline), except for
``@staticmethod`` / ``@classmethod``. A ``@torch.no_grad()`` decorator on a numeric function therefore removes it
from the mutation run without a word; the core writes ``with torch.no_grad():`` in the body instead. Abstract
methods (no body to mutate) and properties (one-expression getters, listed in ``docs/testing.md``) are the only
decorated functions allowed.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ALLOWED = {"staticmethod", "classmethod", "abstractmethod", "property"}


def mutated_files() -> dict[str, Path]:
    rows = re.findall(r'^  "([a-z_0-9]+)\|([^|]+)\|', (ROOT / "scripts" / "mutation.sh").read_text(), re.M)
    return {name: ROOT / "src" / "metarelabel" / file for name, file in rows}


def unmutated_functions(path: Path) -> list[str]:
    """``name: decorators`` of each function in ``path`` that mutmut would skip for a decorator not in ALLOWED,
    and of each property whose body is more than one statement."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) or not node.decorator_list:
            continue
        names = [ast.unparse(d) for d in node.decorator_list]
        body = [s for s in node.body if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant))]
        if any(n not in ALLOWED for n in names) or (names == ["property"] and len(body) > 1):
            out.append(f"{node.name}: {', '.join(names)}")
    return out


def test_the_mutation_table_names_existing_files():
    files = mutated_files()
    assert len(files) >= 28
    assert [name for name, path in files.items() if not path.is_file()] == []


def test_every_function_of_the_mutated_modules_is_mutated():
    skipped = {name: unmutated_functions(path) for name, path in mutated_files().items()}
    assert {name: fns for name, fns in skipped.items() if fns} == {}


def test_the_scope_check_sees_a_decorated_function(tmp_path):
    """The check itself: a no-grad decorator and a two-statement property are found; allowed forms are not."""
    f = tmp_path / "m.py"
    f.write_text(
        "import torch\n"
        "class A:\n"
        "    @torch.no_grad()\n"
        "    def act(self):\n"
        "        return 1\n"
        "    @property\n"
        "    def n(self):\n"
        '        """doc"""\n'
        "        return 2\n"
        "    @property\n"
        "    def m(self):\n"
        "        x = 1\n"
        "        return x\n"
        "    @staticmethod\n"
        "    def s():\n"
        "        return 3\n"
    )
    assert unmutated_functions(f) == ["act: torch.no_grad()", "m: property"]
