"""The `telemu` command: run, sim, report, plot, and the master, slave and netem processes."""

from __future__ import annotations

import argparse
import datetime
import json
import sys
from pathlib import Path

from common.config import ConfigError, load_config, resolve_path


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", default=None,
                   help="a TOML file or a preset name from configs/ (default: paper-asp-noload)")
    p.add_argument("--duration", type=float, metavar="S", help="run for S seconds")
    p.add_argument("--seed", type=int, metavar="N", help="run seed (netem fates derive from it)")
    p.add_argument("--out", type=Path, metavar="DIR", help="run directory (default: runs/<name>-<time>)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override a config value, e.g. --set master.smo.c=5; repeatable")


def _load(args: argparse.Namespace):
    overrides = list(args.overrides)
    if args.duration is not None:
        overrides.append(f"run.duration_s={args.duration!r}")
    if args.seed is not None:
        overrides.append(f"run.seed={args.seed}")
    return load_config(args.config, overrides)


def _default_out(args: argparse.Namespace, mode: str) -> Path:
    name = resolve_path(args.config).stem
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{name}-{mode}-{stamp}"


def cmd_sim(args: argparse.Namespace) -> int:
    from common.recording import CONFIG_TOML
    from telemu import sim
    from telemu.report import print_summary

    if args.replay is not None:
        config = load_config(args.replay / CONFIG_TOML, args.overrides)
        (result, gap), elapsed = sim.timed(sim.replay, args.replay, config)
        out = args.out or args.replay.parent / f"{args.replay.name}-replay"
        sim.write_run(result, out, mode="replay")
        print(f"replayed {args.replay} in {elapsed:.2f} s: "
              f"max |theta_act - recorded| = {gap:.3e} rad")
        print(f"run directory: {out}")
        return 0
    config = _load(args)
    result, elapsed = sim.timed(sim.simulate, config)
    out = args.out or _default_out(args, "sim")
    summary = sim.write_run(result, out)
    print_summary(summary, title=f"telemu sim: {config.master.configuration}, "
                                 f"{config.run.duration_s:g} s in {elapsed:.2f} s "
                                 f"({config.run.duration_s / elapsed:.0f}x real time)")
    print(f"run directory: {out}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from telemu import launcher
    from telemu.report import print_summary

    config = _load(args)
    if args.key_file is not None and not args.key_file.is_file():
        print(f"telemu: --key-file: no file {args.key_file}", file=sys.stderr)
        return 2
    out = args.out or _default_out(args, "run")
    summary = launcher.run(config, out, args.headless, sys.argv, args.key_file)
    print_summary(summary, title=f"telemu run: {config.master.configuration}, "
                                 f"{summary['duration_s']:.1f} s in real time "
                                 f"(stopped by {summary['stopped_by']})")
    print(f"run directory: {out}")
    failed = {n: c for n, c in summary["exit_codes"].items() if c != 0}
    if failed:
        print(f"telemu: processes exited abnormally: {failed}; see {out}/*.log", file=sys.stderr)
        return 1
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from telemu.report import load_summary, print_summary

    from telemu.report import print_comparison

    summaries = [load_summary(d) for d in args.run_dirs]
    if args.json:
        print(json.dumps(summaries[0] if len(summaries) == 1 else
                         {str(d): s for d, s in zip(args.run_dirs, summaries)}, indent=2, sort_keys=True))
    elif len(summaries) == 1:
        print_summary(summaries[0], title=f"telemu report: {args.run_dirs[0]}")
    else:
        print_comparison(args.run_dirs, summaries)
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from telemu.plot import plot_run

    for path in plot_run(args.run_dir, zoom=args.zoom):
        print(path)
    return 0


def cmd_ctl(args: argparse.Namespace) -> int:
    """Talk to a running netem's control endpoint."""
    import socket

    from common.config import apply_overrides
    from common.shell import parse_address

    if args.op == "stats":
        request = {"op": "stats"}
    else:
        if not args.direction or not args.changes:
            print("telemu ctl: set needs a direction and KEY=VALUE changes", file=sys.stderr)
            return 2
        request = {"op": "set", "direction": args.direction,
                   "config": apply_overrides({}, args.changes)}
    address = parse_address(args.address)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(args.timeout)
        sock.sendto(json.dumps(request).encode(), address)
        try:
            reply = json.loads(sock.recv(65536))
        except socket.timeout:
            print(f"telemu ctl: no reply from {args.address} in {args.timeout} s", file=sys.stderr)
            return 1
    print(json.dumps(reply, indent=2, sort_keys=True))
    return 0 if reply.get("ok") else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="telemu", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run master, slave and netem as three processes, with a dashboard")
    _add_config_args(p)
    p.add_argument("--headless", action="store_true", help="no dashboard: plain lines once a second")
    p.add_argument("--key-file", type=Path, metavar="PATH",
                   help="authenticate master-slave datagrams with this shared key (HMAC-SHA256)")
    p.set_defaults(func=cmd_run)

    for name in PROCESS_COMMANDS:
        sub.add_parser(name, help=f"run the {name} process alone (see telemu {name} --help)",
                       add_help=False)

    p = sub.add_parser("sim", help="run in virtual time (deterministic, fast)")
    _add_config_args(p)
    p.add_argument("--replay", type=Path, metavar="RUN_DIR",
                   help="re-run a recorded run from its per-packet delivery ticks")
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("ctl", help="read a running netem's stats, or change its impairments live")
    p.add_argument("address", metavar="HOST:PORT", help="netem's --control address (telemu run shows it)")
    p.add_argument("op", choices=("stats", "set"))
    p.add_argument("direction", nargs="?", choices=("master_to_slave", "slave_to_master"))
    p.add_argument("changes", nargs="*", metavar="KEY=VALUE",
                   help="e.g. loss.p=0.3  'delay={kind=\"constant\", delay_ms=200}'")
    p.add_argument("--timeout", type=float, default=2.0)
    p.set_defaults(func=cmd_ctl)

    p = sub.add_parser("report", help="a run's metrics as a table or JSON; several runs side by side")
    p.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("plot", help="PNG figures of a run, in the manner of the paper's figs. 9-12")
    p.add_argument("run_dir", type=Path)
    p.add_argument("--zoom", type=float, nargs=2, metavar=("T0", "T1"),
                   help="the zoom window in s (default: around the first reference change)")
    p.set_defaults(func=cmd_plot)
    return parser


PROCESS_COMMANDS = ("master", "slave", "netem")


def run_process(name: str, argv: list[str]) -> int:
    """`telemu master|slave|netem ...`: the same as `python -m master|slave|netem ...`."""
    import runpy

    sys.argv = [f"telemu {name}", *argv]
    try:
        runpy.run_module(name, run_name="__main__")
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else 0
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in PROCESS_COMMANDS:
        return run_process(argv[0], argv[1:])
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        print(f"telemu: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"telemu: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
