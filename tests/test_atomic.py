"""gtrl_common.atomic: regular files are replaced atomically; links and non-regular files are
written through, never replaced."""
import os
import stat

import pytest

from gtrl_common.atomic import umask_mode, write_atomic
from gtrl_common.errors import GTRLError


def _write(text):
    return lambda f: f.write(text.encode())


def test_a_regular_file_is_replaced_whole_and_a_failure_leaves_it_as_it_was(tmp_path):
    path = tmp_path / "a.json"
    path.write_text("old")
    write_atomic(path, _write("new"))
    assert path.read_text() == "new"
    assert stat.S_IMODE(os.stat(path).st_mode) == umask_mode()

    def broken(f):
        f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_atomic(path, broken)
    assert path.read_text() == "new"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]   # no temp file left


def test_a_symlink_is_written_through_and_stays_a_link(tmp_path):
    target = tmp_path / "real.json"
    target.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_atomic(link, _write("new"))
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_text() == "new"


def test_a_dangling_symlink_creates_its_target(tmp_path):
    link = tmp_path / "link.json"
    link.symlink_to(tmp_path / "made.json")
    write_atomic(link, _write("x"))
    assert link.is_symlink() and (tmp_path / "made.json").read_text() == "x"


def test_a_non_regular_file_is_written_into_not_replaced(tmp_path):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    reader = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)   # a reader, so the writer's open returns
    try:
        write_atomic(fifo, _write("through the pipe"))
        assert os.read(reader, 100) == b"through the pipe"
    finally:
        os.close(reader)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)          # still the pipe, not a regular file
    link = tmp_path / "out.json"                           # like `--json s.json -> /dev/stdout`
    link.symlink_to("/dev/null")
    write_atomic(link, _write("discarded"))
    assert link.is_symlink() and stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_folders_are_refused_with_a_message(tmp_path):
    with pytest.raises(GTRLError, match="is a folder"):
        write_atomic(tmp_path, _write("x"))
    with pytest.raises(GTRLError, match="does not exist"):
        write_atomic(tmp_path / "missing" / "a.json", _write("x"))
