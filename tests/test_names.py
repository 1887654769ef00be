"""File names from user text: safe, distinct, and never outside the output folder."""

import os

import pytest

from slrigid.errors import InputError
from slrigid.io.names import MAX_STEM, inside, safe_stem

HOSTILE = ["../../../x", "/some/dir/NAME", "a/b", "..", ".", ".hidden", "", "cam\0x", "c:\\win",
           "日本語", "a" * 300, "space name", "-", "con"]


def test_plain_names_are_kept():
    for name in ["cam0", "left", "left_camera-2", "board.v2"]:
        assert safe_stem(name) == name


@pytest.mark.parametrize("name", HOSTILE)
def test_hostile_names_give_plain_stems(name):
    stem = safe_stem(name)
    assert stem and "/" not in stem and "\\" not in stem and "\0" not in stem
    assert not stem.startswith(".")
    assert len(stem) <= MAX_STEM + 9
    assert inside("/tmp", stem + ".png").parent == inside("/tmp", "x").parent


def test_distinct_names_give_distinct_stems():
    names = ["a/b", "a_b", "a b", "a:b", "a\\b", "../a_b"]
    assert len({safe_stem(n) for n in names}) == len(names)


@pytest.mark.parametrize("bad", ["../x", "/etc/passwd", "a/b", "..", "", "x\0"])
def test_inside_refuses_paths(tmp_path, bad):
    with pytest.raises(InputError):
        inside(tmp_path, bad)


def test_inside_refuses_symlink_out(tmp_path):
    (tmp_path / "out").mkdir()
    os.symlink(tmp_path / "elsewhere.png", tmp_path / "out" / "cam.png")
    with pytest.raises(InputError, match="symbolic link"):
        inside(tmp_path / "out", "cam.png")
