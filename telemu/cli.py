"""The `telemu` command: run, sim, report, plot, ctl, and the master, slave and netem processes."""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from pathlib import Path

from telemu.common.config_files import DEFAULT_PRESET, blame_flag, overrides_from
from telemu.common.process import StartupError
from telemu.common.recording import BadRunFile, NotARunDirectory, jsonable
from telemu.common.schema import ConfigError

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
EXIT_STOPPED = {"SIGINT": 128 + 2, "SIGTERM": 128 + 15}
"""A run ended by a signal exits as shells expect of a command the signal stopped (docs/realtime.md);
its files are complete all the same."""


def _add_config_args(p: argparse.ArgumentParser) -> None:
    from telemu.common.config_files import preset_names

    p.add_argument("config", nargs="?", default=None, metavar="CONFIG",
                   help="a TOML file or a preset: " + ", ".join(preset_names())
                        + f" (default: {DEFAULT_PRESET})")
    p.add_argument("--duration", type=float, metavar="S", help="run for S seconds (default: the config's)")
    p.add_argument("--seed", type=int, metavar="N",
                   help="the run seed; netem's per-direction seeds derive from it (default: the config's)")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="the run directory (default: runs/<config>-<mode>-<time>)")
    p.add_argument("--force", action="store_true",
                   help="replace the run already in --out: the files its manifest names are removed "
                        "first, and nothing else (a directory holding other files is refused)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config value, e.g. --set master.smo.c=5 (TOML values); repeatable")
    p.add_argument("--file-format", choices=("csv", "parquet"), default=None,
                   help="the run files' format (run.file_format; default: the config's, csv); "
                        "parquet is compressed and needs the parquet extra (docs/recording.md)")


RUN_EPILOG = """\
keys on the dashboard:
  k        take r over at the keyboard, where it is (again: hand it back to the preset)
  up/down  move r by 0.1 rad (also + and -)
  q        end the run (exit 0)

exit status: 0 finished; 1 a process failed or the run did not keep real time;
2 a bad command line, config or --out; 130 Ctrl-C (SIGINT); 143 SIGTERM.
The run directory is complete in every case (docs/realtime.md).
"""


