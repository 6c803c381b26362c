"""resolve_under: containment of user paths in a root (real folders and symlinks in tmp_path)."""

from __future__ import annotations

import os

import pytest

from shared.errors import PathOutsideRootError
from shared.paths import check_tree_under, resolve_under


@pytest.fixture
def root(tmp_path):
    (tmp_path / "root" / "cmu" / "walk").mkdir(parents=True)
    (tmp_path / "outside").mkdir()
    return tmp_path / "root"


def test_relative_path_resolves_inside(root):
    assert resolve_under(root, "cmu/walk") == (root / "cmu" / "walk").resolve()


def test_path_that_does_not_exist_yet_resolves(root):
    assert resolve_under(root, "runs/new/out") == root.resolve() / "runs" / "new" / "out"


def test_dotdot_inside_the_root_is_fine(root):
    assert resolve_under(root, "cmu/walk/../walk") == (root / "cmu" / "walk").resolve()


@pytest.mark.parametrize("user_path", ["../outside", "cmu/../../outside", "..", "cmu/walk/../../../x"])
def test_dotdot_escape_is_refused(root, user_path):
    with pytest.raises(PathOutsideRootError) as e:
        resolve_under(root, user_path)
    assert e.value.fields == {"path": user_path, "reason": "outside root"}


@pytest.mark.parametrize("user_path", ["/etc/passwd", "/"])
def test_absolute_path_is_refused(root, user_path):
    with pytest.raises(PathOutsideRootError) as e:
        resolve_under(root, user_path)
    assert e.value.fields["reason"] == "absolute"


def test_absolute_path_inside_the_root_is_refused_too(root):
    with pytest.raises(PathOutsideRootError):
        resolve_under(root, str(root / "cmu"))


def test_symlink_leading_outside_is_refused(root):
    os.symlink(root.parent / "outside", root / "escape")
    with pytest.raises(PathOutsideRootError) as e:
        resolve_under(root, "escape/file.bvh")
    assert e.value.fields["reason"] == "outside root"


def test_symlink_staying_inside_is_followed(root):
    os.symlink(root / "cmu", root / "alias")
    assert resolve_under(root, "alias/walk") == (root / "cmu" / "walk").resolve()


def test_root_itself_only_when_allowed(root):
    assert resolve_under(root, ".") == root.resolve()
    with pytest.raises(PathOutsideRootError) as e:
        resolve_under(root, ".", allow_root=False)
    assert e.value.fields["reason"] == "is root"


@pytest.mark.parametrize("user_path", ["", "a\0b"])
def test_empty_or_nul_is_refused(root, user_path):
    with pytest.raises(PathOutsideRootError):
        resolve_under(root, user_path)


def test_overlong_component_is_refused_not_an_os_error(tmp_path):
    with pytest.raises(PathOutsideRootError) as err:
        resolve_under(tmp_path, "a/" + "x" * 300)
    assert err.value.fields["reason"] == "name too long"


def test_check_tree_under_walks_symlinks_inside_and_refuses_those_out(tmp_path):
    root = tmp_path / "root"
    (root / "src" / "images").mkdir(parents=True)
    (root / "src" / "images" / "a.jpg").write_bytes(b"x")
    (root / "src" / "joints.mat").write_bytes(b"x")
    (root / "other").mkdir()
    (root / "other" / "b.jpg").write_bytes(b"x")
    os.symlink(root / "other", root / "src" / "more")  # inside the root: walked
    # top, images, a.jpg, joints.mat, more, b.jpg
    assert check_tree_under(root, root / "src") == 6
    assert check_tree_under(root, root / "missing") == 0
    (tmp_path / "outside").mkdir()
    os.symlink(tmp_path / "outside", root / "src" / "images" / "escape")
    with pytest.raises(PathOutsideRootError) as err:
        check_tree_under(root, root / "src")
    assert err.value.fields["path"] == "src/images/escape" and str(tmp_path) not in err.value.message
