"""Run directories as a trust boundary (docs/security.md): telemu removes only what it wrote, writes
only new files, never through a planted link, and can tell a run's files are the ones it wrote."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from telemu import manifest, rundir
from telemu.common.process import StartupError
from tests.conftest import preset
from tests.harness import telemu_here


def telemu(*args: str) -> subprocess.CompletedProcess:
    """`telemu ARGS` as a real process."""
    return subprocess.run([sys.executable, "-m", "telemu.cli", *args], capture_output=True, text=True, timeout=180)


def user_files(where: Path) -> dict[Path, bytes]:
    """A user's own files of the kinds telemu writes, in `where`."""
    where.mkdir(parents=True, exist_ok=True)
    files = {where / "my_measurements.csv": b"t,x\n0,1\n", where / "package.json": b"{}\n",
             where / "holiday.png": b"\x89PNG not really", where / "notes.log": b"mine\n"}
    for path, data in files.items():
        path.write_bytes(data)
    return files


def intact(files: dict[Path, bytes]) -> bool:
    return all(path.read_bytes() == data for path, data in files.items())


def test_a_directory_of_a_users_files_is_refused_with_or_without_force(tmp_path):
    """The user's files are never deleted, and the message says what is true: not a run."""
    files = user_files(tmp_path / "project")
    for force in ((), ("--force",)):
        done = telemu("sim", "--duration", "1", "--out", str(tmp_path / "project"), *force)
        assert done.returncode == 2, done.stderr
        assert done.stderr.startswith(f"telemu: --out: {tmp_path / 'project'} is not empty and is not a telemu run "
                                      "(it holds holiday.png, my_measurements.csv, notes.log, package.json)")
        assert "Traceback" not in done.stderr
    assert intact(files) and sorted(os.listdir(tmp_path / "project")) == sorted(p.name for p in files)


def test_force_replaces_a_run_and_keeps_what_a_user_added(tmp_path):
    out = tmp_path / "run"
    assert telemu_here("sim", "--duration", "1", "--out", str(out)).returncode == 0
    held = manifest.read(out)
    assert held is not None and held.closed
    assert set(os.listdir(out)) == set(held.files) | {manifest.MANIFEST_JSON}
    done = telemu_here("sim", "--duration", "1", "--out", str(out))
    assert done.returncode == 2 and "already holds a telemu run" in done.stderr and "--force" in done.stderr
    files = user_files(out)
    done = telemu_here("sim", "--duration", "1", "--out", str(out), "--force")
    assert done.returncode == 2 and "files telemu did not write (holiday.png, my_measurements.csv, notes.log" \
        in done.stderr
    assert intact(files) and manifest.changes(out, held) == [f"{p.name}: not written by telemu" for p in sorted(files)]
    for path in files:
        path.unlink()
    assert telemu_here("sim", "--duration", "1", "--out", str(out), "--force").returncode == 0
    assert manifest.changes(out, manifest.read(out)) == []


def test_a_forged_manifest_cannot_make_force_delete_anything_else(tmp_path):
    out = tmp_path / "run"
    victim = user_files(tmp_path / "elsewhere")
    files = user_files(out)
    names = [str(p.name) for p in files] + [f"../elsewhere/{p.name}" for p in victim] + ["config.toml"]
    forged = {"telemu_manifest": 1, "state": "open", "files": dict.fromkeys(names)}
    (out / manifest.MANIFEST_JSON).write_text(json.dumps(forged))
    for table in (forged, {**forged, "files": {"config.toml": None}}, [1] * 10, {"a": "b" * 100_000}, "[" * 100_000):
        (out / manifest.MANIFEST_JSON).write_text(table if isinstance(table, str) else json.dumps(table))
        with pytest.raises(StartupError, match="telemu"):
            rundir.prepare(out, force=True)
    assert intact(files) and intact(victim)


