import pytest

from eebench.budget import Budget
from eebench.errors import EEBenchError


def test_parse_forms():
    assert Budget.parse("16,24,3") == Budget(16, 24, 3)
    assert Budget.parse(" (8, 8, 3) ") == Budget(8, 8, 3)
    assert str(Budget(16, 24, 3)) == "(16,24,3)"
    assert Budget(16, 24, 3).as_list() == [16, 24, 3]


@pytest.mark.parametrize("text", ["16,24", "a,b,c", "1,2,3,4", "", "16;24;3"])
def test_parse_rejects_with_one_line(text):
    with pytest.raises(EEBenchError) as err:
        Budget.parse(text)
    assert "\n" not in str(err.value) and "V,A,D" in str(err.value)


def test_validate_accepts_full_and_exit_depths():
    for b in [Budget(32, 32, 10), Budget(16, 24, 3), Budget(8, 32, 1)]:
        assert b.validate(32, 32, [8, 16, 24], [8, 16, 24]) is b


@pytest.mark.parametrize(
    "budget, fragment",
    [
        (Budget(33, 32, 10), "V=33 is not one of [8, 16, 24, 32]"),
        (Budget(12, 32, 10), "V=12 is not one of [8, 16, 24, 32]"),
        (Budget(32, 0, 10), "A=0 is not one of [8, 16, 24, 32]"),
        (Budget(32, 32, 0), "D=0 must be >= 1"),
    ],
)
def test_impossible_budget_lists_valid_depths(budget, fragment):
    with pytest.raises(EEBenchError) as err:
        budget.validate(32, 32, [8, 16, 24], [8, 16, 24])
    message = str(err.value)
    assert fragment in message and "\n" not in message
