"""A small AST mutation tester for the tracking core (``service/tracking/``).

Each mutant changes one thing in one module: an arithmetic operator, a
comparison (its boundary, or its negation), ``and``/``or``, ``min``/``max``, a
numeric constant (``c`` becomes ``c + 1``), a boolean constant, or drops a
unary minus or a ``not``. Docstrings, annotations, f-strings and ``raise``
statements (error messages) are left alone.

Mutants run one at a time: the tool imports pytest and the third-party
libraries once, then forks a child per mutant; the child puts the mutated code
in place of the module (an import hook: the file on disk is never touched) and
runs the core's test files with ``pytest -x``, those that import the module
first. A failing test (or a collection error, or a timeout) kills the mutant.
One unmutated run under coverage first records which tests run each line; a
mutant is first run on the tests that ran its statement only (most are killed
there, without collecting the rest), and one that survives them is run on every
test before it is counted (:class:`Reach` says why).
Hypothesis runs derandomized and without its example database, so a run is
reproducible.

Every ``*.py`` module of ``service/tracking/`` is mutated, new ones included.
The core's tests are ``tests/tracking/`` and the files in ``LEGACY_CORE_TESTS``.

Mutants judged equivalent (no behaviour can tell them apart) are listed in
``equivalents.toml`` beside this file, keyed by :func:`Mutant.key`, each with
the reason; the score leaves them out:
``killed / (mutants - equivalents)`` per module.

    python tests/mutation/mutate.py                  # every module
    python tests/mutation/mutate.py metrics paths    # some modules
    python tests/mutation/mutate.py --list metrics   # the mutants and their keys, nothing run
"""

from __future__ import annotations

import argparse
import ast
import copy
import importlib.abc
import importlib.machinery
import importlib.util
import io
import os
import select
import signal
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import CodeType, ModuleType

ROOT = Path(__file__).resolve().parents[2]
PACKAGE_DIR = ROOT / "service" / "tracking"
PACKAGE = "service.tracking"
HERE = Path(__file__).resolve().parent
EQUIVALENTS_FILE = HERE / "equivalents.toml"
#: Tests of the core that predate tests/tracking/.
LEGACY_CORE_TESTS = ("tests/test_control.py", "tests/test_kinematics_limits.py", "tests/test_paths.py")
#: A mutant whose tests run this many times longer than the unmutated run (plus a margin) is killed.
TIMEOUT_FACTOR = 5.0
TIMEOUT_MARGIN_S = 10.0

# --- the mutation operators --------------------------------------------------------------

_BINOP_SWAP: dict[type[ast.operator], type[ast.operator]] = {
    ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult,
    ast.Pow: ast.Mult, ast.FloorDiv: ast.Div, ast.Mod: ast.Mult,
}
_COMPARE_BOUNDARY: dict[type[ast.cmpop], type[ast.cmpop]] = {
    ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt,
}
_COMPARE_NEGATE: dict[type[ast.cmpop], type[ast.cmpop]] = {
    ast.Lt: ast.GtE, ast.LtE: ast.Gt, ast.Gt: ast.LtE, ast.GtE: ast.Lt, ast.Eq: ast.NotEq,
    ast.NotEq: ast.Eq, ast.Is: ast.IsNot, ast.IsNot: ast.Is, ast.In: ast.NotIn, ast.NotIn: ast.In,
}
_SWAP_CALLS = {"min": "max", "max": "min"}

#: One way to mutate a node: a description and a function returning the mutated copy of the node.
Variant = tuple[str, Callable[[ast.AST], ast.AST]]


def _binop(node: ast.BinOp | ast.AugAssign, new: type[ast.operator]) -> ast.AST:
    mutated = copy.deepcopy(node)
    mutated.op = new()
    return mutated


def _compare(node: ast.Compare, index: int, new: type[ast.cmpop]) -> ast.AST:
    mutated = copy.deepcopy(node)
    mutated.ops[index] = new()
    return mutated