def cmd_sim(args: argparse.Namespace) -> int:
    from telemu import rundir
    from telemu.common.recording import CONFIG_TOML
    from telemu.config import load_config
    from telemu.report import print_summary

    if args.replay is not None:
        from telemu.replay import replay_run

        given = [flag for flag, value in (("CONFIG", args.config), ("--duration", args.duration),
                                          ("--seed", args.seed), ("--set", args.overrides),
                                          ("--file-format", args.file_format)) if value]
        if given:
            raise StartupError("--replay", f"a replay runs its recording's own config; "
                                           f"{', '.join(given)} cannot go with it")
        run_dir = args.replay
        if not (run_dir / CONFIG_TOML).is_file():
            raise NotARunDirectory(f"{run_dir} is not a run directory (it has no {CONFIG_TOML})")
        config = load_config(run_dir / CONFIG_TOML)
        for line in _unverified(run_dir):
            print(f"telemu: note: {line}", file=sys.stderr)
        if config.master.configuration == "plugin":  # a config file can name code: say whose runs
            print(f"telemu: note: {run_dir}'s config names the plugin {config.master.plugin!r}: the replay "
                  "imports and runs it", file=sys.stderr)
        out = args.out or run_dir.parent / f"{run_dir.name}-replay"
        if out.resolve() == run_dir.resolve():
            raise StartupError("--out", f"{out} is the run being replayed; a replay goes into a directory of its own")
        with rundir.new_run(out, args.force):
            replayed, elapsed = _timed(replay_run, run_dir, config, out)
        print(f"replayed {run_dir} in {elapsed:.2f} s: "
              f"max |theta_act - recorded| = {replayed.gap_rad:.3e} rad")
        if replayed.mismatch_count:
            print(f"but {replayed.mismatch_count} datagram(s) met another fate than recorded, e.g. "
                  + "; ".join(replayed.mismatches))
        print(f"run directory: {out}")
        return EXIT_OK if not replayed.mismatch_count else EXIT_FAILED
    config = load_config(args.config, overrides_from(args))
    engine, note = rundir.engine_for(config, args.engine)
    out = args.out or rundir.default_out(str(args.config or DEFAULT_PRESET), "sim")
    with rundir.new_run(out, args.force):
        (_, summary), elapsed = _timed(rundir.simulate_into, out, config, engine=engine)
    print_summary(summary, title=f"telemu sim: {config.master.configuration}, "
                                 f"{config.run.duration_s:g} s in {elapsed:.2f} s "
                                 f"({config.run.duration_s / elapsed:.0f}x real time, {engine} engine)")
    if note:
        print(f"note: {note}")
    print(f"run directory: {out}")
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from telemu import launcher, realtime_loops, rundir
    from telemu.common import auth
    from telemu.config import load_config
    from telemu.report import print_summary

    config = load_config(args.config, overrides_from(args))
    try:
        secret = auth.read_key(args.key_file)
    except ValueError as e:
        raise StartupError("--key-file", str(e)) from None
    offsets = clock_offsets(args.clock_offset_ms)
    device = launcher.open_device(config)  # before the run directory: a bad device leaves nothing
    out = args.out or rundir.default_out(str(args.config or DEFAULT_PRESET), "run")
    made = not out.exists()
    rundir.prepare(out, args.force)
    before = set(os.listdir(out))
    interactive = not args.headless and sys.stdout.isatty()
    realtime_loops.prepare(config, keyed=secret is not None, spinner=interactive)
    try:
        summary = launcher.run(config, out, args.headless, sys.argv, args.key_file, offsets, device)
    except launcher.StartFailed as e:
        rundir.remove_new(out, before, made)  # no run was made: nothing may look like one
        print(f"telemu: the run did not start: {e}", file=sys.stderr)
        return EXIT_STOPPED.get(e.stopped_by, EXIT_FAILED)
    print_summary(summary, title=f"telemu run: {config.master.configuration}, "
                                 f"{summary['duration_s']:.1f} s in real time "
                                 f"(stopped by {summary['stopped_by']})")
    print(f"run directory: {out}")
    for warning in summary.get("warnings", []):
        print(f"telemu: {warning}", file=sys.stderr)
    failed = {n: c for n, c in summary["exit_codes"].items() if c != 0}
    if failed:
        print(f"telemu: processes exited abnormally: {failed}; see {out}/*.log", file=sys.stderr)
        return EXIT_FAILED
    if summary.get("warnings"):
        return EXIT_FAILED
    return EXIT_STOPPED.get(summary["stopped_by"], EXIT_OK)


def clock_offsets(given: list[str]) -> dict[str, float]:
    """--clock-offset-ms PROCESS=MS, each checked: {process: ms}."""
    from telemu.common.process import MAX_CLOCK_OFFSET_MS

    out = {}
    for item in given:
        name, _, value = item.partition("=")
        try:
            ms = float(value)
        except ValueError:
            ms = math.nan
        if name not in ("master", "slave", "netem") or not (math.isfinite(ms) and abs(ms) <= MAX_CLOCK_OFFSET_MS):
            raise StartupError("--clock-offset-ms", f"{item!r}: give PROCESS=MS, PROCESS one of master, slave, "
                                                    f"netem and MS a number in [-{MAX_CLOCK_OFFSET_MS:g}, "
                                                    f"{MAX_CLOCK_OFFSET_MS:g}]")
        out[name] = ms
    return out


