"""Nothing half-written, nothing unsafe: every output goes through the atomic writer (a failed write leaves the
previous file and no temporary one), an unwritable or full --out is refused before any work on every command
that takes one, no user file is ever unpickled, and external renderer commands run without a shell."""

import argparse
import ast
import errno
import json
import os
import pickle
import shutil
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch

import invrender
import invrender.cli as cli
from invrender.backends import ExternalCommandBackend
from invrender.imageio_utils import (
    atomic_write,
    check_out_dir,
    read_image,
    save_figure,
    write_exr,
    write_gif,
    write_json,
    write_npy,
    write_png,
)

SRC = Path(invrender.__file__).parent
WRITER_MODULE = SRC / "imageio_utils.py"  # the one module that opens files for writing


def _sources():
    for path in sorted(SRC.rglob("*.py")):
        yield path, ast.parse(path.read_text(), str(path))


def _call_name(node: ast.Call) -> str:
    """`a.b.c(...)` -> "a.b.c", `f(...)` -> "f" (the last part alone for calls on expressions)."""
    parts, f = [], node.func
    while isinstance(f, ast.Attribute):
        parts.append(f.attr)
        f = f.value
    if isinstance(f, ast.Name):
        parts.append(f.id)
    return ".".join(reversed(parts))


def _keyword(node: ast.Call, name: str):
    return next((k.value for k in node.keywords if k.arg == name), None)


# ---- atomic writes ---------------------------------------------------------------------------------------------

WRITERS = {
    "png": lambda p: write_png(p, torch.rand(6, 5, 3)),
    "npy": lambda p: write_npy(p, torch.rand(6, 5, 3)),
    "exr": lambda p: write_exr(p, torch.rand(6, 5, 3)),
    "json": lambda p: write_json(p, {"a": [1, 2, 3]}),
    "fig": lambda p: save_figure(p, plt.figure(figsize=(1, 1))),
    "gif": lambda p: write_gif(p, [torch.rand(6, 5, 3), torch.rand(6, 5, 3)]),
}


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_every_writer_renames_a_complete_temporary_file(tmp_path, kind, monkeypatch):
    path = tmp_path / f"out.{kind}"
    renames = []
    real_replace = os.replace

    def replace(src, dst):
        renames.append((Path(src), Path(dst), Path(src).stat().st_size))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    WRITERS[kind](path)
    [(src, dst, size)] = renames
    assert dst == path and src.parent == path.parent and src.name.startswith(".") and src != path
    assert size == path.stat().st_size > 0  # complete before the rename
    assert sorted(tmp_path.iterdir()) == [path]
    assert path.stat().st_mode & 0o644 == 0o644  # the usual permissions, not a temporary file's 0600


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_a_failed_write_keeps_the_previous_file(tmp_path, kind, monkeypatch):
    path = tmp_path / f"out.{kind}"
    path.write_bytes(b"previous")

    def full_disk(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OSError, match="No space"):
        WRITERS[kind](path)
    assert path.read_bytes() == b"previous"
    assert sorted(tmp_path.iterdir()) == [path]  # the temporary file is gone


def test_atomic_write_interrupted_half_way(tmp_path):
    path = tmp_path / "a.bin"
    path.write_bytes(b"old")

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(b"half of the ")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(path, write)
    assert path.read_bytes() == b"old" and sorted(tmp_path.iterdir()) == [path]


def test_only_the_atomic_writers_open_files_for_writing():
    """An audit of src/: no module but imageio_utils.py writes a file itself (open for writing, write_text,
    savefig, imwrite, np.save, torch.save, trimesh export, tofile, json.dump)."""
    writing = {"write_text", "write_bytes", "savefig", "imwrite", "save", "savez", "savez_compressed", "export",
               "tofile", "dump", "mkstemp", "NamedTemporaryFile"}
    found = []
    for path, tree in _sources():
        if path == WRITER_MODULE:
            continue
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            name = _call_name(node)
            last = name.rsplit(".", 1)[-1]
            if name == "open" or last == "fdopen":
                mode = node.args[1] if len(node.args) > 1 else _keyword(node, "mode")
                if mode is not None and not (isinstance(mode, ast.Constant) and set(str(mode.value)) <= set("rbt")):
                    found.append(f"{path.relative_to(SRC)}:{node.lineno} {name}")
            elif last in writing and name not in ("ctx.save_for_backward",):
                found.append(f"{path.relative_to(SRC)}:{node.lineno} {name}")
    assert not found, f"files written outside imageio_utils' atomic writers: {found}"


