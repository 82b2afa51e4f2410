"""Every exercise check passes the teachers' answer and fails wrong ones, including "just call smlib"."""

from __future__ import annotations

import pytest

from course.wrong_answers import EXERCISES
from course import checks as exercises


def test_every_check_of_smlib_exercises_has_registered_answers():
    checks = {name for name in dir(exercises) if name.startswith("check_")}
    assert checks == set(EXERCISES), f"checks without answers: {sorted(checks - set(EXERCISES))}"


@pytest.mark.parametrize("name", sorted(EXERCISES))
def test_the_right_answer_passes(name):
    entry = EXERCISES[name]
    for answer in entry["right"]:
        entry["check"](*answer)


WRONG = [(name, label) for name, entry in sorted(EXERCISES.items()) for label in entry["wrong"]]


@pytest.mark.parametrize("name, label", WRONG, ids=[f"{n}: {label}" for n, label in WRONG])
def test_a_wrong_answer_fails_and_says_what_was_expected(name, label):
    entry = EXERCISES[name]
    with pytest.raises(AssertionError) as error:
        entry["check"](*entry["wrong"][label])
    assert str(error.value), "a failing check must say what was expected"


@pytest.mark.parametrize("name", sorted(EXERCISES))
def test_calling_the_library_fails(name):
    entry = EXERCISES[name]
    with pytest.raises(exercises.ExerciseError, match="write this one yourself"):
        entry["check"](*entry["library"])


def test_unavailable_switches_a_function_off_everywhere_and_puts_it_back():
    import smlib.data
    import smlib.windows

    original = smlib.windows.make_windows
    with exercises.unavailable("smlib.windows.make_windows"):
        for module in (smlib.windows, smlib.data):  # the definition and a re-export
            with pytest.raises(exercises.ExerciseError, match="switched off"):
                module.make_windows(None)
    assert smlib.windows.make_windows is original and smlib.data.make_windows is original
    with pytest.raises(ZeroDivisionError):
        with exercises.unavailable("smlib.windows.make_windows"):
            1 / 0
    assert smlib.windows.make_windows is original