def cmd_offset(args: argparse.Namespace) -> int:
    """`telemu offset`: a recorded run's clock offset (telemu/offset.py)."""
    from telemu import offset
    from telemu.common import recording as rec
    from telemu.common.clock_offset import MIN_SECONDS
    from telemu.config import load_config

    if len(args.run_dirs) > 2:
        raise StartupError("DIR", "give one directory, or two: the master's and the slave's")
    master_dir, slave_dir = args.run_dirs[0], args.run_dirs[-1]
    written = master_dir / rec.CONFIG_TOML
    config = load_config(args.config or (written if written.is_file() else None), overrides_from(args))
    rows, record = offset.analyse(master_dir, slave_dir, config.T, config.control_ticks * config.run.tick_ms,
                                  config.feedback_ticks * config.run.tick_ms)
    if record is None:
        raise NotARunDirectory(f"too few seconds in {', '.join(map(str, args.run_dirs))}'s arrival logs "
                               f"to estimate a clock offset (both directions for {MIN_SECONDS} s)")
    if args.json:
        print(json.dumps({**record, "per_second": [dict(zip(offset.COLUMNS, e.row(), strict=True)) for e in rows]},
                         indent=2, allow_nan=False))
    else:
        print(f"clock offset, slave minus master: {record['offset_ms']:+.3f} +- {record['uncertainty_ms']:.3f} ms "
              f"over {record['seconds']} s (within +-{record['bound_ms']:.0f} ms if the two paths' floors differ)")
        for direction, m in record["margins_ms"].items():
            print(f"  {direction}: playout margin {m['margin']:.2f} ms, the offset takes {m['taken']:.2f} ms")
        if record["netem"] is not None:
            n = record["netem"]
            print(f"netem's clock minus the master's: {n['offset_ms']:+.3f} +- {n['uncertainty_ms']:.3f} ms")
        if record["warning"]:
            print(f"telemu: WARNING: {record['warning']}", file=sys.stderr)
    return EXIT_FAILED if record["warning"] else EXIT_OK


def cmd_probe(args: argparse.Namespace) -> int:
    """`telemu probe` (telemu/probe.py)."""
    from telemu import probe

    return probe.main(args)


def cmd_report(args: argparse.Namespace) -> int:
    from telemu.report import load_summary, print_comparison, print_summary

    if args.verify:
        return _verify(args.run_dirs)
    summaries = [load_summary(d) for d in args.run_dirs]
    if args.json:
        print(json.dumps(summaries[0] if len(summaries) == 1 else
                         {str(d): s for d, s in zip(args.run_dirs, summaries, strict=True)}, indent=2, sort_keys=True))
    elif len(summaries) == 1:
        print_summary(summaries[0], title=f"telemu report: {args.run_dirs[0]}")
    else:
        print_comparison(args.run_dirs, summaries)
    return EXIT_OK


def _verify(run_dirs: list[Path]) -> int:
    """`telemu report --verify`: each run's files against its manifest's sizes and SHA-256."""
    from telemu import manifest

    differ = False
    for run_dir in run_dirs:
        held = manifest.read(run_dir)
        if held is None:
            raise NotARunDirectory(f"{run_dir} has no manifest telemu wrote ({manifest.MANIFEST_JSON}): "
                                   "it is not a run directory, or one written before telemu kept manifests")
        if not held.closed:
            print(f"{run_dir}: the run did not close (it is being written, or its writer was killed)")
            differ = True
            continue
        lines = manifest.changes(run_dir, held)
        differ |= bool(lines)
        print(f"{run_dir}: " + ("; ".join(lines) if lines else
                                f"the {len(held.files)} files are the ones telemu wrote (sizes and SHA-256)"))
    return EXIT_FAILED if differ else EXIT_OK


def _unverified(run_dir: Path) -> list[str]:
    """Why `run_dir`'s files may not be the ones telemu wrote (nothing if they are)."""
    from telemu import manifest

    held = manifest.read(run_dir)
    if held is None or not held.closed:
        return [f"{run_dir} has no closed manifest: whether its files are the ones telemu wrote is not known"]
    return [f"{run_dir}/{line}" for line in manifest.changes(run_dir, held)]


def cmd_plot(args: argparse.Namespace) -> int:
    from telemu import manifest
    from telemu.plot import plot_run

    written = plot_run(args.run_dir, zoom=args.zoom)
    manifest.add(args.run_dir, written)
    for path in written:
        print(path)
    return EXIT_OK