# ---- --out checked before the work ---------------------------------------------------------------------------

def _commands_with_out() -> dict[str, list[str]]:
    """Every subcommand of `invrender` that takes --out -> an argument list with its other required
    arguments filled with placeholders (never read: the --out check comes first)."""
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    commands = {}
    for name, p in sub.choices.items():
        if not any("--out" in a.option_strings for a in p._actions):
            continue
        argv = [name]
        for a in p._actions:
            if not a.option_strings and a.dest != "help":
                argv.append("placeholder")
            elif a.required and "--out" not in a.option_strings:
                argv += [a.option_strings[0], "placeholder"]
        commands[name] = argv
    return commands


def test_every_command_with_out_is_covered():
    assert {"demo", "render", "gradcheck", "pose"} <= set(_commands_with_out())


def _no_work(monkeypatch):
    """Make every command's work function fail the test if it is reached."""
    real = cli.build_parser

    def build():
        parser = real()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))

        def work(args):
            raise AssertionError(f"{args.command} started its work despite a bad --out")

        for p in sub.choices.values():
            p.set_defaults(func=work)
        return parser

    monkeypatch.setattr(cli, "build_parser", build)


@pytest.mark.parametrize("command", sorted(_commands_with_out()))
def test_unwritable_out_refused_before_work(tmp_path, command, monkeypatch, capsys):
    _no_work(monkeypatch)
    (tmp_path / "a_file").write_text("x")
    for out in (tmp_path / "a_file", tmp_path / "a_file" / "below"):  # a file, and a folder below a file
        code = cli.main(_commands_with_out()[command] + ["--out", str(out)])
        err = capsys.readouterr().err
        assert code == 2, err
        assert err.count("\n") == 1 and "--out" in err and str(out) in err, err


