"""Output paths: files get the mode a plain ``open()`` gives them, and an output the file system cannot take (a
link to nothing, a folder that is a file, a name too long, a read-only folder or store) is one ``error: PATH: ...``
line and exit 2, never a traceback, with nothing written."""

from __future__ import annotations

import errno
import json
import os
import shlex
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from vertiadaptor.cli import main
from vertiadaptor.errors import InputError
from vertiadaptor.files import TEMPORARY_NAME_BYTES, write_json, write_tensors, write_text
from vertiadaptor.worlds import generate_world


def _refused(capsys, argv: list[str], names) -> str:
    """Run the CLI; assert exit 2 and one ``error: NAMES...`` line on stderr; the line."""
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {names}"), err
    return err[0]


def _tree(folder) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


@pytest.fixture
def worlds_dir(tmp_path):
    """A folder with one 8 m world file."""
    generate_world("low", "rigid", 0, size_m=8.0).save(tmp_path / "worlds" / "w")
    return tmp_path / "worlds"


def _collect(worlds, out) -> list[str]:
    return ["collect", "--worlds", str(worlds), "--out", str(out), "--episodes-per-world", "1", "--seconds", "1",
            "--no-progress"]


@pytest.fixture(params=[0o022, 0o077, 0o002])
def umask(request):
    """The process umask during the test."""
    old = os.umask(request.param)
    yield request.param
    os.umask(old)


def test_files_get_the_mode_a_plain_open_gives(umask, tmp_path, capsys):
    with open(tmp_path / "plain", "w"):
        pass
    mode = stat.S_IMODE((tmp_path / "plain").stat().st_mode)
    assert mode == 0o666 & ~umask
    result = tmp_path / "result.json"
    assert main(["worlds", "generate", "--out", str(tmp_path / "worlds"), "--levels", "low", "--size-m", "8",
                 "--json-out", str(result)]) == 0
    write_json(tmp_path / "run" / "model.json", {"step": 1})
    write_tensors(tmp_path / "run" / "model.safetensors", {"w": torch.zeros(2)}, {"step": "1"})
    written = [result, *(tmp_path / "worlds").iterdir(), *(tmp_path / "run").iterdir()]
    assert len(written) == 4 and {p.name: stat.S_IMODE(p.stat().st_mode) for p in written} == \
        {p.name: mode for p in written}


def _link_to_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "link").symlink_to(tmp_path / "empty")
    return tmp_path / "link", tmp_path / "link", f"is a symlink to {tmp_path / 'empty'}, not a dataset store"


def _dangling_link(tmp_path):
    (tmp_path / "link").symlink_to(tmp_path / "gone")
    return tmp_path / "link", tmp_path / "link", f"is a symlink to {tmp_path / 'gone'}, which does not exist"


def _under_a_file(tmp_path):
    (tmp_path / "file").write_text("x")
    return tmp_path / "file" / "sub" / "data.zarr", tmp_path / "file", "is a file, not a folder"


def _name_too_long(size: int):
    def out(tmp_path):
        return tmp_path / ("d" * (size - 5) + ".zarr"), tmp_path / "d", f"the name is {size} bytes"
    return out


OUT_PATHS = {
    "a symlink to an empty folder": _link_to_empty_folder,
    "a dangling symlink": _dangling_link,
    "a path under a regular file": _under_a_file,
    "a name whose temporary name exceeds 255 bytes": _name_too_long(255 - TEMPORARY_NAME_BYTES + 1),
    "a name longer than 255 bytes": _name_too_long(300),
}


@pytest.mark.parametrize("case", list(OUT_PATHS))
def test_collect_refuses_an_out_it_cannot_create(case, worlds_dir, tmp_path, capsys):
    out, names, problem = OUT_PATHS[case](tmp_path)
    before = _tree(tmp_path)
    assert problem in _refused(capsys, _collect(worlds_dir, out), names)
    assert _tree(tmp_path) == before


def test_a_name_is_refused_exactly_when_its_temporary_name_exceeds_the_limit(tmp_path):
    longest = tmp_path / ("x" * (255 - TEMPORARY_NAME_BYTES))
    write_text(longest, "ok")
    assert longest.read_text() == "ok"
    with pytest.raises(InputError, match="temporary name") as e:
        write_text(tmp_path / ("y" * (256 - TEMPORARY_NAME_BYTES)), "no")
    assert e.value.path.name.startswith("y") and _tree(tmp_path) == [longest.name]


