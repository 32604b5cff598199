"""Speed of `telemu sim` against its targets, with a plain reference loop measured in the same run
(docs/performance.md).

Prints, as medians over --repeat runs of a --duration s preset (default paper-asp-noload, 60 s):
- the whole `telemu sim` command in a fresh interpreter, on the compiled engine (the default) and
  on the cores engine, as multiples of real time (target: >= 60x for the default);
- each engine alone, in memory, after a warm-up;
- the reference: the same equations (PID, Astrom-Smith predictor, ZOH models, the MTC, RK4 with the
  same sub-steps, a uniform random delay per datagram, a fixed-delay playout with hold) as one plain
  Python loop written below, with no codec, netem objects, records or files; the compiled engine's
  speed over it (target: > 1), and how far the loop's arm angle is from telemu's;
- where the default command's time goes, phase by phase, in a fresh interpreter.
--profile adds the cores engine's top functions by own time.

    python scripts/bench_sim.py [--preset paper-asp-noload] [--duration 60] [--repeat 5]
                                [--json FILE] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import pstats
import random
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from telemu import compiled_driver  # noqa: E402
from telemu.config import Config, load_config  # noqa: E402
from telemu.netem.models import UniformDelay  # noqa: E402
from telemu.virtual_driver import simulate  # noqa: E402

COMMAND_TARGET_X = 60.0


def reference_loop(config: Config) -> list[float]:
    """The run's equations as one plain loop; returns the actual arm's angle at each tick.

    The regulator's playout is deterministic (sample k - L at tick k, the last one held if it is
    missing), so with every delay within L this loop's arm follows telemu's to rounding."""
    timing, plant, m, s = config.timing, config.plant, config.master, config.slave
    if m.configuration != "asp" or s.load.kind != "none":
        raise SystemExit("the reference loop models an asp preset with no load")
    n, T = timing.ticks, timing.T
    L_c, L_f = timing.control_ticks, timing.feedback_ticks
    limit = plant.i_max_A
    nom, act = plant.params, config.slave_setup.actual_params
    delays = [config.netem_setup.links[d].delay for d in ("master_to_slave", "slave_to_master")]
    if not all(isinstance(d, UniformDelay) for d in delays):
        raise SystemExit("the reference loop draws uniform delays only")

    def zoh(a: float, b: float) -> tuple[float, float, float, float]:
        decay = math.exp(-a * T)
        p12 = (1.0 - decay) / a
        return p12, decay, b * (T - p12) / a, b * p12

    mp12, mp22, mg1, mg2 = zoh(nom.B / nom.J, nom.Kt / nom.J)  # both sides' nominal model
    fp12, fp22, fg1, fg2 = zoh(nom.B / nom.J, 1.0)  # the MTC's F(s) = 1/(s(s+a))
    kp, ki, kd = m.pid.kp, m.pid.ki, m.pid.kd
    kpm, kdm = m.asp.kpm, m.asp.kdm
    k_mtc = s.mtc.k
    gain = nom.J * k_mtc / nom.Kt
    substeps = s.rk4_substeps
    h = T / substeps
    torque_per_A, inv_j, B = act.Kt, 1.0 / act.J, act.B
    reference = m.reference.value
    rng = random.Random(config.run.seed)
    lo_c, hi_c = delays[0].min_ms / 1000, delays[0].max_ms / 1000
    lo_f, hi_f = delays[1].min_ms / 1000, delays[1].max_ms / 1000

    to_slave: dict[int, list[tuple[int, float]]] = {}  # arrival tick -> (seq, u)
    to_master: dict[int, list[tuple[int, float]]] = {}  # arrival tick -> (seq, theta_model)
    u_got: dict[int, float] = {}
    y_got: dict[int, float] = {}
    u_held = y_held = 0.0
    ym = wm = 0.0  # the master's model
    history = [0.0] * (L_c + L_f)  # y_m(k - L_rt) .. y_m(k - 1)
    integral, last_e, last_eps = 0.0, None, None
    tm = wmod = 0.0  # the slave's model
    ta = wa = 0.0  # the actual arm
    z = zd = 0.0  # F(s)
    out = []
    for k in range(n):
        t = k * T
        # master: the feedback played at k, the reference, the ASP (eq. 11-13 for M)
        for seq, y in to_master.pop(k, ()):
            y_got[seq] = y  # noqa: PERF403 (the reference loop stays as plainly written as a user would)
        y_held = y_got.pop(k - L_f, y_held)
        r = reference(t)
        history.append(ym)
        eps = y_held - history.pop(0)
        e = r - ym
        d = 0.0 if last_e is None else kd * (e - last_e) / T
        last_e = e
        candidate = integral + T * e
        u_r = kp * e + ki * candidate + d
        if (u_r > limit and e > 0) or (u_r < -limit and e < 0):
            u_r = kp * e + ki * integral + d
        else:
            integral = candidate
        u_r = max(-limit, min(limit, u_r))
        mm = kpm * eps + (0.0 if last_eps is None else kdm * (eps - last_eps) / T)
        last_eps = eps
        ym, wm = ym + mp12 * wm + mg1 * u_r, mp22 * wm + mg2 * u_r
        u = max(-limit, min(limit, u_r - mm))
        to_slave.setdefault(k + math.ceil(rng.uniform(lo_c, hi_c) / T), []).append((k, u))
        # slave: the command played at k, the MTC (eq. 44-56, corrected), the arm by RK4
        for seq, value in to_slave.pop(k, ()):
            u_got[seq] = value  # noqa: PERF403 (the reference loop, as above)
        u_held = u_got.pop(k - L_c, u_held)
        err = ta - tm
        u_aux = -gain * (2.0 * err + k_mtc * z)
        u_arm = max(-limit, min(limit, u_held + u_aux))
        if u_arm == u_held + u_aux:
            z, zd = z + fp12 * zd + fg1 * err, fp22 * zd + fg2 * err
        to_master.setdefault(k + math.ceil(rng.uniform(lo_f, hi_f) / T), []).append((k, tm))
        tm, wmod = tm + mp12 * wmod + mg1 * u_held, mp22 * wmod + mg2 * u_held
        out.append(ta)  # as the slave's row: the arm at the start of tick k
        torque = torque_per_A * u_arm
        for _ in range(substeps):
            k1w = (torque - B * wa) * inv_j
            k2t = wa + 0.5 * h * k1w
            k2w = (torque - B * k2t) * inv_j
            k3t = wa + 0.5 * h * k2w
            k3w = (torque - B * k3t) * inv_j
            k4t = wa + h * k3w
            k4w = (torque - B * k4t) * inv_j
            ta += h / 6.0 * (wa + 2.0 * k2t + 2.0 * k3t + k4t)
            wa += h / 6.0 * (k1w + 2.0 * k2w + 2.0 * k3w + k4w)
    return out


def timed(job, repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        job()
        times.append(time.perf_counter() - start)
    return times


PHASES = """
import time, sys
t0 = time.perf_counter()
from telemu import cli
t1 = time.perf_counter()
import numba
t2 = time.perf_counter()
from telemu.common import states
states.observe(True, 0, 1)  # one compiled function, loaded from numba's cache
t3 = time.perf_counter()
sys.argv = ["telemu", "sim", *sys.argv[1:]]
import contextlib, io
with contextlib.redirect_stdout(io.StringIO()):
    cli.main()
