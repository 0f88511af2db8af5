from tests import mutants


def test_every_mutant_still_fits_the_code():
    # The mutation check itself runs before a release (python -m tests.mutants); this keeps its
    # snippets in step with the code in the meantime.
    assert mutants.check_snippets() == []


def test_a_snippet_that_no_longer_matches_is_reported(tmp_path):
    problems = mutants.check_snippets(tmp_path)  # an empty tree: no source file, no test file
    assert len([p for p in problems if "not once" in p]) == len(mutants.MUTANTS)


def test_a_test_that_no_longer_exists_is_reported(tmp_path):
    mutant = next(m for m in mutants.MUTANTS if any("::" in test for test in m.tests))
    file, _, name = next(test for test in mutant.tests if "::" in test).partition("::")
    (tmp_path / file).parent.mkdir(parents=True)
    (tmp_path / file).write_text(f"def {name}_renamed():\n    pass\n")
    assert f"{mutant.name}: {file} has no test {name}" in mutants.check_snippets(tmp_path)