def cmd_ctl(args: argparse.Namespace) -> int:
    """Talk to a running netem's control endpoint."""
    from telemu.ctl import ctl

    return ctl(args)


def cmd_design(args: argparse.Namespace) -> int:
    """`telemu design`: each loop's margins, exact delay; eq. 11's M gains; the Nyquist figure."""
    from telemu import design, design_view
    from telemu.config import load_config
    from telemu.report import StdoutConsole

    if not 1.0 < args.ns <= 10.0:
        raise StartupError("--ns", "must be in (1, 10]")
    if args.settle is not None and not (math.isfinite(args.settle) and args.settle > 0):
        raise StartupError("--settle", "must be a number of seconds > 0")
    config = load_config(args.config, overrides_from(args))
    report = design.report(config, args.config or DEFAULT_PRESET, args.ns, args.settle)
    if args.json:  # every figure, nulls where one is not defined; no figure file
        print(json.dumps(report.table(), indent=2, allow_nan=False, default=jsonable))
        return 1 if report.unstable else 0
    console = StdoutConsole()
    design_view.show(console, report)
    out = args.out or Path("runs") / f"design-{Path(args.config or DEFAULT_PRESET).stem}"
    out.mkdir(parents=True, exist_ok=True)
    design.nyquist(config, out / "nyquist.png", args.ns, report.loops)
    console.print(f"Nyquist figure: {out / 'nyquist.png'}")
    design_view.warn_unstable(console, report)
    return 1 if report.unstable else 0


def cmd_config(args: argparse.Namespace) -> int:
    """`telemu config show`: the resolved config as TOML, every value (what config.toml holds)."""
    from telemu.common.config_files import to_toml
    from telemu.config import load_config

    config = load_config(args.config, overrides_from(args))
    print(to_toml(config.table()), end="")
    return 0


