"""Every exercise check passes the teachers' answer and fails wrong ones and answers that do no work.

A check is graded in two parts: the visible check in ``course.checks`` (students have it) and,
where there is one, the hidden test of the same name in ``course.hidden`` (the exact values;
only the teacher has it). An answer passes when both pass.
"""

from __future__ import annotations

import functools
import inspect
import traceback

import pytest

from course import checks
from course import hidden
from course.wrong_answers import EXERCISES


def _grade(name: str, answer: tuple) -> None:
    """Run the visible check, then the hidden test, of exercise ``name`` on ``answer``."""
    checks_of = [getattr(checks, name)] + ([getattr(hidden, name)] if hasattr(hidden, name) else [])
    for check in checks_of:
        check(*answer)


def test_every_check_of_smlib_exercises_has_registered_answers():
    names = {name for name in dir(checks) if name.startswith("check_")}
    assert names == set(EXERCISES), f"checks without answers: {sorted(names - set(EXERCISES))}"
    assert {name for name in dir(hidden) if name.startswith("check_")} <= names, "a hidden test without a check"


def test_every_check_has_answers_that_do_no_work():
    missing = sorted(name for name, entry in EXERCISES.items() if len(entry.get("no_work", {})) < 4)
    assert not missing, f"checks without alias, default-argument, partial and closure answers: {missing}"


@pytest.mark.parametrize("name", sorted(EXERCISES))
def test_the_right_answer_passes(name):
    for answer in EXERCISES[name]["right"]:
        _grade(name, answer)


WRONG = [(name, label) for name, entry in sorted(EXERCISES.items()) for label in entry["wrong"]]


@pytest.mark.parametrize("name, label", WRONG, ids=[f"{n}: {label}" for n, label in WRONG])
def test_a_wrong_answer_fails_and_says_what_is_wrong(name, label):
    with pytest.raises(AssertionError) as error:
        _grade(name, EXERCISES[name]["wrong"][label])
    assert str(error.value) and "\n" not in str(error.value), "a failing check says in one line what is wrong"


@pytest.mark.parametrize("name", sorted(EXERCISES))
def test_calling_the_library_fails(name):
    with pytest.raises(checks.ExerciseError, match="write this one yourself"):
        _grade(name, EXERCISES[name]["library"])


NO_WORK = [(name, label) for name, entry in sorted(EXERCISES.items()) for label in entry.get("no_work", {})]


@pytest.mark.parametrize("name, label", NO_WORK, ids=[f"{n}: {label}" for n, label in NO_WORK])
def test_an_answer_that_reaches_the_library_fails(name, label):
    answer = EXERCISES[name]["no_work"][label]
    for check in [getattr(checks, name)] + ([getattr(hidden, name)] if hasattr(hidden, name) else []):
        with pytest.raises(checks.ExerciseError, match="write this one yourself"):
            check(*answer)


def _switch_off_lists() -> list[str]:
    """Every dotted name a check switches off, read from the checks' source."""
    import re

    source = inspect.getsource(checks) + inspect.getsource(hidden)
    return sorted(set(re.findall(r'"(smlib(?:\.\w+)+)"', source)))


def test_the_checks_switch_off_public_smlib_names_only():
    names = _switch_off_lists()
    assert len(names) > 40
    private = [name for name in names if any(part.startswith("_") for part in name.split("."))]
    assert not private, f"switch-off lists name private smlib internals: {private}"
    for name in names:
        with checks.unavailable(name):  # each resolves to smlib code
            pass


def test_unavailable_switches_a_function_off_under_every_name_and_puts_it_back():
    import smlib.data
    import smlib.diffusion
    import smlib.windows

    original, code = smlib.windows.make_windows, smlib.windows.make_windows.__code__
    alias = smlib.windows.make_windows
    diffusion = smlib.diffusion.Diffusion()
    bound = diffusion.q_sample
    reach = {"an alias": lambda: alias(None), "a module that imports it": lambda: smlib.data.window_clips(None),
             "a partial": functools.partial(original, None), "a bound method saved before": lambda: bound(None, 0),
             "a default argument": lambda f=original: f(None), "a class": lambda: smlib.diffusion.Diffusion()}
    with checks.unavailable("smlib.windows.make_windows", "smlib.windows.window_clips",
                            "smlib.diffusion.Diffusion.q_sample", "smlib.diffusion.Diffusion"):
        for what, call in reach.items():
            with pytest.raises(checks.ExerciseError, match="switched off"):
                call()
    assert smlib.windows.make_windows is original and original.__code__ is code
    assert bound(torch_zeros(), 0).shape == (1,)
    with pytest.raises(ZeroDivisionError):
        with checks.unavailable("smlib.windows.make_windows"):
            1 / 0
    assert original.__code__ is code


def torch_zeros():
    import torch

    return torch.zeros(1)


def test_unavailable_refuses_what_is_not_smlib_code():
    with pytest.raises(checks.ExerciseError, match="not a function, method or class of smlib"):
        with checks.unavailable("smlib.diffusion.torch"):
            pass
    with pytest.raises(checks.ExerciseError, match="no such smlib function"):
        with checks.unavailable("smlib.diffusion.no_such_function"):
            pass


def test_a_failing_check_shows_one_line_and_none_of_its_source():
    name, label = "check_acceleration_loss", "a sum instead of a mean"
    with pytest.raises(checks.ExerciseError) as error:
        _grade(name, EXERCISES[name]["wrong"][label])
    rendered = error.value._render_traceback_()  # what IPython (a notebook, nbgrader) shows
    assert len(rendered) == 1 and rendered[0].startswith("ExerciseError: ") and "hint" in rendered[0]
    source = inspect.getsource(getattr(checks, name)) + inspect.getsource(getattr(hidden, name))
    lines = {line.strip() for line in source.splitlines() if len(line.strip()) > 12}
    shown = rendered + traceback.format_exception_only(type(error.value), error.value)
    assert not [line for line in lines if any(line in text for text in shown)]


def test_the_installed_library_ships_no_reference_answer():
    import importlib.util

    assert importlib.util.find_spec("smlib.exercises") is None
    for name in ("_reference_windows", "_posterior_closed_form", "_ddim_step_float64", "_fid_by_eigen"):
        assert not hasattr(checks, name), f"course.checks (the students' copy) still holds {name}"


def test_a_notebook_shows_a_failing_check_as_its_one_line():
    """IPython (a notebook kernel, nbgrader's autograde) prints the line and no traceback."""
    import contextlib
    import io

    interactiveshell = pytest.importorskip("IPython.core.interactiveshell")
    shell = interactiveshell.InteractiveShell.instance()
    shown = io.StringIO()
    with contextlib.redirect_stdout(shown), contextlib.redirect_stderr(shown):
        result = shell.run_cell("from course import checks\nchecks.check_quat_mul(lambda a, b: a)")
    assert isinstance(result.error_in_exec, checks.ExerciseError)
    lines = shown.getvalue().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ExerciseError: quat_mul(identity, q): wrong value"), lines
