"""The course around the notebooks: the exercises' self-checks, student copies, nbgrader metadata.

Not part of the installed ``smlib`` package: the notebooks import it from the folder beside them
(``sys.path.insert(0, "..")``), and ``python -m course`` runs its tools from the repository root.
"""
