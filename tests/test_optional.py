"""Optional dependencies: one place detects them, the ImportError says what to install."""

import pytest

from mkgrid import _optional


def test_missing_module_names_what_to_install(monkeypatch):
    assert not _optional.available("mkgrid_no_such_module")
    with pytest.raises(ImportError, match="pip install mkgrid_no_such_module"):
        _optional.require("mkgrid_no_such_module")
    monkeypatch.setitem(_optional.EXTRAS, "mkgrid_no_such_module", "fem")
    with pytest.raises(ImportError, match=r"pip install 'mkgrid\[fem\]'"):
        _optional.require("mkgrid_no_such_module")


def test_present_module_is_returned():
    import numpy

    assert _optional.available("numpy") and _optional.require("numpy") is numpy