def _variants(node: ast.AST) -> list[Variant]:
    out: list[Variant] = []
    if isinstance(node, ast.BinOp | ast.AugAssign) and type(node.op) in _BINOP_SWAP:
        new_op = _BINOP_SWAP[type(node.op)]
        out.append((f"{type(node.op).__name__}->{new_op.__name__}", lambda n, o=new_op: _binop(n, o)))  # type: ignore[arg-type,misc]
    elif isinstance(node, ast.Compare):
        for index, op in enumerate(node.ops):
            for table in (_COMPARE_BOUNDARY, _COMPARE_NEGATE):
                if type(op) in table:
                    new_cmp = table[type(op)]
                    out.append((f"{type(op).__name__}->{new_cmp.__name__}",
                                lambda n, i=index, o=new_cmp: _compare(n, i, o)))  # type: ignore[arg-type,misc]
    elif isinstance(node, ast.BoolOp):
        other = ast.Or if isinstance(node.op, ast.And) else ast.And

        def boolop(n: ast.AST, o: type[ast.boolop] = other) -> ast.AST:
            mutated = copy.deepcopy(n)
            mutated.op = o()  # type: ignore[attr-defined]
            return mutated
        out.append((f"{type(node.op).__name__}->{other.__name__}", boolop))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.Not):
        out.append((f"drop {type(node.op).__name__}", lambda n: copy.deepcopy(n.operand)))  # type: ignore[attr-defined]
    elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in _SWAP_CALLS:
        def call(n: ast.AST) -> ast.AST:
            mutated = copy.deepcopy(n)
            mutated.func.id = _SWAP_CALLS[mutated.func.id]  # type: ignore[attr-defined]
            return mutated
        out.append((f"{node.func.id}->{_SWAP_CALLS[node.func.id]}", call))
    elif isinstance(node, ast.Constant) and isinstance(node.value, bool):
        out.append((f"{node.value}->{not node.value}", lambda n: ast.Constant(not n.value)))  # type: ignore[attr-defined]
    elif isinstance(node, ast.Constant) and isinstance(node.value, int | float):
        out.append(("constant+1", lambda n: ast.Constant(n.value + 1)))  # type: ignore[attr-defined]
    return out


# --- finding the mutants of a module -------------------------------------------------------


@dataclass(frozen=True)
class Mutant:
    module: str  # file name in service/tracking/, e.g. "limits.py"
    #: Position of the mutated node in the deterministic walk of :func:`_walk`, and which variant.
    node_index: int
    variant_index: int
    scope: str  # qualified name of the enclosing function or class, "<module>" at top level
    line: int
    description: str
    before: str
    after: str
    #: 1 for the first mutant with this scope, description and text; 2 for the next ...
    ordinal: int
    #: First and last line of the innermost statement holding the mutated node: the lines whose
    #: coverage says which tests can reach the mutant.
    statement_lines: tuple[int, int] = (0, 0)

    def key(self) -> str:
        """Stable across edits elsewhere in the file (no line numbers)."""
        suffix = f" #{self.ordinal}" if self.ordinal > 1 else ""
        return f"{self.module}::{self.scope}::{self.before} => {self.after}{suffix}"


def _is_docstring(node: ast.AST, parent: ast.AST | None) -> bool:
    body = getattr(parent, "body", None)
    return (isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
            and isinstance(node.value.value, str) and isinstance(body, list) and bool(body) and body[0] is node)