def test_outputs_under_a_file_are_one_error_line_naming_it(recorded_dataset, worlds_dir, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    line = _refused(capsys, ["worlds", "info", str(next(worlds_dir.iterdir())), "--json-out",
                             str(tmp_path / "file" / "info.json")], tmp_path / "file")
    assert line.endswith("is a file, not a folder")
    _refused(capsys, ["dataset", "show", str(recorded_dataset.path), "--out", str(tmp_path / "file" / "ep.png")],
             tmp_path / "file")
    assert (tmp_path / "file").read_text() == "x"


@pytest.fixture
def read_only(monkeypatch):
    """``read_only(folder)``: writing under ``folder`` fails as on a read-only file system (EROFS: opening a file
    to write, making a folder, renaming), reading works."""
    folders: list[str] = []
    real_open, real_mkdir, real_replace, real_rename = os.open, os.mkdir, os.replace, os.rename

    def inside(path) -> bool:
        path = os.path.abspath(os.fspath(path))
        return any(path == f or path.startswith(f + os.sep) for f in folders)

    def refuse(path, other=None):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), os.fspath(path), None,
                      None if other is None else os.fspath(other))

    def fake_open(path, flags, *args, **kwargs):
        if inside(path) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
            refuse(path)
        return real_open(path, flags, *args, **kwargs)

    def fake_mkdir(path, *args, **kwargs):
        if inside(path) and not os.path.lexists(path):
            refuse(path)
        return real_mkdir(path, *args, **kwargs)

    def moving(real):
        def move(src, dst, *args, **kwargs):
            if inside(src) or inside(dst):
                refuse(src, dst)
            return real(src, dst, *args, **kwargs)
        return move

    monkeypatch.setattr(os, "open", fake_open)
    monkeypatch.setattr(os, "mkdir", fake_mkdir)
    monkeypatch.setattr(os, "replace", moving(real_replace))
    monkeypatch.setattr(os, "rename", moving(real_rename))
    return lambda folder: folders.append(os.path.abspath(folder))


def _read_only_cases(recorded_dataset, tmp_path, worlds) -> dict[str, tuple[list[str], object]]:
    """Writing commands -> (arguments, the path their error line names) for a read-only ``tmp_path / "ro"`` that
    holds a copy of the recorded dataset, ``ro / "store.zarr"``."""
    ro = tmp_path / "ro"
    ro.mkdir()
    store = Path(shutil.move(recorded_dataset.path, ro / "store.zarr"))
    return {
        "worlds generate": (["worlds", "generate", "--out", str(ro / "worlds"), "--levels", "low", "--size-m", "8"],
                            ro / "worlds"),
        "collect": (_collect(worlds, ro / "data.zarr"), ro),
        "dataset split": (["dataset", "split", str(store), "--test-fraction", "0.5", "--val-fraction", "0",
                           "--allow-missing-classes"], store / "writer.lock"),
        "dataset verify --repair": (["dataset", "verify", str(store), "--repair"], store / "writer.lock"),
        "--json-out": (["dataset", "info", str(store), "--json-out", str(ro / "info.json")], ro / "info.json"),
    }


@pytest.mark.parametrize("command", ["worlds generate", "collect", "dataset split", "dataset verify --repair",
                                     "--json-out"])
def test_a_read_only_folder_or_store_is_one_error_line_naming_the_path(command, read_only, recorded_dataset,
                                                                       worlds_dir, tmp_path, capsys):
    argv, names = _read_only_cases(recorded_dataset, tmp_path, worlds_dir)[command]
    before = _tree(tmp_path / "ro")
    read_only(tmp_path / "ro")
    assert "Read-only file system" in _refused(capsys, argv, names)
    assert _tree(tmp_path / "ro") == before


READ_ONLY_CHILD = """
import contextlib, io, json, sys
from vertiadaptor.cli import main
codes = []
for argv in json.loads(sys.argv[1]):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        codes.append([main(argv), err.getvalue().strip().splitlines()])
print(json.dumps(codes))
"""


def _clear_write_bits(folder) -> dict:
    """Clear the write bits of ``folder`` and everything in it; the modes they had."""
    modes = {p: stat.S_IMODE(p.stat().st_mode) for p in [folder, *folder.rglob("*")]}
    for p, mode in modes.items():
        os.chmod(p, mode & ~0o222)
    return modes


def _run_read_only(folder, cases: list[list[str]]) -> list:
    """Run the CLI on each argument list in a child process that cannot write under ``folder``: as root (whom no
    file mode stops) in a mount namespace of its own where ``folder`` is a read-only bind mount, else with the write
    bits cleared. [exit code, stderr lines] of each."""
    child = [sys.executable, "-c", READ_ONLY_CHILD, json.dumps(cases)]
    if os.geteuid() != 0:
        modes = _clear_write_bits(folder)
        try:
            return json.loads(subprocess.run(child, capture_output=True, text=True, check=True).stdout)
        finally:
            for p, mode in modes.items():
                os.chmod(p, mode)
    folder = shlex.quote(str(folder))
    mount = ["unshare", "--mount", "sh", "-c",
             f"mount --bind {folder} {folder} && mount -o remount,bind,ro {folder} && exec \"$@\"", "sh"]
    if shutil.which("unshare") is None or subprocess.run([*mount, "true"], capture_output=True).returncode != 0:
        pytest.skip("root, and no read-only bind mount in a mount namespace of its own to test with")
    run = subprocess.run([*mount, *child], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    return json.loads(run.stdout)


def test_a_truly_read_only_folder_and_store(recorded_dataset, worlds_dir, tmp_path):
    cases = _read_only_cases(recorded_dataset, tmp_path, worlds_dir)
    before = _tree(tmp_path / "ro")
    results = _run_read_only(tmp_path / "ro", [argv for argv, _ in cases.values()])
    for (command, (_, names)), (code, err) in zip(cases.items(), results):
        assert code == 2 and len(err) == 1 and err[0].startswith(f"error: {names}"), (command, err)
        assert "Read-only file system" in err[0] or "Permission denied" in err[0], (command, err)
    assert _tree(tmp_path / "ro") == before
