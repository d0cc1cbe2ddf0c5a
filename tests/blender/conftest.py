"""Fixtures shared by the Blender tests (the extension fixtures live in tests/conftest.py)."""
import tempfile

import pytest


@pytest.fixture
def private_tmp(tmp_path, monkeypatch):
    """A temporary-files folder of this test alone, so leftovers are seen (and others' are not)."""
    folder = tmp_path / "tmp"
    folder.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    return folder
