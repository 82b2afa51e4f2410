"""Every error on bad input is a SmlibError (a ValueError) that names what is at fault (smlib.errors)."""

import pytest

from smlib import errors


@pytest.mark.parametrize("kind", [errors.BVHError, errors.DataError, errors.CheckpointError,
                                  errors.TrainingError, errors.EvaluationError])
def test_every_error_is_a_smlib_error_and_a_value_error(kind):
    assert issubclass(kind, errors.SmlibError) and issubclass(kind, ValueError)


def test_bvh_error_names_file_and_line():
    error = errors.BVHError("walk.bvh", "expected 96 values, got 95", line=212)
    assert str(error) == "walk.bvh:212: expected 96 values, got 95" and (error.path, error.line) == ("walk.bvh", 212)
    assert str(errors.BVHError("walk.bvh", "no MOTION section")) == "walk.bvh: no MOTION section"