def _walk(tree: ast.AST) -> Iterator[tuple[ast.AST, str, ast.AST]]:
    """Every mutable node with its scope and its innermost enclosing statement, in a fixed order
    (depth first, fields in order); skipping docstrings, annotations, f-strings and raise statements."""

    def visit(node: ast.AST, parent: ast.AST | None, scope: tuple[str, ...],
              statement: ast.AST) -> Iterator[tuple[ast.AST, str, ast.AST]]:
        if _is_docstring(node, parent) or isinstance(node, ast.JoinedStr | ast.Raise):
            return
        if isinstance(node, ast.stmt):
            statement = node
        yield node, ".".join(scope) or "<module>", statement
        inner = (*scope, node.name) if isinstance(node, ast.FunctionDef | ast.ClassDef | ast.AsyncFunctionDef) \
            else scope
        for field, value in ast.iter_fields(node):
            if field in ("annotation", "returns", "decorator_list", "type_comment"):
                continue
            children = value if isinstance(value, list) else [value]
            for child in children:
                if isinstance(child, ast.AST):
                    yield from visit(child, node, inner, statement)

    yield from visit(tree, None, (), tree)


def find_mutants(module_file: Path, source: str) -> list[Mutant]:
    tree = ast.parse(source)
    mutants: list[Mutant] = []
    seen: dict[tuple[str, str, str, str], int] = {}
    for node_index, (node, scope, statement) in enumerate(_walk(tree)):
        for variant_index, (description, mutate) in enumerate(_variants(node)):
            before = ast.unparse(node)
            after = ast.unparse(mutate(node))
            identity = (scope, description, before, after)
            seen[identity] = seen.get(identity, 0) + 1
            lines = (getattr(statement, "lineno", 0), getattr(statement, "end_lineno", 0) or 0)
            mutants.append(Mutant(module_file.name, node_index, variant_index, scope,
                                  getattr(node, "lineno", 0), description, before, after, seen[identity], lines))
    return mutants


def mutated_code(module_file: Path, source: str, mutant: Mutant) -> CodeType:
    """The module's code with one mutant in it, compiled from the ``source`` it was found in
    (so that a file edited during a run cannot shift the mutants)."""
    tree = ast.parse(source)
    for node_index, (node, _scope, _statement) in enumerate(_walk(tree)):
        if node_index == mutant.node_index:
            replacement = _variants(node)[mutant.variant_index][1](node)
            _replace(tree, node, replacement)
            break
    else:
        raise LookupError(f"no node {mutant.node_index} in {module_file}")
    ast.fix_missing_locations(tree)
    return compile(tree, str(module_file), "exec")


def _replace(tree: ast.AST, old: ast.AST, new: ast.AST) -> None:
    for parent in ast.walk(tree):
        for field, value in ast.iter_fields(parent):
            if value is old:
                setattr(parent, field, ast.copy_location(new, old))
                return
            if isinstance(value, list):
                for index, child in enumerate(value):
                    if child is old:
                        value[index] = ast.copy_location(new, old)
                        return
    raise LookupError("node to mutate not found")


# --- running one mutant ------------------------------------------------------------------------


class _MutantFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Serves the mutated code for one module name; every other import goes on as usual."""

    def __init__(self, fullname: str, path: Path, code: CodeType) -> None:
        self.fullname, self.path, self.code = fullname, path, code

    def find_spec(self, fullname: str, path: Sequence[str] | None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        if fullname != self.fullname:
            return None
        return importlib.util.spec_from_loader(fullname, self, origin=str(self.path))

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> None:
        return None

    def exec_module(self, module: ModuleType) -> None:
        module.__file__ = str(self.path)
        exec(self.code, module.__dict__)


def tests_for(module: str, core_tests: Sequence[Path]) -> list[str]:
    """The core's test files, those that import ``module`` first (so ``-x`` stops early)."""
    name = module.removesuffix(".py")
    needles = (f"{PACKAGE}.{name}", f"from {PACKAGE} import {name}")
    direct = [t for t in core_tests if any(n in t.read_text() for n in needles)]
    return [str(t) for t in direct + [t for t in core_tests if t not in direct]]


