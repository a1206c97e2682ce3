"""Fixtures shared by several test modules."""
import pytest

from ultrahit.anatomy import Subject, standard_views


@pytest.fixture(scope="session")
def anat():
    """The standard subject's anatomy (voxelised once per test run)."""
    return Subject.standard().anatomy()


@pytest.fixture(scope="session")
def views(anat):
    """Named standard probe poses of the standard subject."""
    return standard_views(anat)
