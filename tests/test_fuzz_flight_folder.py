"""The flight folder's readers under mutated input (``tools/fuzz.py``): bit flips, truncation, inserted bytes, random
JSON values in the manifest and flight file, files swapped for folders. Every case either reads or raises
FlightFormatError naming a file of the folder: never another exception. ``python -m tools.fuzz`` runs 10 000."""
import pytest

from tools.fuzz import flight_folder_case, make_pristine


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    return make_pristine(tmp_path_factory.mktemp("pristine") / "flight")


@pytest.mark.parametrize("seed", range(300))
def test_a_mutated_flight_folder_reads_or_is_rejected_naming_the_file(pristine, tmp_path, seed):
    assert flight_folder_case(pristine, tmp_path / "flight", seed) in ("read", "rejected")