def _child_run(tests: Sequence[str], finder: _MutantFinder | None, log_fd: int,
               coverage_file: Path | None = None, coverage_source: Path = PACKAGE_DIR) -> int:
    os.dup2(log_fd, 1)
    os.dup2(log_fd, 2)
    sys.stdout = io.TextIOWrapper(os.fdopen(1, "wb", buffering=0), write_through=True)
    sys.stderr = sys.stdout
    if finder is not None:
        sys.meta_path.insert(0, finder)
    import pytest
    from hypothesis import settings

    settings.register_profile("mutation", database=None, derandomize=True, deadline=None)
    settings.load_profile("mutation")
    args = ["-x", "-q", "--no-header", "-p", "no:cacheprovider", "-o", "addopts=", "--rootdir", str(ROOT), *tests]
    if coverage_file is None:
        return int(pytest.main(args))
    import coverage

    cov = coverage.Coverage(data_file=str(coverage_file), source=[str(coverage_source)], config_file=False)
    order: list[str] = []

    class EachTestItsContext:
        """Lines run by a test (its setup, call and teardown) are recorded under its id (its file's
        absolute path and its node id's test part);
        lines run outside any test (imports, collection) under the empty context."""

        @pytest.hookimpl(wrapper=True)
        def pytest_runtest_protocol(self, item: pytest.Item, nextitem: pytest.Item | None) -> object:
            test_id = f"{item.path}::{item.nodeid.split('::', 1)[1]}"  # runnable from anywhere
            order.append(test_id)
            cov.switch_context(test_id)
            try:
                return (yield)
            finally:
                cov.switch_context("")

    cov.start()
    try:
        return int(pytest.main(args, plugins=[EachTestItsContext()]))
    finally:
        cov.stop()
        cov.save()
        coverage_file.with_suffix(".order").write_text("\n".join(order))


def run_once(tests: Sequence[str], finder: _MutantFinder | None, timeout_s: float,
             coverage_file: Path | None = None, coverage_source: Path = PACKAGE_DIR) -> tuple[str, float, str]:
    """Fork, run the tests (with the mutant in place when given); ``(outcome, seconds, log)``.
    Outcome: "survived" (the tests pass), "killed", "timeout", or "error" (pytest found no test
    or could not start). With ``coverage_file``, also record which test runs which line of the core
    there (see :class:`Reach`)."""
    read_fd, write_fd = os.pipe()
    started = time.monotonic()
    pid = os.fork()
    if pid == 0:  # the child
        os.close(read_fd)
        code = 3
        try:
            code = _child_run(tests, finder, write_fd, coverage_file, coverage_source)
        finally:
            os._exit(code)
    os.close(write_fd)
    chunks: list[bytes] = []
    deadline = started + timeout_s
    status: int | None = None
    while status is None:
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            os.close(read_fd)
            return "timeout", time.monotonic() - started, b"".join(chunks).decode(errors="replace")
        ready, _, _ = select.select([read_fd], [], [], min(remaining, 0.5))
        if ready:
            data = os.read(read_fd, 65536)
            if data:
                chunks.append(data)
                continue
        done, wait_status = os.waitpid(pid, os.WNOHANG)
        if done:
            status = os.waitstatus_to_exitcode(wait_status)
    while data := os.read(read_fd, 65536):
        chunks.append(data)
    os.close(read_fd)
    seconds = time.monotonic() - started
    log = b"".join(chunks).decode(errors="replace")
    if status == 0:
        return "survived", seconds, log
    if status in (1, 2, 3) or status < 0:  # failed, collection error (a broken module), crash, signal
        return "killed", seconds, log
    return "error", seconds, log


# --- which tests can reach a mutant --------------------------------------------------------------