def cmd_maketable(args: argparse.Namespace) -> int:
    """`telemu maketable TRACE`: a tc-netem distribution table from measured values."""
    from telemu.common.tables import read_numbers
    from telemu.netem.dist_tables import format_table, make_table

    try:
        values = [row[0] for row in read_numbers(args.trace, 1)]
        table = make_table(values)
    except (OSError, ValueError) as e:
        raise StartupError("TRACE", f"{args.trace}: {getattr(e, 'strerror', None) or e}") from None
    print(format_table(table, "experimental"), end="")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    """`telemu sweep` and `telemu compare`: a grid × seeds in virtual time (docs/experiments.md)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from telemu import experiment as ex
    from telemu import experiment_report as report
    from telemu.common.recording import write_atomic
    from telemu.report import StdoutConsole

    configurations = args.configs if args.command == "compare" else [args.config or DEFAULT_PRESET]
    if len(set(configurations)) != len(configurations) or (args.command == "compare" and len(configurations) < 2):
        raise StartupError("CONFIG", "compare needs two or more different configurations")
    axes = ex.parse_vary(args.vary)
    overrides = list(args.overrides) + ([f"run.duration_s={args.duration!r}"] if args.duration else [])
    scenarios = ex.plan(configurations, axes, args.seeds, overrides)
    if args.command == "compare":
        ex.check_same_network(scenarios)
    out = args.out or Path("runs") / f"{args.command}-{Path(configurations[0]).stem}-{_stamp()}"
    manifest = {"command": args.command, "configurations": configurations,
                "vary": [[a.key, list(a.values)] for a in axes], "seeds": args.seeds,
                "overrides": overrides, "engine": args.engine}
    ex.check_manifest(out, manifest, args.force)
    results = ex.Results(out, axes)
    dask = args.scheduler or args.cluster  # None: local worker processes
    console = StdoutConsole()
    done_before = sum(results.done(s) for s in scenarios)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("ETA"), TimeRemainingColumn(), console=console, transient=False) as progress:
        task = progress.add_task(f"{args.command} {', '.join(configurations)}", total=len(scenarios),
                                 completed=done_before)
        ran = ex.run_scenarios(scenarios, axes, results, dask=dask,
                               workers=args.workers, engine=args.engine,
                               on_done=lambda n: progress.advance(task, n))
    if args.design:
        ex.design_columns(scenarios, results)
    rows = results.rewrite(scenarios)
    write_atomic(out / "results.md", report.markdown(rows, axes, configurations).encode())
    written = report.figures(rows, axes, configurations, out)
    if args.command == "compare":
        written.append(_overlay(scenarios, axes, configurations, args.overlay, out))
    unstable = sum(not report.is_stable(r) for r in rows)
    console.print(f"{len(rows)} runs ({ran} now, {len(rows) - ran} from before), {unstable} unstable; "
                  f"{out / ex.RESULTS_CSV}, {out / 'results.md'}, {len(written)} figures")
    return 0


def _overlay(scenarios, axes, configurations, cell_index: int, out: Path) -> Path:
    from telemu import experiment as ex
    from telemu import experiment_report as report

    cells = sorted({s.cell for s in scenarios}, key=[s.cell for s in scenarios].index)
    if not 0 <= cell_index < len(cells):
        raise StartupError("--overlay", f"must be a cell index in [0, {len(cells) - 1}]")
    chosen = cells[cell_index]
    runs = {s.configuration: ex.trajectories(s) for s in scenarios if s.cell == chosen and s.seed == 1}
    where = ", ".join(f"{a.key} = {v}" for a, v in zip(axes, chosen, strict=True)) or "the base config"
    return report.overlay(runs, f"{where}, seed 1: every configuration on the same network trace",
                          out / "overlay.png")


def _stamp() -> str:
    import datetime

    return datetime.datetime.now().strftime("%Y%m%d-%H%M%S")


def _add_experiment_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vary", action="append", default=[], metavar="KEY=V1,V2,...",
                   help="a config key and its values (TOML, as for --set); repeatable: the grid is "
                        "every combination")
    p.add_argument("--seeds", type=int, default=1, metavar="N",
                   help="replicates: run.seed = 1..N in every cell (default 1)")
    p.add_argument("--duration", type=float, metavar="S", help="each run's length (default: the config's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config value in every run; repeatable")
    p.add_argument("--out", type=Path, metavar="DIR",
                   help="where results.csv, results.md and the figures go; rerun with the same "
                        "arguments to resume (default: runs/<command>-<config>-<time>)")
    p.add_argument("--force", action="store_true", help="start again in --out, discarding what it holds")
    p.add_argument("--design", action="store_true",
                   help="add each cell's telemu design figures to results.csv (design.* columns; a few "
                        "seconds a cell)")
    p.add_argument("--engine", choices=("auto", "cores"), default="auto",
                   help="auto: the compiled kernel where it can (default); cores: the Python cores")
    p.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: one per core)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--cluster", choices=("local",),
                       help="run on a Dask LocalCluster started here (pip install -e '.[cluster]')")
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                       help="run on the Dask cluster of this scheduler (docs/experiments.md)")


def build_parser() -> argparse.ArgumentParser:
    from telemu import version

    parser = argparse.ArgumentParser(prog="telemu", description=__doc__)
    parser.add_argument("--version", action="version", version=version.line(),
                        help="telemu's version (and its git commit, run from a checkout)")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run master, slave and netem as three processes, with a dashboard",
                       description="Run master, slave and netem as three processes on 127.0.0.1, "
                                   "with a live dashboard, then write a summary and a run directory.",
                       epilog=RUN_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_config_args(p)
    p.add_argument("--headless", action="store_true", help="no dashboard: plain lines once a second")
    p.add_argument("--key-file", type=Path, metavar="PATH",
                   help="authenticate every port with this shared secret (or set $TELEMU_KEY); "
                        "docs/security.md")
    p.add_argument("--clock-offset-ms", action="append", default=[], metavar="PROCESS=MS",
                   help="run one process's clock MS ahead of the others (e.g. slave=5), a drill for the "
                        "clock offset estimate; repeatable")
    p.set_defaults(func=cmd_run)

    for name in PROCESS_COMMANDS:
        sub.add_parser(name, help=f"run the {name} process alone (see telemu {name} --help)",
                       add_help=False)

    p = sub.add_parser("sim", help="run in virtual time (deterministic, fast)",
                       description="Run the same cores in virtual time: deterministic, and much "
                                   "faster than real time. Writes a run directory and prints the metrics.")
    _add_config_args(p)
    p.add_argument("--replay", type=Path, metavar="RUN_DIR",
                   help="re-run a recorded run from its arrival logs, under its own config, and print "
                        "the largest trajectory difference (rad)")
    p.add_argument("--engine", choices=("auto", "compiled", "cores"), default="auto",
                   help="compiled: the numba kernel, byte-identical to the cores and much faster; "
                        "cores: the Python cores that real time runs; auto: compiled where it can (default)")
    p.set_defaults(func=cmd_sim)

    from telemu.ctl import add_arguments
    p = sub.add_parser("ctl", help="read a running netem's stats, or change its impairments live")
    add_arguments(p)
    p.set_defaults(func=cmd_ctl)

    p = sub.add_parser("sweep", help="a grid of config values x seeds in virtual time: tables, figures",
                       description="Run every combination of the --vary values, for --seeds seeds "
                                   "each, in virtual time; write results.csv, results.md and figures.")
    p.add_argument("config", nargs="?", default=None, metavar="CONFIG",
                   help=f"a TOML file or a preset (default: {DEFAULT_PRESET})")
    _add_experiment_args(p)
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("compare", help="several configurations over one grid, on identical network traces",
                       description="Run each configuration over the same grid and seeds: in each cell "
                                   "and seed every configuration meets the same network trace.")
    p.add_argument("configs", nargs="+", metavar="CONFIG", help="two or more TOML files or presets")
    _add_experiment_args(p)
    p.add_argument("--overlay", type=int, default=0, metavar="CELL",
                   help="the cell (0-based, in grid order) whose seed-1 runs overlay.png draws (default 0)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("design", help="each loop's margins with the exact delay; eq. 11's gains; Nyquist",
                       description="Analyse the config's loops as implemented (discrete, exact delay): "
                                   "gain, phase and delay margins, peak sensitivity and closed-loop "
                                   "stability; the ASP's M gains by eq. 11; the Nyquist figure (fig. 4). "
                                   "Exit status 1 when a loop is unstable (docs/design-analysis.md).")
    p.add_argument("config", nargs="?", default=None, metavar="CONFIG",
                   help=f"a TOML file or a preset (default: {DEFAULT_PRESET})")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config value; repeatable")
    p.add_argument("--ns", type=float, default=1.5, metavar="N_S",
                   help="the sensitivity N_s for eq. 11's gains (eq. 12-13; 1.3-2 is reasonable; default 1.5)")
    p.add_argument("--json", action="store_true",
                   help="print every figure of every loop as JSON (null where a margin is not defined) "
                        "and write no figure")
    p.add_argument("--settle", type=float, default=None, metavar="S",
                   help="flag a mode outside the loops (the SMO's observer error, ...) slower than S seconds "
                        "(default: the run's duration)")
    p.add_argument("--out", type=Path, metavar="DIR", help="where nyquist.png goes (default: runs/design-<config>)")
    p.set_defaults(func=cmd_design)

    p = sub.add_parser("config", help="print a config as it resolves: every key, a tc line's keys too")
    p.add_argument("action", choices=("show",), help="show: print the resolved config as TOML")
    p.add_argument("config", nargs="?", default=None, metavar="CONFIG",
                   help=f"a TOML file or a preset (default: {DEFAULT_PRESET})")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config value, e.g. --set netem.master_to_slave.tc=\"delay 100ms 10ms\"")
    p.set_defaults(func=cmd_config)

    p = sub.add_parser("maketable", help="a tc-netem distribution table (.dist) from measured delays",
                       description="Build a distribution table from measured values, as iproute2's "
                                   "maketable does, and print it: use it as `distribution FILE` in "
                                   "a tc line, for telemu or for tc-netem (docs/netem.md).")
    p.add_argument("trace", type=Path, metavar="TRACE",
                   help="a file of values, one per line (or the first column of a CSV), any unit")
    p.set_defaults(func=cmd_maketable)

    p = sub.add_parser("report", help="a run's metrics as a table or JSON; several runs side by side")
    p.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR",
                   help="one or more run directories (their metrics are recomputed from the CSVs)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--verify", action="store_true",
                   help="check instead that each run's files are the ones telemu wrote (its manifest's "
                        "sizes and SHA-256); exit 1 if any differ")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("offset", help="the clock offset between master and slave of a real-time run, from "
                                      "their arrival logs (processes on several hosts: docs/realtime.md)",
                       description="Estimate how far the slave's clock ran ahead of the master's, from the "
                                   "one-way delays in master_arrivals and slave_arrivals (the minimum-delay "
                                   "filter of both directions), with its uncertainty, and what it takes of each "
                                   "direction's playout margin. Exit status 1 when it takes too much.")
    p.add_argument("run_dirs", type=Path, nargs="+", metavar="DIR",
                   help="the directory holding both arrival logs, or the master's and then the slave's")
    p.add_argument("--config", default=None, metavar="CONFIG",
                   help=f"the run's config, for its tick and regulated delays (default: DIR's config.toml, "
                        f"else {DEFAULT_PRESET})")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config value; repeatable")
    p.add_argument("--json", action="store_true", help="print the estimate as JSON")
    p.set_defaults(func=cmd_offset)

    from telemu.probe import add_arguments as probe_arguments
    p = sub.add_parser("probe", help="measure a real link both ways at the run's rate, then emulate it",
                       description="On one host, telemu probe --listen HOST:PORT --peer HOST:PORT; on the other, "
                                   "telemu probe HOST:PORT --duration S --out DIR: probes of a control datagram's size "
                                   "at the run's tick, answered with replies of a feedback datagram's size. DIR gets "
                                   "each direction's one-way delays (offset-corrected) as a trace netem replays, a "
                                   ".dist table, probe.json (percentiles, loss with its interval, bursts, reordering, "
                                   "duplicates), histogram.png and emulate.toml. --from-ping and --from-irtt make "
                                   "the same from records you have (docs/netem.md).")
    probe_arguments(p)
    p.set_defaults(func=cmd_probe)

    p = sub.add_parser("plot", help="PNG figures of a run, in the manner of the paper's figs. 9-12")
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="the run directory; the PNGs go into it")
    p.add_argument("--zoom", type=float, nargs=2, metavar=("T0", "T1"),
                   help="the zoom window, s (default: around the first reference change)")
    p.set_defaults(func=cmd_plot)
    return parser


PROCESS_COMMANDS = ("master", "slave", "netem")


def run_process(name: str, argv: list[str]) -> int:
    """`telemu master|slave|netem ...`: the same as `python -m telemu.master|slave|netem ...`."""
    import importlib

    shell = importlib.import_module(f"telemu.{name}.shell")
    return shell.main(argv, prog=f"telemu {name}")


def _timed(fn, *args, **kwargs):
    import time

    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    """The command; every failure is one line on stderr and its exit status (docs/realtime.md)."""
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in PROCESS_COMMANDS:
        return run_process(argv[0], argv[1:])
    args = build_parser().parse_args(argv)
    from telemu.virtual_driver import NotReplayable

    try:
        return args.func(args)
    except ConfigError as e:
        return _fail(blame_flag(e, args), EXIT_USAGE)
    except (StartupError, BadRunFile) as e:  # a bad command line, config, --out or file read
        return _fail(e, EXIT_USAGE)
    except NotReplayable as e:  # the run reads, and cannot be replayed exactly
        return _fail(e, EXIT_FAILED)
    except BrokenPipeError:  # `telemu ... | head`: the reader is gone, quietly, as any Unix tool
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    except KeyboardInterrupt:
        return EXIT_STOPPED["SIGINT"]


def _fail(error: Exception, status: int) -> int:
    print(f"telemu: {error}", file=sys.stderr)
    return status


if __name__ == "__main__":
    sys.exit(main())
