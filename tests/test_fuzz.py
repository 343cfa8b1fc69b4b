"""Every parser of outside input under seeded mutations of valid inputs (``tools/fuzz.py``): each case reads or raises
that parser's InputError (naming the file for the file readers), never another exception nor a hang.
``python -m tools.fuzz`` runs 10 000 cases per parser; the suite runs a few hundred."""
import random

import pytest

from tools.fuzz import TARGETS

CASES = {"config file": 100, "config overrides": 150}  # each loads and validates a whole config: slower


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    made = {}

    def get(name):
        if name not in made:
            made[name] = TARGETS[name].make(tmp_path_factory.mktemp("pristine") / "input")
        return made[name]

    return get


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_a_mutated_input_reads_or_is_rejected_with_its_error(pristine, tmp_path, name):
    target, source = TARGETS[name], pristine(name)
    outcomes = set()
    for seed in range(CASES.get(name, 300)):
        outcomes.add(target.case(source, tmp_path / f"case_{seed}", random.Random(seed)))
    assert outcomes <= {"read", "rejected"} and "rejected" in outcomes