@pytest.mark.parametrize("command", sorted(_commands_with_out()))
def test_full_disk_refused_before_work(tmp_path, command, monkeypatch, capsys):
    _no_work(monkeypatch)
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=4096))
    code = cli.main(_commands_with_out()[command] + ["--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--out" in err and "MiB free" in err, err


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_out_refused(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with pytest.raises(ValueError, match="--out: cannot write into the folder"):
            check_out_dir(folder)
    finally:
        folder.chmod(0o700)


def test_check_out_dir_creates_the_folder_and_leaves_nothing(tmp_path):
    out = check_out_dir(tmp_path / "a" / "b")
    assert out.is_dir() and list(out.iterdir()) == []


def test_pose_module_entry_point_checks_out(tmp_path, capsys):
    from invrender.tasks.pose_cli import main

    (tmp_path / "f").write_text("x")
    argv = ["--mesh", "m", "--image", "i", "--camera", "c", "--init", "p", "--light", "l", "--out", str(tmp_path / "f")]
    assert main(argv) == 2
    assert "--out" in capsys.readouterr().err


# ---- nothing unpickled ---------------------------------------------------------------------------------------

class _Payload:
    """Unpickling this runs code: it creates the file `marker`."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def test_no_pickle_and_safe_loads_in_the_sources():
    """No module imports pickle-like loaders; every torch.load passes weights_only=True and every np.load
    allow_pickle=False."""
    problems = []
    for path, tree in _sources():
        where = path.relative_to(SRC)
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                problems += [f"{where}:{node.lineno} imports {n}" for n in names
                             if n.split(".")[0] in ("pickle", "cPickle", "dill", "joblib", "shelve", "marshal")]
            elif isinstance(node, ast.Call):
                name = _call_name(node)
                if name.endswith("torch.load"):
                    flag = _keyword(node, "weights_only")
                    if not (isinstance(flag, ast.Constant) and flag.value is True):
                        problems.append(f"{where}:{node.lineno} torch.load without weights_only=True")
                if name in ("np.load", "numpy.load"):
                    flag = _keyword(node, "allow_pickle")
                    if not (isinstance(flag, ast.Constant) and flag.value is False):
                        problems.append(f"{where}:{node.lineno} np.load without allow_pickle=False")
    assert not problems, problems


def test_pickled_npy_is_refused_unopened(tmp_path):
    marker = tmp_path / "ran"
    array = np.empty(1, dtype=object)
    array[0] = _Payload(str(marker))
    np.save(tmp_path / "objects.npy", array, allow_pickle=True)
    with open(tmp_path / "plain_pickle.npy", "wb") as f:
        pickle.dump(_Payload(str(marker)), f)
    for name in ("objects.npy", "plain_pickle.npy"):
        with pytest.raises(ValueError, match="path: "):
            read_image(tmp_path / name)
    assert not marker.exists()


def test_pickled_weights_are_refused_unopened(tmp_path):
    from invrender.features.deep import load_trunk

    marker = tmp_path / "ran"
    torch.save({"features.0.0.weight": torch.zeros(1), "payload": _Payload(str(marker))}, tmp_path / "w.pth")
    with pytest.raises(ValueError, match="weights: .* is not a loadable torch state dict"):
        load_trunk(tmp_path / "w.pth")
    assert not marker.exists()


# ---- external commands without a shell ---------------------------------------------------------------------------

ECHO_RENDERER = """
import json, sys
from pathlib import Path
import numpy as np
poses, out = json.loads(Path(sys.argv[1]).read_text()), Path(sys.argv[2])
(out.parent / "argv.json").write_text(json.dumps(sys.argv[3:]))
for i in range(len(poses)):
    np.save(out / f"{i:04d}.npy", np.full((4, 6, 3), 0.25, np.float32))
"""


def test_external_command_runs_without_a_shell(tmp_path, monkeypatch):
    script = tmp_path / "renderer.py"
    script.write_text(ECHO_RENDERER)
    marker = tmp_path / "pwned"
    hostile = ["; touch " + str(marker), "&& touch " + str(marker), "$(touch " + str(marker) + ")",
               "`touch " + str(marker) + "`", "| touch " + str(marker), "$HOME", "*"]
    seen = {}
    import subprocess

    real_run = subprocess.run

    def run(args, **kwargs):
        seen.update(kwargs, args=args)
        return real_run(args, **kwargs)

    monkeypatch.setattr(subprocess, "run", run)
    backend = ExternalCommandBackend([sys.executable, str(script), "{poses}", "{outdir}", *hostile], timeout_s=60)
    captured = {}
    real_read = ExternalCommandBackend._read

    def read(outdir, index):  # the argument dump lies next to outdir, inside the backend's temporary folder
        captured.setdefault("argv", json.loads((outdir.parent / "argv.json").read_text()))
        return real_read(outdir, index)

    monkeypatch.setattr(ExternalCommandBackend, "_read", staticmethod(read))
    images = backend.render([invrender.Pose(translation=torch.tensor([0.0, 0.0, 2.0]))])
    assert images.shape == (1, 4, 6, 3)
    assert isinstance(seen["args"], list) and not seen.get("shell", False)
    assert captured["argv"] == hostile  # every metacharacter reached the program as it was written
    assert not marker.exists()


def test_external_command_string_is_split_not_given_to_a_shell(tmp_path):
    script = tmp_path / "renderer.py"
    script.write_text(ECHO_RENDERER)
    marker = tmp_path / "pwned"
    backend = ExternalCommandBackend(f"{sys.executable} {script} {{poses}} {{outdir}} ; touch {marker}",
                                     timeout_s=60)
    assert backend.command[-3:] == [";", "touch", str(marker)]
    backend.render([invrender.Pose(translation=torch.tensor([0.0, 0.0, 2.0]))])
    assert not marker.exists()


def test_no_shell_anywhere_in_the_sources():
    problems = []
    for path, tree in _sources():
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            name = _call_name(node)
            shell = _keyword(node, "shell")
            if name in ("os.system", "os.popen", "subprocess.getoutput", "subprocess.getstatusoutput") or (
                    shell is not None and not (isinstance(shell, ast.Constant) and shell.value is False)):
                problems.append(f"{path.relative_to(SRC)}:{node.lineno} {name}")
    assert not problems, problems
