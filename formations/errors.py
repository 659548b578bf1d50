"""Errors of the formations package."""


class FormationError(ValueError):
    """A formation, assignment or plan breaks a constraint; the message says which and by how much."""