@dataclass(frozen=True)
class Reach:
    """Which tests ran each line of the core, from one unmutated run under coverage.

    A test that never runs a mutant's statement runs exactly as without the mutant, so only the
    tests that ran it need to run: a mutant they kill is killed. The converse is not certain (a
    statement run once for many tests, as a module-scoped fixture or a module imported inside a
    test, is recorded for the first of them only), so a mutant that survives them is run again
    on every test before it is called a survivor. A statement also run outside any test (at
    import) is run on every test at once."""

    lines: dict[str, dict[int, frozenset[str]]]  # module file name -> line -> node ids
    order: dict[str, int]  # node id -> its place in the unmutated run

    @classmethod
    def read(cls, coverage_file: Path) -> Reach:
        from coverage import CoverageData

        data = CoverageData(basename=str(coverage_file))
        data.read()
        lines: dict[str, dict[int, frozenset[str]]] = {}
        for measured in data.measured_files():
            by_line = data.contexts_by_lineno(measured)
            lines[Path(measured).name] = {line: frozenset(ids) for line, ids in by_line.items()}
        ran = coverage_file.with_suffix(".order").read_text().splitlines()
        return cls(lines, {node_id: index for index, node_id in enumerate(ran)})

    def tests_for(self, mutant: Mutant) -> list[str] | None:
        """The node ids of the tests that ran the mutant's statement, in their order; None where a
        line of it also ran outside any test (then every test must run)."""
        by_line = self.lines.get(mutant.module, {})
        first, last = mutant.statement_lines
        ids: set[str] = set()
        for line in range(first, last + 1):
            ids |= by_line.get(line, frozenset())
        if "" in ids:
            return None
        return sorted(ids, key=lambda node_id: self.order.get(node_id, len(self.order)))


# --- equivalents and the report ------------------------------------------------------------------


def load_equivalents(path: Path = EQUIVALENTS_FILE) -> dict[str, str]:
    if not path.exists():
        return {}
    data = tomllib.loads(path.read_text())
    out: dict[str, str] = {}
    for entry in data.get("equivalent", []):
        key, why = entry.get("key"), entry.get("why")
        if not isinstance(key, str) or not isinstance(why, str) or not why.strip():
            raise ValueError(f"{path}: every [[equivalent]] needs a key and a why, got {entry!r}")
        out[key] = why
    return out


def modules(selected: Sequence[str]) -> list[Path]:
    found = sorted(p for p in PACKAGE_DIR.glob("*.py"))
    if not selected:
        return found
    wanted = {name.removesuffix(".py") for name in selected}
    unknown = wanted - {p.stem for p in found}
    if unknown:
        raise SystemExit(f"no such module in {PACKAGE_DIR}: {', '.join(sorted(unknown))}")
    return [p for p in found if p.stem in wanted]


