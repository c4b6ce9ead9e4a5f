"""The `hunt` command line. For now one subcommand: `hunt sim SCENARIO`, the in-process run.

Exit status: 0 success, 2 bad usage or scenario (one line "hunt: error: ..." on stderr),
1 an output file could not be written, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from agent.scenario import ScenarioError
from tools.scenario_files import BUILTINS, load_scenario

PROG = "hunt"
# summary keys printed first and last; everything else keeps summarize()'s order in between
FIRST_KEYS = ("scenario", "robots", "seed", "duration_s", "steps", "clock", "window_s")
LAST_KEYS = ("wall_s", "realtime_factor")


class UsageError(Exception):
    """A command-line error (argparse's or ours), printed as one line with exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Decentralized car-like multi-robot pursuit (follow, hunt, cover).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    sim = sub.add_parser(
        "sim",
        help="run a scenario in one process (no network) and print its metrics",
        description=(
            "Run SCENARIO in one process with no network and print a summary of its metrics. "
            "Overrides apply in this order: the scenario file, each --set, then --robots, "
            "--duration and --seed."
        ),
    )
    sim.add_argument(
        "scenario",
        metavar="SCENARIO",
        help=f"a built-in scenario ({', '.join(BUILTINS)}) or the path of a .toml scenario file",
    )
    sim.add_argument(
        "--robots",
        type=int,
        metavar="N",
        help="number of robots at t = 0 (sets run.robots; default: the scenario's value); "
        "robots beyond initial.robots start by the seeded spawn rule",
    )
    sim.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="simulated time in seconds (sets run.duration_s; default: the scenario's value)",
    )
    sim.add_argument(
        "--seed",
        type=int,
        metavar="K",
        help="random seed, >= 0 (sets run.seed; default: the scenario's value)",
    )
    sim.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="TABLE.KEY=VALUE",
        help="override one scenario value, e.g. --set control.kp=4 or "
        "--set 'run.window_s=[50, 100]'; VALUE is read as TOML, else as a bare string; "
        "repeatable (default: none)",
    )
    sim.add_argument(
        "--json",
        action="store_true",
        help="print the summary as one JSON object on stdout instead of a table (default: table)",
    )
    sim.add_argument(
        "--plots",
        metavar="DIR",
        help="also write the figures into DIR, created if missing (default: no figures)",
    )
    sim.add_argument(
        "--trajectory",
        metavar="FILE.npz",
        help="also save the true states (t, robots, target) as a NumPy .npz file "
        "(default: not saved)",
    )
    sim.set_defaults(func=cmd_sim)
    return parser


# --------------------------------------------------------------------------------- output


def _jsonable(value: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays -> Python, tuples -> lists, NaN/inf -> None."""
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def order_summary(summary: dict) -> dict:
    """`summary` with FIRST_KEYS first, LAST_KEYS last, the rest in their order between."""
    first = {k: summary[k] for k in FIRST_KEYS if k in summary}
    last = {k: summary[k] for k in LAST_KEYS if k in summary}
    middle = {k: v for k, v in summary.items() if k not in first and k not in last}
    return {**first, **middle, **last}


def _format_value(value: Any) -> str:
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        value = value.tolist()
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_format_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_format_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, Any]]:
    rows = []
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            rows.extend(_flatten(value, f"{name}."))
        else:
            rows.append((name, value))
    return rows


def format_summary(summary: dict) -> str:
    """One aligned line per metric; nested dicts as "a.b", floats to 4 significant digits."""
    rows = _flatten(summary)
    width = max((len(name) for name, _ in rows), default=0)
    return "\n".join(f"{name:<{width}}  {_format_value(value)}" for name, value in rows)


# ------------------------------------------------------------------------------- commands


def cmd_sim(args: argparse.Namespace) -> int:
    scenario = load_scenario(
        args.scenario, sets=args.sets, robots=args.robots, duration=args.duration, seed=args.seed
    )
    from tools.metrics import summarize  # imported only once the scenario is valid
    from tools.sim import run

    start = time.perf_counter()
    log = run(scenario, progress=sys.stderr.isatty())
    wall_s = time.perf_counter() - start

    summary = dict(summarize(log))
    duration_s = scenario.run.duration_s
    summary["duration_s"] = duration_s
    summary["steps"] = len(log.t) - 1
    summary["wall_s"] = wall_s
    summary["realtime_factor"] = duration_s / wall_s if wall_s > 0 else math.inf
    summary = order_summary(summary)

    status = 0
    if args.trajectory:
        try:
            log.save_trajectory(args.trajectory)
        except OSError as e:
            print(
                f"{PROG}: error: cannot write trajectory {args.trajectory}: {e.strerror}",
                file=sys.stderr,
            )
            status = 1
    if args.plots:
        from tools.plots import write_figures

        try:
            Path(args.plots).mkdir(parents=True, exist_ok=True)
            write_figures(log, args.plots)
        except OSError as e:
            print(
                f"{PROG}: error: cannot write figures to {args.plots}: {e.strerror}",
                file=sys.stderr,
            )
            status = 1

    if args.json:
        print(json.dumps(_jsonable(summary)))
    else:
        print(format_summary(summary))
    return status


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return args.func(args)
    except (UsageError, ScenarioError) as e:
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help / --version: argparse exits 0 after printing
        return e.code if isinstance(e.code, int) else 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