def test_a_link_planted_in_the_run_directory_is_not_followed(tmp_path):
    """prepare, then a link planted at a name the run writes: the write fails, naming the file,
    and what the link points to is untouched."""
    target = tmp_path / "target.txt"
    target.write_bytes(b"precious")
    out = tmp_path / "run"
    rundir.prepare(out)
    (out / "slave.csv").symlink_to(target)
    with pytest.raises(FileExistsError) as caught:
        rundir.simulate_into(out, preset("paper-asp-noload", "run.duration_s=0.5"), engine="cores")
    assert Path(caught.value.filename).name == "slave.csv"
    assert target.read_bytes() == b"precious"
    # With --force the link is removed as a file of the run's name; its target stays.
    rundir.prepare(out, force=True)
    assert not (out / "slave.csv").exists() and target.read_bytes() == b"precious"


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="the rule is root's")
def test_as_root_an_out_resolving_into_a_system_directory_is_refused(tmp_path):
    link = tmp_path / "runs"
    link.symlink_to("/etc")
    with pytest.raises(StartupError, match=r"in the system directory /etc"):
        rundir.prepare(link / "telemu-test-run")
    assert not Path("/etc/telemu-test-run").exists()
    rundir.prepare(Path("/var/tmp") / f"telemu-test-{os.getpid()}")  # /var/tmp is not one
    rundir.remove_new(Path("/var/tmp") / f"telemu-test-{os.getpid()}", set(), made=True)
    assert not (Path("/var/tmp") / f"telemu-test-{os.getpid()}").exists()


def test_verify_tells_a_run_as_written_from_one_changed(tmp_path):
    out = tmp_path / "run"
    assert telemu_here("sim", "--duration", "1", "--out", str(out)).returncode == 0
    done = telemu_here("report", str(out), "--verify")
    assert done.returncode == 0 and "are the ones telemu wrote" in done.stdout, done.stdout + done.stderr
    data = bytearray((out / "slave.csv").read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit, the size unchanged
    (out / "slave.csv").write_bytes(bytes(data))
    (out / "meta.json").unlink()
    done = telemu_here("report", str(out), "--verify")
    assert done.returncode == 1
    assert done.stdout.strip() == f"{out}: meta.json: missing; slave.csv: changed since written (its SHA-256 differs)"
    (out / "meta.json").write_text("{}")
    replay = telemu_here("sim", "--replay", str(out), "--out", str(tmp_path / "replay"))
    assert f"telemu: note: {out}/slave.csv: changed since written" in replay.stderr
    done = telemu_here("sim", "--replay", str(out), "--out", str(out), "--force")
    assert done.returncode == 2 and "is the run being replayed" in done.stderr and (out / "slave.csv").exists()
    done = telemu_here("report", str(tmp_path), "--verify")
    assert done.returncode == 2 and "has no manifest telemu wrote" in done.stderr


def test_a_run_that_never_started_leaves_nothing_behind(tmp_path):
    out = tmp_path / "new"
    rundir.prepare(out)
    before = set(os.listdir(out))
    (out / "master.csv").write_text("half")
    rundir.remove_new(out, before, made=True)
    assert not out.exists()


def test_a_sweep_never_writes_among_a_users_files(tmp_path):
    from telemu import experiment

    files = user_files(tmp_path / "project")
    for force in (False, True):
        with pytest.raises(StartupError, match="is not empty and is not a telemu sweep"):
            experiment.check_manifest(tmp_path / "project", {"command": "sweep"}, force)
    assert intact(files) and len(os.listdir(tmp_path / "project")) == len(files)
    experiment.check_manifest(tmp_path / "sweep", {"command": "sweep"}, False)  # new: made
    experiment.check_manifest(tmp_path / "sweep", {"command": "sweep"}, False)  # the same: resumed


def test_a_replay_says_when_the_run_it_replays_names_a_plugin(tmp_path, capsys):
    from telemu import cli

    plugin = ["--set", "master.configuration='plugin'", "--set", "master.plugin='telemu.master.example_plugin:SmithPD'"]
    assert cli.main(["sim", *plugin, "--duration", "0.5", "--out", str(tmp_path / "run")]) == 0
    capsys.readouterr()
    assert cli.main(["sim", "--replay", str(tmp_path / "run"), "--out", str(tmp_path / "replay")]) == 0
    assert "names the plugin 'telemu.master.example_plugin:SmithPD': the replay imports and runs it" \
        in capsys.readouterr().err