def core_test_files() -> list[Path]:
    files = sorted((ROOT / "tests" / "tracking").rglob("test_*.py"))
    files += [ROOT / name for name in LEGACY_CORE_TESTS if (ROOT / name).exists()]
    return files


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("modules", nargs="*", help="module names in service/tracking/ (default: all)")
    parser.add_argument("--list", action="store_true", help="list the mutants and their keys, run nothing")
    parser.add_argument("--fail-under", type=float, default=None,
                        help="exit 1 if any module scores below this percentage")
    parser.add_argument("--show-killed", action="store_true", help="also print each killed mutant")
    args = parser.parse_args(argv)

    os.chdir(ROOT)
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    equivalents = load_equivalents()
    files = modules(args.modules)
    sources = {f: f.read_text() for f in files}
    plan = {f: find_mutants(f, sources[f]) for f in files}
    if args.list:
        for f, mutants in plan.items():
            for m in mutants:
                mark = "  [equivalent]" if m.key() in equivalents else ""
                print(f"{f.name}:{m.line}: {m.description:14} {m.key()}{mark}")
        return 0

    # Import the heavy third-party libraries once; every child inherits them.
    import hypothesis  # noqa: F401
    import pytest  # noqa: F401

    core_tests = core_test_files()
    with tempfile.TemporaryDirectory(prefix="neurotrack-mutation-") as scratch:
        coverage_file = Path(scratch) / "coverage"
        outcome, baseline_s, log = run_once([str(t) for t in core_tests], None, 600.0, coverage_file)
        if outcome != "survived":
            print(log)
            print("the core's tests fail without any mutant: fix them first")
            return 2
        reach = Reach.read(coverage_file)
    timeout_s = TIMEOUT_FACTOR * baseline_s + TIMEOUT_MARGIN_S
    total = sum(len(m) for m in plan.values())
    print(f"{total} mutants over {len(files)} modules; tests: {len(core_tests)} files, {len(reach.order)} tests "
          f"({baseline_s:.1f} s unmutated under coverage, timeout {timeout_s:.0f} s)", flush=True)
    selected_runs = confirming_runs = 0

    run_started = time.monotonic()
    rows: list[tuple[str, int, int, int, int, float | None]] = []
    used_equivalents: set[str] = set()
    surviving: list[Mutant] = []
    worst = 100.0
    for f, mutants in plan.items():
        tests = tests_for(f.name, core_tests)
        fullname = f"{PACKAGE}.{f.stem}"
        killed = equivalent = survived = 0
        for m in mutants:
            key = m.key()
            finder = _MutantFinder(fullname, f, mutated_code(f, sources[f], m))
            reaching = reach.tests_for(m)
            result = "survived"
            if reaching:  # first only the tests that ran the mutant's statement
                selected_runs += 1
                result, _seconds, log = run_once(reaching, finder, timeout_s)
                if result == "error":
                    print(f"  note: the tests reaching {key} could not run alone; running them all")
                    result = "survived"
            # Reached at import, by no test, or survived those that reach it: all tests (but a listed
            # equivalent that survived the tests reaching it does not count either way).
            if result == "survived" and (reaching is None or key not in equivalents):
                confirming_runs += bool(reaching)
                result, _seconds, log = run_once(tests, finder, timeout_s)
            if result == "error":
                print(log)
                raise SystemExit(f"pytest could not run for {key}")
            if key in equivalents:
                used_equivalents.add(key)
                equivalent += 1
                if result != "survived":
                    print(f"  note: listed as equivalent but {result}: {key}")
                continue
            if result == "survived":
                survived += 1
                surviving.append(m)
                print(f"  SURVIVED {f.name}:{m.line} {key}", flush=True)
            else:
                killed += 1
                if args.show_killed:
                    print(f"  {result} {f.name}:{m.line} {key}")
        scored = killed + survived
        score = 100.0 * killed / scored if scored else None
        if score is not None:
            worst = min(worst, score)
        rows.append((f.name, len(mutants), killed, equivalent, survived, score))
        print(f"{f.name}: {killed}/{scored} killed, {equivalent} equivalent", flush=True)

    print()
    print("| module | mutants | killed | equivalent | survived | score without equivalents |")
    print("|---|---|---|---|---|---|")
    for name, count, killed, equivalent, survived, score in rows:
        shown = "n/a (no mutants)" if score is None else f"{score:.1f} %"
        print(f"| {name} | {count} | {killed} | {equivalent} | {survived} | {shown} |")
    all_killed = sum(r[2] for r in rows)
    all_scored = sum(r[2] + r[4] for r in rows)
    if all_scored:
        print(f"| all | {sum(r[1] for r in rows)} | {all_killed} | {sum(r[3] for r in rows)} | "
              f"{sum(r[4] for r in rows)} | {100.0 * all_killed / all_scored:.1f} % |")
    print(f"({time.monotonic() - run_started:.0f} s; {selected_runs} mutants first run on the tests that reach "
          f"their statement, {confirming_runs} of them then on every test)")
    if surviving:
        print("\nsurviving mutants:")
        for m in surviving:
            print(f"  {m.module}:{m.line}  {m.key()}")
    names = {f.name for f in files}
    stale = [k for k in equivalents if k.split("::", 1)[0] in names and k not in used_equivalents]
    if stale:
        print("\nlisted equivalents that match no mutant any more (the code changed; review them):")
        for key in stale:
            print(f"  {key}")
    if args.fail_under is not None and worst < args.fail_under:
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