t4 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2, t4 - t3)
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="paper-asp-noload")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    config = load_config(args.preset, [f"run.duration_s={args.duration}"])
    fast = compiled_driver.supports(config) is None

    figures: dict[str, list[float]] = {"reference loop": timed(lambda: reference_loop(config), args.repeat),
                                       "cores engine": timed(lambda: simulate(config), args.repeat)}
    if fast:
        compiled_driver.simulate(config)  # the warm-up: numba's start and the cache
        figures["compiled engine"] = timed(lambda: compiled_driver.simulate(config), args.repeat)
    with tempfile.TemporaryDirectory() as tmp:
        for engine in ("auto", "cores"):
            def command(engine=engine):
                out = Path(tmp) / "run"
                subprocess.run([sys.executable, "-m", "telemu.cli", "sim", args.preset, "--duration",
                                str(args.duration), "--engine", engine, "--out", str(out), "--force"],
                               check=True, capture_output=True, cwd=ROOT)
            figures[f"telemu sim --engine {engine}"] = timed(command, args.repeat)
        phases = [[float(x) for x in subprocess.run(
            [sys.executable, "-c", PHASES, args.preset, "--duration", str(args.duration), "--out",
             str(Path(tmp) / f"phases{i}")], check=True, capture_output=True, text=True, cwd=ROOT
        ).stdout.split()] for i in range(args.repeat)]

    medians = {name: statistics.median(t) for name, t in figures.items()}
    print(f"telemu sim {args.preset}, {args.duration:g} s simulated; medians of {args.repeat} "
          f"[min-max], all measured in this run\n")
    print(f"  {'':28s} {'median s':>9s} {'x real time':>12s}")
    for name, times in figures.items():
        print(f"  {name:28s} {medians[name]:9.3f} {args.duration / medians[name]:11.1f}x"
              f"   [{min(times):.3f}-{max(times):.3f}]")

    command_x = args.duration / medians["telemu sim --engine auto"]
    ref = medians["reference loop"]
    engine = medians.get("compiled engine", medians["cores engine"])
    theta_ref = reference_loop(config)
    theta = [row.theta_act for row in simulate(config).slave_rows]
    gap = max(abs(a - b) for a, b in zip(theta_ref, theta, strict=True))
    print("\ntargets")
    print(f"  whole command (default engine)  {command_x:6.1f}x real time   target >= {COMMAND_TARGET_X:g}x   "
          f"{'met' if command_x >= COMMAND_TARGET_X else 'NOT MET'}")
    print(f"  engine vs the reference loop    {ref / engine:6.1f}x faster      target > 1x        "
          f"{'met' if engine < ref else 'NOT MET'}")
    print(f"  cores engine vs the loop        {ref / medians['cores engine']:6.2f}x")
    print(f"  the loop's arm vs telemu's      max |dtheta| {gap:.2e} rad")
    names = ("import telemu.cli", "import numba", "numba's start (cache load)", "the command itself")
    print("\nwhere the default command's time goes (fresh interpreter, medians)")
    for j, name in enumerate(names):
        print(f"  {name:28s} {statistics.median(p[j] for p in phases):6.3f} s")

    if args.profile:
        profiler = cProfile.Profile()
        profiler.enable()
        simulate(config)
        profiler.disable()
        out = io.StringIO()
        pstats.Stats(profiler, stream=out).sort_stats("tottime").print_stats(15)
        print("\ncores engine profile (own time)\n" + out.getvalue())
    if args.json:
        args.json.write_text(json.dumps({
            "preset": args.preset, "duration_s": args.duration, "repeat": args.repeat,
            "times_s": figures, "medians_s": medians, "command_x_real_time": command_x,
            "engine_vs_reference_loop": ref / engine, "reference_loop_gap_rad": gap,
            "phases_s": dict(zip(names, (statistics.median(p[j] for p in phases) for j in range(4)), strict=True))},
            indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
