"""Adding a scheme, as docs/controllers.md says, in a copy of telemu: it runs on every engine.

The test copies telemu's package, makes the edits the walk-through lists
(its entry in master/schemes.py, its branch of `control` and its numbers in
`ControlGains`, its gains table in master/config.py, its SchemeDesign in
telemu/design.py, a preset) and nothing else, then runs the new scheme on
the cores and on the compiled kernel in virtual time (byte for byte the
same run directory), on the compiled real-time loops and on the Python
ones, and through `telemu design`. Each edit finds the text it changes or
fails naming it, so a change to those files that the walk-through no
longer fits fails here rather than in a contributor's hands.

The toy is a proportional controller on the raw delayed feedback,
u = sat(kp (r - theta_fb)): with kp small the loop is stable at the
regulated round trip, which `telemu design` says and the run shows.
"""

from __future__ import annotations

import contextlib
import filecmp
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import telemu
from telemu.common.recording import read_columns

PACKAGE = Path(telemu.__file__).parent

EDITS = {
    "master/schemes.py": [
        ("PID_ON_FEEDBACK, SP, ASP, SMO, CDOB, WAVE = range(6)\n",
         "PID_ON_FEEDBACK, SP, ASP, SMO, CDOB, WAVE, TOY = range(7)\n"),
        ('design="telemu.design:WAVE"),\n',
         'design="telemu.design:WAVE"),\n'
         '    Scheme("toy", TOY, predicts=False, adaptive=True, what="a toy: P on the raw delayed feedback",\n'
         '           design="telemu.design:TOY"),\n'),
    ],
    "master/controllers.py": [
        ("from telemu.master.schemes import ASP, CDOB, PID_ON_FEEDBACK, SCHEMES, SMO, SP\n",
         "from telemu.master.schemes import ASP, CDOB, PID_ON_FEEDBACK, SCHEMES, SMO, SP, TOY\n"),
        ("    wave_bound: float\n", "    wave_bound: float\n    toy_kp: float\n"),
        ("wave_bound(b, plant))\n", "wave_bound(b, plant), m.toy.kp)\n"),
        ("    # wave: wave variables",
         "    if kind == TOY:\n"
         "        s.theta_hat = theta_fb\n"
         "        return saturate(g.toy_kp * (r - theta_fb), g.limit)\n"
         "    # wave: wave variables"),
    ],
    "master/config.py": [
        ("MAX_MODEL_DELAY_MS = 10_000.0\n",
         "@dataclass(frozen=True)\n"
         "class ToyGains:\n"
         "    kp: float = 0.1\n\n"
         "    def check(self) -> None:\n"
         '        require(0 < self.kp <= 1e3, "kp", "must be in (0, 1000] A/rad")\n\n\n'
         "MAX_MODEL_DELAY_MS = 10_000.0\n"),
        ("    cdob: CdobGains = CdobGains()\n", "    cdob: CdobGains = CdobGains()\n    toy: ToyGains = ToyGains()\n"),
    ],
    "design.py": [
        ("PLUGIN_NOT_ANALYSED = ",
         "TOY = SchemeDesign(lambda config: [Margins(\n"
         '    "toy", "kp P_n z^-N: the toy on the delayed feedback",\n'
         "    *series((np.array([config.master.toy.kp]), ONE), _model(config), delay(config.round_trip_ticks)),\n"
         "    config.T)])\n"
         "PLUGIN_NOT_ANALYSED = "),
    ],
}
PRESET = '''base = "paper-base.toml"
description = "a toy scheme: P on the raw delayed feedback"

[master]
configuration = "toy"

[master.toy]
kp = 0.1
'''


def copy_with_toy(to: Path) -> Path:
    """telemu's package copied under `to` (its rooms as real folders), with the toy scheme added."""
    package = to / "telemu"
    shutil.copytree(PACKAGE, package, symlinks=False, ignore=shutil.ignore_patterns("__pycache__"))
    for name, edits in EDITS.items():
        path = package / name
        text = path.read_text()
        for old, new in edits:
            assert text.count(old) == 1, f"{name} no longer has {old.strip()!r}: update this walk-through and its page"
            text = text.replace(old, new)
        path.write_text(text)
    (package / "configs" / "toy.toml").write_text(PRESET)
    return to


def cache_root_with_this_telemus(root: Path) -> Path:
    """A cache root (TELEMU_CACHE_DIR) holding a copy of this telemu's numba cache, as a user's
    holds the version before an upgrade: the copy's own cache starts from it (common/jit.py's
    seed) and compiles only what the edits reach."""
    from telemu.common import jit

    ours = jit.cache_dir()
    for source in (ours / "telemu").rglob("*.nb[ic]"):
        target = root / "numba" / ours.name / source.relative_to(ours)
        target.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(FileNotFoundError):  # being replaced by a test compiling now
            shutil.copyfile(source, target)
    return root


def index_files(cache_root: Path, room: str) -> dict[str, int]:
    """The numba index files of one room of the copy's cache, with their inodes (a file numba
    writes again is a new one: it replaces it)."""
    from telemu.common import jit

    (theirs,) = [d for d in (cache_root / "numba").iterdir() if d.name != jit.source_digest()]
    return {f.name: f.stat().st_ino for f in (theirs / "telemu" / room).glob("*.nbi")}


