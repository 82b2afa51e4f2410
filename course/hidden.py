from course.checks import ExerciseError  # noqa: F401  (placeholder until the hidden tests move here)
