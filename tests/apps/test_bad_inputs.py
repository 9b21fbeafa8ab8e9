"""Every case of the bad-input catalogue (:mod:`.bad_inputs`) ends cleanly:
its exit status, one ``error:`` line that says what and where, no
traceback, no payload run, nothing outside ``--out`` changed."""

import pytest

from testkit.bad_inputs import CASES, make_samples, run_case


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    return make_samples(tmp_path_factory.mktemp("samples"))


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_a_bad_input_ends_cleanly(case, samples, tmp_path):
    outcome = run_case(case, samples, tmp_path / "work")
    assert not outcome.problems(case), (outcome.problems(case), outcome.stderr[-2000:], outcome.stdout[-500:])