def telemu_in(copy: Path, cache: Path, *args: str, timeout_s: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(copy), "TELEMU_CACHE_DIR": str(cache)}
    env.pop("NUMBA_CACHE_DIR", None)
    return subprocess.run([sys.executable, "-m", "telemu.cli", *args], cwd=copy, env=env, capture_output=True,
                          text=True, timeout=timeout_s)


@pytest.mark.slow
@pytest.mark.realtime
@pytest.mark.own_cache
def test_a_scheme_added_as_the_docs_say_runs_on_every_engine_and_in_telemu_design(tmp_path, compiled_loops_loaded):
    """One test, so that the copy compiles once (its sources differ from telemu's: a cache of its
    own). It starts from this telemu's, once the real-time loops are in it, and what the toy's
    edits do not reach (netem, the slave) is loaded from there, never compiled again."""
    copy, cache = copy_with_toy(tmp_path / "src"), cache_root_with_this_telemus(tmp_path / "cache")
    for engine in ("cores", "compiled"):
        done = telemu_in(copy, cache, "sim", "toy", "--duration", "6", "--engine", engine, "--out",
                         str(tmp_path / engine))
        assert done.returncode == 0, done.stderr
        if engine == "cores":
            seeded = {room: index_files(cache, room) for room in ("netem", "slave", "master")}
    for f in ("master.csv", "slave.csv", "netem.csv", "master_arrivals.csv", "slave_arrivals.csv", "summary.json",
              "config.toml"):
        assert filecmp.cmp(tmp_path / "cores" / f, tmp_path / "compiled" / f, shallow=False), f
    assert 'configuration = "toy"' in (tmp_path / "compiled" / "config.toml").read_text()
    # The law is what ran: u = kp (r - theta_fb) on the feedback the master played (well inside
    # the arm's current limit here).
    m = read_columns(tmp_path / "compiled" / "master.csv")
    assert np.max(np.abs(m["u"] - 0.1 * (m["r"] - m["y_fb"]))) < 1e-12

    # telemu design analyses it, and virtual time agrees: at kp 0.1 the loop is stable with a gain
    # margin of 1.9, so at 0.3 it is not, and the arm's error grows.
    done = telemu_in(copy, cache, "design", "toy", "--json")
    loop = next(loop for loop in json.loads(done.stdout)["loops"] if loop["name"] == "toy")
    assert loop["verdict"] == "stable" and 1.5 < loop["gain_margin"] < 2.5 and loop["delay_margin_s"] > 0.1, loop
    done = telemu_in(copy, cache, "design", "toy", "--set", "master.toy.kp=0.3", "--json")
    assert next(loop for loop in json.loads(done.stdout)["loops"] if loop["name"] == "toy")["verdict"] == "unstable"
    errors = {}
    for kp in (0.1, 0.3):
        out = tmp_path / f"kp{kp}"
        done = telemu_in(copy, cache, "sim", "toy", "--set", f"master.toy.kp={kp}", "--duration", "30",
                         "--out", str(out))
        m = read_columns(out / "master.csv")
        errors[kp] = np.abs(m["r"] - m["y_fb"])
    first = {kp: e[:10_000].max() for kp, e in errors.items()}
    last = {kp: e[-10_000:].max() for kp, e in errors.items()}
    assert last[0.1] < 1.1 * first[0.1] < 2.0, (first, last)  # as bounded at the end as in its first 10 s
    assert last[0.3] > 3 * first[0.3] > 10.0, (first, last)  # growing

    refused = telemu_in(copy, cache, "sim", "toy", "--set", "master.toy.kp=-1", "--duration", "1")
    assert refused.returncode == 2 and "master.toy.kp" in refused.stderr

    # In real time, on the compiled loops and on the Python ones.
    for loop_kind in ("auto", "python"):
        run = tmp_path / f"run-{loop_kind}"
        done = telemu_in(copy, cache, "run", "toy", "--headless", "--duration", "3", "--set", f"run.loop='{loop_kind}'",
                         "--set", "run.late_tick_limit=1", "--out", str(run))
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        summary = json.loads((run / "summary.json").read_text())
        assert summary["stopped_by"] == "duration" and set(summary["exit_codes"].values()) == {0}
        loops = summary["start"]["loops"]  # what each process said before the epoch
        assert all(said == "compiled" if loop_kind == "auto" else said.startswith("Python") for said in loops.values())
        m = read_columns(run / "master.csv")
        assert len(m["u"]) > 2000 and np.max(np.abs(m["u"] - 0.1 * (m["r"] - m["y_fb"]))) < 1e-12

    # netem's and the slave's compiled loops ran (said "compiled" above) from the files of the
    # seed, never written again; the master's loop, which the edits reach, was compiled anew.
    for room in ("netem", "slave"):
        assert any(name.startswith("compiled_loop.") for name in seeded[room]), seeded[room]
        assert index_files(cache, room) == seeded[room], room
    loop = {n for n in seeded["master"] if n.startswith("compiled_loop.")}
    assert loop and all(index_files(cache, "master")[n] != seeded["master"][n] for n in loop)
