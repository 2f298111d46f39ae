"""Test setup: the dataset comes from CROWDNAV_DATA_DIR (CI sets it to ../shared/data)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

import crowdnav_py


def _data_dir() -> Path | None:
    d = os.environ.get("CROWDNAV_DATA_DIR")
    if d and (Path(d) / "hbs.csv").is_file():
        return Path(d)
    here = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
    return here if (here / "hbs.csv").is_file() else None


DATA_DIR = _data_dir()
if DATA_DIR is None:
    raise pytest.UsageError("hbs.csv not found: set CROWDNAV_DATA_DIR (CI sets it to ../shared/data)")
os.environ["CROWDNAV_DATA_DIR"] = str(DATA_DIR)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    assert DATA_DIR is not None
    return DATA_DIR


@pytest.fixture()
def pkg():
    return crowdnav_py
