"""The mutation tool itself: which mutants it makes, that its keys survive edits
elsewhere in a file, that a mutant really replaces the module in the tests' process
(and only there), and that the list of equivalents names real mutants."""

from __future__ import annotations

import importlib.util
import sys
import textwrap
from pathlib import Path
from types import ModuleType

import pytest

HERE = Path(__file__).resolve().parent


def _load_tool() -> ModuleType:
    spec = importlib.util.spec_from_file_location("neurotrack_mutate", HERE / "mutate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


mutate = _load_tool()

SAMPLE = textwrap.dedent('''
    """A docstring is not mutated."""
    LIMIT = 2.0


    def clamp(x: float, lo: float) -> float:
        """Neither is this one."""
        if x < lo and not x == 0:
            raise ValueError(f"below {lo - 1}")
        return min(x * LIMIT, -x) + (x if x >= 1 else 0) ** 2
''')


def mutants_of(source: str, tmp_path: Path) -> list:  # type: ignore[type-arg]
    file = tmp_path / "sample.py"
    file.write_text(source)
    return mutate.find_mutants(file, source)


def test_the_mutants_of_a_small_module(tmp_path: Path) -> None:
    keys = [m.key() for m in mutants_of(SAMPLE, tmp_path)]
    scope = "sample.py::clamp::"
    expected = [
        "sample.py::<module>::2.0 => 3.0",
        f"{scope}x < lo and (not x == 0) => x < lo or not x == 0",
        f"{scope}x < lo => x <= lo",
        f"{scope}x < lo => x >= lo",
        f"{scope}not x == 0 => x == 0",
        f"{scope}x == 0 => x != 0",
        f"{scope}0 => 1",
        f"{scope}min(x * LIMIT, -x) + (x if x >= 1 else 0) ** 2 => min(x * LIMIT, -x) - (x if x >= 1 else 0) ** 2",
        f"{scope}min(x * LIMIT, -x) => max(x * LIMIT, -x)",
        f"{scope}x * LIMIT => x / LIMIT",
        f"{scope}-x => x",
        f"{scope}(x if x >= 1 else 0) ** 2 => (x if x >= 1 else 0) * 2",
        f"{scope}x >= 1 => x > 1",
        f"{scope}x >= 1 => x < 1",
        f"{scope}1 => 2",
        f"{scope}0 => 1 #2",
        f"{scope}2 => 3",
    ]
    assert keys == expected  # nothing from the docstrings, the annotations or the raise


def test_keys_do_not_depend_on_line_numbers(tmp_path: Path) -> None:
    shifted = "import math\n\n\n" + SAMPLE
    before = [m.key() for m in mutants_of(SAMPLE, tmp_path)]
    after = [m.key() for m in mutants_of(shifted, tmp_path)]
    assert before == after


def test_a_mutant_replaces_the_module_only_in_the_child(tmp_path: Path) -> None:
    (tmp_path / "nt_mut_sample.py").write_text("def double(x):\n    return x * 2\n")
    test_file = tmp_path / "test_nt_mut_sample.py"
    test_file.write_text("from nt_mut_sample import double\n\n\ndef test_double():\n    assert double(3) == 6\n")
    sys.path.insert(0, str(tmp_path))
    try:
        source = (tmp_path / "nt_mut_sample.py").read_text()
        [mutant, const] = mutate.find_mutants(tmp_path / "nt_mut_sample.py", source)
        assert mutant.after == "x / 2" and const.after == "3"
        outcome, _, _ = mutate.run_once([str(test_file)], None, 60.0)
        assert outcome == "survived"
        for m in (mutant, const):
            finder = mutate._MutantFinder("nt_mut_sample", tmp_path / "nt_mut_sample.py",
                                          mutate.mutated_code(tmp_path / "nt_mut_sample.py", source, m))
            outcome, _, log = mutate.run_once([str(test_file)], finder, 60.0)
            assert outcome == "killed", log
        assert (tmp_path / "nt_mut_sample.py").read_text() == source  # the file is never touched
    finally:
        sys.path.remove(str(tmp_path))


def test_a_mutant_that_hangs_is_killed_by_the_timeout(tmp_path: Path) -> None:
    (tmp_path / "nt_mut_loop.py").write_text("def wait(n):\n    while n > 0:\n        n -= 1\n    return n\n")
    test_file = tmp_path / "test_nt_mut_loop.py"
    test_file.write_text("from nt_mut_loop import wait\n\n\ndef test_wait():\n    assert wait(3) == 0\n")
    sys.path.insert(0, str(tmp_path))
    try:
        source = (tmp_path / "nt_mut_loop.py").read_text()
        hang = next(m for m in mutate.find_mutants(tmp_path / "nt_mut_loop.py", source) if m.after == "n += 1")
        finder = mutate._MutantFinder("nt_mut_loop", tmp_path / "nt_mut_loop.py",
                                      mutate.mutated_code(tmp_path / "nt_mut_loop.py", source, hang))
        outcome, _, _ = mutate.run_once([str(test_file)], finder, 3.0)
        assert outcome == "timeout"
    finally:
        sys.path.remove(str(tmp_path))


def test_every_listed_equivalent_has_a_reason_and_names_a_module_of_the_core() -> None:
    equivalents = mutate.load_equivalents()
    assert equivalents
    modules = {p.name for p in mutate.PACKAGE_DIR.glob("*.py")}
    for key, why in equivalents.items():
        assert key.split("::", 1)[0] in modules, key
        assert len(why) > 20, key


def test_a_list_entry_without_a_reason_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "equivalents.toml"
    bad.write_text('[[equivalent]]\nkey = "metrics.py::x::a => b"\nwhy = " "\n')
    with pytest.raises(ValueError, match="needs a key and a why"):
        mutate.load_equivalents(bad)


def test_a_mutant_runs_first_on_the_tests_that_reach_its_statement(tmp_path: Path) -> None:
    pytest.importorskip("coverage")
    package = tmp_path / "src"
    package.mkdir()
    module = package / "nt_mut_reach.py"
    module.write_text("SCALE = 5\n\n\ndef double(x):\n    return x * SCALE\n\n\ndef halve(x):\n"
                      "    if x > 0:\n        return x / 2\n    return 0.0\n")
    test_file = tmp_path / "test_nt_mut_reach.py"
    test_file.write_text("import pytest\nfrom nt_mut_reach import double, halve\n\n\n"
                         "def test_double():\n    assert double(3) == 15\n\n\n"
                         "@pytest.mark.parametrize('x', [4.0, -1.0])\ndef test_halve(x):\n"
                         "    assert halve(x) == max(x, 0.0) / 2\n")
    sys.path.insert(0, str(package))
    try:
        coverage_file = tmp_path / "coverage"
        outcome, _, log = mutate.run_once([str(test_file)], None, 60.0, coverage_file, package)
        assert outcome == "survived", log
        reach = mutate.Reach.read(coverage_file)
        by_after = {m.after: m for m in mutate.find_mutants(module, module.read_text())}
        node = str(test_file)
        assert reach.tests_for(by_after["x / SCALE"]) == [f"{node}::test_double"]
        # The `if` statement's lines hold its body: both cases of halve reach it, in their order.
        assert reach.tests_for(by_after["x <= 0"]) == [f"{node}::test_halve[4.0]", f"{node}::test_halve[-1.0]"]
        assert reach.tests_for(by_after["x * 2"]) == [f"{node}::test_halve[4.0]"]  # x / 2, only for x > 0
        assert reach.tests_for(by_after["6"]) is None  # SCALE = 5 runs at import: every test must run
    finally:
        sys.path.remove(str(package))
        sys.modules.pop("nt_mut_reach", None)
