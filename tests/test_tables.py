"""Numeric tables read from files."""

import pytest

from telemu.common.tables import read_numbers


def test_read_numbers_skips_a_header_comments_and_blank_lines(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("# made by hand\nt,theta,extra\n\n0, 1.5, x\n2,-3\n")
    assert read_numbers(path, 2) == [(0.0, 1.5), (2.0, -3.0)]
    assert read_numbers(path, 1) == [(0.0,), (2.0,)]


def test_read_numbers_names_the_bad_line(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("t,theta\n0,0\n1\n")
    with pytest.raises(ValueError, match="line 3"):
        read_numbers(path, 2)
    path.write_text("a,b\nc,d\n")  # only one header line is allowed
    with pytest.raises(ValueError, match="line 2"):
        read_numbers(path, 2)
